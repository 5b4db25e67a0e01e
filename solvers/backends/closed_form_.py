"""The closed form as a back-end: exact for one row (hard or soft) and no finite bounds."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from .._finalize import finalize
from ..closed_form import P_NORM_EPS, closed_form, closed_form_slack
from ..exceptions import ProblemError
from ..fallback import NULL_ROW_Q_TOL
from ..problem import ICBFProblem
from ..registry import register
from ..solution import ICBFSolution


class ClosedFormBackend:
    """``v* = max(q,0)/‖p‖² · p`` (hard) or its slack form (soft)."""

    name = "closed_form"
    native_time_limit = True
    """A few floating-point operations: a ``time_limit`` option is accepted and needs no action."""

    def solve(self, problem: ICBFProblem, **options: Any) -> ICBFSolution:
        """Solve ``problem`` (one row, no finite bound) in closed form."""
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
            # p ≈ 0: v = 0 satisfies the row to tolerance unless q is beyond it (fallback.null_rows)
            w = None if q > NULL_ROW_Q_TOL * (1.0 + abs(q)) else np.zeros(problem.m)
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
