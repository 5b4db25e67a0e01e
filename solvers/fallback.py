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
from .tolerances import INFEASIBILITY_MARGIN

__all__ = ["fallback_v", "hard_feasible", "null_rows", "null_rows_as_zero", "NULL_ROW_Q_TOL"]

NULL_ROW_Q_TOL = 1e-6
"""q_i (scaled by 1 + |q_i|) above which a row with ‖p_i‖² ≤ P_NORM_EPS is unsatisfiable."""


def null_rows(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Rows (k,) with ‖p_i‖² ≤ P_NORM_EPS and q_i > 0 beyond tolerance: no usable v.

    Such a row is satisfiable only by a v of norm ~q/‖p‖, which no actuator
    delivers; every back-end and the closed form treat it as infeasible.
    """
    pp = np.einsum("ij,ij->i", p, p)
    return (pp <= P_NORM_EPS) & (q > NULL_ROW_Q_TOL * (1.0 + np.abs(q)))


def null_rows_as_zero(problem: ICBFProblem) -> ICBFProblem:
    """``problem`` with every satisfiable hard null row read as ``0 ≥ min(q_i, 0)``.

    A hard row with ``‖p_i‖² ≤ P_NORM_EPS`` counts as ``p_i = 0`` throughout the
    library: it is unsatisfiable when ``q_i`` exceeds ``NULL_ROW_Q_TOL · (1 + |q_i|)``
    (``null_rows``; such rows are kept, so the problem stays infeasible) and holds
    for every v otherwise. ``solvers.solve`` hands every back-end this reading, so
    that none honours a row such as ``2.3e-13 · v ≥ 1.6e-13`` (which asks for
    v = 0.701) while another ignores it within its tolerance: the answers then
    differ by far more than any tolerance. Soft rows are kept as they are: their
    slack ``q_i − p_iᵀv`` is priced, however small ``p_i`` is. Returns ``problem``
    itself when nothing changes.
    """
    p, q = problem.p, problem.q
    pp = problem.row_norms_sq
    if pp.min(initial=np.inf) > P_NORM_EPS:
        return problem  # the hot path: no null row (one reduction, about 1 µs)
    null = (pp <= P_NORM_EPS) & ~problem.soft
    if not np.any(null):
        return problem
    null &= q <= NULL_ROW_Q_TOL * (1.0 + np.abs(q))
    if not np.any(null & (np.any(p != 0.0, axis=1) | (q > 0.0))):
        return problem
    p, q = p.copy(), q.copy()
    p[null] = 0.0
    q[null] = np.minimum(q[null], 0.0)
    return problem.with_data(p=p, q=q)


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
    """Whether some v satisfies every hard row and the box exactly (up to LP round-off).

    Solves the margin LP (docs/reliability.md)::

        t* = max_{v, t ≤ 1} t   s.t.  p_iᵀv − (1 + |q_i|) t ≥ q_i  (hard rows),
                                      lower ≤ v ≤ upper

    and calls the problem feasible when ``t* ≥ −INFEASIBILITY_MARGIN``. A row
    with ``‖p_i‖² ≤ P_NORM_EPS`` counts as ``p_i = 0``: infeasible when
    ``q_i > NULL_ROW_Q_TOL·(1 + |q_i|)`` (the closed form's convention), else
    satisfied. This decides ``infeasible`` versus ``solver-failed`` and when
    the exact slack mode relaxes; a *returned point* is judged by the looser
    ``FEASIBILITY_TOL`` (``solvers.certify``). A point that violates a row or bound
    by more than ``REFINE_TOL`` on a problem this calls infeasible, and that the
    polish cannot replace, is answered ``infeasible`` (``solvers._finalize``).

    The answer is kept on the (immutable) problem, as its other derived data
    are, so the back-ends of one problem share one LP.
    """
    known = problem.__dict__.get("_hard_feasible")
    if known is not None:
        return bool(known)
    answer = _hard_feasible(problem)
    problem.__dict__["_hard_feasible"] = answer
    return answer


def _hard_feasible(problem: ICBFProblem) -> bool:
    """``hard_feasible`` without the cache."""
    if problem.bounds_empty:
        return False
    hard = ~problem.soft
    if not np.any(hard):
        return True
    p, q = problem.p[hard], problem.q[hard]
    if np.any(null_rows(p, q)):
        return False  # a null row with q > 0 (the closed form's convention)
    live = np.einsum("ij,ij->i", p, p) > P_NORM_EPS
    p, q = p[live], q[live]
    if p.shape[0] == 0:
        return True
    if not problem.has_bounds and p.shape[0] == 1:
        return True
    return _margin(p, q, problem.lower, problem.upper) >= -INFEASIBILITY_MARGIN


def _margin(p: np.ndarray, q: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> float:
    """``t*`` of the margin LP, scaled for conditioning (a lower bound on it where the LP
    solver stops early; −inf when no point is found).

    With ``v = σu`` (σ the largest ``|q_i| / ‖p_i‖∞``, at least 1) and each row
    divided by its largest coefficient, the LP's entries are O(1) even where
    ‖p‖ ~ 1e-6 and q ~ 1e10 ask for ‖v‖ ~ 1e16 (HiGHS drops matrix entries
    below 1e-9).
    """
    from scipy.optimize import linprog

    m = p.shape[1]
    weight = 1.0 + np.abs(q)
    pinf = np.abs(p).max(axis=1)
    with np.errstate(over="ignore"):
        sigma = max(1.0, float(np.max(np.maximum(q, 0.0) / pinf)))
    if not np.isfinite(sigma):
        return -np.inf  # a row needs ‖v‖ ≥ q_i/‖p_i‖ beyond the largest float: no finite v
    # variables (u, t): −σp_iᵀu + w_i t ≤ −q_i, divided by σ·max(‖p_i‖∞, w_i/σ) so that
    # every entry is at most 1 in magnitude and nothing overflows
    w_s = weight / sigma
    denom = np.maximum(pinf, w_s)
    A = np.hstack([-p / denom[:, None], (w_s / denom)[:, None]])
    b = -(q / sigma) / denom
    bounds = [
        (None if not np.isfinite(lo) else lo / sigma, None if not np.isfinite(hi) else hi / sigma)
        for lo, hi in zip(lower.tolist(), upper.tolist())
    ] + [(None, 1.0)]
    c = np.zeros(m + 1)
    c[-1] = -1.0
    res = linprog(c, A_ub=A, b_ub=b, bounds=bounds, method="highs")
    if res.status == 0 and res.x is not None:
        return float(res.x[-1])
    # HiGHS stopped without an optimum (it does, "model status unknown", on boxes ~1e14
    # wide after scaling): a point is still a certificate. The margin any v in the box
    # achieves is a lower bound on t*, so the best of the LP's last point and the optimum
    # of the LP without the box, each clipped into the box, is returned (−inf if none).
    points = [res.x] if res.x is not None else []
    free = linprog(c, A_ub=A, b_ub=b, bounds=[(None, None)] * m + [(None, 1.0)], method="highs")
    if free.x is not None:
        points.append(free.x)
    best = -np.inf
    for x in points:
        v = np.clip(sigma * np.asarray(x[:m], dtype=float), lower, upper)
        with np.errstate(over="ignore", invalid="ignore"):
            t = float(np.min((p @ v - q) / weight))
        if np.isfinite(t):
            best = max(best, min(t, 1.0))
    return best
