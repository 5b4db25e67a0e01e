"""The exact optimum of a small filter QP, in rational arithmetic.

The fuzz judges a back-end's answer against ``reference_solution``, itself a float64
solve. Where the two differ by more than the agreement bar, the float64 reference may
be the one that is off: on rows nearly parallel in the scaled variables (a soft row
against an opposite hard row with ρ‖p‖² ~ 1e17) every float64 method, the reference
included, is about cond·ε ≈ 1e-7 from the optimum. ``exact_optimum`` settles it.

For the QP in qpsolvers' form (``solvers.problem.QPMatrices``, P diagonal and
positive), ``minimize ½ wᵀPw + cᵀw`` subject to ``a_jᵀw ≤ b_j`` (the rows of G and the
finite box sides), a set S of constraints gives the equality-constrained optimum::

    w = −P⁻¹(c + A_Sᵀμ),   (A_S P⁻¹ A_Sᵀ) μ = −b_S − A_S P⁻¹ c,

and ``w`` is the QP's unique optimum exactly when μ ≥ 0 and every constraint holds
(Nocedal & Wright, *Numerical Optimization*, 2nd ed., Thm. 16.4). Every float64 datum
converts to a ``fractions.Fraction`` without error, so the solve and both tests are
exact. S comes from the constraints nearly active at guessed points (the answer and
the reference), then a primal–dual active-set iteration in the same arithmetic drops
the most negative multiplier or adds the most violated constraint.

[choice] Written by hand, not with a library: the point is a verdict independent of
every float64 solver under test, and for the few (≤ 16) constraints of these problems
Gaussian elimination on fractions takes milliseconds. Only disagreements reach it.
"""

from __future__ import annotations

from collections.abc import Sequence
from fractions import Fraction

import numpy as np

from ..problem import ICBFProblem

__all__ = ["EXACT_ROUNDS", "exact_optimum"]

EXACT_ROUNDS = 64
"""Active-set rounds before ``exact_optimum`` gives up (None)."""

_GUESS_TOLS = (1e-9, 1e-6, 1e-4)
"""Relative gaps within which a constraint starts active at a guessed point."""


def _rows(problem: ICBFProblem) -> tuple[list[list[Fraction]], list[Fraction]]:
    mats = problem.matrices()
    n = mats.P.shape[0]
    a: list[list[Fraction]] = [[Fraction(float(x)) for x in row] for row in mats.G]
    b: list[Fraction] = [Fraction(float(x)) for x in mats.h]
    for i in range(n):
        if np.isfinite(mats.lb[i]):
            a.append([Fraction(-1 if j == i else 0) for j in range(n)])
            b.append(Fraction(-float(mats.lb[i])))
        if np.isfinite(mats.ub[i]):
            a.append([Fraction(1 if j == i else 0) for j in range(n)])
            b.append(Fraction(float(mats.ub[i])))
    return a, b


def _solve(matrix: list[list[Fraction]], rhs: list[Fraction]) -> list[Fraction] | None:
    """Gaussian elimination with exact pivots; None when ``matrix`` is singular."""
    k = len(rhs)
    m = [row[:] + [r] for row, r in zip(matrix, rhs)]
    for col in range(k):
        pivot = next((r for r in range(col, k) if m[r][col] != 0), None)
        if pivot is None:
            return None
        m[col], m[pivot] = m[pivot], m[col]
        for r in range(k):
            if r != col and m[r][col] != 0:
                f = m[r][col] / m[col][col]
                m[r] = [x - f * y for x, y in zip(m[r], m[col])]
    return [m[i][k] / m[i][i] for i in range(k)]


def _independent(a: list[list[Fraction]], rows: list[int]) -> bool:
    """Whether the rows ``rows`` of ``a`` are linearly independent (exact rank)."""
    m = [a[j][:] for j in rows]
    rank, cols = 0, len(a[0]) if a else 0
    for col in range(cols):
        pivot = next((r for r in range(rank, len(m)) if m[r][col] != 0), None)
        if pivot is None:
            continue
        m[rank], m[pivot] = m[pivot], m[rank]
        for r in range(len(m)):
            if r != rank and m[r][col] != 0:
                f = m[r][col] / m[rank][col]
                m[r] = [x - f * y for x, y in zip(m[r], m[rank])]
        rank += 1
    return rank == len(rows)


def _equality_optimum(
    d: list[Fraction], c: list[Fraction], a: list[list[Fraction]], b: list[Fraction], S: list[int]
) -> tuple[list[Fraction], list[Fraction]] | None:
    n = len(d)
    if not S:
        return [-c[i] / d[i] for i in range(n)], []
    zero = Fraction(0)
    gram = [[sum((a[i][t] * a[j][t] / d[t] for t in range(n)), zero) for j in S] for i in S]
    rhs = [-b[i] - sum((a[i][t] * c[t] / d[t] for t in range(n)), zero) for i in S]
    mu = _solve(gram, rhs)
    if mu is None:
        return None
    w = [-(c[t] + sum(mu[k] * a[j][t] for k, j in enumerate(S))) / d[t] for t in range(n)]
    return w, mu


def _active_guess(
    a: list[list[Fraction]], b: list[Fraction], w: np.ndarray, tol: float
) -> list[int]:
    af = np.array([[float(x) for x in row] for row in a], dtype=float).reshape(len(a), -1)
    bf = np.array([float(x) for x in b], dtype=float)
    norms = np.linalg.norm(af, axis=1)
    with np.errstate(all="ignore"):
        gap = (bf - af @ w) / np.where(norms > 0, norms, 1.0)
    scale = 1.0 + float(np.abs(w).max(initial=0.0))
    order = np.argsort(gap, kind="stable")
    chosen: list[int] = []
    for j in order.tolist():
        if norms[j] > 0 and np.isfinite(gap[j]) and gap[j] <= tol * scale:
            if _independent(a, chosen + [j]):
                chosen.append(j)
    return chosen


def exact_optimum(problem: ICBFProblem, guesses: Sequence[np.ndarray]) -> np.ndarray | None:
    """The exact optimum ``w`` (n_vars,) of ``problem``'s QP, rounded to float64, or None.

    Parameters
    ----------
    problem : ICBFProblem
        The QP (as the reference solves it: ``effective_problem``, null rows read as
        zero).
    guesses : sequence of arrays (n_vars,)
        Points near the optimum (an answer's ``(v, s)``, the reference's); the
        constraints nearly active at them seed the active set.

    Returns
    -------
    array or None
        ``w`` verified optimal in rational arithmetic (μ ≥ 0, every constraint
        holds), or None when no seeded active set settles within ``EXACT_ROUNDS``.
    """
    mats = problem.matrices()
    d = [Fraction(float(x)) for x in np.diag(mats.P)]
    if any(x <= 0 for x in d):
        return None
    c = [Fraction(float(x)) for x in mats.c]
    a, b = _rows(problem)
    tried: set[tuple[int, ...]] = set()
    for guess in guesses:
        g = np.asarray(guess, dtype=float).reshape(-1)
        if g.shape != (len(d),) or not np.all(np.isfinite(g)):
            continue
        for tol in _GUESS_TOLS:
            S = _active_guess(a, b, g, tol)
            if tuple(S) in tried:
                continue
            tried.add(tuple(S))
            w = _iterate(d, c, a, b, S)
            if w is not None:
                return np.array([float(x) for x in w])
    return None


def _iterate(
    d: list[Fraction], c: list[Fraction], a: list[list[Fraction]], b: list[Fraction], S: list[int]
) -> list[Fraction] | None:
    """The primal–dual active-set iteration from S; the verified optimum or None."""
    S = list(S)
    for _ in range(EXACT_ROUNDS):
        solved = _equality_optimum(d, c, a, b, S)
        if solved is None:
            return None
        w, mu = solved
        if mu and min(mu) < 0:
            S.pop(min(range(len(mu)), key=mu.__getitem__))
            continue
        viol = [sum(x * y for x, y in zip(row, w)) - r for row, r in zip(a, b)]
        outside = [j for j in range(len(a)) if j not in S and viol[j] > 0]
        if not outside:
            return w
        j = max(outside, key=viol.__getitem__)
        if not _independent(a, S + [j]):
            return None
        S.append(j)
    return None
