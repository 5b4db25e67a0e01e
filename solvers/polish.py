"""Active-set polish: turn an approximate optimum into the exact one, or say why not.

Interior-point and first-order back-ends (Clarabel, cvxpy's Clarabel, PIQP)
stop at a point that is optimal to their tolerance. On a degenerate problem
(two nearly opposite rows through the origin: a thin wedge) such a point can
lie on both rows within ``KKT_ACTIVE_TOL`` and be stationary with large,
nearly cancelling multipliers, so the honesty rule accepts it although it is
several 1e-6 from the optimum (docs/reliability.md). The polish settles that
by solving the problem exactly on the active set the point suggests.

For the QP in qpsolvers' form (``solvers.problem.QPMatrices``; here ``P`` is
diagonal and positive)::

    minimize ½ wᵀPw + cᵀw   subject to  a_jᵀw ≤ b_j   (rows of G, and the finite box sides)

with every constraint normalised to ``‖a_j‖ = 1``, a guess ``A`` of the active
set gives the equality-constrained problem whose KKT system is::

    P w + c + A_Aᵀ λ = 0,    A_A w = b_A.

In ``y = P^½ w`` (``B = A_A P^{-½}``, ``y₀ = −P^{-½} c``) it reads ``y − y₀ + Bᵀλ = 0``,
``B y = b_A``: ``y = y₀ + B⁺ (b_A − B y₀)`` and ``λ = (Bᵀ)⁺ (y₀ − y)``, both by
least squares on ``B`` itself (not on the worse-conditioned ``B Bᵀ``). ``w`` is the optimum of the
QP exactly when it also satisfies every constraint outside ``A`` and ``λ ≥ 0``
(Nocedal & Wright, *Numerical Optimization*, 2nd ed., Thm. 16.4 and §16.5, the
active-set method this iterates). Starting from the constraints within
``POLISH_ACTIVE_TOL`` of the back-end's point, nearest first and each only if
it is linearly independent of those already in (an optimum always has an
active set with independent rows and λ ≥ 0), a constraint with a negative
multiplier leaves ``A`` and the most violated one outside joins it, for at most
``2·(number of constraints) + 4`` rounds. Tiny hard rows (``‖p_i‖² ≤
P_NORM_EPS``) count as ``p_i = 0`` (as everywhere in the library) and are left
out.
"""

from __future__ import annotations

import math

import numpy as np

from ._finalize import _feasible_quietly, finalize
from .certify import feasibility_violation
from .closed_form import P_NORM_EPS
from .problem import ICBFProblem, QPMatrices
from .solution import ICBFSolution
from .tolerances import REFINE_TOL

__all__ = [
    "POLISH_ACTIVE_TOL",
    "POLISH_DUAL_TOL",
    "POLISH_PRIMAL_TOL",
    "polish",
    "polished_answer",
]

POLISH_ACTIVE_TOL = 1e-6
"""Distance (relative to ``1 + ‖w‖∞``) within which a constraint starts in the active set."""

POLISH_PRIMAL_TOL = 1e-10
"""Distance (relative to ``1 + ‖w‖∞``) by which the polished point may violate a constraint
or miss an active one (round-off of the small linear solves)."""

INDEPENDENCE_TOL = 1e-9
"""Smallest singular value of the active unit rows below which a row counts as dependent on
the others (a duplicated row, or one of three through a point in two dimensions)."""

POLISH_DUAL_TOL = 1e-10
"""Multiplier (relative to ``1 + max(‖Pw + c‖∞, max λ)``) below which λ counts as negative."""


def _original_rows(problem: ICBFProblem, mats: QPMatrices) -> tuple[np.ndarray, np.ndarray]:
    """Every constraint of ``problem.matrices()`` as rows ``a_jᵀw ≤ b_j`` as the problem
    states them: the rows of G (``(-p_i, -e_soft) w ≤ -q_i``; a hard row with ``‖p_i‖² ≤
    P_NORM_EPS`` counts as p = 0 and is left out), then the finite box sides; ``mats`` is
    ``problem.matrices()``."""
    n = mats.P.shape[0]
    keep = np.ones(mats.G.shape[0], dtype=bool)
    hard = ~problem.soft
    keep[hard] = np.einsum("ij,ij->i", problem.p[hard], problem.p[hard]) > P_NORM_EPS
    eye = np.eye(n)
    lo, hi = np.isfinite(mats.lb), np.isfinite(mats.ub)
    a = np.vstack([mats.G[keep], -eye[lo], eye[hi]])
    b = np.concatenate([mats.h[keep], -mats.lb[lo], mats.ub[hi]])
    return a, b


def _constraints(
    problem: ICBFProblem, mats: QPMatrices
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``_original_rows`` as unit-norm rows, the rows' norms, and the original rows."""
    a, b = _original_rows(problem, mats)
    # ‖a_j‖ as peak · ‖a_j / peak‖: a row of entries 1e200 has a finite norm
    peak = np.abs(a).max(axis=1, initial=0.0)
    norms = peak * np.linalg.norm(a / np.where(peak > 0, peak, 1.0)[:, None], axis=1)
    return a / norms[:, None], b / norms, norms, a, b


REFINE_ROUNDS = 4
"""Rounds of iterative refinement of the settled active set's solution."""

REFINE_CONDITION = 1e4
"""The float64 solve of the active set is refined unless its error bound, ``cond(B)·ε·‖y‖∞``
in y (``min √P`` times that in w), is at most ``REFINE_CONDITION·ε ≈ 2e-12`` of
``1 + ‖v‖∞``: rows of condition above 1e4, or a solution whose slack dwarfs v (a soft row
asking for q ≈ 4e7 makes ‖y‖∞ ~ 5e9 for a v of size 40, so the solve's rounding alone
moves v by ~1e-6)."""

_SPLIT = 134217729.0  # 2^27 + 1: Veltkamp's splitting constant for float64
_SPLIT_LIMIT = 1e290  # |x| beyond which splitting x would overflow


def _two_product(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``a·b = p + e`` exactly, elementwise (Dekker's product on Veltkamp's split)."""
    p = a * b
    ta, tb = _SPLIT * a, _SPLIT * b
    ah, bh = ta - (ta - a), tb - (tb - b)
    al, bl = a - ah, b - bh
    return p, ((ah * bh - p) + ah * bl + al * bh) + al * bl


def _exact_rows(base: np.ndarray, a: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``base_i + Σ_j a_ij x_j`` for each row i, correctly rounded (exact products, then
    ``math.fsum``)."""
    p, e = _two_product(a, np.broadcast_to(x, a.shape))
    return np.array(
        [math.fsum([float(base[i]), *p[i].tolist(), *e[i].tolist()]) for i in range(a.shape[0])]
    )


def _refined(
    mats: QPMatrices,
    rows: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    idx: np.ndarray,
    x: np.ndarray,
    lam: np.ndarray,
    m: int,
) -> np.ndarray:
    """``x`` refined on the active set ``idx``: the KKT system's residuals computed
    exactly (then rounded), corrections by the same least-squares solves in float64.

    The active-set system is solved on rows normalised and scaled by P^{-½}, each entry
    rounded: on rows nearly parallel in y (a soft row against an opposite hard row
    with ρ‖p‖² ~ 1e11, say) that rounding alone moves the solution by cond·ε, some 1e-7
    relative. Iterative refinement with residuals in higher precision (Higham, *Accuracy
    and Stability of Numerical Algorithms*, 2nd ed., §12.1) computes the residuals of
    the problem as stated, ``g = Pw + c + A_Aᵀμ`` and ``r = b_A − A_A w`` with μ = λ/‖a‖
    (the multipliers of the original rows), each correctly rounded from exact products
    (the multiplier terms of two opposite rows cancel by a factor ρ‖p‖s/‖v‖, too much
    for 80-bit arithmetic), and solves ``P dw + A_Aᵀdμ = −g``, ``A_A dw = r`` in the
    scaled variables: ``dy = s + B⁺(r/‖a‖ − B s)``, ``dλ = (Bᵀ)⁺(s − dy)`` with
    ``s = −g/√P``. It converges while cond(B)·ε ≪ 1, to about the float64 point nearest
    the exact solution; the solves' rounding only slows it. Of the iterates (the first
    is ``x``) the one with the smallest exact residual is returned, so an iteration that
    does not converge returns ``x`` or better; where a residual would overflow it stops.
    ``x`` is returned as it is where the plain solve is already accurate
    (``REFINE_CONDITION``; ``m`` is the number of v entries, first in ``x``).
    """
    if idx.size == 0:
        return x
    unit, norms, a_all, b_all = rows
    d = np.diag(mats.P).astype(float)
    root = np.sqrt(d)
    bmat = unit[idx] / root
    singular = np.linalg.svd(bmat, compute_uv=False)
    eps = float(np.finfo(float).eps)
    y_size = float(np.abs(root * x).max(initial=0.0))
    bound = singular[0] / singular[-1] * eps * y_size / float(root.min())
    if bound <= REFINE_CONDITION * eps * (1.0 + float(np.abs(x[:m]).max(initial=0.0))):
        return x  # the float64 solve is already within ~2e-12 of the exact v
    a_o, b_o = a_all[idx], b_all[idx]
    stacked_t = np.hstack([np.diag(d), a_o.T])  # g = [P | A_Aᵀ] (w, μ) + c
    w, mu = x.copy(), lam / norms[idx]
    best, best_err = x, np.inf
    for round_ in range(REFINE_ROUNDS + 1):
        residual = _kkt_residuals(mats, stacked_t, a_o, b_o, w, mu)
        if residual is None:
            break
        s, rn = -residual[0] / root, residual[1] / norms[idx]
        # the iterate's exact KKT residual, scaled as the polish's own tests
        err = max(
            float(np.abs(s).max(initial=0.0)) / (1.0 + float(np.abs(root * w).max(initial=0.0))),
            float(np.abs(rn).max(initial=0.0)) / (1.0 + float(np.abs(w).max(initial=0.0))),
        )
        if err < best_err:
            best, best_err = w, err  # the first iterate is x: never worse than the input
        if round_ == REFINE_ROUNDS or err == 0.0:
            break
        dy = s + np.linalg.lstsq(bmat, rn - bmat @ s, rcond=None)[0]
        dlam = np.linalg.lstsq(bmat.T, s - dy, rcond=None)[0]
        w, mu = w + dy / root, mu + dlam / norms[idx]
        if not (np.all(np.isfinite(w)) and np.all(np.isfinite(mu))):
            break
    return best


def _kkt_residuals(
    mats: QPMatrices,
    stacked_t: np.ndarray,
    a_o: np.ndarray,
    b_o: np.ndarray,
    w: np.ndarray,
    mu: np.ndarray,
) -> tuple[np.ndarray, np.ndarray] | None:
    """``(g, r)`` = ``(Pw + c + A_Aᵀμ, b_A − A_A w)``, each entry correctly rounded from
    exact products; None where a product or a sum would overflow."""
    z = np.concatenate([w, mu])
    with np.errstate(all="ignore"):
        scale_g = float(np.abs(stacked_t).max(initial=0.0)) * float(np.abs(z).max(initial=0.0))
        scale_r = float(np.abs(a_o).max(initial=0.0)) * float(np.abs(w).max(initial=0.0))
    worst = max(scale_g, scale_r, float(np.abs(mats.c).max(initial=0.0)), float(np.abs(b_o).max()))
    if not worst * z.size < _SPLIT_LIMIT:  # every term, and every sum of them, stays finite
        return None
    try:
        return _exact_rows(mats.c, stacked_t, z), _exact_rows(b_o, -a_o, w)
    except (ArithmeticError, ValueError):  # math.fsum on an overflowing sum
        return None


def _independent(a: np.ndarray, active: set[int], j: int) -> bool:
    """Whether unit row ``a_j`` is linearly independent of the rows in ``active``
    (smallest singular value of the stacked rows above ``INDEPENDENCE_TOL``)."""
    rows = a[sorted(active) + [j]]
    if rows.shape[0] > rows.shape[1]:
        return False
    return bool(np.linalg.svd(rows, compute_uv=False)[-1] > INDEPENDENCE_TOL)


def polish(problem: ICBFProblem, w: np.ndarray) -> tuple[np.ndarray | None, str]:
    """The exact optimum near ``w`` (n_vars,), or ``(None, why)`` when the polish cannot find it.

    Parameters
    ----------
    problem : ICBFProblem
        The QP the back-end solved (its ``matrices()``).
    w : array (n_vars,)
        The back-end's decision vector ``(v, s)``; finite.

    Returns
    -------
    (array or None, str)
        The polished ``w`` and ``''``, or None and the reason (a round that
        found no consistent point, a violated constraint that depends on the
        active ones, or no settled active set).
    """
    mats = problem.matrices()
    d = np.diag(mats.P).astype(float)
    if not np.all(d > 0) or not np.all(np.isfinite(d)):
        return None, "the objective is not a positive diagonal quadratic"
    w = np.asarray(w, dtype=float).reshape(-1)
    if w.shape != (d.size,) or not np.all(np.isfinite(w)):
        return None, f"the point has shape {w.shape} or is not finite"
    a, b, norms, a_all, b_all = _constraints(problem, mats)
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        return None, "a constraint is not finite after normalisation"
    c = mats.c
    with np.errstate(over="ignore", invalid="ignore"):
        gap = b - a @ w
    if not np.all(np.isfinite(gap)):
        return None, "the constraint residuals overflow"
    near = np.flatnonzero(gap <= POLISH_ACTIVE_TOL * (1.0 + float(np.abs(w).max(initial=0.0))))
    active_set: set[int] = set()
    for j in near[np.argsort(gap[near], kind="stable")].tolist():
        if _independent(a, active_set, j):
            active_set.add(j)
    rounds = 2 * a.shape[0] + 4
    root = np.sqrt(d)
    y0 = -c / root  # the unconstrained minimiser, in y = P^½ w
    for _ in range(rounds):
        idx = np.array(sorted(active_set), dtype=int)
        if idx.size:
            bmat = a[idx] / root  # the active rows in y
            y = y0 + np.linalg.lstsq(bmat, b[idx] - bmat @ y0, rcond=None)[0]
            lam = np.linalg.lstsq(bmat.T, y0 - y, rcond=None)[0]
        else:
            y, lam = y0, np.zeros(0)
        x = y / root
        if not np.all(np.isfinite(x)):
            return None, "the active-set system has no finite solution"
        scale = 1.0 + float(np.abs(x).max(initial=0.0))
        if idx.size and float(np.abs(a[idx] @ x - b[idx]).max()) > POLISH_PRIMAL_TOL * scale:
            return None, f"the active constraints {idx.tolist()} admit no common point"
        if lam.size:
            grad = float(np.abs(d * x + c).max(initial=0.0))
            dual_tol = POLISH_DUAL_TOL * (1.0 + max(grad, float(np.abs(lam).max())))
            worst = int(np.argmin(lam))
            if lam[worst] < -dual_tol:
                active_set.discard(int(idx[worst]))
                continue
        viol = a @ x - b
        viol[idx] = -np.inf
        j = int(np.argmax(viol)) if viol.size else -1
        if j >= 0 and viol[j] > POLISH_PRIMAL_TOL * scale:
            if not _independent(a, active_set, j):
                return None, f"constraint {j} is violated but depends on the active ones"
            active_set.add(j)
            continue
        with np.errstate(all="ignore"):
            try:
                sharp = _refined(mats, (a, norms, a_all, b_all), idx, x, lam, problem.m)
            except (ArithmeticError, ValueError, np.linalg.LinAlgError):
                sharp = x  # the refinement is an improvement or nothing, never a failure
            outside = a @ sharp - b
        outside[idx] = -np.inf
        if float(np.max(outside, initial=-np.inf)) <= POLISH_PRIMAL_TOL * scale:
            return sharp, ""
        return x, ""
    return None, f"the active set did not settle in {rounds} rounds"


def polished_answer(
    problem: ICBFProblem, w: np.ndarray | None, name: str, elapsed: float, message: str = ""
) -> ICBFSolution:
    """``finalize`` of the polished ``w`` (``solvers.polish``), or an honest failure.

    A point the honesty rule rejects keeps that verdict. A point it would accept
    is replaced by the exact optimum of its active set; where the polish finds
    none, the claim cannot be confirmed to the back-end's 1e-6 agreement bar
    and the answer is the fallback v with status ``solver-failed`` and the
    reason in the message. A polished point that violates a hard row or bound by
    more than ``REFINE_TOL`` on a problem ``hard_feasible`` calls infeasible is the
    fallback with status ``infeasible``, as in ``finalize``.
    """
    raw = finalize(problem, w, name, elapsed, message=message, refine=False)
    if not raw.optimal or w is None:
        return raw
    with np.errstate(all="ignore"):
        try:
            exact, why = polish(problem, np.asarray(w, dtype=float))
        except (ArithmeticError, ValueError, np.linalg.LinAlgError) as err:
            exact, why = None, f"{type(err).__name__}: {err}"
    if exact is None:
        note = f"{name} claimed an optimum the active-set polish could not confirm: {why}"
        return finalize(problem, None, name, elapsed, message=note)
    sol = finalize(problem, exact, name, elapsed, message=message, refine=False)
    if not sol.optimal:
        note = f"{name}'s polished point failed the honesty rule ({sol.message})"
        return finalize(problem, None, name, elapsed, message=note)
    if feasibility_violation(problem, sol.v) > REFINE_TOL and not _feasible_quietly(problem):
        # within tolerance of rows that admit no v by the library's one test (as finalize)
        note = f"{name} returned a point within tolerance of hard rows that admit no v"
        return finalize(problem, None, name, elapsed, message=note)
    return sol
