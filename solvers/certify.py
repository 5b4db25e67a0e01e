"""The honesty rule: a status may claim a solution only for a certified point.

For the filter QP (docs/design.md §2, ``solvers.problem``)::

    minimize ‖v‖² + ρ‖s‖²  s.t.  p_iᵀv + s_i ≥ q_i,  lower ≤ v ≤ upper,  s ≥ 0

a point ``v`` with its minimal slack ``s_i = max(q_i − p_iᵀv, 0)`` (soft rows)
is certified when

1. **feasible**: every hard row holds to ``FEASIBILITY_TOL · (1 + |q_i|)`` beyond
   the rounding error of its residual (``RESIDUAL_ROUNDING · Σ_j |p_ij v_j|``) and
   every bound to ``FEASIBILITY_TOL · (1 + |bound|)``;
2. **optimal** (Karush–Kuhn–Tucker; Nocedal & Wright, *Numerical
   Optimization*, 2nd ed., Thm. 12.1): there are multipliers ``λ ≥ 0`` on the
   active rows and ``μ ≥ 0`` on the active bounds with::

       2v − Σ_{active} λ_i p_i − Σ_{relaxed} 2ρ s_i p_i − μ_lb + μ_ub = 0

   to ``OPTIMALITY_TOL``, measured as the Newton step that residual asks of v,
   relative to ``1 + ‖v‖∞`` (``stationarity_residual``).
   A soft row whose slack is above the active tolerance carries the fixed
   multiplier ``λ_i = 2ρ s_i`` (the gradient of ``ρ s_i²``); the free ones are
   recovered by non-negative least squares on the active set, so nothing the
   back-end says about its duals is trusted. Complementarity holds by
   construction: only constraints within ``KKT_ACTIVE_TOL`` carry a multiplier.
   Rows are measured here by their distance in v, ``(p_iᵀv − q_i)/‖p_i‖``,
   relative to ``1 + ‖v‖∞``, and a hard row's violation in that measure must
   also be within ``OPTIMALITY_TOL``: a row with a small ‖p_i‖ that holds to
   ``FEASIBILITY_TOL`` in its own units may still be far from v's optimum.

The objective is strictly convex in ``v``, so a certified point is within
about ``OPTIMALITY_TOL`` (relative) of the unique optimum.
"""

from __future__ import annotations

import math

import numpy as np

from .closed_form import P_NORM_EPS
from .problem import ICBFProblem
from .tolerances import FEASIBILITY_TOL, KKT_ACTIVE_TOL, OPTIMALITY_TOL, RESIDUAL_ROUNDING

__all__ = ["certify", "feasibility_violation", "nnls", "stationarity_residual"]


def feasibility_violation(problem: ICBFProblem, v: np.ndarray) -> float:
    """Largest scaled violation of a hard row or a bound by ``v`` (m,); 0 when feasible.

    Rows are scaled by ``1 + |q_i|`` after their residual's rounding error
    (``RESIDUAL_ROUNDING · Σ_j |p_ij v_j|``) is taken off a violation, bounds by
    ``1 + |bound|`` (dimensionless).
    """
    v = np.asarray(v, dtype=float)
    worst = 0.0
    hard = ~problem.soft
    if np.any(hard):
        q, p = problem.q[hard], problem.p[hard]
        with np.errstate(over="ignore", invalid="ignore"):
            rounding = RESIDUAL_ROUNDING * (np.abs(p) @ np.abs(v))
            rounding = np.where(np.isfinite(rounding), rounding, 0.0)  # overflow: no allowance
            short = q - p @ v  # > 0 where the row is violated
        short = np.where(short > 0.0, np.maximum(short - rounding, 0.0), short)
        gap = short / (1.0 + np.abs(q))
        worst = max(worst, float(np.max(gap, initial=0.0)))
    if problem.has_bounds:
        lo, hi = problem.lower, problem.upper
        with np.errstate(invalid="ignore"):
            below = np.where(np.isfinite(lo), (lo - v) / (1.0 + np.abs(lo)), 0.0)
            above = np.where(np.isfinite(hi), (v - hi) / (1.0 + np.abs(hi)), 0.0)
        worst = max(worst, float(np.max(below, initial=0.0)), float(np.max(above, initial=0.0)))
    return worst


def stationarity_residual(problem: ICBFProblem, v: np.ndarray) -> float:
    """Scaled KKT residual of ``v`` (m,) with its minimal slack (dimensionless; 0 at the optimum).

    The larger of

    - stationarity, as a distance in v: ``‖H⁻¹ r‖∞ / (1 + ‖v‖∞)`` where
      ``r = 2v − Σ λ_i p_i − Σ_relaxed 2ρ s_i p_i − μ_lb + μ_ub`` with the
      non-negative least-squares multipliers on the active set (found on
      unit-norm columns) and ``H = 2I + 2ρ Σ_relaxed p_i p_iᵀ`` the Hessian of
      ``‖v‖² + ρ‖s(v)‖²`` (one Newton step: how far v is from stationary);
    - primal distance: how far ``v`` lies outside a hard row's half-space,
      ``max(q_i − p_iᵀv, 0) / ‖p_i‖``, over ``1 + ‖v‖∞``.

    Rows are tested by their distance ``(p_iᵀv − q_i) / ‖p_i‖`` (active within
    ``KKT_ACTIVE_TOL · (1 + ‖v‖∞)``), so a row with a small ‖p_i‖ cannot hide a
    large error in v; hard rows with ``‖p_i‖² ≤ P_NORM_EPS`` count as ``p_i = 0``
    and carry no multiplier (a relaxed soft one keeps its fixed one). A bound is
    active within ``KKT_ACTIVE_TOL · (1 + |bound|)``, on the nearer side only where
    the box is narrower than that.
    """
    v = np.asarray(v, dtype=float)
    quick = _quick_residual(problem, v)
    if quick is not None:
        return quick
    return _residual(problem, v)


def _quick_residual(problem: ICBFProblem, v: np.ndarray) -> float | None:
    """``stationarity_residual`` on Python floats for the filter's usual case, else None.

    Handles at most one active constraint (row or bound) and no relaxed soft row,
    the same formula as ``_residual`` (which tests hold it to); None hands
    anything else to ``_residual``.
    """
    if problem.k > 4 or problem.m > 4:
        return None
    vl = v.tolist()
    if not all(math.isfinite(x) for x in vl):
        return None
    vscale = 1.0 + max(abs(x) for x in vl)
    tol = KKT_ACTIVE_TOL * vscale
    primal = 0.0
    column: list[float] | None = None
    soft = problem.soft.tolist()
    for row, qi, is_soft in zip(problem.p.tolist(), problem.q.tolist(), soft):
        pp = math.fsum(a * a for a in row)
        r = math.fsum(a * x for a, x in zip(row, vl)) - qi
        if pp <= P_NORM_EPS:
            if is_soft and r < 0.0:
                return None  # relaxed: a fixed multiplier, the general path
            continue
        if not math.isfinite(pp) or not math.isfinite(r):
            return None
        pn = math.sqrt(pp)
        dist = r / pn
        if is_soft and dist < -tol:
            return None
        if not is_soft:
            primal = max(primal, -dist / vscale)
        if abs(dist) <= tol or (not is_soft and dist < 0.0):
            if column is not None:
                return None
            column = [a / pn for a in row]
    if problem.has_bounds:
        for j, (lo, hi, x) in enumerate(zip(problem.lower.tolist(), problem.upper.tolist(), vl)):
            d_lo, d_hi = abs(x - lo), abs(hi - x)
            at_lo = math.isfinite(lo) and d_lo <= KKT_ACTIVE_TOL * (1.0 + abs(lo))
            at_hi = math.isfinite(hi) and d_hi <= KKT_ACTIVE_TOL * (1.0 + abs(hi))
            if at_lo and at_hi and lo < hi:
                at_lo, at_hi = d_lo <= d_hi, d_hi < d_lo
            if at_lo or at_hi:
                if column is not None:
                    return None
                column = [0.0] * len(vl)
                column[j] = 1.0 if at_lo else -1.0
    g = [2.0 * x for x in vl]
    if column is not None:
        y = max(math.fsum(c * gi for c, gi in zip(column, g)), 0.0)
        g = [gi - y * c for gi, c in zip(g, column)]
    err = max(abs(gi) for gi in g) / 2.0
    return max(primal, err / vscale)


def _residual(problem: ICBFProblem, v: np.ndarray) -> float:
    """``stationarity_residual`` for any problem, on numpy arrays."""
    p, q = problem.p, problem.q
    pn = np.sqrt(problem.row_norms_sq)
    live = pn * pn > P_NORM_EPS
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        dist = np.where(live, (p @ v - q) / np.where(live, pn, 1.0), 0.0)
    vscale = 1.0 + float(np.max(np.abs(v), initial=0.0))
    tol = KKT_ACTIVE_TOL * vscale
    hard = ~problem.soft
    primal = float(np.max(np.where(hard & live, -dist, 0.0), initial=0.0)) / vscale
    g = 2.0 * v
    # a soft row with p_i ≈ 0 still pulls on v through its (possibly huge) slack
    relaxed = problem.soft & np.where(live, dist < -tol, q - p @ v > 0.0)
    H = None
    if np.any(relaxed):
        pr = p[relaxed]
        s = np.maximum(q[relaxed] - pr @ v, 0.0)
        g = g - (2.0 * problem.slack_weight * s) @ pr
        H = 2.0 * np.eye(problem.m) + 2.0 * problem.slack_weight * (pr.T @ pr)
    # a hard row violated within the feasibility tolerance is treated as active
    active = live & ((np.abs(dist) <= tol) | (hard & (dist < 0.0)))
    cols = [p[active] / pn[active, None]]
    if problem.has_bounds:
        lo, hi = problem.lower, problem.upper
        eye = np.eye(problem.m)
        with np.errstate(invalid="ignore"):
            d_lo, d_hi = np.abs(v - lo), np.abs(hi - v)
            at_lo = np.isfinite(lo) & (d_lo <= KKT_ACTIVE_TOL * (1.0 + np.abs(lo)))
            at_hi = np.isfinite(hi) & (d_hi <= KKT_ACTIVE_TOL * (1.0 + np.abs(hi)))
            both = at_lo & at_hi & (lo < hi)
            at_lo &= ~both | (d_lo <= d_hi)
            at_hi &= ~both | (d_hi < d_lo)
        cols += [eye[at_lo], -eye[at_hi]]
    C = np.concatenate(cols, axis=0) if len(cols) > 1 else cols[0]
    if C.shape[0] == 0:
        res = g
    elif C.shape[0] == 1:
        res = g - max(float(C[0] @ g), 0.0) * C[0]
    else:
        # g ≈ Cᵀ y, y ≥ 0; rescaled so that a huge v does not hurt the tolerances. The
        # unconstrained fit usually is non-negative already (one small solve); else NNLS.
        gs = float(np.max(np.abs(g), initial=0.0)) or 1.0
        gn = g / gs
        y_arr = None
        if C.shape[0] <= problem.m:
            try:
                y_try = np.linalg.solve(C @ C.T, C @ gn)
            except np.linalg.LinAlgError:
                y_try = None
            if y_try is not None and np.all(y_try >= 0.0) and np.all(np.isfinite(y_try)):
                y_arr = y_try
        if y_arr is None:
            y_arr = nnls(C.T, gn)
        res = g - gs * (C.T @ y_arr)
    if H is None:
        step = res / 2.0
    else:
        with np.errstate(all="ignore"):
            try:
                step = np.linalg.solve(H, res)
            except np.linalg.LinAlgError:
                step = np.full(problem.m, np.inf)
    err = float(np.max(np.abs(step), initial=0.0))
    if not math.isfinite(err):
        return math.inf
    return max(primal, err / vscale)


def nnls(A: np.ndarray, b: np.ndarray, max_iter: int | None = None) -> np.ndarray:
    """``argmin_{y ≥ 0} ‖A y − b‖₂`` (Lawson & Hanson, *Solving Least Squares Problems*, 1974,
    ch. 23), for the few columns of an active set.

    Parameters
    ----------
    A : array (m, n)
        Columns of roughly unit norm.
    b : array (m,)
    max_iter : int or None
        Outer iterations (default ``3 n + 3``); the best point so far is returned.

    Returns
    -------
    y : array (n,), non-negative.
    """
    n = A.shape[1]
    y = np.zeros(n)
    passive = np.zeros(n, dtype=bool)
    tol = 1e-12 * (1.0 + float(np.abs(b).max(initial=0.0)))
    for _ in range(3 * n + 3 if max_iter is None else max_iter):
        w = A.T @ (b - A @ y)
        free = ~passive & (w > tol)
        if not free.any():
            break
        passive[int(np.argmax(np.where(free, w, -np.inf)))] = True
        for _ in range(n + 1):
            z = np.zeros(n)
            z[passive] = np.linalg.lstsq(A[:, passive], b, rcond=None)[0]
            if np.all(z[passive] > 0.0):
                y = z
                break
            neg = passive & (z <= 0.0)
            step = y[neg] - z[neg]
            alpha = float(
                np.min(np.where(step > 0.0, y[neg] / np.where(step > 0.0, step, 1.0), 0.0))
            )
            y = y + alpha * (z - y)
            passive &= y > 1e-15
            y[~passive] = 0.0
    return y


def certify(problem: ICBFProblem, v: np.ndarray) -> str:
    """'' when ``v`` (m,) passes the honesty rule for ``problem``, else the reason.

    The reason names the failed test and its measured value against the
    tolerance, e.g. ``"KKT residual 3.2e-02 > OPTIMALITY_TOL 1e-06"``.
    """
    v = np.asarray(v, dtype=float)
    if v.shape != (problem.m,) or not np.all(np.isfinite(v)):
        return f"v must be finite with shape ({problem.m},), got shape {v.shape}"
    bad = feasibility_violation(problem, v)
    if bad > FEASIBILITY_TOL:
        return f"point violates a hard row or bound by {bad:.3g} (scaled) > {FEASIBILITY_TOL:g}"
    kkt = stationarity_residual(problem, v)
    if not kkt <= OPTIMALITY_TOL:
        return f"KKT residual {kkt:.3g} > OPTIMALITY_TOL {OPTIMALITY_TOL:g}"
    return ""
