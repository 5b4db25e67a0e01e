"""The ICBF safety filter: from (x, u) to a safe next input (docs/design.md §1–2).

Each step computes the barrier rows at (x, u), forms ``p = (∂h/∂u)ᵀ`` and
``q = −(∂h/∂x·F + ∂h/∂u·φ + γ(h))``, solves::

    v* = argmin ‖v‖²  s.t.  pᵀv ≥ q  (+ bounds, slack; solvers.ICBFProblem)

and updates the input by the integral law with zero-order hold::

    u ← u + Δt (φ(x, u) + v*)              input_update="integral" (default)
    u ← π(x) + Δt v*(x, π(x))              input_update="paper" (eq. u_safe_neural)

``mode="closed_form"`` combines k rows by the soft-min and uses
``v* = max(q,0)/‖p‖² · p``; ``mode="qp"`` keeps every row and solves the
explicit QP with any back-end. The filter never returns NaN: a model that
returns non-finite values, or a failed solve, yields the documented fallback
(solvers.fallback; v = 0 when the model itself is non-finite) and says so.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from solvers import ICBFProblem, ICBFSolution, Status, default_solver, get_backend
from solvers import solve as solve_qp
from solvers._validate import as_bound_array
from solvers.closed_form import closed_form
from solvers.exceptions import ProblemError

from .class_k import as_class_k
from .icbf import p_q, soft_min
from .protocols import BarrierRows

__all__ = ["ICBFFilter", "FilterResult"]

MODES = ("qp", "closed_form")
INPUT_UPDATES = ("integral", "paper")


@dataclass(frozen=True, eq=False)
class FilterResult:
    """One filter step.

    ``u_next`` (m,) the next input; ``v`` (m,) the correction; ``h`` (k,) the
    barrier rows at (x, u) (≥ 0 safe); ``p`` (k', m) and ``q`` (k',) the QP rows
    (k' = 1 after the soft-min); ``phi`` (m,); ``solution`` the solver's record;
    ``compute_time`` seconds for the whole step; ``guarded`` True when the input-set
    guard or the barrier guard shortened the step (see ICBFFilter's ``input_set`` and
    ``barrier_guard``).
    """

    u_next: np.ndarray
    v: np.ndarray
    h: np.ndarray
    p: np.ndarray
    q: np.ndarray
    phi: np.ndarray
    solution: ICBFSolution
    compute_time: float
    guarded: bool = False

    @property
    def status(self) -> Status:
        """The solve's status (see solvers.Status)."""
        return self.solution.status

    @property
    def fallback(self) -> bool:
        """True when v is the fallback, not the QP's solution."""
        return self.solution.fallback


INFEASIBLE_MESSAGE = "‖p‖ ≈ 0 and q > 0: no v satisfies the row; fallback v = 0"
NON_FINITE_MESSAGE = "model returned non-finite h, F, φ or gradients; v = 0"


def closed_form_solution(
    v: np.ndarray,
    q: float,
    infeasible: bool,
    solve_time: float,
    slack: np.ndarray,
    bound_active: np.ndarray,
) -> ICBFSolution:
    """The closed-form mode's record of one row: solved (row active when q > 0) or
    infeasible (‖p‖ ≈ 0 with q > 0, v = 0). ``slack`` (1,) and ``bound_active`` (m,)
    are zeros (the closed form has neither); shared by the compiled step."""
    if infeasible:
        return ICBFSolution(
            v, slack, Status.INFEASIBLE, (), "closed_form", solve_time, bound_active,
            INFEASIBLE_MESSAGE,
        )  # fmt: skip
    active = (0,) if q > 0.0 else ()
    return ICBFSolution(v, slack, Status.SOLVED, active, "closed_form", solve_time, bound_active)


def non_finite_solution(v: np.ndarray, slack: np.ndarray, bound_active: np.ndarray) -> ICBFSolution:
    """The record of a step whose model returned NaN/inf: v = 0, solver-failed."""
    return ICBFSolution(
        v, slack, Status.SOLVER_FAILED, (), "none", 0.0, bound_active, NON_FINITE_MESSAGE
    )


def _passes(values: Any, x: np.ndarray, u: np.ndarray, threshold: float) -> bool:
    """Every barrier value at (x, u) is finite and ≥ ``threshold``."""
    h = np.asarray(values(x, u), dtype=float)
    return bool(np.all(np.isfinite(h))) and float(np.min(h)) >= threshold


def _last_passing(
    ok: Any, good: np.ndarray, bad: np.ndarray, bisections: int, hint: float | None = None
) -> tuple[np.ndarray, float]:
    """The point of the segment ``good → bad`` nearest ``bad`` that passes ``ok``, to
    within δ = 2⁻ᵇⁱˢᵉᶜᵗⁱᵒⁿˢ of its length, and its fraction s (``good`` passes, ``bad``
    does not): s passes (or is 0) and s + δ fails (or is 1).

    Bisection, warm-started: a ``hint`` (the fraction this guard ended on last step) is
    tried first, and kept when it is such a boundary already (1–2 evaluations instead of
    b). Where ``ok`` is monotone along the segment there is one such s on the δ-grid, so
    the answer is the bisection's either way; otherwise both are boundaries of the set
    that passes."""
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


class ICBFFilter:
    """Safety filter for ``ẋ = F(x,u)``, ``u̇ = φ(x,u) + v`` with an ICBF h(x,u).

    Parameters
    ----------
    dynamics : callable F(x (n,), u (m,)) -> (n,)
    barrier : object with ``rows(x, u) -> BarrierRows`` (h ≥ 0 safe)
    law : callable φ(x, u, f) -> (m,); a TrackingLaw for the paper mode
    dt : float
        Control period Δt (s).
    gamma : float or callable
        Extended class-K∞ γ; a float γ₀ means ``γ(h) = γ₀ h`` (1/s).
    mode : {"qp", "closed_form"}
    solver : str or None
        QP back-end (``solvers.available_solvers()``); None is ``solvers.default_solver()``
        (daqp_direct where installed).
    input_update : {"integral", "paper"}
    v_lb, v_ub, u_lb, u_ub : (m,) arrays or None
        Rate bounds on v and bounds on the next input (QP mode only).
    soft : bool array (k,) or None
        Barrier rows that may be relaxed with a slack (QP mode only).
    slack_weight : float
        ρ, the slack penalty.
    slack_mode : {"exact", "penalty"}
        See solvers.ICBFProblem.
    beta : float
        Soft-min sharpness for the closed-form mode (1/units of h).
    solver_options : dict
        Passed to the back-end.
    input_set : Ball or None
        The known input set U. When given, a step whose Euler update
        ``u + Δt(φ + v)`` would leave U is shortened along the same direction to
        end on ∂U, and the result says ``guarded``. [choice] The ICBF condition is
        a continuous-time statement; with a large φ (a policy that changes fast)
        one Δt step can overshoot U even though ḣ ≥ −γ(h) holds at the start.
    barrier_guard : bool
        When True, a step whose new input leaves the barrier's safe set at the current
        state, ``min_i h_i(x, u_next) < min(0, min_i h_i(x, u))``, is shortened along the
        same direction (bisection) to the largest fraction that does not, and the
        result says ``guarded``. [choice] For an ICBF h(x, u) the input is part of the
        state; a nominal that jumps (a supervisor switching its goal) moves u by Δt·φ in
        one step, beyond what the linearised condition saw (measured: the learned
        structured filter with the supervisor touched an obstacle on 2 of 100 vehicle
        starts without it). Costs one barrier evaluation per step: ``barrier.values(x,
        u) -> (k,)`` where the barrier has it (values only), else ``barrier.rows``.
    lookahead_guard : bool
        When True, the step is also checked in discrete time: with the filter's own
        model, ``x⁺ = x + Δt F(x, u_next)``, it must keep ``min_i h_i(x⁺, u_next) ≥ τ``
        and ``min_i h_i(x⁺, u_b) ≥ τ`` (τ = 0 unless ``lookahead_margin``; and, with
        ``barrier_guard``, pass that guard's test at x). A step
        that does not is moved toward the backup input u_b (``backup_input``, default
        the centre of ``input_set``) by bisection, to the first fraction that passes,
        or to u_b itself when none does; the result says ``guarded``. [choice] A
        learned h_θ trained on labels is flat on the safe set and falls to zero in a
        wall narrower than one step (measured: ~2 cm against 4.5 cm per Δt on the
        vehicle), so q < 0 until the state is already inside; the continuous-time
        condition cannot see that wall, one predicted step can. The predicted state must
        be safe even when (x, u) is not (h < 0 by the model's error): the guard then
        steers back, or stops at u_b; a relaxed test, as the barrier guard's, let the
        learned vehicle creep 6 mm into an obstacle (measured). For the vehicle u_b = 0
        stops the car (x⁺ = x), also where u_b fails the test itself (the state is
        already where the learned h < 0): a recovery rule that took any step the model
        predicted to raise h from there let the supervised learned vehicle back 1.7 cm
        into an obstacle (measured), so the car waits for the supervisor's next
        escape instead. Costs one F and two barrier values per step, a third when a
        step falls below the margin (the Euler
        prediction: on the learned vehicle's 100 evaluation starts it gave the same outcomes
        as RK4, with a quarter of the F evaluations).
    backup_input : (m,) array or None
        u_b for ``lookahead_guard``; None is the centre of ``input_set``.
    warm_start : bool
        When True (default), each guard's bisection first tries the fraction it ended on
        at the previous step, and keeps it when it is still the boundary (``s`` passes,
        ``s + 2⁻ᵇ`` does not): the same answer wherever the guard's test is monotone
        along the step, in 1–2 evaluations instead of b. [choice] In a stall the guards
        bisect on every step (measured on the learned vehicle's 100 benchmark starts:
        11.4 barrier and 5.2 model evaluations per step, most of them bisections), and
        consecutive steps end at nearly the same fraction. ``reset()`` forgets the
        fractions (call it between trajectories).
    lookahead_margin : float
        μ ≥ 0 (units of h) for ``lookahead_guard``. A step u passes when, with
        τ = min(μ, max(0, min_i h_i(x, u_b))), both ``min_i h_i(x⁺, u) ≥ τ`` and
        ``min_i h_i(x⁺, u_b) ≥ τ``: the predicted state keeps a margin while there is
        room for one, and the backup input stays safe there, so the car is never
        parked where even u_b fails the test (it would wait at u_b for ever). Near the
        bottom of the margin τ is the backup's own value now: a step may not lower it,
        and one that raises it (driving away) passes. [choice] Measured on the learned
        vehicle with the supervisor (``paper-input`` run of session 4, 100 benchmark
        starts): with the candidate's test alone 14 of its 20 failures were such parks,
        1.5–2.8 cm from an obstacle; with the backup test 7 (success 80 → 85/100), with
        μ = 0.005 too 86/100, 0 collisions in each.
    """

    def __init__(
        self,
        dynamics: Any,
        barrier: Any,
        law: Any,
        *,
        dt: float,
        gamma: Any = 1.0,
        mode: str = "qp",
        solver: str | None = None,
        input_update: str = "integral",
        v_lb: Any = None,
        v_ub: Any = None,
        u_lb: Any = None,
        u_ub: Any = None,
        soft: Any = None,
        slack_weight: float = 1e4,
        slack_mode: str = "exact",
        beta: float = 15.0,
        solver_options: dict[str, Any] | None = None,
        input_set: Any = None,
        barrier_guard: bool = False,
        lookahead_guard: bool = False,
        backup_input: Any = None,
        lookahead_margin: float = 0.0,
        warm_start: bool = True,
    ) -> None:
        if mode not in MODES:
            raise ProblemError(f"mode must be one of {MODES}, got {mode!r}")
        if input_update not in INPUT_UPDATES:
            raise ProblemError(f"input_update must be one of {INPUT_UPDATES}, got {input_update!r}")
        dt = float(dt)
        if not math.isfinite(dt) or dt <= 0:
            raise ProblemError(f"dt must be a finite positive float (seconds), got {dt}")
        if not math.isfinite(beta) or beta <= 0:
            raise ProblemError(f"beta must be a finite positive float, got {beta}")
        if not math.isfinite(slack_weight) or slack_weight <= 0:
            raise ProblemError(f"slack_weight must be a finite positive float, got {slack_weight}")
        if slack_mode not in ("exact", "penalty"):
            raise ProblemError(f"slack_mode must be 'exact' or 'penalty', got {slack_mode!r}")
        bounded = any(b is not None for b in (v_lb, v_ub, u_lb, u_ub)) or soft is not None
        if mode == "closed_form" and bounded:
            raise ProblemError(
                "mode='closed_form' takes no bounds or soft rows (the closed form ignores them); "
                "use mode='qp', or encode the input set as a barrier row"
            )
        if input_update == "paper" and not hasattr(law, "policy"):
            raise ProblemError("input_update='paper' needs a law with a .policy (a TrackingLaw)")
        if mode == "qp":
            get_backend(solver if solver is not None else default_solver())  # fail early
        self.dynamics = dynamics
        self.barrier = barrier
        self.law = law
        self.dt = dt
        self.gamma = as_class_k(gamma)
        self.mode = mode
        self.solver = solver
        self.input_update = input_update
        self.beta = float(beta)
        self.slack_weight = float(slack_weight)
        self.slack_mode = slack_mode
        self.solver_options = dict(solver_options or {})
        self.input_set = input_set
        self.barrier_guard = bool(barrier_guard)
        self.lookahead_guard = bool(lookahead_guard)
        if not (math.isfinite(float(lookahead_margin)) and float(lookahead_margin) >= 0.0):
            raise ProblemError(
                f"lookahead_margin must be finite and >= 0, got {lookahead_margin!r}"
            )
        self.lookahead_margin = float(lookahead_margin)
        self.warm_start = bool(warm_start)
        self._hints: dict[str, float] = {}
        self._backup: np.ndarray | None = None
        if backup_input is not None:
            self._backup = np.asarray(backup_input, dtype=float).reshape(-1)
            if not np.all(np.isfinite(self._backup)):
                raise ProblemError(f"backup_input must be finite, got {self._backup}")
        elif input_set is not None:
            self._backup = np.asarray(input_set.center, dtype=float).reshape(-1)
        if self.lookahead_guard and self._backup is None:
            raise ProblemError(
                "lookahead_guard=True needs a backup input: pass backup_input (m,) or input_set"
            )
        # the guard needs values only: the barrier's own value path when it has one
        self._barrier_values = getattr(barrier, "values", None) or (
            lambda x, u: barrier.rows(x, u).h
        )
        if input_set is not None:
            self._u_center = np.asarray(input_set.center, dtype=float)
            self._u_radius = float(input_set.radius)
        self._bounds_in = (v_lb, v_ub, u_lb, u_ub)
        self._soft_in = soft
        self._m: int | None = None

    # ------------------------------------------------------------------ setup
    def _bind(self, x: np.ndarray, u: np.ndarray, rows: BarrierRows) -> None:
        """Check the user's models once, at the first point, and fix the shapes."""
        n, m = x.size, u.size
        k = rows.h.shape[0] if rows.h.ndim == 1 else -1
        if k <= 0 or rows.dh_dx.shape != (k, n) or rows.dh_du.shape != (k, m):
            raise ProblemError(
                f"barrier.rows must give h (k,), dh_dx (k, {n}), dh_du (k, {m}); got "
                f"{rows.h.shape}, {rows.dh_dx.shape}, {rows.dh_du.shape}"
            )
        f = np.asarray(self.dynamics(x, u))
        if f.shape != (n,):
            raise ProblemError(f"dynamics must return shape ({n},), got {f.shape}")
        phi = np.asarray(self.law(x, u, f))
        if phi.shape != (m,):
            raise ProblemError(f"law must return shape ({m},), got {phi.shape}")
        if self._backup is not None and self._backup.shape != (m,):
            raise ProblemError(f"backup_input must have shape ({m},), got {self._backup.shape}")
        v_lb, v_ub, u_lb, u_ub = self._bounds_in
        self._v_lb = as_bound_array("v_lb", v_lb, m, -np.inf)
        self._v_ub = as_bound_array("v_ub", v_ub, m, np.inf)
        self._u_lb = as_bound_array("u_lb", u_lb, m, -np.inf)
        self._u_ub = as_bound_array("u_ub", u_ub, m, np.inf)
        if np.any(self._v_lb > self._v_ub) or np.any(self._u_lb > self._u_ub):
            raise ProblemError("empty bounds: need v_lb <= v_ub and u_lb <= u_ub")
        self._has_u_bounds = bool(
            np.any(np.isfinite(self._u_lb)) or np.any(np.isfinite(self._u_ub))
        )
        soft = self._soft_in
        if soft is None:
            self._soft = np.zeros(k, dtype=bool)
        else:
            s = np.asarray(soft, dtype=bool)
            self._soft = np.full(k, bool(s)) if s.ndim == 0 else s
            if self._soft.shape != (k,):
                raise ProblemError(f"soft must have shape ({k},), got {self._soft.shape}")
        self._soft_index = np.flatnonzero(self._soft)
        finite = [np.isfinite(b).any() for b in (self._v_lb, self._v_ub, self._u_lb, self._u_ub)]
        self._bounded = None if any(finite) else False
        # The finite-bound pattern of lower/upper is fixed by which bounds are finite.
        lo_fin = np.isfinite(self._v_lb) | np.isfinite(self._u_lb)
        hi_fin = np.isfinite(self._v_ub) | np.isfinite(self._u_ub)
        self._structure = (
            k,
            m,
            tuple(self._soft.tolist()),
            tuple(lo_fin.tolist()),
            tuple(hi_fin.tolist()),
        )
        self._n, self._m, self._k = n, m, k

    @property
    def backup_input(self) -> np.ndarray | None:
        """u_b of the look-ahead guard (``backup_input``, else the centre of ``input_set``)."""
        return self._backup

    def reset(self) -> None:
        """Forget the guards' warm-start fractions (call between trajectories)."""
        self._hints = {}

    def _bisect(self, guard: str, ok: Any, good: np.ndarray, bad: np.ndarray, b: int) -> np.ndarray:
        """``_last_passing`` with this guard's warm start (``warm_start``)."""
        hint = self._hints.get(guard) if self.warm_start else None
        point, fraction = _last_passing(ok, good, bad, b, hint)
        self._hints[guard] = fraction
        return point

    # ------------------------------------------------------------------- step
    def step(self, x: Any, u: Any) -> tuple[np.ndarray, FilterResult]:
        """The safe next input for state x (n,) and current input u (m,)."""
        start = time.perf_counter()
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        if self.input_update == "paper":
            u = np.asarray(self.law.policy(x), dtype=float)
        rows = self.barrier.rows(x, u)
        if self._m is None:
            if x.ndim != 1 or u.ndim != 1:
                raise ProblemError(f"x and u must be 1-D, got shapes {x.shape}, {u.shape}")
            self._bind(x, u, rows)
        elif x.shape != (self._n,) or u.shape != (self._m,):
            raise ProblemError(
                f"x must have shape ({self._n},) and u ({self._m},), got {x.shape}, {u.shape}"
            )
        f = self.dynamics(x, u)
        phi = self.law(x, u, f)
        if self.mode == "closed_form":
            rows = soft_min(rows, self.beta)
        p, q = p_q(rows, f, phi, self.gamma)
        # One reduction catches NaN/inf anywhere in p, q or φ (inf·0 is NaN too).
        if not math.isfinite(float(q @ q + p.ravel() @ p.ravel() + phi @ phi)):
            sol = self._non_finite(p.shape[0])
            phi = np.where(np.isfinite(phi), phi, 0.0)
        elif self.mode == "closed_form":
            sol = self._closed_form(p[0], float(q[0]))
        else:
            lower, upper = self._v_lb, self._v_ub
            if self._has_u_bounds:
                lower = np.maximum(lower, (self._u_lb - u) / self.dt - phi)
                upper = np.minimum(upper, (self._u_ub - u) / self.dt - phi)
            prob = ICBFProblem.trusted(
                p,
                q,
                self._soft,
                lower,
                upper,
                self.slack_weight,
                self.slack_mode,
                soft_index=self._soft_index,
                bounded=self._bounded,
                structure=self._structure,
            )
            sol = solve_qp(prob, self.solver, **self.solver_options)
        v = sol.v
        if self.input_update == "paper":
            u_next = u + self.dt * v
        else:
            u_next = u + self.dt * (phi + v)
        if not math.isfinite(float(u_next.sum())):
            u_next = u.copy()
        guarded = False
        if self.input_set is not None:
            u_next, guarded = self._guard(u, u_next)
        if self.barrier_guard:
            u_next, shortened = self._barrier_guard(x, u, u_next, rows.h)
            guarded = guarded or shortened
        if self.lookahead_guard:
            u_next, backed_off = self._lookahead_guard(x, u_next, rows.h)
            guarded = guarded or backed_off
        elapsed = time.perf_counter() - start
        return u_next, FilterResult(u_next, v, rows.h, p, q, phi, sol, elapsed, guarded)

    __call__ = step

    def _guard(self, u: np.ndarray, u_next: np.ndarray) -> tuple[np.ndarray, bool]:
        """Shorten ``u → u_next`` to end on the ball U when it would leave it."""
        c, r = self._u_center, self._u_radius
        d = u_next - c
        if float(d @ d) <= r * r:
            return u_next, False
        e, step = u - c, u_next - u
        a, b, cc = float(step @ step), 2.0 * float(e @ step), float(e @ e) - r * r
        if cc >= 0.0 or a == 0.0:  # u itself is on or outside ∂U: project radially
            return c + d * (r / math.sqrt(float(d @ d))), True
        s = (-b + math.sqrt(b * b - 4.0 * a * cc)) / (2.0 * a)
        return u + min(max(s, 0.0), 1.0) * step, True

    def _barrier_guard(
        self, x: np.ndarray, u: np.ndarray, u_next: np.ndarray, h_now: np.ndarray
    ) -> tuple[np.ndarray, bool]:
        """Shorten ``u → u + s(u_next − u)`` (bisection on s ∈ [0, 1]) so that
        ``min_i h_i(x, ·) ≥ min(0, min_i h_i(x, u))``: the step may not carry the input
        out of the barrier's safe set at the current state (or deeper, if already out)."""
        values, threshold = self._barrier_values, min(0.0, float(np.min(h_now)))

        def ok(candidate: np.ndarray) -> bool:
            return _passes(values, x, candidate, threshold)

        if ok(u_next):
            return u_next, False
        return self._bisect("barrier", ok, u, u_next, self.GUARD_BISECTIONS), True

    def _lookahead_guard(
        self, x: np.ndarray, u_next: np.ndarray, h_now: np.ndarray
    ) -> tuple[np.ndarray, bool]:
        """Move ``u_next`` toward u_b (bisection) until the predicted state passes,
        ``min_i h_i(x⁺, u) ≥ τ`` and ``min_i h_i(x⁺, u_b) ≥ τ`` (see the class doc)."""
        values, dyn, dt = self._barrier_values, self.dynamics, self.dt
        backup = self._backup
        assert backup is not None  # checked in __init__, its shape in _bind
        mu = self.lookahead_margin
        tau: list[float] = []  # τ, evaluated only when a value falls below μ (τ ≤ μ)

        def above(value: Any) -> bool:
            """All finite and ≥ τ; a value ≥ μ passes without τ."""
            h = np.asarray(value, dtype=float)
            if not np.all(np.isfinite(h)):
                return False
            lowest = float(np.min(h))
            if lowest >= mu:
                return True
            if not tau:
                tau.append(min(mu, max(0.0, float(np.min(values(x, backup))))))
            return lowest >= tau[0]

        def predicted_safe(candidate: np.ndarray) -> bool:
            x_next = x + dt * np.asarray(dyn(x, candidate), dtype=float)
            if not above(values(x_next, candidate)):
                return False
            return candidate is backup or above(values(x_next, backup))

        # u_next has passed the barrier guard's test at x already: only x⁺ is new
        if predicted_safe(u_next):
            return u_next, False
        # candidates off the step must also pass the barrier guard's test at x
        now = min(0.0, float(np.min(h_now))) if self.barrier_guard else None

        def ok(candidate: np.ndarray) -> bool:
            return predicted_safe(candidate) and (now is None or _passes(values, x, candidate, now))

        if not ok(backup):
            return backup.copy(), True
        return self._bisect("lookahead", ok, backup, u_next, self.LOOKAHEAD_BISECTIONS), True

    GUARD_BISECTIONS = 12
    """Bisection steps of the barrier guard (the step is kept to within 2⁻¹² of the largest
    safe fraction)."""

    LOOKAHEAD_BISECTIONS = 6
    """Bisection steps of the look-ahead guard (the back-off toward u_b to within 1/64;
    on the learned vehicle's 100 evaluation starts the same outcomes as 12)."""

    def _closed_form(self, p: np.ndarray, q: float) -> ICBFSolution:
        t0 = time.perf_counter()
        v, infeasible = closed_form(p, q, return_info=True)
        return closed_form_solution(
            v,
            q,
            bool(infeasible),
            time.perf_counter() - t0,
            np.zeros(1),
            np.zeros(p.size, dtype=bool),
        )

    def _non_finite(self, k: int) -> ICBFSolution:
        m = self._m or 0
        return non_finite_solution(np.zeros(m), np.zeros(k), np.zeros(m, dtype=bool))
