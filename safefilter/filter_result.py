"""What one filter step returns, and the solution records of its fallbacks."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from solvers import ICBFSolution, Status

__all__ = [
    "FilterResult",
    "INFEASIBLE_MESSAGE",
    "NON_FINITE_MESSAGE",
    "closed_form_solution",
    "non_finite_input_solution",
    "non_finite_solution",
    "with_message",
]


@dataclass(frozen=True, eq=False)
class FilterResult:
    """One filter step.

    ``u_next`` (m,) the next input; ``v`` (m,) the correction; ``h`` (k,) the
    barrier rows at (x, u) (≥ 0 safe); ``p`` (k', m) and ``q`` (k',) the QP rows
    (k' = 1 after the soft-min); ``phi`` (m,); ``solution`` the solver's record;
    ``compute_time`` seconds for the whole step; ``guarded`` True when a guard
    (``safefilter.guards``) changed the step.
    """

    u_next: np.ndarray
    v: np.ndarray
    h: np.ndarray
    p: np.ndarray
    q: np.ndarray
    phi: np.ndarray
    solution: ICBFSolution
    compute_time: float
    guarded: bool = False

    @property
    def status(self) -> Status:
        """The solve's status (see solvers.Status)."""
        return self.solution.status

    @property
    def fallback(self) -> bool:
        """True when v is the fallback, not the QP's solution."""
        return self.solution.fallback


INFEASIBLE_MESSAGE = "‖p‖ ≈ 0 and q > 0: no v satisfies the row; fallback v = 0"
NON_FINITE_MESSAGE = "model returned non-finite h, F, φ or gradients; v = 0"


def closed_form_solution(
    v: np.ndarray,
    q: float,
    infeasible: bool,
    solve_time: float,
    slack: np.ndarray,
    bound_active: np.ndarray,
) -> ICBFSolution:
    """The closed-form mode's record of one row: solved (row active when q > 0) or
    infeasible (‖p‖ ≈ 0 with q > 0, v = 0). ``slack`` (1,) and ``bound_active`` (m,)
    are zeros (the closed form has neither); shared by the compiled step."""
    if infeasible:
        return ICBFSolution(
            v, slack, Status.INFEASIBLE, (), "closed_form", solve_time, bound_active,
            INFEASIBLE_MESSAGE,
        )  # fmt: skip
    active = (0,) if q > 0.0 else ()
    return ICBFSolution(v, slack, Status.SOLVED, active, "closed_form", solve_time, bound_active)


def non_finite_solution(v: np.ndarray, slack: np.ndarray, bound_active: np.ndarray) -> ICBFSolution:
    """The record of a step whose model returned NaN/inf: v = 0, solver-failed."""
    return ICBFSolution(
        v, slack, Status.SOLVER_FAILED, (), "none", 0.0, bound_active, NON_FINITE_MESSAGE
    )


def non_finite_input_solution(name: str, m: int, action: str) -> ICBFSolution:
    """The record of a step whose ``name`` (x, u or u_nominal) was NaN/inf."""
    return ICBFSolution(
        np.zeros(m), np.zeros(0), Status.SOLVER_FAILED, (), "none", 0.0,
        np.zeros(m, dtype=bool), f"{name} is not finite; {action}",
    )  # fmt: skip


def with_message(result: FilterResult, message: str) -> FilterResult:
    """``result`` with ``message`` as its solution's message."""
    return replace(result, solution=replace(result.solution, message=message))
