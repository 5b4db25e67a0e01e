"""High-accuracy reference solutions, cross-checked by KKT residuals.

For the QP in qpsolvers' form (``solvers.problem.QPMatrices``)::

    minimize  ½ wᵀPw + cᵀw   subject to  G w ≤ h,  lb ≤ w ≤ ub

a point ``w*`` is optimal iff there are multipliers ``λ ≥ 0`` (rows),
``μ_lb, μ_ub ≥ 0`` (box) with (Karush–Kuhn–Tucker; Nocedal & Wright,
*Numerical Optimization*, 2nd ed., Thm. 12.1 / eq. 16.37)::

    P w* + c + Gᵀλ − μ_lb + μ_ub = 0               (stationarity)
    G w* ≤ h,  lb ≤ w* ≤ ub                         (primal feasibility)
    λ_i (h − G w*)_i = 0,  μ (w* − bound) = 0       (complementarity)

``kkt_residual`` recovers the multipliers itself, by non-negative least
squares on the constraints active at ``w*``, so it checks a solver's answer
without trusting the solver's duals. The reference is the closed form where
it applies (one row, no finite bound), else the best (smallest KKT residual)
of tight quadprog, daqp and clarabel solves.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import nnls

from ..closed_form import P_NORM_EPS, closed_form_slack
from ..exceptions import ProblemError
from ..fallback import NULL_ROW_Q_TOL, hard_feasible, null_rows_as_zero
from ..isolation import run_in_process, run_in_thread
from ..problem import ICBFProblem, QPMatrices

__all__ = [
    "KKTResidual",
    "Reference",
    "kkt_residual",
    "reference_solution",
    "compute_references",
    "effective_problem",
    "REFERENCE_KKT_TOL",
]

REFERENCE_KKT_TOL = 1e-7
"""Worst scaled KKT residual under which a reference counts as trusted."""

_CANDIDATES = ("quadprog", "daqp", "clarabel")


@dataclass(frozen=True)
class KKTResidual:
    """Scaled KKT residuals of a point (all dimensionless, 0 at an exact optimum).

    Attributes
    ----------
    stationarity : float
        ``‖Pw + c + Gᵀλ − μ_lb + μ_ub‖∞ / (1 + ‖Pw + c‖∞)`` with the best
        non-negative multipliers on the active constraints.
    primal : float
        Largest distance outside a row's half-space (rows normalised to unit
        norm) or outside the box, divided by ``1 + ‖w‖∞``.
    complementarity : float
        ``max λ_i · dist_i`` over the constraints counted active (rows
        normalised), divided by ``1 + ‖w‖∞``.
    lam : array (k,)
        Row multipliers for the original (unnormalised) rows.
    mu_lb, mu_ub : arrays (n,)
        Box multipliers.
    """

    stationarity: float
    primal: float
    complementarity: float
    lam: np.ndarray
    mu_lb: np.ndarray
    mu_ub: np.ndarray

    @property
    def worst(self) -> float:
        """The largest of the three residuals."""
        return max(self.stationarity, self.primal, self.complementarity)


def kkt_residual(mats: QPMatrices, w: np.ndarray, active_tol: float = 1e-7) -> KKTResidual:
    """KKT residuals of ``w`` (n,) for the QP ``mats``, multipliers recovered by NNLS.

    Parameters
    ----------
    mats : QPMatrices
        ``P`` (n, n), ``c`` (n,), ``G`` (k, n), ``h`` (k,), ``lb`` / ``ub`` (n,).
    w : array (n,)
        The candidate point.
    active_tol : float
        A constraint whose (normalised) distance to its boundary is within
        ``active_tol · (1 + ‖w‖∞)`` counts as active and may carry a multiplier.

    Raises
    ------
    ProblemError
        If ``w`` has the wrong shape or is not finite.
    """
    w = np.asarray(w, dtype=float).reshape(-1)
    n = mats.P.shape[0]
    if w.shape != (n,):
        raise ProblemError(f"w must have shape ({n},) to match P {mats.P.shape}, got {w.shape}")
    if not np.all(np.isfinite(w)):
        raise ProblemError(f"w must be finite, got {w!r}")
    scale = 1.0 + float(np.abs(w).max(initial=0.0))
    tol = active_tol * scale
    G, h = np.asarray(mats.G, dtype=float), np.asarray(mats.h, dtype=float)
    norms = np.linalg.norm(G, axis=1)
    safe = np.where(norms > 0, norms, 1.0)
    Gn, hn = G / safe[:, None], h / safe
    row_gap = hn - Gn @ w  # ≥ 0 when the row holds; distance to the row's boundary
    row_gap = np.where(norms > 0, row_gap, np.where(h >= 0, np.inf, h))
    lo_gap = w - mats.lb  # +inf where unbounded
    hi_gap = mats.ub - w
    primal = max(
        float(np.maximum(-row_gap, 0.0).max(initial=0.0)),
        float(np.maximum(-lo_gap, 0.0).max(initial=0.0)),
        float(np.maximum(-hi_gap, 0.0).max(initial=0.0)),
    )
    act_r = np.flatnonzero((norms > 0) & (np.abs(row_gap) <= tol))
    act_l = np.flatnonzero(np.abs(lo_gap) <= tol)
    act_u = np.flatnonzero(np.abs(hi_gap) <= tol)
    g = mats.P @ w + mats.c
    eye = np.eye(n)
    cols = np.hstack([Gn[act_r].T, -eye[:, act_l], eye[:, act_u]])
    if cols.shape[1]:
        y, _ = nnls(cols, -g)
        r = cols @ y + g
    else:
        y, r = np.zeros(0), g
    lam = np.zeros(G.shape[0])
    lam[act_r] = y[: act_r.size] / safe[act_r]
    mu_lb, mu_ub = np.zeros(n), np.zeros(n)
    mu_lb[act_l] = y[act_r.size : act_r.size + act_l.size]
    mu_ub[act_u] = y[act_r.size + act_l.size :]
    gaps = np.concatenate([row_gap[act_r], lo_gap[act_l], hi_gap[act_u]])
    comp = float(np.max(y * np.abs(gaps), initial=0.0))
    return KKTResidual(
        stationarity=float(np.abs(r).max(initial=0.0)) / (1.0 + float(np.abs(g).max(initial=0.0))),
        primal=primal / scale,
        complementarity=comp / scale,
        lam=lam,
        mu_lb=mu_lb,
        mu_ub=mu_ub,
    )


@dataclass(frozen=True, eq=False)
class Reference:
    """The reference answer to one instance.

    Attributes
    ----------
    feasible : bool
        False when the hard rows and bounds admit no v (the right answer is then
        the infeasible status).
    v : array (m,)
        Optimal auxiliary input (NaN when infeasible).
    slack : array (k,)
        Optimal one-signed slack per row (0 on hard rows; NaN when infeasible).
    objective : float
        ``‖v‖² + ρ‖s‖²`` (NaN when infeasible).
    method : str
        ``"closed_form"``, a solver name, or ``"infeasible"``.
    kkt : float
        Worst scaled KKT residual of the reference point (0 when infeasible).
    trusted : bool
        ``kkt ≤ REFERENCE_KKT_TOL`` (or infeasible by the LP test).
    """

    feasible: bool
    v: np.ndarray
    slack: np.ndarray
    objective: float
    method: str
    kkt: float
    trusted: bool


def effective_problem(problem: ICBFProblem) -> ICBFProblem:
    """The QP whose optimum the filter should return (the exact slack mode's logic).

    In ``slack_mode="exact"`` a problem with soft rows is solved hard first; the
    penalised QP matters only when the hard one is infeasible (see
    ``solvers.registry.solve``).
    """
    if problem.n_soft and problem.slack_mode == "exact" and hard_feasible(problem.hardened):
        return problem.hardened
    return problem


def _closed_form_w(problem: ICBFProblem) -> np.ndarray | None:
    p, q = problem.p[0], float(problem.q[0])
    if problem.soft[0]:
        v, s = closed_form_slack(p, q, problem.slack_weight)
        return np.concatenate([v, [s]])
    if q <= 0:
        return np.zeros(problem.m)
    if float(p @ p) <= P_NORM_EPS:
        # p ≈ 0: infeasible only beyond the null-row tolerance (solvers.fallback.null_rows)
        return None if q > NULL_ROW_Q_TOL * (1.0 + abs(q)) else np.zeros(problem.m)
    return p * (q / float(p @ p))


REFERENCE_TIME_LIMIT = 10.0
"""Seconds a reference candidate may take (an abandoned quadprog call's worker process is
killed; another candidate's abandoned call runs on in its thread)."""


def _qpsolvers_x(name: str, qp: Any, settings: dict[str, Any]) -> np.ndarray | None:
    """``qpsolvers.solve_problem(qp, solver=name, **settings).x`` (None when not found)."""
    import warnings

    import qpsolvers

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = qpsolvers.solve_problem(qp, solver=name, **settings)
    return result.x if result.found else None


def _tight_solve(problem: ICBFProblem, name: str) -> np.ndarray | None:
    import qpsolvers

    from ..backends import clarabel_, daqp_, quadprog_

    settings = {"quadprog": quadprog_.SETTINGS, "daqp": daqp_.SETTINGS}.get(
        name, clarabel_.SETTINGS
    )
    mats = problem.matrices()
    lb = mats.lb if np.any(np.isfinite(mats.lb)) else None
    ub = mats.ub if np.any(np.isfinite(mats.ub)) else None
    P, G = mats.P, mats.G
    if name == "clarabel":
        import scipy.sparse as sp

        P, G = sp.csc_matrix(P), sp.csc_matrix(G)
    qp = qpsolvers.Problem(P, mats.c, G, mats.h, None, None, lb, ub)
    try:
        # quadprog can loop without end on a few degenerate problems: a candidate that
        # does not answer within REFERENCE_TIME_LIMIT is not the reference either, and
        # quadprog runs in a worker process that is then terminated (a thread would spin on)
        if name == "quadprog":
            finished, x = run_in_process(
                "reference-quadprog", _qpsolvers_x, (name, qp, settings), REFERENCE_TIME_LIMIT
            )
        else:
            finished, x = run_in_thread(
                lambda: _qpsolvers_x(name, qp, settings), REFERENCE_TIME_LIMIT
            )
    except Exception:  # a candidate that raises simply is not the reference
        return None
    if not finished:
        return None
    if x is None or x.shape != (problem.n_vars,) or not np.all(np.isfinite(x)):
        return None
    return np.asarray(x, dtype=float)


def _from_w(problem: ICBFProblem, w: np.ndarray, method: str, kkt: float) -> Reference:
    v = np.minimum(np.maximum(w[: problem.m], problem.lower), problem.upper)
    s = problem.minimal_slack(v)
    return Reference(True, v, s, problem.objective(v, s), method, kkt, kkt <= REFERENCE_KKT_TOL)


def reference_solution(problem: ICBFProblem, candidates: Sequence[str] = _CANDIDATES) -> Reference:
    """The high-accuracy answer to ``problem``.

    Closed form where ``problem.closed_form_applies``; otherwise each of
    ``candidates`` (quadprog, daqp, clarabel at tight tolerances, in that
    order) is tried, stopping at the first whose KKT residual is at most
    ``1e-10``, and the one with the smallest residual is kept. Infeasibility
    is decided by ``solvers.hard_feasible`` (an LP, with ``‖p‖² ≤ P_NORM_EPS``
    counting as ``p = 0`` as everywhere in the library).
    """
    eff = effective_problem(problem)
    nan_v, nan_s = np.full(problem.m, np.nan), np.full(problem.k, np.nan)
    if eff.bounds_empty or not hard_feasible(eff):
        return Reference(False, nan_v, nan_s, math.nan, "infeasible", 0.0, True)
    eff = null_rows_as_zero(eff)
    mats = eff.matrices()
    if eff.closed_form_applies:
        w = _closed_form_w(eff)
        if w is None:
            return Reference(False, nan_v, nan_s, math.nan, "infeasible", 0.0, True)
        return _from_w(eff, w, "closed_form", kkt_residual(mats, w).worst)
    best: tuple[float, str, np.ndarray] | None = None
    for name in candidates:
        w = _tight_solve(eff, name)
        if w is None:
            continue
        res = kkt_residual(mats, w).worst
        if best is None or res < best[0]:
            best = (res, name, w)
        if res <= 1e-10:
            break
    if best is None:
        return Reference(True, nan_v, nan_s, math.nan, "none", math.inf, False)
    return _from_w(eff, best[2], best[1], best[0])


def compute_references(problems: Sequence[ICBFProblem]) -> dict[str, np.ndarray]:
    """References for many problems, as flat arrays (for ``.npz`` storage).

    Returns
    -------
    dict with ``feasible`` (N,) bool, ``v`` (Σm,), ``slack`` (Σk,), ``objective``
    (N,), ``method`` (N,) str, ``kkt`` (N,), ``trusted`` (N,) bool.
    """
    refs = [reference_solution(p) for p in problems]
    return {
        "feasible": np.array([r.feasible for r in refs], dtype=bool),
        "v": np.concatenate([r.v for r in refs]) if refs else np.zeros(0),
        "slack": np.concatenate([r.slack for r in refs]) if refs else np.zeros(0),
        "objective": np.array([r.objective for r in refs], dtype=float),
        "method": np.array([r.method for r in refs], dtype=np.str_),
        "kkt": np.array([r.kkt for r in refs], dtype=float),
        "trusted": np.array([r.trusted for r in refs], dtype=bool),
    }
