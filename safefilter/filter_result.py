"""What one filter step returns, and the solution records of its fallbacks."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from solvers import ICBFSolution, Status

__all__ = [
    "FLAGS",
    "FilterResult",
    "INFEASIBLE_MESSAGE",
    "MODEL_ERROR",
    "NON_FINITE_INPUT",
    "NON_FINITE_MESSAGE",
    "NON_FINITE_OUTPUT",
    "TIME_LIMIT",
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
    (``safefilter.guards``) changed the step; ``flags`` the fallbacks this step took
    (``FLAGS``; empty on a normal step), each explained in ``solution.message``;
    ``certified`` whether (x, u) lies in a certified cell of the filter's
    ``certified_region`` and in S (every row of h ≥ 0), where the certificate's proof
    holds (None without one).
    After a ``non-finite-input`` fallback no model was evaluated: ``h``, ``p`` and
    ``q`` are NaN, ``u_next`` and ``v`` are finite.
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
    flags: tuple[str, ...] = ()
    certified: bool | None = None

    @property
    def status(self) -> Status:
        """The solve's status (see solvers.Status)."""
        return self.solution.status

    @property
    def fallback(self) -> bool:
        """True when v is the fallback, not the QP's solution."""
        return self.solution.fallback


NON_FINITE_INPUT = "non-finite-input"
"""Flag: x, u or u_nominal held NaN/inf or had a norm beyond ``DOMAIN_LIMIT``."""
MODEL_ERROR = "model-error"
"""Flag: F, h, φ or a gradient returned NaN/inf, or raised an arithmetic error."""
TIME_LIMIT = "time-limit"
"""Flag: the solve hit the filter's ``time_limit``; v is ``solvers.fallback``'s."""
NON_FINITE_OUTPUT = "non-finite-output"
"""Flag: the input update overflowed; the input is held."""
FLAGS = (NON_FINITE_INPUT, MODEL_ERROR, TIME_LIMIT, NON_FINITE_OUTPUT)
"""Every flag a ``FilterResult`` may carry (docs/design.md §2.1)."""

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


def non_finite_input_solution(
    name: str, m: int, action: str, why: str = "is not finite"
) -> ICBFSolution:
    """The record of a step whose ``name`` (x, u or u_nominal) was NaN/inf or out of
    the models' domain (``why`` says which)."""
    return ICBFSolution(
        np.zeros(m), np.zeros(0), Status.SOLVER_FAILED, (), "none", 0.0,
        np.zeros(m, dtype=bool), f"{name} {why}; {action}",
    )  # fmt: skip


def with_message(result: FilterResult, message: str, flag: str | None = None) -> FilterResult:
    """``result`` with ``message`` as its solution's message (appended to one it has
    already), and ``flag`` added to its flags."""
    old = result.solution.message
    text = message if not old or old == message else f"{old}; {message}"
    flags = result.flags if flag is None or flag in result.flags else (*result.flags, flag)
    return replace(result, solution=replace(result.solution, message=text), flags=flags)
