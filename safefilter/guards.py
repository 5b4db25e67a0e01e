"""Guards: discrete-time checks on the filter's next input (docs/design.md §2.2).

The ICBF condition ``ḣ ≥ −γ(h)`` is a continuous-time statement; the filter
applies ``u_next = u + Δt(φ + v*)`` for a whole period Δt. A guard looks at that
step and, where it would break something the condition cannot see, shortens it
or moves it toward a backup input, and says so (``FilterResult.guarded``).

- ``InputSetGuard(input_set)``: ``u_next`` stays in the known input set U (a
  ``Box`` or a ``Ball``): the step ``u → u_next`` is shortened along its own
  direction to end on ∂U (projected onto U when u itself is outside).
- ``BarrierGuard()``: the new input may not leave the barrier's safe set at the
  current state, ``min_i h_i(x, u_next) ≥ min(0, min_i h_i(x, u))``; bisection on
  the step's fraction s ∈ [0, 1].
- ``LookaheadGuard(backup_input=None, margin=0.0)``: with the filter's own model,
  ``x⁺ = x + Δt F(x, u_next)`` must keep ``min_i h_i(x⁺, u_next) ≥ τ`` and
  ``min_i h_i(x⁺, u_b) ≥ τ`` with ``τ = min(μ, max(0, min_i h_i(x, u_b)))``; a step
  that does not is moved toward the backup input ``u_b`` by bisection (to u_b
  itself when nothing passes). u_b defaults to the centre of the input-set
  guard's set.

A filter runs its guards in this order (input set, barrier, look-ahead) whatever
the order of its ``guards=[...]`` list: each later guard keeps what the earlier
ones checked. Each bisection is warm-started from the fraction the guard ended on
at the previous step (``ICBFFilter(warm_start=True)``; ``reset()`` forgets it).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from solvers.exceptions import ProblemError

from .sets import Ball, Box

__all__ = [
    "BarrierGuard",
    "Guard",
    "GuardStep",
    "InputSetGuard",
    "LookaheadGuard",
    "last_passing",
    "order_guards",
]

Values = Callable[[np.ndarray, np.ndarray], Any]


@dataclass(eq=False)
class GuardStep:
    """What the guards of one filter step share.

    ``x`` (n,) the state, ``u`` (m,) the input before the step, ``h_now`` (k,) the
    barrier rows at (x, u); ``values(x, u) -> (k,)`` the barrier's values without
    gradients; ``dynamics(x, u) -> (n,)`` the filter's model; ``dt`` (s);
    ``barrier_guarded`` whether a ``BarrierGuard`` runs in this filter; ``hints``
    the warm-start fractions per guard name (None: no warm start).
    """

    x: np.ndarray
    u: np.ndarray
    h_now: np.ndarray
    values: Values
    dynamics: Any
    dt: float
    barrier_guarded: bool
    hints: dict[str, float] | None = field(default=None)

    def bisect(
        self, name: str, ok: Callable[[np.ndarray], bool], good: np.ndarray, bad: np.ndarray, b: int
    ) -> np.ndarray:
        """``last_passing`` with guard ``name``'s warm start; records the new fraction."""
        hint = None if self.hints is None else self.hints.get(name)
        point, fraction = last_passing(ok, good, bad, b, hint)
        if self.hints is not None:
            self.hints[name] = fraction
        return point


MODEL_FAILURES = (ArithmeticError, ValueError)
"""What a model may raise at an extreme point; a guard counts such a point as failing."""


def evaluate(fn: Callable[..., Any], *args: np.ndarray) -> np.ndarray | None:
    """``fn(*args)`` as a float array, or None when it raises an arithmetic error or
    holds NaN/inf (a point a guard must not accept)."""
    try:
        out = np.asarray(fn(*args), dtype=float)
    except MODEL_FAILURES:
        return None
    return out if bool(np.all(np.isfinite(out))) else None


def passes(values: Values, x: np.ndarray, u: np.ndarray, threshold: float) -> bool:
    """Every barrier value at (x, u) is finite and ≥ ``threshold``."""
    h = evaluate(values, x, u)
    return h is not None and float(np.min(h)) >= threshold


def last_passing(
    ok: Callable[[np.ndarray], bool],
    good: np.ndarray,
    bad: np.ndarray,
    bisections: int,
    hint: float | None = None,
) -> tuple[np.ndarray, float]:
    """The point of the segment ``good → bad`` nearest ``bad`` that passes ``ok``, to
    within δ = 2⁻ᵇ of its length (b = ``bisections``), and its fraction s.

    ``good`` passes and ``bad`` does not; the answer's s passes (or is 0) and s + δ
    fails (or is 1). A ``hint`` (the fraction this guard ended on at the previous
    step) is tried first and kept when it is such a boundary already (1–2
    evaluations instead of b). Where ``ok`` is monotone along the segment there is
    one such s on the δ-grid, so the answer is the plain bisection's either way.
    """
    step = bad - good
    if hint is not None and 0.0 <= hint < 1.0:
        up = hint + 2.0**-bisections
        if (hint == 0.0 or ok(good + hint * step)) and (up >= 1.0 or not ok(good + up * step)):
            return good + hint * step, hint
    lo, hi = 0.0, 1.0
    for _ in range(bisections):
        mid = 0.5 * (lo + hi)
        if ok(good + mid * step):
            lo = mid
        else:
            hi = mid
    return good + lo * step, lo


def _positive_int(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ProblemError(f"{name} must be an int >= 1, got {value!r}")
    return int(value)


@dataclass(frozen=True, eq=False)
class InputSetGuard:
    """Keep the next input in the known input set U.

    Parameters
    ----------
    input_set : Box or Ball
        U ⊂ Rᵐ. A step ``u → u_next`` that would leave U is shortened to
        ``u + s(u_next − u)`` with the largest s ∈ [0, 1] inside U; when u itself
        is on ∂U or outside U, ``u_next`` is projected onto U (radially for a ball,
        clipped for a box), so the step's components along ∂U are kept.
    """

    input_set: Any
    name: ClassVar[str] = "input_set"
    rank: ClassVar[int] = 0

    def __post_init__(self) -> None:
        if not isinstance(self.input_set, (Box, Ball)):
            raise ProblemError(
                f"InputSetGuard input_set must be a safefilter Box or Ball, got "
                f"{type(self.input_set).__name__}"
            )

    def apply(self, step: GuardStep, u_next: np.ndarray) -> tuple[np.ndarray, bool]:
        """``(u_next in U, changed)`` for the step ``step.u → u_next``."""
        if isinstance(self.input_set, Ball):
            return self._ball(step.u, u_next)
        return self._box(step.u, u_next)

    def _ball(self, u: np.ndarray, u_next: np.ndarray) -> tuple[np.ndarray, bool]:
        c, r = self.input_set.center, self.input_set.radius
        d = u_next - c
        d_max = float(np.max(np.abs(d)))
        if d_max <= r and float(d @ d) <= r * r:
            return u_next, False
        # Lengths are taken after dividing by the largest entry, so a step of any
        # finite size neither overflows (inf/inf) nor underflows r away.
        e, step = u - c, u_next - u
        step_max = float(np.max(np.abs(step)))
        inside = float(np.max(np.abs(e))) < r and float(e @ e) < r * r
        if not inside or step_max == 0.0:  # u itself is on or outside ∂U: project radially
            unit_d = d / d_max
            return c + unit_d * (r / math.sqrt(float(unit_d @ unit_d))), True
        unit = step / step_max
        unit = unit / math.sqrt(float(unit @ unit))
        b, cc = float(e @ unit), float(e @ e) - r * r  # |e + t·unit| = r at t ≥ 0
        t = -b + math.sqrt(max(b * b - cc, 0.0))
        return u + t * unit, True

    def _box(self, u: np.ndarray, u_next: np.ndarray) -> tuple[np.ndarray, bool]:
        lo, hi = self.input_set.lo, self.input_set.hi
        if bool(np.all((u_next >= lo) & (u_next <= hi))):
            return u_next, False
        if not bool(np.all((u > lo) & (u < hi))):  # u on or outside ∂U: project
            return np.clip(u_next, lo, hi), True
        step = u_next - u
        s = 1.0
        for j in range(step.size):  # the first face the segment crosses
            if step[j] > 0.0:
                s = min(s, (hi[j] - u[j]) / step[j])
            elif step[j] < 0.0:
                s = min(s, (lo[j] - u[j]) / step[j])
        return np.clip(u + max(s, 0.0) * step, lo, hi), True


@dataclass(frozen=True, eq=False)
class BarrierGuard:
    """Keep the new input inside the barrier's safe set at the current state.

    A step is shortened (bisection on its fraction s) until
    ``min_i h_i(x, u_next) ≥ min(0, min_i h_i(x, u))``: the input is part of the
    ICBF's state, and a nominal that jumps moves u by Δt·φ in one step, beyond
    what the linearised condition saw. One barrier evaluation per step when the
    step passes.

    Parameters
    ----------
    bisections : int
        b: the step is kept to within 2⁻ᵇ of the largest passing fraction.
    """

    bisections: int = 12
    name: ClassVar[str] = "barrier"
    rank: ClassVar[int] = 1

    def __post_init__(self) -> None:
        _positive_int("BarrierGuard bisections", self.bisections)

    def apply(self, step: GuardStep, u_next: np.ndarray) -> tuple[np.ndarray, bool]:
        """``(u_next, shortened)``."""
        values, x = step.values, step.x
        threshold = min(0.0, float(np.min(step.h_now)))

        def ok(candidate: np.ndarray) -> bool:
            return passes(values, x, candidate, threshold)

        if ok(u_next):
            return u_next, False
        return step.bisect(self.name, ok, step.u, u_next, self.bisections), True


@dataclass(frozen=True, eq=False)
class LookaheadGuard:
    """Check the step in discrete time on the filter's own model.

    With ``x⁺ = x + Δt F(x, u_next)`` and ``τ = min(μ, max(0, min_i h_i(x, u_b)))`` a
    step passes when ``min_i h_i(x⁺, u_next) ≥ τ`` and ``min_i h_i(x⁺, u_b) ≥ τ``;
    with a ``BarrierGuard`` in the filter a candidate off the step must also pass
    that guard's test at x. A step that fails is moved toward u_b by bisection to
    the first passing fraction, or to u_b itself when u_b fails. A learned h_θ
    trained on labels falls to zero in a wall thinner than one step: the
    continuous-time condition cannot see it, one predicted step can. The backup
    test keeps the state out of places where even u_b fails (it would wait there).

    Parameters
    ----------
    backup_input : (m,) array or None
        u_b; None is the centre of the filter's ``InputSetGuard`` set.
    margin : float
        μ ≥ 0, in units of h.
    bisections : int
        b: the back-off toward u_b is kept to within 2⁻ᵇ.
    """

    backup_input: Any = None
    margin: float = 0.0
    bisections: int = 6
    name: ClassVar[str] = "lookahead"
    rank: ClassVar[int] = 2

    def __post_init__(self) -> None:
        margin = float(self.margin)
        if not (math.isfinite(margin) and margin >= 0.0):
            raise ProblemError(
                f"LookaheadGuard margin must be finite and >= 0, got {self.margin!r}"
            )
        object.__setattr__(self, "margin", margin)
        _positive_int("LookaheadGuard bisections", self.bisections)
        if self.backup_input is not None:
            backup = np.asarray(self.backup_input, dtype=float).reshape(-1)
            if backup.size == 0 or not np.all(np.isfinite(backup)):
                raise ProblemError(
                    f"LookaheadGuard backup_input must be a finite (m,) array, got "
                    f"{self.backup_input!r}"
                )
            object.__setattr__(self, "backup_input", backup)

    def resolve_backup(self, input_set: Any) -> np.ndarray:
        """u_b: ``backup_input``, else the centre of ``input_set``."""
        if self.backup_input is not None:
            return np.asarray(self.backup_input)
        if input_set is None:
            raise ProblemError(
                "LookaheadGuard needs a backup input: pass LookaheadGuard(backup_input=...) "
                "or put an InputSetGuard in the same guards list (its centre is the default)"
            )
        return np.asarray(input_set.center, dtype=float).reshape(-1)

    def apply(
        self, step: GuardStep, u_next: np.ndarray, backup: np.ndarray
    ) -> tuple[np.ndarray, bool]:
        """``(u_next, backed_off)`` with u_b = ``backup`` (m,)."""
        values, dyn, dt, x = step.values, step.dynamics, step.dt, step.x
        mu = self.margin
        tau: list[float] = []  # τ, evaluated only when a value falls below μ (τ ≤ μ)

        def above(h: np.ndarray | None) -> bool:
            """All finite (not None) and ≥ τ; a value ≥ μ passes without τ."""
            if h is None:
                return False
            lowest = float(np.min(h))
            if lowest >= mu:
                return True
            if not tau:
                at_backup = evaluate(values, x, backup)
                floor = 0.0 if at_backup is None else float(np.min(at_backup))
                tau.append(min(mu, max(0.0, floor)))
            return lowest >= tau[0]

        def predicted_safe(candidate: np.ndarray) -> bool:
            f = evaluate(dyn, x, candidate)
            if f is None:
                return False
            x_next = x + dt * f
            h = evaluate(values, x_next, candidate)
            if h is None or not above(h):
                return False
            return candidate is backup or above(evaluate(values, x_next, backup))

        # u_next has passed the barrier guard's test at x already: only x⁺ is new
        if predicted_safe(u_next):
            return u_next, False
        # candidates off the step must also pass the barrier guard's test at x
        now = min(0.0, float(np.min(step.h_now))) if step.barrier_guarded else None

        def ok(candidate: np.ndarray) -> bool:
            return predicted_safe(candidate) and (now is None or passes(values, x, candidate, now))

        if not ok(backup):
            return backup.copy(), True
        return step.bisect(self.name, ok, backup, u_next, self.bisections), True


Guard = InputSetGuard | BarrierGuard | LookaheadGuard
"""A guard object of this module."""


def order_guards(guards: Any) -> tuple[Any, ...]:
    """The guards in their run order (input set, barrier, look-ahead), each at most once.

    Raises ``ProblemError`` on an object that is not a guard of this module, or on a
    guard kind given twice.
    """
    if guards is None:
        return ()
    if isinstance(guards, (InputSetGuard, BarrierGuard, LookaheadGuard)):
        guards = [guards]
    try:
        items = list(guards)
    except TypeError as exc:
        raise ProblemError(f"guards must be a list of guard objects, got {guards!r}") from exc
    seen: dict[str, Any] = {}
    for guard in items:
        if not isinstance(guard, (InputSetGuard, BarrierGuard, LookaheadGuard)):
            raise ProblemError(
                "guards must hold InputSetGuard, BarrierGuard or LookaheadGuard objects, got "
                f"{type(guard).__name__}"
            )
        if guard.name in seen:
            raise ProblemError(f"guards holds two {type(guard).__name__}s; give each kind once")
        seen[guard.name] = guard
    return tuple(sorted(seen.values(), key=lambda g: g.rank))
