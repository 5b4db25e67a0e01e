"""Back-end registry and the ``solve`` entry point.

Back-ends register themselves when their import succeeds (see
``solvers.backends``); a missing optional solver is simply absent from
``available_solvers()``, and asking for it names the pip extra to install.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from .exceptions import ProblemError, SolverNotFoundError
from .problem import ICBFProblem
from .solution import ICBFSolution, Status

__all__ = [
    "Backend",
    "register",
    "available_solvers",
    "default_solver",
    "get_backend",
    "solve",
    "DEFAULT_SOLVER",
    "KNOWN_SOLVERS",
]

DEFAULT_SOLVER = "daqp_direct"
"""The filter's default QP back-end, chosen by the solver study (docs/solver_study.md):
exact, stateless, the most robust on the hard set, and fastest called directly.
Where daqp is not installed, ``default_solver()`` falls back to ``osqp_direct``."""

_DEFAULT_ORDER = (DEFAULT_SOLVER, "osqp_direct", "quadprog", "clarabel")

KNOWN_SOLVERS: dict[str, str] = {
    "closed_form": "(built in)",
    "osqp_direct": "qp",
    "daqp_direct": "qp",
    "cvxpy": "qp",
    "osqp": "qp",
    "daqp": "qp",
    "quadprog": "qp",
    "piqp": "qp",
    "proxqp": "qp",
    "clarabel": "qp",
    "highs": "qp",
    "scs": "qp",
}
"""Every back-end this package has an adapter for (``solvers/backends/NAME_.py``), with
the extra that installs its solver package."""


class Backend(Protocol):
    """A QP back-end: a name and a ``solve`` that never raises on solver trouble."""

    name: str

    def solve(self, problem: ICBFProblem, **options: Any) -> ICBFSolution:
        """Solve ``problem`` and return a finalized solution."""
        ...


_BACKENDS: dict[str, Backend] = {}


def register(backend: Backend) -> None:
    """Make ``backend`` available under ``backend.name`` (the last registration wins)."""
    _BACKENDS[backend.name] = backend


_loaded = False


def _load() -> None:
    global _loaded
    if not _loaded:
        from . import backends  # noqa: F401  (import registers what is installed)

        _loaded = True


def available_solvers() -> list[str]:
    """Names of the back-ends installed here, sorted."""
    _load()
    return sorted(_BACKENDS)


def get_backend(name: str) -> Backend:
    """The back-end registered as ``name``; raises SolverNotFoundError naming the extra."""
    backend = _BACKENDS.get(name)
    if backend is not None:
        return backend
    _load()
    try:
        return _BACKENDS[name]
    except KeyError:
        extra = KNOWN_SOLVERS.get(name)
        if extra is None:
            raise SolverNotFoundError(
                f"unknown solver {name!r}; known solvers: {sorted(KNOWN_SOLVERS)} "
                f"(installed here: {sorted(_BACKENDS)})"
            ) from None
        hint = f"pip install 'safefilter[{extra}]'" if extra == "qp" else extra
        raise SolverNotFoundError(f"solver {name!r} is not installed: {hint}") from None


def default_solver() -> str:
    """The first installed of DEFAULT_SOLVER, osqp_direct, quadprog, clarabel."""
    names = available_solvers()
    for name in _DEFAULT_ORDER:
        if name in names:
            return name
    return "closed_form"


def solve(problem: ICBFProblem, solver: str | None = None, **options: Any) -> ICBFSolution:
    """Solve the filter QP with the named back-end (default ``DEFAULT_SOLVER``).

    In the exact slack mode (the default) a problem with soft rows is first
    solved with every row hard; only if that is infeasible is the penalised
    QP solved, so the returned slack is nonzero only when it has to be.

    A back-end is not trusted blindly: one that raises (other than a
    ProblemError about the data), returns something that is not an
    ICBFSolution, or a v / slack of the wrong shape or not finite gives the
    fallback (``solvers.fallback``) with status solver-failed and a message
    saying what the back-end did.
    """
    backend = get_backend(default_solver() if solver is None else solver)
    if problem.bounds_empty:
        # Rate and next-input bounds leave no v: nothing to solve (and OSQP would
        # reject l > u, keep its old data and print an error).
        from ._finalize import finalize

        return finalize(
            problem,
            None,
            backend.name,
            0.0,
            message="rate and input bounds leave no feasible v; fallback used",
        )
    if problem.n_soft == 0 or problem.slack_mode == "penalty":
        return _call(backend, problem, options)
    first = _call(backend, problem.hardened, options)
    if first.status is not Status.INFEASIBLE:
        return first
    second = _call(backend, problem, options)
    if second.optimal:
        return _with_time(second, first.solve_time + second.solve_time)
    return second


def _call(backend: Backend, problem: ICBFProblem, options: dict[str, Any]) -> ICBFSolution:
    """``backend.solve``, with whatever it does wrong turned into a flagged fallback."""
    try:
        sol = backend.solve(problem, **options)
    except ProblemError:
        raise  # the data (or the choice of back-end) is wrong: the caller must know
    except Exception as exc:
        return _failed(problem, backend, f"raised {type(exc).__name__}: {exc}")
    if not isinstance(sol, ICBFSolution):
        return _failed(problem, backend, f"returned {type(sol).__name__}, not an ICBFSolution")
    why = _unusable(sol, problem)
    if why:
        return _failed(problem, backend, why, sol.solve_time)
    return sol


def _unusable(sol: ICBFSolution, problem: ICBFProblem) -> str:
    """'' for a well-formed solution, else what is wrong with it (cheap: the hot path)."""
    if not isinstance(sol.status, Status):
        return f"returned status {sol.status!r}, not a Status"
    v, s = sol.v, sol.slack
    if not isinstance(v, np.ndarray) or v.shape != (problem.m,):
        return f"returned v of shape {np.shape(v)}, expected ({problem.m},)"
    if not isinstance(s, np.ndarray) or s.shape != (problem.k,):
        return f"returned slack of shape {np.shape(s)}, expected ({problem.k},)"
    try:
        finite = bool(np.isfinite(v).all() and np.isfinite(s).all())
    except TypeError:
        finite = False
    if not finite:
        return "returned a non-finite v or slack"
    return ""


def _failed(
    problem: ICBFProblem, backend: Backend, why: str, solve_time: float = 0.0
) -> ICBFSolution:
    from ._finalize import _fallback

    name = str(getattr(backend, "name", type(backend).__name__))
    try:
        seconds = float(solve_time)
    except (TypeError, ValueError):
        seconds = 0.0
    message = f"back-end {name!r} {why}; fallback v used"
    return _fallback(problem, Status.SOLVER_FAILED, name, seconds, None, message)


def _with_time(sol: ICBFSolution, seconds: float) -> ICBFSolution:
    from dataclasses import replace

    return replace(sol, solve_time=seconds)
