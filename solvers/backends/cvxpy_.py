"""cvxpy back-end: the problem is built once per structure with Parameters, re-solved per call.

Many users model their filter QPs in cvxpy; this back-end shows what that
costs and serves as an independent cross-check of the explicit matrices. With
Clarabel (the default) every answer goes through the active-set polish
(``solvers.polish``), as the ``clarabel`` back-end's does.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from typing import Any

import cvxpy as cp
import numpy as np

from .._finalize import finalize
from ..polish import polished_answer
from ..problem import ICBFProblem
from ..registry import register
from ..solution import ICBFSolution

SETTINGS: dict[str, Any] = dict(
    solver="CLARABEL", tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10, tol_ktratio=1e-8
)

MAX_MODELS = 32
"""How many compiled models (one per problem structure) the back-end keeps; beyond it
the least recently used model is dropped and rebuilt when its structure comes back."""


class _Model:
    def __init__(self, problem: ICBFProblem) -> None:
        k, m, ns = problem.k, problem.m, problem.n_soft
        self.v = cp.Variable(m)
        self.p = cp.Parameter((k, m))
        self.q = cp.Parameter(k)
        self.lo_mask = np.isfinite(problem.lower)
        self.hi_mask = np.isfinite(problem.upper)
        self.lo = cp.Parameter(int(self.lo_mask.sum()))
        self.hi = cp.Parameter(int(self.hi_mask.sum()))
        self.rho = cp.Parameter(nonneg=True)
        lhs = self.p @ self.v
        cons = []
        objective = cp.sum_squares(self.v)
        self.s: cp.Variable | None = None
        if ns:
            self.s = cp.Variable(ns)
            E = np.zeros((k, ns))
            E[problem.soft_index, np.arange(ns)] = 1.0
            lhs = lhs + E @ self.s
            cons.append(self.s >= 0)
            objective = objective + self.rho * cp.sum_squares(self.s)
        cons.append(lhs >= self.q)
        if self.lo_mask.any():
            cons.append(self.v[np.flatnonzero(self.lo_mask)] >= self.lo)
        if self.hi_mask.any():
            cons.append(self.v[np.flatnonzero(self.hi_mask)] <= self.hi)
        self.problem = cp.Problem(cp.Minimize(objective), cons)

    def solve(self, problem: ICBFProblem, settings: dict[str, Any]) -> np.ndarray | None:
        self.p.value = problem.p
        self.q.value = problem.q
        if self.lo_mask.any():
            self.lo.value = problem.lower[self.lo_mask]
        if self.hi_mask.any():
            self.hi.value = problem.upper[self.hi_mask]
        self.rho.value = problem.slack_weight
        self.problem.solve(**settings)
        if self.problem.status not in ("optimal", "optimal_inaccurate") or self.v.value is None:
            return None
        if self.s is None:
            return np.asarray(self.v.value)
        return np.concatenate([self.v.value, self.s.value])


class CvxpyBackend:
    """cvxpy with Parameters (DPP), one compiled model per problem structure.

    The models live in an LRU cache of at most ``max_models`` structures
    (``MAX_MODELS`` by default), so a stream of ever new structures keeps the
    memory bounded.
    """

    name = "cvxpy"
    native_time_limit = True
    """``time_limit`` goes to Clarabel's own ``time_limit`` setting (seconds)."""

    def __init__(self, max_models: int = MAX_MODELS) -> None:
        if int(max_models) < 1:
            raise ValueError(f"max_models must be >= 1, got {max_models}")
        self.max_models = int(max_models)
        self._models: OrderedDict[tuple, _Model] = OrderedDict()

    def _model(self, problem: ICBFProblem) -> _Model:
        key = problem.structure
        model = self._models.get(key)
        if model is None:
            model = self._models[key] = _Model(problem)
            while len(self._models) > self.max_models:
                self._models.popitem(last=False)
        else:
            self._models.move_to_end(key)
        return model

    def reset(self) -> None:
        """Drop every compiled model."""
        self._models.clear()

    def solve(self, problem: ICBFProblem, **options: Any) -> ICBFSolution:
        """Solve ``problem``; ``time_limit`` (s) and cvxpy ``solve`` options may be passed."""
        settings = {**SETTINGS, **options}
        if settings.get("solver") != "CLARABEL":
            for clarabel_only in ("tol_gap_abs", "tol_gap_rel", "tol_feas", "tol_ktratio"):
                settings.pop(clarabel_only, None)
            # only Clarabel is known here to take ``time_limit``; others ignore the limit
            settings.pop("time_limit", None)
        model = self._model(problem)
        start = time.perf_counter()
        message = ""
        try:
            w = model.solve(problem, settings)
            if w is None:
                message = f"cvxpy status: {model.problem.status}"
        except Exception as exc:  # a raising back-end is a failed solve, not a crash
            w, message = None, f"cvxpy raised {type(exc).__name__}: {exc}"
        elapsed = time.perf_counter() - start
        if settings.get("solver") == "CLARABEL":
            return polished_answer(problem, w, self.name, elapsed, message)
        return finalize(problem, w, self.name, elapsed, message=message)


register(CvxpyBackend())
