"""DAQP called directly (no qpsolvers layer): the filter's default back-end.

DAQP is a dual active-set solver for small dense QPs: exact up to round-off on
the filter's problems, no warm-start state to go stale, and the most robust on
the solver study's hard set (docs/solver_study.md). Called directly it costs
a few µs per solve; through qpsolvers the conversions add ~30 µs.

DAQP form: ``min ½wᵀHw + fᵀw  s.t.  blower ≤ [I; A] w ≤ bupper`` where the first
``n`` bounds are simple bounds on ``w = (v, s)`` (the box on v, ``s ≥ 0``) and
the remaining rows are the barrier rows ``q_i ≤ p_iᵀv + s_i``.
"""

from __future__ import annotations

import time
from typing import Any

import daqp
import numpy as np

from .._finalize import finalize
from ..closed_form import P_NORM_EPS
from ..problem import ICBFProblem
from ..registry import register
from ..solution import ICBFSolution

INFINITY = 1e30
"""DAQP's default infinity."""

SETTINGS: dict[str, Any] = dict(primal_tol=1e-9, dual_tol=1e-12)


class _Buffers:
    """Preallocated H, A and bound vectors for one problem structure."""

    def __init__(self, problem: ICBFProblem) -> None:
        m, ns, k = problem.m, problem.n_soft, problem.k
        n = m + ns
        self.m, self.k, self.n = m, k, n
        self.H = np.zeros((n, n))
        self.H[np.arange(m), np.arange(m)] = 2.0
        self.H[np.arange(m, n), np.arange(m, n)] = 2.0 * problem.slack_weight
        self.rho = problem.slack_weight
        self.A = np.zeros((k, n))
        self.A[problem.soft_index, m + np.arange(ns)] = 1.0
        self.f = np.zeros(n)
        self.bupper = np.full(n + k, INFINITY)
        self.blower = np.zeros(n + k)
        self.blower[:m] = -INFINITY

    def load(self, problem: ICBFProblem) -> None:
        m, n = self.m, self.n
        if problem.slack_weight != self.rho:
            self.H[np.arange(m, n), np.arange(m, n)] = 2.0 * problem.slack_weight
            self.rho = problem.slack_weight
        c = row_scales(problem.p, problem.row_norms_sq)
        self.A[:, :m] = problem.p * c[:, None]
        self.A[problem.soft_index, m + np.arange(problem.n_soft)] = c[problem.soft_index]
        self.bupper[:m] = np.minimum(problem.upper, INFINITY)
        self.blower[:m] = np.maximum(problem.lower, -INFINITY)
        self.blower[n:] = problem.q * c


def row_scales(p: np.ndarray, pp: np.ndarray | None = None) -> np.ndarray:
    """``c_i = 1/‖p_i‖`` (k,) for rows with ``P_NORM_EPS < ‖p_i‖² < 1``, 1 for the others.

    Row ``i`` of DAQP's data is ``c_i (p_i, e_i) w ≥ c_i q_i``: the same set and the same
    objective, but DAQP's absolute ``primal_tol`` (1e-9) then bounds the *distance* to
    the half-space of a short row instead of ``‖p_i‖`` times it (a row with ‖p_i‖ = 1e-4
    held to 1e-9 would leave v up to 1e-5 off the optimum). Rows are only ever
    lengthened: shortening one with ‖p_i‖ = 1e8 would let DAQP leave it violated by
    1e-9 · 1e8 in its own units, far past the result check's ``FEASIBILITY_TOL``. The
    norms are formed as ``a_i ‖p_i / a_i‖`` with ``a_i = max_j |p_ij|`` so that rows of
    1e±200 do not overflow.
    """
    pp = np.einsum("ij,ij->i", p, p) if pp is None else pp  # ‖p_i‖², if not given
    if np.all(pp >= 1.0):
        return np.ones(p.shape[0])
    if np.all((pp > P_NORM_EPS) & (pp < 1e300)):
        return 1.0 / np.sqrt(np.minimum(pp, 1.0))
    a = np.abs(p).max(axis=1)
    safe = np.where(a > 0.0, a, 1.0)
    norm = a * np.sqrt(np.einsum("ij,ij->i", p / safe[:, None], p / safe[:, None]))
    short = (norm > np.sqrt(P_NORM_EPS)) & (norm < 1.0)
    return np.where(short, 1.0 / np.where(short, norm, 1.0), 1.0)


class DAQPDirectBackend:
    """DAQP on the explicit matrices, without qpsolvers (buffers cached per structure)."""

    name = "daqp_direct"
    native_time_limit = True
    """DAQP's own ``time_limit`` setting (seconds) bounds the solve."""

    def __init__(self, settings: dict[str, Any] | None = None) -> None:
        self.settings = dict(SETTINGS if settings is None else settings)
        self._buffers: dict[tuple, _Buffers] = {}

    def reset(self) -> None:
        """Drop the cached buffers (DAQP itself keeps no state between calls)."""
        self._buffers.clear()

    def solve(self, problem: ICBFProblem, **options: Any) -> ICBFSolution:
        """Solve ``problem``; ``time_limit`` (s) and DAQP settings may be passed as options."""
        settings = {**self.settings, **options} if options else self.settings
        buf = self._buffers.get(problem.structure)
        if buf is None:
            if len(self._buffers) > 64:
                self._buffers.clear()
            buf = self._buffers[problem.structure] = _Buffers(problem)
        buf.load(problem)
        start = time.perf_counter()
        message = ""
        iterations = None
        try:
            x, _, exitflag, info = daqp.solve(
                buf.H, buf.f, buf.A, buf.bupper, buf.blower, **settings
            )
            w = x if exitflag == 1 else None
            if w is None:
                message = f"DAQP exit flag {exitflag}"
            iterations = int(info.get("iterations", 0))
        except Exception as exc:  # a raising back-end is a failed solve, not a crash
            w, message = None, f"DAQP raised {type(exc).__name__}: {exc}"
        elapsed = time.perf_counter() - start
        return finalize(problem, w, self.name, elapsed, iterations, message)


register(DAQPDirectBackend())
