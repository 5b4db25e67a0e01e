"""Back-end registry and the ``solve`` entry point.

Back-ends register themselves when their import succeeds (see
``solvers.backends``); a missing optional solver is simply absent from
``available_solvers()``, and asking for it names the pip extra to install.
"""

from __future__ import annotations

import math
import time
from typing import Any, Protocol

import numpy as np

from ._finalize import certified
from .certify import certify
from .exceptions import ProblemError, SolverNotFoundError
from .fallback import null_rows_as_zero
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
    "DEFAULT_TIME_LIMIT",
    "KNOWN_SOLVERS",
    "needs_relaxation",
    "reset_solver_state",
]

DEFAULT_TIME_LIMIT = 1.0
"""Seconds one ``solve`` call may spend in back-ends unless told otherwise: finite, so no
call blocks for long (docs/reliability.md)."""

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
    """A QP back-end: a name and a ``solve`` that never raises on solver trouble.

    Optional attributes: ``native_time_limit = True`` when ``solve`` honours a
    ``time_limit=`` option (seconds) itself (otherwise ``solve`` runs it in a
    daemon thread it can abandon, or in a worker process where ``isolation =
    "process"``), and a ``reset()`` method that drops process-wide state
    (``reset_solver_state``).
    """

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
        from .backends import load_all

        load_all()
        _loaded = True


def _load_one(name: str) -> Backend | None:
    """Import the adapter of built-in back-end ``name`` alone (``solvers/backends/NAME_.py``
    registers itself); None when it is not built in or its solver is not installed.

    So a filter that names its back-end, or takes the default, imports one solver
    package, not all twelve (cvxpy, Clarabel, SCS, HiGHS, ... take over a second).
    """
    if name not in KNOWN_SOLVERS:
        return None
    from .backends import load

    load(name)
    return _BACKENDS.get(name)


def available_solvers() -> list[str]:
    """Names of the back-ends installed here, sorted."""
    _load()
    return sorted(_BACKENDS)


def get_backend(name: str) -> Backend:
    """The back-end registered as ``name``; raises SolverNotFoundError naming the extra."""
    backend = _BACKENDS.get(name)
    if backend is None:
        backend = _load_one(name)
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
    """The first installed of DEFAULT_SOLVER, osqp_direct, quadprog, clarabel (else
    closed_form); imports only the adapters it tries."""
    for name in _DEFAULT_ORDER:
        if name in _BACKENDS or _load_one(name) is not None:
            return name
    return "closed_form"


def solve(
    problem: ICBFProblem,
    solver: str | None = None,
    *,
    time_limit: float | None = DEFAULT_TIME_LIMIT,
    **options: Any,
) -> ICBFSolution:
    """Solve the filter QP with the named back-end (default ``default_solver()``).

    Parameters
    ----------
    problem : ICBFProblem
        ``min ‖v‖² + ρ‖s‖²  s.t.  p_iᵀv + s_i ≥ q_i,  lower ≤ v ≤ upper,  s ≥ 0``
        (docs/design.md §2).
    solver : str or None
        A name from ``available_solvers()``; None picks ``default_solver()``.
    time_limit : float or None
        Wall-clock seconds the whole call may spend in back-ends (both phases
        of the exact slack mode together); default ``DEFAULT_TIME_LIMIT`` = 1 s,
        None for no limit. A back-end with a native limit (``native_time_limit``:
        OSQP, HiGHS, Clarabel, SCS, DAQP, cvxpy's Clarabel) gets the remaining
        time as its own option; any other one (quadprog, PIQP, ProxQP, a
        registered back-end without the attribute) runs where it can be
        abandoned when the time is up: a daemon thread, or, for PIQP and ProxQP
        (which hold the GIL) and quadprog (which can loop without end), a
        worker process that is terminated (``solvers.isolation``).
        A call that ends without an optimal point after using up its time
        returns the fallback v with status ``time-limit``.
    **options
        Passed to the back-end (its solver settings).

    Returns
    -------
    ICBFSolution
        An optimal status (``solved``, ``bound-active``, ``relaxed``) only for a
        point that passes the honesty rule (``solvers.certify``: feasible to
        ``FEASIBILITY_TOL`` and KKT-stationary to ``OPTIMALITY_TOL``); otherwise
        the fallback v (``solvers.fallback``) with ``fallback=True`` and the
        reason in ``message``.

    Raises
    ------
    ProblemError
        If ``time_limit`` is not a positive number of seconds or None, or the
        back-end rejects the data.
    SolverNotFoundError
        If ``solver`` is unknown or not installed.

    Notes
    -----
    In the exact slack mode (the default) a problem with soft rows is first
    solved with every row hard; the penalised QP is solved only if that hard
    problem is infeasible: reported ``infeasible``, or a failed solve of a
    problem ``hard_feasible`` finds infeasible (a margin LP, decided exactly),
    so the returned slack is nonzero only when it has to be.

    A back-end is not trusted blindly: one that raises (other than a
    ProblemError about the data), returns something that is not an
    ICBFSolution, or a v / slack of the wrong shape or not finite gives the
    fallback with status solver-failed and a message saying what the back-end
    did; an optimal status that the back-end built itself is checked against
    the honesty rule.
    """
    deadline = _deadline(time_limit)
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
        return _call(backend, problem, options, deadline)
    first = _call(backend, problem.hardened, options, deadline)
    if not needs_relaxation(first, problem):
        return first
    second = _call(backend, problem, options, deadline)
    if second.optimal:
        return _with_time(second, first.solve_time + second.solve_time)
    return second


def needs_relaxation(first: ICBFSolution, problem: ICBFProblem) -> bool:
    """Whether the exact slack mode goes on to the penalised QP after the hard phase.

    ``first`` is the solution of ``problem.hardened``. It does when the hard
    phase reported ``infeasible``, or failed (``solver-failed`` / ``fallback``)
    on a hard problem that ``hard_feasible`` finds infeasible; never after an
    optimal or ``time-limit`` answer, nor after a failure on a feasible one.
    """
    if first.status is Status.INFEASIBLE:
        return True
    if first.status in (Status.SOLVER_FAILED, Status.FALLBACK):
        from .fallback import hard_feasible

        return not hard_feasible(problem.hardened)
    return False


def reset_solver_state() -> None:
    """Forget every back-end's process-wide state: warm starts, workspaces, compiled models.

    After it the next solve of each back-end starts cold, so results no longer
    depend on what the process solved before (osqp_direct's warm start moves
    its answer within its tolerance). Back-ends opt in with a ``reset()``
    method; ``ICBFFilter.reset()`` calls this.
    """
    for backend in list(_BACKENDS.values()):
        reset = getattr(backend, "reset", None)
        if callable(reset):
            reset()
    from .isolation import stop_workers

    stop_workers()


def _deadline(time_limit: float | None) -> float:
    if time_limit is None:
        return math.inf
    if isinstance(time_limit, bool) or not isinstance(time_limit, (int, float, np.floating)):
        raise ProblemError(
            f"time_limit must be a positive number of seconds or None, got {time_limit!r}"
        )
    seconds = float(time_limit)
    if math.isnan(seconds) or seconds <= 0.0:
        raise ProblemError(
            f"time_limit must be a positive number of seconds or None, got {time_limit!r}"
        )
    return time.perf_counter() + seconds


def _call(
    backend: Backend, problem: ICBFProblem, options: dict[str, Any], deadline: float
) -> ICBFSolution:
    """``backend.solve`` within the deadline, whatever it does wrong turned into a fallback.

    The back-end is given ``null_rows_as_zero(problem)``: the library's reading of
    hard rows with ``‖p_i‖² ≤ P_NORM_EPS``, the same for every back-end.
    """
    problem = null_rows_as_zero(problem)
    start = time.perf_counter()
    remaining = deadline - start
    if remaining <= 0.0:
        return _out_of_time(problem, backend, 0.0, "no time was left for this phase")
    native = bool(getattr(backend, "native_time_limit", False))
    try:
        if native:
            opts = options if remaining == math.inf else {**options, "time_limit": remaining}
            sol = backend.solve(problem, **opts)
        else:
            done, sol = _run_abandonable(backend, problem, options, remaining)
            if not done:
                elapsed = time.perf_counter() - start
                return _out_of_time(
                    problem, backend, elapsed, f"did not return within {remaining:.3g} s"
                )
    except ProblemError:
        raise  # the data (or the choice of back-end) is wrong: the caller must know
    except Exception as exc:
        return _failed(problem, backend, f"raised {type(exc).__name__}: {exc}")
    elapsed = time.perf_counter() - start
    if not isinstance(sol, ICBFSolution):
        return _failed(problem, backend, f"returned {type(sol).__name__}, not an ICBFSolution")
    why = _unusable(sol, problem)
    if why:
        return _failed(problem, backend, why, sol.solve_time)
    if sol.optimal and not certified(sol):
        why = certify(problem, sol.v)
        if why:
            return _failed(
                problem, backend, f"claimed {sol.status.value} but {why}", sol.solve_time
            )
    if not sol.optimal and sol.status is not Status.INFEASIBLE and elapsed >= remaining:
        return _out_of_time(
            problem, backend, elapsed, f"used its {remaining:.3g} s ({sol.message})"
        )
    return sol


def _run_abandonable(
    backend: Backend, problem: ICBFProblem, options: dict[str, Any], seconds: float
) -> tuple[bool, Any]:
    """Run ``backend.solve`` where it can be abandoned; ``(False, None)`` if not back in time.

    A back-end with ``isolation = "process"`` (a built-in one whose solver holds
    the GIL, or may never return) runs in its worker process, killed on
    time-out; any other one in a daemon thread (``solvers.isolation``).
    """
    from .isolation import run_in_thread, worker_for

    if getattr(backend, "isolation", "thread") == "process" and seconds != math.inf:
        return worker_for(backend.name).solve(problem, options, seconds)
    return run_in_thread(lambda: backend.solve(problem, **options), seconds)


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


def _out_of_time(problem: ICBFProblem, backend: Backend, seconds: float, why: str) -> ICBFSolution:
    from ._finalize import _fallback

    name = str(getattr(backend, "name", type(backend).__name__))
    message = f"time limit: back-end {name!r} {why}; fallback v used"
    return _fallback(problem, Status.TIME_LIMIT, name, seconds, None, message)


def _with_time(sol: ICBFSolution, seconds: float) -> ICBFSolution:
    from dataclasses import replace

    return replace(sol, solve_time=seconds)
