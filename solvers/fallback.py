"""The documented fallback used whenever a solve does not give an optimal v.

The fallback never returns NaN and always respects the bounds it can:

1. start from the closed form of the most violated *hard* row at v = 0
   (``v = q_i p_i / ‖p_i‖²``), or v = 0 if no hard row is violated or its
   ‖p_i‖ is ~0;
2. clip into the box ``lower ≤ v ≤ upper`` (rate and next-input bounds);
3. where the box is empty in a component (the input cannot reach its set
   within the rate bound this step), move as fast as the rate bound allows
   towards the input set.
"""

from __future__ import annotations

import numpy as np

from .closed_form import P_NORM_EPS
from .problem import ICBFProblem

__all__ = ["fallback_v", "hard_feasible", "null_rows", "NULL_ROW_Q_TOL"]

NULL_ROW_Q_TOL = 1e-6
"""q_i (scaled by 1 + |q_i|) above which a row with ‖p_i‖² ≤ P_NORM_EPS is unsatisfiable."""


def null_rows(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Rows (k,) with ‖p_i‖² ≤ P_NORM_EPS and q_i > 0 beyond tolerance: no usable v.

    Such a row is satisfiable only by a v of norm ~q/‖p‖, which no actuator
    delivers; every back-end and the closed form treat it as infeasible.
    """
    pp = np.einsum("ij,ij->i", p, p)
    return (pp <= P_NORM_EPS) & (q > NULL_ROW_Q_TOL * (1.0 + np.abs(q)))


def fallback_v(problem: ICBFProblem) -> np.ndarray:
    """The fallback auxiliary input (m,), finite by construction."""
    v = np.zeros(problem.m)
    hard = ~problem.soft
    if np.any(hard):
        q = np.where(hard, problem.q, -np.inf)
        i = int(np.argmax(q))
        pp = float(problem.p[i] @ problem.p[i])
        if q[i] > 0 and pp > P_NORM_EPS:
            v = problem.p[i] * (problem.q[i] / pp)
    lower, upper = problem.lower, problem.upper
    v = np.minimum(np.maximum(v, lower), upper)
    empty = lower > upper
    if np.any(empty):
        # lower came from the input bound (input below its set): push up at the rate limit.
        toward = np.where(lower > problem.v_ub, problem.v_ub, problem.v_lb)
        v = np.where(empty, toward, v)
    return np.where(np.isfinite(v), v, 0.0)


def hard_feasible(problem: ICBFProblem) -> bool:
    """Whether some v satisfies every hard row and the box (an LP feasibility test).

    Used only on the failure path, to tell ``infeasible`` from ``solver-failed``.
    """
    if problem.bounds_empty:
        return False
    hard = ~problem.soft
    if not np.any(hard):
        return True
    p, q = problem.p[hard], problem.q[hard]
    if np.any(null_rows(p, q)):
        return False  # a null row with q > 0 (the closed form's convention)
    if not problem.has_bounds and p.shape[0] == 1:
        return True
    from scipy.optimize import linprog

    bounds = [
        (None if not np.isfinite(lo) else lo, None if not np.isfinite(hi) else hi)
        for lo, hi in zip(problem.lower, problem.upper)
    ]
    # Feasible within the tolerance finalize() accepts, so the two never disagree.
    from ._finalize import FEASIBILITY_TOL

    slackened = q - FEASIBILITY_TOL * (1.0 + np.abs(q))
    res = linprog(np.zeros(problem.m), A_ub=-p, b_ub=-slackened, bounds=bounds, method="highs")
    return bool(res.status == 0)
