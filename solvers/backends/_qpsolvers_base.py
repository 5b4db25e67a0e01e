"""Shared adapter for back-ends reached through qpsolvers.

Each solver file holds only its tight-tolerance settings (the defaults of
several solvers stop at 1e-3 accuracy) and registers one ``QpsolversBackend``.
Where the solver has a run-time limit of its own (``TIME_LIMIT_OPTIONS``) a
``time_limit`` option (s) is passed to it under the solver's name for it. The
answers of the interior-point solvers (``POLISHED``) go through the active-set
polish (``solvers.polish``) before the honesty rule.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import qpsolvers
import scipy.sparse as sp

from .._finalize import finalize
from ..polish import polished_answer
from ..problem import ICBFProblem
from ..registry import register
from ..solution import ICBFSolution

POLISHED = ("clarabel", "piqp")
"""Interior-point solvers whose answers are polished (``solvers.polish``): on a thin wedge
their point, optimal to their tolerance, was several 1e-6 from the optimum."""

GIL_HOLDING = ("piqp", "proxqp")
"""Solvers whose C++ core keeps the GIL while it runs (a waiting thread cannot wake)."""

NON_TERMINATING = ("quadprog",)
"""Solvers without a limit of their own that loop without end on a few problems (quadprog on
two equal rows of norm ~1e150): an abandoned thread would spin on a core for good."""

PROCESS_ISOLATED = GIL_HOLDING + NON_TERMINATING
"""Solvers ``solvers.solve`` runs in a worker process it terminates on time-out."""

TIME_LIMIT_OPTIONS: dict[str, str] = {
    "osqp": "time_limit",
    "highs": "time_limit",
    "clarabel": "time_limit",
    "scs": "time_limit_secs",
    "daqp": "time_limit",
}
"""Each solver's own run-time limit setting (seconds), as its installed version names it;
quadprog, PIQP and ProxQP have none (``solvers.solve`` runs them in a worker process,
``PROCESS_ISOLATED``)."""


class QpsolversBackend:
    """Solve the explicit QP through ``qpsolvers.solve_problem``.

    Parameters
    ----------
    name : str
        The qpsolvers solver name.
    settings : dict
        Tight-tolerance keyword arguments passed to the solver.
    sparse : bool
        Default matrix format (the study also runs the other one).
    dense_only : bool
        The solver takes dense matrices only (quadprog): ``sparse=True`` is ignored.
    polished : bool or None
        Polish every answer (``polished_answer``); None: when ``name`` is in ``POLISHED``.
    """

    def __init__(
        self,
        name: str,
        settings: dict[str, Any],
        sparse: bool,
        dense_only: bool = False,
        polished: bool | None = None,
    ) -> None:
        self.name = name
        self.polished = name in POLISHED if polished is None else bool(polished)
        self.settings = dict(settings)
        self.sparse = sparse
        self.dense_only = dense_only
        self.native_time_limit = name in TIME_LIMIT_OPTIONS
        # PIQP and ProxQP hold the GIL while they iterate, and an abandoned quadprog call may
        # never end: only a process can be stopped (terminated) when the time is up
        self.isolation = "process" if name in PROCESS_ISOLATED else "thread"

    def solve(self, problem: ICBFProblem, **options: Any) -> ICBFSolution:
        """Solve ``problem``; ``sparse``, ``time_limit`` (s) and solver settings may be passed."""
        options = dict(options)
        sparse = bool(options.pop("sparse", self.sparse)) and not self.dense_only
        time_limit = options.pop("time_limit", None)
        settings = {**self.settings, **options}
        if time_limit is not None and self.name in TIME_LIMIT_OPTIONS:
            settings[TIME_LIMIT_OPTIONS[self.name]] = float(time_limit)
        mats = problem.matrices()
        # qpsolvers passes ±inf through to every solver it drives; omit an all-infinite box.
        lb = mats.lb if np.any(np.isfinite(mats.lb)) else None
        ub = mats.ub if np.any(np.isfinite(mats.ub)) else None
        P, G = mats.P, mats.G
        if sparse:
            P, G = sp.csc_matrix(P), sp.csc_matrix(G)
        qp = qpsolvers.Problem(P, mats.c, G, mats.h, None, None, lb, ub)
        start = time.perf_counter()
        message = ""
        try:
            result = qpsolvers.solve_problem(qp, solver=self.name, **settings)
            w = result.x if result.found else None
            if w is None:
                message = f"{self.name} reported no solution"
        except Exception as exc:  # a back-end that raises is a failed solve, not a crash
            w, message = None, f"{self.name} raised {type(exc).__name__}: {exc}"
        elapsed = time.perf_counter() - start
        if self.polished:
            return polished_answer(problem, w, self.name, elapsed, message)
        return finalize(problem, w, self.name, elapsed, message=message)


def register_qpsolvers(
    name: str, settings: dict[str, Any], sparse: bool, dense_only: bool = False
) -> None:
    """Register ``name`` if qpsolvers can drive it here."""
    if name in qpsolvers.available_solvers:
        register(QpsolversBackend(name, settings, sparse, dense_only))
