"""Turn a back-end's raw answer into an ICBFSolution with an honest status.

Every back-end's raw answer passes through ``finalize``, so the honesty rule
(``solvers.certify``, docs/reliability.md) is applied here, once, for all of
them. This runs on every filter step, so the feasibility pass works on Python
floats for the tiny row counts of a filter (a handful of numpy calls cost more
than the loop).
"""

from __future__ import annotations

import math
import weakref

import numpy as np

from .certify import feasibility_violation, stationarity_residual
from .closed_form import P_NORM_EPS
from .fallback import NULL_ROW_Q_TOL, fallback_v, hard_feasible
from .problem import ICBFProblem
from .solution import ICBFSolution, Status
from .tolerances import (
    ACTIVE_TOL,
    FEASIBILITY_TOL,
    KKT_ACTIVE_TOL,
    OPTIMALITY_TOL,
    REFINE_TOL,
    RESIDUAL_ROUNDING,
    SLACK_TOL,
)

__all__ = ["ACTIVE_TOL", "FEASIBILITY_TOL", "OPTIMALITY_TOL", "SLACK_TOL", "finalize"]

_CERTIFIED: weakref.WeakSet[ICBFSolution] = weakref.WeakSet()
"""Solutions built here (already held to the honesty rule): ``solve`` need not check again."""


def certified(sol: ICBFSolution) -> bool:
    """True when ``sol`` was built by ``finalize`` (its status already obeys the rule)."""
    return sol in _CERTIFIED


def finalize(
    problem: ICBFProblem,
    w: np.ndarray | None,
    solver: str,
    solve_time: float,
    iterations: int | None = None,
    message: str = "",
    refine: bool = True,
) -> ICBFSolution:
    """Check a raw decision vector ``w`` (or None on failure) and build the solution.

    The honesty rule (``solvers.certify``): a point is accepted when it lies
    in the box to ``FEASIBILITY_TOL · (1 + |bound|)`` (it is then clipped into
    it), every hard row holds to ``FEASIBILITY_TOL · (1 + |q_i|)`` beyond its residual's
    rounding error (``RESIDUAL_ROUNDING · Σ_j |p_ij v_j|``), and its KKT
    stationarity residual is at most ``OPTIMALITY_TOL``; its slack is the
    minimal one-signed slack ``max(q_i − p_iᵀv, 0)`` on soft rows (exact for the
    optimal v). Otherwise the fallback v (``solvers.fallback``) is returned
    with status ``infeasible`` (no v satisfies the hard rows and bounds),
    ``fallback`` (the point violates a hard row or bound) or ``solver-failed``
    (no point, or a feasible point that is not optimal), the reason in the
    message.

    An accepted point that is loose — a hard row or bound violated by more than
    ``REFINE_TOL`` (scaled), a KKT residual above it, or a row or bound that the KKT
    test may count as active (within ``KKT_ACTIVE_TOL``) although the point is farther
    than ``REFINE_TOL`` from it (the optimum may then lie on it, up to
    ``KKT_ACTIVE_TOL`` away; off it beyond the residual's rounding error) — is refined
    by the active-set polish (``solvers.polish``): the exact optimum of the active set
    the point suggests replaces it when that optimum passes the same rule with a KKT
    residual no larger than the point's (or ``REFINE_TOL``), and the point is kept as
    it is otherwise, unless it violates a hard row or bound by more than ``REFINE_TOL``
    and the problem is infeasible by ``solvers.hard_feasible`` (the test every
    back-end's "infeasible" comes from): then the status is ``infeasible``. A tight
    point (a direct back-end on a well-scaled problem) costs no polish. Without the
    refinement a point within ``FEASIBILITY_TOL`` of a row of norm 1e150 beside rows
    of norm 1 can be 1e-6 from the optimum, and quadprog's point on a soft row with
    q ≈ 4e7 and ρ ≈ 7e3 stops 7e-7 inside a bound that the optimum is on
    (docs/reliability.md "Fuzzing").

    Parameters
    ----------
    problem : ICBFProblem
    w : array (n_vars,) or None
        The back-end's decision vector ``(v, s)``, or None when it found none.
    solver : str
        Back-end name, recorded in the solution.
    solve_time : float
        Seconds spent in the back-end.
    iterations : int or None
    message : str
        The back-end's own account of a failure ('' when it claims success).
    refine : bool
        Polish a loose accepted point (above); False checks the point as it is.
    """
    m = problem.m
    if w is not None:
        w = np.asarray(w, dtype=float).reshape(-1)
        if w.shape[0] != problem.n_vars or not math.isfinite(float(w @ w)):
            message = message or f"back-end returned an unusable point {w!r}"
            w = None
    if w is None or problem.bounds_empty:
        status = Status.SOLVER_FAILED if hard_feasible(problem) else Status.INFEASIBLE
        return _fallback(problem, status, solver, solve_time, iterations, message)
    p = problem.p
    v = w[:m].copy()  # never a view into a solver-owned buffer
    if problem.has_bounds:
        lo, hi = problem.lower, problem.upper
        with np.errstate(invalid="ignore"):
            out = max(
                float(np.max(np.where(v < lo, (lo - v) / (1.0 + np.abs(lo)), 0.0))),
                float(np.max(np.where(v > hi, (v - hi) / (1.0 + np.abs(hi)), 0.0))),
            )
        if out > FEASIBILITY_TOL:
            message = message or f"returned point violates a bound by {out:.3g} (scaled)"
            return _fallback(problem, Status.FALLBACK, solver, solve_time, iterations, message)
        v = np.minimum(np.maximum(v, lo), hi)
        near = _near_bound(lo, hi, v)
    else:
        out = near = 0.0
    residual = (p @ v - problem.q).tolist()
    q_list = problem.q.tolist()
    pp_list = problem.row_norms_sq.tolist()
    soft = problem.soft_index.tolist() if problem.n_soft else ()
    slack = [0.0] * len(residual)
    active = []
    relaxed = False
    worst = 0.0
    loose = out  # the largest scaled violation of a hard row or bound
    v_scale = 1.0 + max(abs(x) for x in v.tolist())
    band = (REFINE_TOL * v_scale, KKT_ACTIVE_TOL * v_scale)  # distances in v
    for i, r in enumerate(residual):
        qi = q_list[i]
        tol = 1.0 + abs(qi)
        if pp_list[i] <= P_NORM_EPS and qi > NULL_ROW_Q_TOL * tol and not (soft and i in soft):
            # a null hard row with q > 0: the closed form's convention, for every back-end
            return _fallback(
                problem,
                Status.INFEASIBLE,
                solver,
                solve_time,
                iterations,
                "a hard row has ‖p_i‖² ≤ P_NORM_EPS and q_i > 0: no v satisfies it",
            )
        if soft and i in soft:
            if r < 0.0:
                slack[i] = -r
                relaxed = relaxed or -r > SLACK_TOL
                r = 0.0
        elif r < 0.0:
            if r < -REFINE_TOL * tol:  # beyond the residual's own rounding error only
                allowance = RESIDUAL_ROUNDING * _magnitude(p[i], v)
                if allowance < math.inf:  # an overflowing row keeps its residual as it is
                    r = min(0.0, r + allowance)
            loose = max(loose, -r / tol)
            if r < -FEASIBILITY_TOL * tol:
                worst = max(worst, -r / tol)
                continue
        if abs(r) <= ACTIVE_TOL * tol:
            active.append(i)
        if 0.0 < r and pp_list[i] > P_NORM_EPS:
            norm = math.sqrt(pp_list[i])
            if band[0] * norm < r <= band[1] * norm:
                # off the row only beyond the residual's own rounding error: a row of norm
                # 1e30 at v ~ 1e-7 has a float64 residual ~1e7 off the exact one
                distance = (r - RESIDUAL_ROUNDING * _magnitude(p[i], v)) / norm
                if distance > band[0]:
                    near = max(near, distance / v_scale)
    if worst > 0.0:
        if not hard_feasible(problem):
            return _fallback(problem, Status.INFEASIBLE, solver, solve_time, iterations, message)
        message = message or f"returned point violates a hard row by {worst:.3g} (scaled)"
        return _fallback(problem, Status.FALLBACK, solver, solve_time, iterations, message)
    kkt = stationarity_residual(problem, v)
    if not kkt <= OPTIMALITY_TOL:
        why = f"returned point is not optimal: KKT residual {kkt:.3g} > {OPTIMALITY_TOL:g}"
        message = f"{message}; {why}" if message else why
        return _fallback(problem, Status.SOLVER_FAILED, solver, solve_time, iterations, message)
    if refine and max(loose, kkt, near) > REFINE_TOL:
        exact = _polished(problem, w)
        polished = None
        if exact is not None:
            polished = finalize(problem, exact, solver, solve_time, iterations, message, False)
            if not polished.optimal:
                polished = None
            elif stationarity_residual(problem, polished.v) > max(kkt, REFINE_TOL):
                polished = None  # never trade a stationary point for a less stationary one
        if polished is not None:  # infeasible only when neither point holds the rows
            loose = min(loose, feasibility_violation(problem, polished.v))
        if loose > REFINE_TOL and not _feasible_quietly(problem):
            # by the library's one test no v satisfies the hard rows and bounds: a point
            # within FEASIBILITY_TOL of rows infeasible by less is not claimed as a solution
            note = "returned a point within tolerance of hard rows and bounds that admit no v"
            return _fallback(problem, Status.INFEASIBLE, solver, solve_time, iterations, note)
        if polished is not None:
            return polished
    bound_active = _bound_active(problem, v)
    if relaxed:
        status = Status.RELAXED
    elif bound_active.any():
        status = Status.BOUND_ACTIVE
    else:
        status = Status.SOLVED
    sol = ICBFSolution(
        v,
        np.array(slack),
        status,
        tuple(active),
        solver,
        solve_time,
        bound_active,
        message,
        iterations,
    )
    _CERTIFIED.add(sol)
    return sol


def _feasible_quietly(problem: ICBFProblem) -> bool:
    """``hard_feasible(problem)`` with floating-point warnings off: the refinement must
    neither warn nor raise, whatever ``np.errstate`` the caller set."""
    with np.errstate(all="ignore"):
        return bool(hard_feasible(problem))


def _near_bound(lo: np.ndarray, hi: np.ndarray, v: np.ndarray) -> float:
    """The largest scaled gap ``(v_j − lo_j)/(1 + |lo_j|)`` (or to ``hi_j``) of a bound that
    ``v`` (inside the box) is near but not on: in ``(REFINE_TOL, KKT_ACTIVE_TOL]``, where the
    KKT test may give the bound a multiplier although the point is off it; 0 if none."""
    near = 0.0
    for a, b, x in zip(lo.tolist(), hi.tolist(), v.tolist()):
        for gap, bound in ((x - a, a), (b - x, b)):
            if math.isfinite(bound):
                scaled = gap / (1.0 + abs(bound))
                if REFINE_TOL < scaled <= KKT_ACTIVE_TOL:
                    near = max(near, scaled)
    return near


def _magnitude(row: np.ndarray, v: np.ndarray) -> float:
    """``Σ_j |p_ij v_j|``: the size of the terms of a row's residual (inf where it
    overflows)."""
    try:
        return math.fsum(abs(a * x) for a, x in zip(row.tolist(), v.tolist()))
    except OverflowError:
        return math.inf


def _polished(problem: ICBFProblem, w: np.ndarray) -> np.ndarray | None:
    """``solvers.polish.polish(problem, w)``'s point, or None where it finds none.

    Silent and never raising: ``finalize`` runs on every filter step, and a row of norm
    2e-6 with q = −1e308 overflows the polish's normalised right-hand side (a warning,
    or an exception under ``np.errstate(all="raise")``); that is "no polished point"."""
    from .polish import polish  # polish builds its answers with finalize

    try:
        with np.errstate(all="ignore"):
            exact, _ = polish(problem, w)
    except (ArithmeticError, ValueError, np.linalg.LinAlgError):
        return None
    return exact


def _bound_active(problem: ICBFProblem, v: np.ndarray) -> np.ndarray:
    if not problem.has_bounds:
        return np.zeros(problem.m, dtype=bool)
    # m is tiny: a list comprehension beats four numpy calls here.
    lo, hi = problem.lower.tolist(), problem.upper.tolist()
    return np.array(
        [
            abs(vi - a) <= ACTIVE_TOL or abs(vi - b) <= ACTIVE_TOL
            for vi, a, b in zip(v.tolist(), lo, hi)
        ]
    )


def _fallback(
    problem: ICBFProblem,
    status: Status,
    solver: str,
    solve_time: float,
    iterations: int | None,
    message: str,
) -> ICBFSolution:
    v = fallback_v(problem)
    slack = problem.minimal_slack(v)
    if not np.all(np.isfinite(slack)):
        # pᵀv overflowed (‖p‖ near the largest float): the slack is beyond float64
        big = np.finfo(float).max
        slack = np.nan_to_num(slack, nan=big, posinf=big)
        note = "the soft rows' slack overflows float64 and is capped at the largest float"
        message = f"{message}; {note}" if message else note
    sol = ICBFSolution(
        v=v,
        slack=slack,
        status=status,
        active=(),
        solver=solver,
        solve_time=solve_time,
        bound_active=_bound_active(problem, v),
        message=message or f"{status.value}: fallback v used",
        iterations=iterations,
    )
    _CERTIFIED.add(sol)
    return sol
