"""The closed form as a back-end: exact for one row (hard or soft) and no finite bounds."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from .._finalize import finalize
from ..closed_form import P_NORM_EPS, closed_form, closed_form_slack
from ..exceptions import ProblemError
from ..problem import ICBFProblem
from ..registry import register
from ..solution import ICBFSolution


class ClosedFormBackend:
    """``v* = max(q,0)/‖p‖² · p`` (hard) or its slack form (soft)."""

    name = "closed_form"

    def solve(self, problem: ICBFProblem, **options: Any) -> ICBFSolution:
        if not problem.closed_form_applies:
            raise ProblemError(
                "solver 'closed_form' applies to one barrier row without finite bounds, "
                f"got k={problem.k} rows, bounds={'yes' if problem.has_bounds else 'no'}; "
                "use a QP back-end (see available_solvers())"
            )
        start = time.perf_counter()
        p, q = problem.p[0], float(problem.q[0])
        pp = float(p @ p)
        if problem.soft[0]:
            v, s = closed_form_slack(p, q, problem.slack_weight)
            w: np.ndarray | None = np.concatenate([v, [s]])
        elif q <= 0:
            w = np.zeros(problem.m)
        elif pp <= P_NORM_EPS:
            w = None
        else:
            v, too_large = closed_form(p, q, return_info=True)  # scaled where ‖p‖² overflows
            w = None if too_large else v
        elapsed = time.perf_counter() - start
        if w is None:
            msg = (
                "‖p‖ ≈ 0 and q > 0: no v satisfies the row"
                if pp <= P_NORM_EPS
                else "the minimum-norm v is too large to represent (q/‖p‖ overflows)"
            )
        else:
            msg = ""
        return finalize(problem, w, self.name, elapsed, message=msg)


register(ClosedFormBackend())
