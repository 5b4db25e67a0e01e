"""Turn a back-end's raw answer into an ICBFSolution with an honest status.

This runs on every filter step, so it works on Python floats for the tiny
row counts of a filter (a handful of numpy calls cost more than the loop).
"""

from __future__ import annotations

import math

import numpy as np

from .closed_form import P_NORM_EPS
from .fallback import NULL_ROW_Q_TOL, fallback_v, hard_feasible
from .problem import ICBFProblem
from .solution import ICBFSolution, Status

FEASIBILITY_TOL = 1e-6
"""Violation of a hard row (scaled by 1 + |q_i|) above which a returned point is rejected."""
ACTIVE_TOL = 1e-6
"""Residual (scaled by 1 + |q_i|) under which a row or bound counts as active."""
SLACK_TOL = 1e-9
"""Slack above which a solve counts as relaxed."""


def finalize(
    problem: ICBFProblem,
    w: np.ndarray | None,
    solver: str,
    solve_time: float,
    iterations: int | None = None,
    message: str = "",
) -> ICBFSolution:
    """Check a raw decision vector ``w`` (or None on failure) and build the solution.

    A point is accepted when, after clipping v into the box, every hard row
    holds to FEASIBILITY_TOL; its slack is then recomputed as the minimal
    one-signed slack ``max(q_i − p_iᵀv, 0)`` on soft rows (exact for the
    optimal v). Otherwise the fallback v (``solvers.fallback``) is returned
    with status infeasible, solver-failed or fallback.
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
        v = np.minimum(np.maximum(v, problem.lower), problem.upper)
    residual = (p @ v - problem.q).tolist()
    q_list = problem.q.tolist()
    pp_list = np.einsum("ij,ij->i", p, p).tolist()
    soft = problem.soft_index.tolist() if problem.n_soft else ()
    slack = [0.0] * len(residual)
    active = []
    relaxed = False
    worst = 0.0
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
        elif r < -FEASIBILITY_TOL * tol:
            worst = max(worst, -r / tol)
            continue
        if abs(r) <= ACTIVE_TOL * tol:
            active.append(i)
    if worst > 0.0:
        if not hard_feasible(problem):
            return _fallback(problem, Status.INFEASIBLE, solver, solve_time, iterations, message)
        message = message or f"returned point violates a hard row by {worst:.3g} (scaled)"
        return _fallback(problem, Status.FALLBACK, solver, solve_time, iterations, message)
    bound_active = _bound_active(problem, v)
    if relaxed:
        status = Status.RELAXED
    elif bound_active.any():
        status = Status.BOUND_ACTIVE
    else:
        status = Status.SOLVED
    return ICBFSolution(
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
    return ICBFSolution(
        v=v,
        slack=problem.minimal_slack(v),
        status=status,
        active=(),
        solver=solver,
        solve_time=solve_time,
        bound_active=_bound_active(problem, v),
        message=message or f"{status.value}: fallback v used",
        iterations=iterations,
    )
