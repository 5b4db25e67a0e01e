"""The ICBF safety filter: from (x, u) to a safe next input (docs/design.md §1–2).

Each step computes the barrier rows at (x, u), forms ``p = (∂h/∂u)ᵀ`` and
``q = −(∂h/∂x·F + ∂h/∂u·φ + γ(h))``, solves::

    v* = argmin ‖v‖²  s.t.  pᵀv ≥ q  (+ bounds, slack: QPOptions, solvers.ICBFProblem)

and updates the input by the integral law with zero-order hold::

    u ← u + Δt (φ(x, u) + v*)              input_update="integral" (default)
    u ← π(x) + Δt v*(x, π(x))              input_update="paper" (the paper's literal update)

then runs its guards (``safefilter.guards``) on the step. ``mode="closed_form"``
combines k rows by the soft-min and uses ``v* = max(q,0)/‖p‖² · p``; ``mode="qp"``
keeps every row and solves the explicit QP with any back-end, each solve under
``time_limit`` seconds. A ``SampledDataMargin`` tightens every row to
``pᵀv ≥ q + δ + γ(h) − γ(h − ε)`` (``safefilter.sampled_data``). The filter never
returns NaN and never raises on a value: a failed or timed-out solve, a model that
returns non-finite values or raises an arithmetic error, or a non-finite or
out-of-domain state or input yields the documented fallback (docs/design.md §2.1),
flagged in ``FilterResult.flags`` and explained in its message. Shapes are checked
before any model is called; a wrong shape raises ``ProblemError``.
"""

from __future__ import annotations

import inspect
import math
import time
from dataclasses import replace
from typing import Any

import numpy as np

import solvers
from solvers import ICBFProblem, ICBFSolution, default_solver, get_backend
from solvers import solve as solve_qp
from solvers._validate import as_bound_array
from solvers.closed_form import closed_form
from solvers.exceptions import ProblemError

from .certified_region import CertifiedRegion
from .class_k import as_class_k
from .filter_result import (
    MODEL_ERROR,
    NON_FINITE_INPUT,
    NON_FINITE_OUTPUT,
    TIME_LIMIT,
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
from .sampled_data import SampledDataMargin

__all__ = ["DOMAIN_LIMIT", "DEFAULT_TIME_LIMIT", "ICBFFilter", "FilterResult"]

MODES = ("qp", "closed_form")
INPUT_UPDATES = ("integral", "paper")

DOMAIN_LIMIT = 1e100
"""Largest Euclidean norm of x, u or u_nominal the filter passes to a model. Beyond
it a value is out of every model's domain (a product of three such entries already
overflows float64) and is treated like NaN: ``ProblemError`` with ``strict``, else
the ``non-finite-input`` fallback (docs/design.md §2.1)."""

DEFAULT_TIME_LIMIT = float(getattr(solvers, "DEFAULT_TIME_LIMIT", 1.0))
"""Seconds one QP solve may take (``solvers.DEFAULT_TIME_LIMIT``, ≤ 1 s): past it the
solve stops and the step uses ``solvers.fallback``'s v, flagged ``time-limit``."""

_MODEL_FAILURES = (ArithmeticError, ValueError)
"""What a model may raise on a finite, in-domain point (math.cos(inf) inside it, an
overflow): the step falls back, flagged ``model-error``. Anything else is a bug in
the model and propagates."""


def _solve_takes_time_limit() -> bool:
    """Whether ``solvers.solve`` accepts ``time_limit=`` (its parameter, or the
    package's ``DEFAULT_TIME_LIMIT`` that comes with it)."""
    try:
        parameters = inspect.signature(solve_qp).parameters
    except (TypeError, ValueError):
        return False
    return "time_limit" in parameters or hasattr(solvers, "DEFAULT_TIME_LIMIT")


def _system_dims(dynamics: Any) -> tuple[int | None, int | None]:
    """(n, m) of a built-in system's bound ``dynamics`` method, else (None, None)."""
    owner = getattr(dynamics, "__self__", None)
    n, m = getattr(owner, "state_dim", None), getattr(owner, "input_dim", None)
    if isinstance(n, int) and isinstance(m, int) and n > 0 and m > 0:
        return n, m
    return None, None


def _optional_dim(name: str, value: Any) -> int | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ProblemError(f"{name} must be an int >= 1 or None, got {value!r}")
    return int(value)


def _out_of_domain(value: np.ndarray) -> str:
    """'' when ``value`` (1-D) is finite with ``‖value‖₂ ≤ DOMAIN_LIMIT``, else why not."""
    # math.hypot scales (no overflow) and is NaN or inf for any NaN/inf entry; on the
    # hot path it costs a fraction of a numpy reduction.
    if math.hypot(*value.tolist()) <= DOMAIN_LIMIT:
        return ""
    if not np.all(np.isfinite(value)):
        return "is not finite"
    return f"has a norm beyond {DOMAIN_LIMIT:g} (out of the models' domain)"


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
        When True a non-finite or out-of-domain (norm > ``DOMAIN_LIMIT``) x, u or
        u_nominal, and a model that raises an arithmetic error, raise ``ProblemError``;
        otherwise the step falls back (the input is held, or reset to the backup),
        flagged ``non-finite-input`` (``model-error``), and says so.
    time_limit : float or None
        Seconds one QP solve may take (finite, > 0); None is ``DEFAULT_TIME_LIMIT``
        (``solvers.DEFAULT_TIME_LIMIT``, ≤ 1 s), so no call of the filter blocks a
        control loop for much longer. A solve that reaches it returns
        ``solvers.fallback``'s v with status ``time-limit``, and the result is
        flagged ``time-limit``. It overrides a ``time_limit`` in
        ``QPOptions.solver_options``.
    sampled_data_margin : SampledDataMargin or None
        Tightens every row to ``pᵀv ≥ q + δ + γ(h) − γ(h − ε)`` so that h stays ≥ 0
        over the whole period Δt and not only at the samples
        (``safefilter.sampled_data``, docs/design.md §2.3); after the closed form's
        soft-min, the largest δ and ε of the rows.
    certified_region : CertifiedRegion or None
        The certified cells of a barrier certificate (``safefilter.CertifiedRegion``,
        from ``verification.certify_icbf`` or a ``certificate.json``): each result's
        ``certified`` says whether the step's (x, u) lies in one of them and in S
        (every barrier row h ≥ 0), where the certificate's proof holds; None leaves
        ``certified`` None.
    state_dim, input_dim : int or None
        n and m, checked on every call before any model runs; None: those of a
        built-in system whose ``dynamics`` method is passed, else fixed by the first
        call (whose shapes the plug-in checks then verify).

    Notes
    -----
    Fallbacks, never NaN (docs/design.md §2.1): a non-optimal solve gives
    ``solvers.fallback``'s v; a model that returns NaN/inf or raises an arithmetic
    error gives v = 0 (``solver-failed``, flag ``model-error``); a non-finite x holds
    the input, a non-finite u restarts from the backup input (the look-ahead guard's
    u_b, else the centre of the input set, else 0), flag ``non-finite-input``; an
    input update that overflows holds the input (``non-finite-output``). Each says
    so in ``result.solution.message``.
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
        time_limit: float | None = None,
        sampled_data_margin: SampledDataMargin | None = None,
        certified_region: CertifiedRegion | None = None,
        state_dim: int | None = None,
        input_dim: int | None = None,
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
        limit = DEFAULT_TIME_LIMIT if time_limit is None else time_limit
        try:
            limit = float(limit)
        except (TypeError, ValueError) as exc:
            raise ProblemError(
                f"time_limit must be a float (seconds) or None, got {time_limit!r}"
            ) from exc
        if not math.isfinite(limit) or limit <= 0:
            raise ProblemError(f"time_limit must be a finite positive float (seconds), got {limit}")
        if sampled_data_margin is not None and not isinstance(
            sampled_data_margin, SampledDataMargin
        ):
            raise ProblemError(
                "sampled_data_margin must be a safefilter.SampledDataMargin or None, got "
                f"{type(sampled_data_margin).__name__}"
            )
        dims = _system_dims(dynamics)
        n_given = _optional_dim("state_dim", state_dim)
        m_given = _optional_dim("input_dim", input_dim)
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
        self.time_limit = limit
        self.sampled_data_margin = sampled_data_margin
        if certified_region is not None and not isinstance(certified_region, CertifiedRegion):
            raise ProblemError(
                "certified_region must be a safefilter.CertifiedRegion or None, got "
                f"{type(certified_region).__name__} (CertifiedRegion.from_certificate(cert))"
            )
        self.certified_region = certified_region
        self._solve_options = dict(qp.solver_options)
        if _solve_takes_time_limit():
            self._solve_options["time_limit"] = limit
        self._state_dim = dims[0] if n_given is None else n_given
        self._input_dim = dims[1] if m_given is None else m_given
        self._delta: np.ndarray | None = None  # δ (k,) and ε (k,) of the margin
        self._offset = np.zeros(0)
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
        what = "barrier.rows(x, u)"
        try:
            rows = check_barrier(self.barrier, x, u)
            what = "dynamics(x, u)"
            f = check_dynamics(self.dynamics, x, u)
            what = "law(x, u, f)"
            check_law(law, x, u, f)
        except ProblemError:
            raise
        except Exception as exc:
            raise ProblemError(
                f"{what} raised {type(exc).__name__} at the first call, with x of shape "
                f"{x.shape} and u of shape {u.shape}: {exc}. Check that x is (n,) and u (m,) "
                "for this model (or pass state_dim=, input_dim= to ICBFFilter)"
            ) from exc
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
        if self.sampled_data_margin is not None:
            self._delta, self._offset = self.sampled_data_margin.margins(self.dt, k, n, m)
        self._n, self._m, self._k = n, m, k
        return rows

    def reset(self, u0: Any = None) -> None:
        """Start a new episode: forget the guards' warm-start fractions and the held
        input. ``u0`` (m,) is the input ``filter`` starts from; None: its first
        ``u_nominal``, moved into the input set. Also clears the QP back-ends' warm
        starts (``solvers.reset_solver_state``)."""
        self._hints = {}
        reset_solvers = getattr(solvers, "reset_solver_state", None)
        if callable(reset_solvers):
            reset_solvers()
        if u0 is None:
            self._applied = None
            return
        u0 = np.asarray(u0, dtype=float).reshape(-1)
        m = self._m if self._m is not None else self._input_dim
        if m is not None and u0.shape != (m,):
            raise ProblemError(f"u0 must have shape ({m},), got {u0.shape}")
        if _out_of_domain(u0):
            raise ProblemError(
                f"u0 must be a finite (m,) array of norm <= {DOMAIN_LIMIT:g}, got {u0}"
            )
        self._applied = u0

    # ------------------------------------------------------------------- calls
    def filter(self, x: Any, u_nominal: Any) -> tuple[np.ndarray, FilterResult]:
        """The safe input for state x (n,) and a nominal input u_nominal (m,).

        The filter holds the applied input u; this call advances it by one step of
        ``u̇ = −K(u − u_nominal) + v*`` (K = ``tracking_gain``) with the guards, and
        returns it: apply it for the next Δt. A non-finite ``u_nominal`` is not
        tracked (φ = 0 for this step), and the result is flagged ``non-finite-input``;
        so is one of norm beyond ``DOMAIN_LIMIT``.
        """
        u_nominal = np.asarray(u_nominal, dtype=float)
        m = self._m if self._m is not None else self._input_dim
        if u_nominal.ndim != 1 or (m is not None and u_nominal.shape != (m,)):
            expected = f"({m},)" if m is not None else "(m,)"
            raise ProblemError(f"u_nominal must have shape {expected}, got {u_nominal.shape}")
        why = _out_of_domain(u_nominal)
        if why and self.strict:
            raise ProblemError(f"u_nominal {why}: {u_nominal}")
        held = self._applied
        if held is None:
            if why:
                start = self._backup if self._backup is not None else np.zeros(u_nominal.shape)
            else:
                start = u_nominal
            held = start if self.input_set is None else self.input_set.project(start)
        self._nominal_law.nominal = held if why else u_nominal
        u_next, result = self._step(x, held, self._nominal_law)
        if why:
            result = with_message(
                result, f"u_nominal {why}; it is not tracked this step", NON_FINITE_INPUT
            )
        self._applied = u_next  # only once the step has passed its checks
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

    def step_batch(self, X: Any, U: Any) -> Any:
        """N steps at the rows of X (N, n) and U (N, m) (``safefilter.batch.step_batch``):
        every row from the current warm-start fractions, which are kept."""
        from .batch import step_batch

        return step_batch(self, X, U)

    def _inputs(self, x: Any, u: Any) -> tuple[np.ndarray, np.ndarray]:
        """x (n,) and u (m,) as float arrays; ``ProblemError`` on any other shape,
        before a model sees them."""
        try:
            x = np.asarray(x, dtype=float)
            u = np.asarray(u, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ProblemError(f"x and u must be arrays of floats: {exc}") from exc
        n = self._n if self._m is not None else self._state_dim
        m = self._m if self._m is not None else self._input_dim
        for name, value, size in (("x", x, n), ("u", u, m)):
            if value.ndim != 1 or value.size == 0 or (size is not None and value.size != size):
                expected = f"({size},)" if size is not None else "a non-empty 1-D shape"
                raise ProblemError(f"{name} must have shape {expected}, got {value.shape}")
        return x, u

    def _step(self, x: Any, u: Any, law: Any) -> tuple[np.ndarray, FilterResult]:
        u_next, result = self._filter_step(x, u, law)
        region = self.certified_region
        if region is not None:
            # the certificate's proof covers the points of its cells where h ≥ 0
            inside = bool(np.all(np.asarray(result.h, dtype=float) >= 0))
            result = replace(result, certified=inside and region.contains(x, u))
        return u_next, result

    def _filter_step(self, x: Any, u: Any, law: Any) -> tuple[np.ndarray, FilterResult]:
        start = time.perf_counter()
        x, u = self._inputs(x, u)
        bad = self._non_finite_argument(x, u)
        if bad is not None:
            return self._input_fallback(bad, x, u, start)
        if self.input_update == "paper":
            try:
                policy_u = np.asarray(law.policy(x), dtype=float)
            except _MODEL_FAILURES as exc:
                return self._model_failure("law.policy(x)", exc, x, u, start)
            if policy_u.shape != u.shape or _out_of_domain(policy_u):
                return self._model_failure("law.policy(x)", None, x, u, start)
            u = policy_u
        if self._m is None:
            try:
                rows = self._bind(x, u, law)
            except ProblemError as exc:
                cause = exc.__cause__
                known = self._state_dim is not None and self._input_dim is not None
                if known and isinstance(cause, _MODEL_FAILURES):
                    return self._model_failure("a model", cause, x, u, start)
                raise
            f = np.asarray(self.dynamics(x, u), dtype=float)
            phi = np.asarray(law(x, u, f), dtype=float)
        else:
            what = "barrier.rows(x, u)"
            try:
                rows = self.barrier.rows(x, u)
                what = "dynamics(x, u)"
                f = np.asarray(self.dynamics(x, u), dtype=float)
                what = "law(x, u, f)"
                phi = np.asarray(law(x, u, f), dtype=float)
            except _MODEL_FAILURES as exc:
                return self._model_failure(what, exc, x, u, start)
        if self.mode == "closed_form":
            rows = soft_min(rows, self.beta)
        p, q = p_q(rows, f, phi, self.gamma)
        if self._delta is not None:
            q = self._tightened(q, rows.h)
        flags: tuple[str, ...] = ()
        # One sum of squares catches NaN/inf anywhere in p, q or φ (inf·0 is NaN too),
        # and values whose squares overflow; Python floats give inf without a warning.
        size = sum(t * t for t in (*q.tolist(), *p.ravel().tolist(), *phi.tolist()))
        if not math.isfinite(size):
            sol = self._non_finite(p.shape[0])
            phi = np.where(np.isfinite(phi), phi, 0.0)
            flags = (MODEL_ERROR,)
        elif self.mode == "closed_form":
            sol = self._closed_form(p[0], float(q[0]))
        else:
            sol = self._solve(p, q, u, phi)
            if str(sol.status) == TIME_LIMIT:
                flags = (TIME_LIMIT,)
                if not sol.message:
                    sol = replace(
                        sol,
                        message=f"the solve reached time_limit = {self.time_limit:g} s; "
                        "fallback v used",
                    )
        v = sol.v
        u_next = u + self.dt * v if self.input_update == "paper" else u + self.dt * (phi + v)
        overflow = bool(_out_of_domain(u_next))
        if overflow:
            u_next = u.copy()
        u_next, guarded = self._run_guards(x, u, u_next, rows.h)
        if not overflow and _out_of_domain(u_next):
            u_next, overflow = u.copy(), True
        elapsed = time.perf_counter() - start
        result = FilterResult(u_next, v, rows.h, p, q, phi, sol, elapsed, guarded, flags)
        if overflow:
            result = with_message(
                result, "the input update is not finite; the input is held", NON_FINITE_OUTPUT
            )
        return u_next, result

    def _tightened(self, q: np.ndarray, h: np.ndarray) -> np.ndarray:
        """``q + δ + γ(h) − γ(h − ε)`` (``safefilter.sampled_data``); after the soft-min
        (one row for k) the largest δ and ε."""
        assert self._delta is not None  # set in _bind with the margin
        delta, offset = self._delta, self._offset
        if q.shape != delta.shape:
            delta, offset = delta.max(keepdims=True), offset.max(keepdims=True)
        with np.errstate(over="ignore", invalid="ignore"):
            shift = np.asarray(self.gamma(h), dtype=float) - np.asarray(
                self.gamma(h - offset), dtype=float
            )
        return q + delta + shift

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
        return solve_qp(prob, self.solver, **self._solve_options)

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
    def _non_finite_argument(self, x: np.ndarray, u: np.ndarray) -> tuple[str, str] | None:
        """(name, why) of the first of u, x that holds NaN/inf or has a norm beyond
        ``DOMAIN_LIMIT``; None when both are fine. Raises ``ProblemError`` when
        ``strict``."""
        bad = None
        for name, value in (("u", u), ("x", x)):  # a bad u decides the fallback
            why = _out_of_domain(value)
            if why:
                if self.strict:
                    raise ProblemError(f"{name} {why}: {value}")
                bad = bad or (name, why)
        return bad

    def _input_fallback(
        self, bad: tuple[str, str], x: np.ndarray, u: np.ndarray, start: float
    ) -> tuple[np.ndarray, FilterResult]:
        """A step whose state or input is NaN/inf or out of domain: hold u when it is
        fine, else restart from the backup input (else 0)."""
        name, why = bad
        m = u.size
        if name == "x":
            u_next, action = u.copy(), "the input is held"
        elif self._backup is not None and self._backup.shape == (m,):
            u_next, action = self._backup.copy(), "the input restarts from the backup input"
        else:
            u_next, action = np.zeros(m), "the input restarts from 0"
        sol = non_finite_input_solution(name, m, action, why)
        return u_next, self._blank_result(u_next, sol, start, NON_FINITE_INPUT)

    def _model_failure(
        self, what: str, exc: BaseException | None, x: np.ndarray, u: np.ndarray, start: float
    ) -> tuple[np.ndarray, FilterResult]:
        """A model raised an arithmetic error (or the paper mode's policy returned an
        unusable input): hold u (else restart from the backup, else 0), v = 0."""
        detail = (
            "returned a non-finite or mis-shaped input"
            if exc is None
            else (f"raised {type(exc).__name__}: {exc}")
        )
        if self.strict:
            raise ProblemError(f"{what} {detail} at x = {x}, u = {u}") from exc
        m = self._m if self._m is not None else u.size
        if u.shape == (m,):
            u_next, action = u.copy(), "the input is held"
        elif self._backup is not None and self._backup.shape == (m,):
            u_next, action = self._backup.copy(), "the input restarts from the backup input"
        else:
            u_next, action = np.zeros(m), "the input restarts from 0"
        sol = replace(
            non_finite_solution(np.zeros(m), np.zeros(0), np.zeros(m, dtype=bool)),
            message=f"{what} {detail}; v = 0 and {action}",
        )
        return u_next, self._blank_result(u_next, sol, start, MODEL_ERROR)

    def _blank_result(
        self, u_next: np.ndarray, sol: ICBFSolution, start: float, flag: str
    ) -> FilterResult:
        """The record of a step that evaluated no barrier: h, p, q are NaN."""
        m = u_next.size
        nan = np.full(1, np.nan)
        return FilterResult(
            u_next, sol.v, nan, np.full((1, m), np.nan), nan, np.zeros(m), sol,
            time.perf_counter() - start, False, (flag,),
        )  # fmt: skip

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
