"""The ICBF filter's quadratic program: its data, closed form, and solver back-ends.

>>> from solvers import ICBFProblem, solve, closed_form
>>> sol = solve(ICBFProblem(p=[[1.0, 0.0]], q=[0.5]), solver="closed_form")
>>> sol.v.tolist()
[0.5, 0.0]
"""

from __future__ import annotations

from .certify import certify
from .closed_form import closed_form, closed_form_slack
from .exceptions import (
    InfeasibleError,
    MissingDependencyError,
    ProblemError,
    SafeFilterError,
    SolverError,
    SolverNotFoundError,
)
from .fallback import fallback_v, hard_feasible
from .problem import ICBFProblem, QPMatrices
from .registry import (
    DEFAULT_SOLVER,
    DEFAULT_TIME_LIMIT,
    available_solvers,
    default_solver,
    get_backend,
    register,
    reset_solver_state,
    solve,
)
from .solution import ICBFSolution, Status

__all__ = [
    "DEFAULT_SOLVER",
    "DEFAULT_TIME_LIMIT",
    "ICBFProblem",
    "ICBFSolution",
    "InfeasibleError",
    "MissingDependencyError",
    "ProblemError",
    "QPMatrices",
    "SafeFilterError",
    "SolverError",
    "SolverNotFoundError",
    "Status",
    "available_solvers",
    "certify",
    "closed_form",
    "closed_form_slack",
    "default_solver",
    "fallback_v",
    "get_backend",
    "hard_feasible",
    "register",
    "reset_solver_state",
    "solve",
]
