"""The ICBF safety filter: from (x, u) to a safe next input (docs/design.md §1–2).

Each step computes the barrier rows at (x, u), forms ``p = (∂h/∂u)ᵀ`` and
``q = −(∂h/∂x·F + ∂h/∂u·φ + γ(h))``, solves::

    v* = argmin ‖v‖²  s.t.  pᵀv ≥ q  (+ bounds, slack: QPOptions, solvers.ICBFProblem)

and updates the input by the integral law with zero-order hold::

    u ← u + Δt (φ(x, u) + v*)              input_update="integral" (default)
    u ← π(x) + Δt v*(x, π(x))              input_update="paper" (the paper's literal update)

then runs its guards (``safefilter.guards``) on the step. ``mode="closed_form"``
combines k rows by the soft-min and uses ``v* = max(q,0)/‖p‖² · p``; ``mode="qp"``
keeps every row and solves the explicit QP with any back-end. The filter never
returns NaN: a failed solve, a model that returns non-finite values or a
non-finite state or input yields the documented fallback and says so.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from solvers import ICBFProblem, ICBFSolution, default_solver, get_backend
from solvers import solve as solve_qp
from solvers._validate import as_bound_array
from solvers.closed_form import closed_form
from solvers.exceptions import ProblemError

from .class_k import as_class_k
from .filter_result import (
    FilterResult,
    closed_form_solution,
    non_finite_input_solution,
    non_finite_solution,
    with_message,
)
from .guards import BarrierGuard, GuardStep, InputSetGuard, LookaheadGuard, order_guards
from .icbf import p_q, soft_min
from .plugins import check_barrier, check_dynamics, check_law
from .protocols import BarrierRows
from .qp_options import QPOptions

__all__ = ["ICBFFilter", "FilterResult"]

MODES = ("qp", "closed_form")
INPUT_UPDATES = ("integral", "paper")


def _check_gamma(gamma: Any) -> Any:
    """γ as a callable, refused unless γ(0) = 0 and it increases on a probe grid."""
    gamma = as_class_k(gamma)
    probe = np.linspace(-2.0, 2.0, 9)
    try:
        values = np.asarray(gamma(probe), dtype=float)
    except Exception as exc:  # noqa: BLE001 - a user's callable; say which argument failed
        raise ProblemError(f"gamma(h) failed on a numpy array h (9,): {exc}") from exc
    if values.shape != probe.shape or not np.all(np.isfinite(values)):
        raise ProblemError(f"gamma(h) must return finite values of h's shape (9,), got {values}")
    if abs(float(np.asarray(gamma(np.zeros(1)))[0])) > 1e-12 or np.any(np.diff(values) <= 0):
        raise ProblemError(
            "gamma must be an extended class-K function: γ(0) = 0 and strictly increasing; "
            f"on h = {probe.tolist()} it gives {values.tolist()}"
        )
    return gamma


class _NominalTracking:
    """``φ(x, u) = −K(u − u_nominal)``: the law of ``ICBFFilter.filter`` (K in 1/s)."""

    __slots__ = ("gain", "nominal")

    def __init__(self, gain: float) -> None:
        self.gain = gain
        self.nominal: np.ndarray | None = None

    def __call__(self, x: np.ndarray, u: np.ndarray, f: np.ndarray | None = None) -> np.ndarray:
        assert self.nominal is not None  # set by filter() before every step
        return -self.gain * (u - self.nominal)


class ICBFFilter:
    """Safety filter for ``ẋ = F(x,u)``, ``u̇ = φ(x,u) + v`` with an ICBF h(x,u) ≥ 0.

    Two ways to call it:

    - ``u_safe, result = filt.filter(x, u_nominal)``: the filter holds the applied
      input u itself (the ICBF's extra state) and tracks the nominal input with
      ``φ = −K(u − u_nominal)``, K = ``tracking_gain``; ``reset(u0)`` starts an episode.
    - ``u_next, result = filt.step(x, u)``: u is the input applied so far and φ comes
      from ``law`` (e.g. ``TrackingLaw`` of a policy π).

    Parameters
    ----------
    dynamics : callable
        F(x (n,), u (m,)) -> ẋ (n,): the model the filter trusts.
    barrier : Barrier
        An object with ``rows(x, u) -> BarrierRows`` (h (k,) ≥ 0 safe, dh_dx (k, n),
        dh_du (k, m)); a plain function goes through ``sf.FunctionBarrier``.
    law : callable or None
        φ(x, u, f) -> (m,) for ``step``; None when only ``filter`` is used.
    dt : float
        Control period Δt (s).
    gamma : float or callable
        Extended class-K∞ γ; a float γ₀ means ``γ(h) = γ₀ h`` (1/s). A callable is
        checked on a probe grid: γ(0) = 0 and strictly increasing.
    mode : {"qp", "closed_form"}
        "qp": every row in the explicit QP with ``solver``; "closed_form": the rows'
        soft-min (sharpness ``beta``, 1/units of h) and ``v* = max(q,0)/‖p‖²·p``.
    solver : str or None
        QP back-end (``solvers.available_solvers()``); None is ``solvers.default_solver()``.
    input_update : {"integral", "paper"}
        The integral law's Euler step, or the paper's literal update (needs a ``law``
        with a ``.policy``).
    qp : QPOptions or None
        Bounds, soft rows and slack of the QP mode.
    beta : float
        Soft-min sharpness of the closed-form mode.
    guards : list of guards
        ``InputSetGuard(U)``, ``BarrierGuard()``, ``LookaheadGuard(...)`` (each at
        most once; they run in that order): see ``safefilter.guards``.
    warm_start : bool
        The guards' bisections start from the fraction they ended on at the previous
        step (1–2 evaluations instead of b where the guard's test is monotone along
        the step; the same answer there). ``reset()`` forgets it.
    tracking_gain : float
        K > 0 (1/s) of ``filter``'s law ``φ = −K(u − u_nominal)``: with v = 0 the held
        input reaches the nominal exponentially with time constant 1/K.
    strict : bool
        When True a non-finite x, u or u_nominal raises ``ProblemError``; otherwise
        the step falls back (the input is held, or reset to the backup) and says so.

    Notes
    -----
    Fallbacks, never NaN: a non-optimal solve gives ``solvers.fallback``'s v; a model
    that returns NaN/inf gives v = 0 (``solver-failed``); a non-finite x holds the
    input, a non-finite u restarts from the backup input (the look-ahead guard's
    u_b, else the centre of the input set, else 0); each says so in
    ``result.solution.message``.
    """

    def __init__(
        self,
        dynamics: Any,
        barrier: Any,
        law: Any = None,
        *,
        dt: float,
        gamma: Any = 1.0,
        mode: str = "qp",
        solver: str | None = None,
        input_update: str = "integral",
        qp: QPOptions | None = None,
        beta: float = 15.0,
        guards: Any = (),
        warm_start: bool = True,
        tracking_gain: float = 10.0,
        strict: bool = False,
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
        gain = float(tracking_gain)
        if not math.isfinite(gain) or gain <= 0:
            raise ProblemError(f"tracking_gain must be a finite positive float (1/s), got {gain}")
        qp = QPOptions() if qp is None else qp
        if not isinstance(qp, QPOptions):
            raise ProblemError(f"qp must be a safefilter.QPOptions, got {type(qp).__name__}")
        if mode == "closed_form" and qp.extended:
            raise ProblemError(
                "mode='closed_form' takes no bounds or soft rows (the closed form ignores them); "
                "use mode='qp', or encode the input set as a barrier row or an InputSetGuard"
            )
        if not callable(getattr(barrier, "rows", None)):
            check_barrier(barrier, np.zeros(0), np.zeros(0))  # raises the protocol's error
        if not callable(dynamics):
            check_dynamics(dynamics, np.zeros(0), np.zeros(0))
        if law is not None and not callable(law):
            check_law(law, np.zeros(0), np.zeros(0), np.zeros(0))
        if input_update == "paper" and not hasattr(law, "policy"):
            raise ProblemError("input_update='paper' needs a law with a .policy (a TrackingLaw)")
        if mode == "qp":
            get_backend(solver if solver is not None else default_solver())  # fail early
        self.dynamics = dynamics
        self.barrier = barrier
        self.law = law
        self.dt = dt
        self.gamma = _check_gamma(gamma)
        self.mode = mode
        self.solver = solver
        self.input_update = input_update
        self.qp = qp
        self.beta = float(beta)
        self.guards = order_guards(guards)
        self.warm_start = bool(warm_start)
        self.tracking_gain = gain
        self.strict = bool(strict)
        by_name = {g.name: g for g in self.guards}
        self._input_guard: InputSetGuard | None = by_name.get("input_set")
        self._barrier_guard: BarrierGuard | None = by_name.get("barrier")
        self._lookahead: LookaheadGuard | None = by_name.get("lookahead")
        self._backup: np.ndarray | None = None
        if self._lookahead is not None:
            self._backup = self._lookahead.resolve_backup(self.input_set)
        elif self.input_set is not None:
            self._backup = np.asarray(self.input_set.center, dtype=float).reshape(-1)
        # the guards need values only: the barrier's own value path when it has one
        self._barrier_values = getattr(barrier, "values", None) or (
            lambda x, u: barrier.rows(x, u).h
        )
        self._hints: dict[str, float] = {}
        self._nominal_law = _NominalTracking(gain)
        self._applied: np.ndarray | None = None
        self._m: int | None = None

    # ------------------------------------------------------------ properties
    @property
    def input_set(self) -> Any:
        """U of the ``InputSetGuard`` (a Box or Ball), or None."""
        return None if self._input_guard is None else self._input_guard.input_set

    @property
    def barrier_guard(self) -> bool:
        """True when a ``BarrierGuard`` runs."""
        return self._barrier_guard is not None

    @property
    def lookahead_guard(self) -> bool:
        """True when a ``LookaheadGuard`` runs."""
        return self._lookahead is not None

    @property
    def lookahead_margin(self) -> float:
        """μ of the ``LookaheadGuard`` (0 without one)."""
        return 0.0 if self._lookahead is None else self._lookahead.margin

    @property
    def backup_input(self) -> np.ndarray | None:
        """u_b: the look-ahead guard's backup input, else the centre of the input set."""
        return self._backup

    @property
    def applied_input(self) -> np.ndarray | None:
        """The input ``filter`` holds (the last one it returned), or None after ``reset``."""
        return None if self._applied is None else self._applied.copy()

    def guard(self, name: str) -> Any:
        """The guard called ``name`` ("input_set", "barrier", "lookahead"), or None."""
        return next((g for g in self.guards if g.name == name), None)

    # ------------------------------------------------------------------ setup
    def _bind(self, x: np.ndarray, u: np.ndarray, law: Any) -> BarrierRows:
        """Check the plug-ins once, at the first point, and fix the shapes."""
        rows = check_barrier(self.barrier, x, u)
        f = check_dynamics(self.dynamics, x, u)
        check_law(law, x, u, f)
        n, m, k = x.size, u.size, rows.h.shape[0]
        if self._backup is not None and self._backup.shape != (m,):
            raise ProblemError(
                f"the backup input (LookaheadGuard backup_input, else the input set's centre) "
                f"must have shape ({m},), got {self._backup.shape}"
            )
        if self.input_set is not None and self.input_set.dim != m:
            raise ProblemError(
                f"the InputSetGuard's set has dimension {self.input_set.dim}; u has m = {m}"
            )
        qp = self.qp
        self._v_lb = as_bound_array("v_lb", qp.v_lb, m, -np.inf)
        self._v_ub = as_bound_array("v_ub", qp.v_ub, m, np.inf)
        self._u_lb = as_bound_array("u_lb", qp.u_lb, m, -np.inf)
        self._u_ub = as_bound_array("u_ub", qp.u_ub, m, np.inf)
        if np.any(self._v_lb > self._v_ub) or np.any(self._u_lb > self._u_ub):
            raise ProblemError("empty bounds: need v_lb <= v_ub and u_lb <= u_ub")
        self._has_u_bounds = bool(
            np.any(np.isfinite(self._u_lb)) or np.any(np.isfinite(self._u_ub))
        )
        if qp.soft is None:
            self._soft = np.zeros(k, dtype=bool)
        else:
            s = np.asarray(qp.soft, dtype=bool)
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
        return rows

    def reset(self, u0: Any = None) -> None:
        """Start a new episode: forget the guards' warm-start fractions and the held
        input. ``u0`` (m,) is the input ``filter`` starts from; None: its first
        ``u_nominal``, moved into the input set."""
        self._hints = {}
        if u0 is None:
            self._applied = None
            return
        u0 = np.asarray(u0, dtype=float).reshape(-1)
        if not np.all(np.isfinite(u0)):
            raise ProblemError(f"u0 must be a finite (m,) array, got {u0}")
        if self._m is not None and u0.shape != (self._m,):
            raise ProblemError(f"u0 must have shape ({self._m},), got {u0.shape}")
        self._applied = u0

    # ------------------------------------------------------------------- calls
    def filter(self, x: Any, u_nominal: Any) -> tuple[np.ndarray, FilterResult]:
        """The safe input for state x (n,) and a nominal input u_nominal (m,).

        The filter holds the applied input u; this call advances it by one step of
        ``u̇ = −K(u − u_nominal) + v*`` (K = ``tracking_gain``) with the guards, and
        returns it: apply it for the next Δt. A non-finite ``u_nominal`` is not
        tracked (φ = 0 for this step, the message says so).
        """
        u_nominal = np.asarray(u_nominal, dtype=float)
        if self._m is not None and u_nominal.shape != (self._m,):
            raise ProblemError(f"u_nominal must have shape ({self._m},), got {u_nominal.shape}")
        finite = bool(np.all(np.isfinite(u_nominal)))
        if not finite and self.strict:
            raise ProblemError(f"u_nominal is not finite: {u_nominal}")
        if self._applied is None:
            if not finite:
                start = self._backup if self._backup is not None else np.zeros(u_nominal.shape)
            else:
                start = u_nominal.reshape(-1)
            self._applied = start if self.input_set is None else self.input_set.project(start)
        held = self._applied
        self._nominal_law.nominal = u_nominal if finite else held
        u_next, result = self._step(x, held, self._nominal_law)
        if not finite and result.solution.message == "":
            result = with_message(result, "u_nominal is not finite; it is not tracked this step")
        self._applied = u_next
        return u_next.copy(), result

    def step(self, x: Any, u: Any) -> tuple[np.ndarray, FilterResult]:
        """The safe next input for state x (n,) and current input u (m,) under ``law``."""
        if self.law is None:
            raise ProblemError(
                "step(x, u) needs the integral law φ: pass law=... to ICBFFilter, or call "
                "filter(x, u_nominal)"
            )
        return self._step(x, u, self.law)

    __call__ = step

    def _inputs(self, x: Any, u: Any) -> tuple[np.ndarray, np.ndarray]:
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        if self._m is None:
            if x.ndim != 1 or u.ndim != 1:
                raise ProblemError(f"x and u must be 1-D, got shapes {x.shape}, {u.shape}")
        elif x.shape != (self._n,) or u.shape != (self._m,):
            raise ProblemError(
                f"x must have shape ({self._n},) and u ({self._m},), got {x.shape}, {u.shape}"
            )
        return x, u

    def _step(self, x: Any, u: Any, law: Any) -> tuple[np.ndarray, FilterResult]:
        start = time.perf_counter()
        x, u = self._inputs(x, u)
        bad = self._non_finite_argument(x, u)
        if bad is not None:
            return self._input_fallback(bad, x, u, start)
        if self.input_update == "paper":
            u = np.asarray(law.policy(x), dtype=float)
        if self._m is None:
            rows = self._bind(x, u, law)
        else:
            rows = self.barrier.rows(x, u)
        f = self.dynamics(x, u)
        phi = law(x, u, f)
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
            sol = self._solve(p, q, u, phi)
        v = sol.v
        if self.input_update == "paper":
            u_next = u + self.dt * v
        else:
            u_next = u + self.dt * (phi + v)
        if not math.isfinite(float(u_next.sum())):
            u_next = u.copy()
        u_next, guarded = self._run_guards(x, u, u_next, rows.h)
        elapsed = time.perf_counter() - start
        return u_next, FilterResult(u_next, v, rows.h, p, q, phi, sol, elapsed, guarded)

    def _solve(self, p: np.ndarray, q: np.ndarray, u: np.ndarray, phi: np.ndarray) -> ICBFSolution:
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
            self.qp.slack_weight,
            self.qp.slack_mode,
            soft_index=self._soft_index,
            bounded=self._bounded,
            structure=self._structure,
        )
        return solve_qp(prob, self.solver, **self.qp.solver_options)

    def _run_guards(
        self, x: np.ndarray, u: np.ndarray, u_next: np.ndarray, h_now: np.ndarray
    ) -> tuple[np.ndarray, bool]:
        """The guards in their order; True when any changed the step."""
        if not self.guards:
            return u_next, False
        step = GuardStep(
            x,
            u,
            h_now,
            self._barrier_values,
            self.dynamics,
            self.dt,
            self._barrier_guard is not None,
            self._hints if self.warm_start else None,
        )
        guarded = False
        if self._input_guard is not None:
            u_next, changed = self._input_guard.apply(step, u_next)
            guarded = changed
        if self._barrier_guard is not None:
            u_next, changed = self._barrier_guard.apply(step, u_next)
            guarded = guarded or changed
        if self._lookahead is not None:
            assert self._backup is not None  # resolved in __init__, its shape in _bind
            u_next, changed = self._lookahead.apply(step, u_next, self._backup)
            guarded = guarded or changed
        return u_next, guarded

    # --------------------------------------------------------------- fallbacks
    def _non_finite_argument(self, x: np.ndarray, u: np.ndarray) -> str | None:
        """'x' or 'u' when that argument holds NaN/inf (raises when ``strict``)."""
        for name, value in (("x", x), ("u", u)):
            if not np.all(np.isfinite(value)):
                if self.strict:
                    raise ProblemError(f"{name} is not finite: {value}")
                return name
        return None

    def _input_fallback(
        self, name: str, x: np.ndarray, u: np.ndarray, start: float
    ) -> tuple[np.ndarray, FilterResult]:
        """A step whose state or input is NaN/inf: hold a finite u, else restart from
        the backup input (else 0)."""
        m = u.size
        if name == "x":
            u_next, action = u.copy(), "the input is held"
        elif self._backup is not None and self._backup.shape == (m,):
            u_next, action = self._backup.copy(), "the input restarts from the backup input"
        else:
            u_next, action = np.zeros(m), "the input restarts from 0"
        sol = non_finite_input_solution(name, m, action)
        nan = np.full(1, np.nan)
        result = FilterResult(
            u_next, sol.v, nan, np.full((1, m), np.nan), nan, np.zeros(m), sol,
            time.perf_counter() - start, False,
        )  # fmt: skip
        return u_next, result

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
