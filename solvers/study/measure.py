"""Measure one configuration on one instance set: time, outcome and accuracy per instance.

Each configuration makes ``repeats`` passes over the set, with a fresh
back-end per pass (so warm starts and cached workspaces only ever carry
from one instance to the next, never from a repeat of the same instance);
the time kept per instance is the median over passes, the accuracy and
status those of the first pass. A back-end that raises, or returns
something that is not a well-formed ``ICBFSolution`` (NaN, wrong size), is
recorded as a failure of that instance and the study goes on.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
import warnings
from collections.abc import Iterator
from typing import Any

import numpy as np

from ..exceptions import ProblemError
from ..fallback import null_rows_as_zero
from ..problem import ICBFProblem
from ..registry import DEFAULT_TIME_LIMIT, needs_relaxation
from ..solution import ICBFSolution, Status
from .configs import SolverConfig
from .instances import InstanceSet

__all__ = [
    "ACCURACY_TOL",
    "MAX_SLOW_CALLS",
    "OUTCOMES",
    "SLOW_CALL_S",
    "STUDY_TIME_LIMIT",
    "run_config",
    "silenced_c_stdout",
]

ACCURACY_TOL = 1e-5
"""Relative primal error ``‖v − v_ref‖∞ / max(1, ‖v_ref‖∞)`` up to which a solve succeeds."""

OUTCOMES: tuple[str, ...] = tuple(s.value for s in Status) + ("raised", "garbage", "n/a", "skipped")
"""Per-instance outcome codes: a Status value, or the study's own kinds (``skipped``: not
run because the configuration's calls on that instance class were too slow; a failure)."""

_RAISED, _GARBAGE, _NA, _SKIPPED = (
    OUTCOMES.index(x) for x in ("raised", "garbage", "n/a", "skipped")
)
SLOW_CALL_S = 1.0
"""A call longer than this (s) is not repeated, and counts towards the class's slow calls."""
MAX_SLOW_CALLS = 3
"""After this many slow calls on one instance class, a configuration skips the rest of it."""
_OPTIMAL_CODES = {
    OUTCOMES.index(s.value) for s in (Status.SOLVED, Status.BOUND_ACTIVE, Status.RELAXED)
}
_INFEASIBLE_CODE = OUTCOMES.index(Status.INFEASIBLE.value)


@contextlib.contextmanager
def silenced_c_stdout() -> Iterator[None]:
    """Send file descriptor 1 to ``/dev/null`` for the duration (solvers that print from C).

    HiGHS prints a banner and OSQP prints validation errors straight to the C
    stdout, which no Python-level setting reaches; the progress bar writes to
    stderr and is unaffected. A no-op where fd 1 cannot be duplicated.
    """
    try:
        sys.stdout.flush()
        saved = os.dup(1)
    except (OSError, ValueError, AttributeError):
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


STUDY_TIME_LIMIT = DEFAULT_TIME_LIMIT
"""Seconds given to a back-end with a native time limit (``native_time_limit``) per call,
as ``solvers.solve`` gives them by default."""


def _solve(backend: Any, problem: ICBFProblem, options: dict[str, Any]) -> Any:
    """``solvers.solve`` for a back-end object (the exact slack mode's two phases).

    As in ``solve``: each phase's problem is read with ``null_rows_as_zero``, and a
    back-end with a native time limit gets ``STUDY_TIME_LIMIT`` as its
    ``time_limit`` option. Unlike ``solve``: each phase of the exact slack mode gets
    the whole limit (``solve`` shares one budget between them), and there is no
    thread or worker process (so a
    time is the solver's own; the study's slow-call breaker bounds a back-end
    without a native limit) and no re-check of the answer beyond the back-end's own
    result check: the study records what the back-end itself does, raising and
    garbage included.
    """
    if getattr(backend, "native_time_limit", False) and "time_limit" not in options:
        options = {**options, "time_limit": STUDY_TIME_LIMIT}
    if problem.n_soft == 0 or problem.slack_mode == "penalty":
        return backend.solve(null_rows_as_zero(problem), **options)
    first = backend.solve(null_rows_as_zero(problem.hardened), **options)
    if not isinstance(first, ICBFSolution) or not needs_relaxation(first, problem):
        return first
    return backend.solve(null_rows_as_zero(problem), **options)


def _check(sol: Any, problem: ICBFProblem) -> str:
    """'' for a well-formed solution, else why it is garbage."""
    if not isinstance(sol, ICBFSolution):
        return f"returned {type(sol).__name__}, not an ICBFSolution"
    if not isinstance(sol.status, Status):
        return f"status {sol.status!r} is not a Status"
    v = np.asarray(sol.v)
    if v.shape != (problem.m,) or not np.all(np.isfinite(v)):
        return f"v must be finite with shape ({problem.m},), got shape {v.shape}"
    s = np.asarray(sol.slack)
    if s.shape != (problem.k,) or not np.all(np.isfinite(s)):
        return f"slack must be finite with shape ({problem.k},), got shape {s.shape}"
    return ""


def run_config(
    config: SolverConfig,
    iset: InstanceSet,
    refs: dict[str, np.ndarray],
    repeats: int = 1,
    progress: bool = True,
    slow_call_s: float = SLOW_CALL_S,
    max_slow_calls: int = MAX_SLOW_CALLS,
) -> dict[str, np.ndarray]:
    """Solve every instance of ``iset`` with ``config``; per-instance result arrays.

    A call that takes longer than ``slow_call_s`` is not repeated; once
    ``max_slow_calls`` calls on one instance class were slow, the rest of
    that class is skipped (outcome ``skipped``, a failure), so one back-end
    that takes tens of seconds per call cannot stall the study.

    Returns
    -------
    dict of arrays (N,): ``time`` (s, median over passes of the whole ``solve``
    call), ``backend_time`` (s, the back-end's own ``solve_time``), ``outcome``
    (int index into ``OUTCOMES``), ``error`` (relative primal error vs the
    reference; NaN where undefined), ``violation`` (largest row/bound violation
    of the returned v with minimal slack), ``objective_gap`` (relative),
    ``success`` (bool), ``applies`` (bool), plus ``messages`` (N,) str.
    """
    if repeats < 1:
        raise ProblemError(f"repeats must be a positive int, got {repeats}")
    n = len(iset)
    times = np.full((repeats, n), np.nan)
    btimes = np.full((repeats, n), np.nan)
    outcome = np.full(n, _NA, dtype=np.int16)
    error = np.full(n, np.nan)
    violation = np.full(n, np.nan)
    gap = np.full(n, np.nan)
    messages = [""] * n
    applies = np.array(
        [True if config.applies is None else bool(config.applies(p)) for p in iset.problems]
    )
    ref_off = np.concatenate([[0], np.cumsum([p.m for p in iset.problems])])
    slow = np.zeros(n, dtype=bool)
    slow_calls: dict[str, int] = {}
    tripped: set[str] = set()
    bar = _progress(repeats * int(applies.sum()), config.name, iset.name, progress)
    try:
        with warnings.catch_warnings(), silenced_c_stdout():
            warnings.simplefilter("ignore")
            for r in range(repeats):
                try:
                    backend = config.factory()
                except Exception as exc:  # a back-end that cannot be built fails every instance
                    outcome[applies] = _RAISED
                    for j in np.flatnonzero(applies).tolist():
                        messages[j] = f"factory raised {type(exc).__name__}: {exc}"
                    break
                for i, problem in enumerate(iset.problems):
                    if not applies[i]:
                        continue
                    label = iset.labels[i]
                    if r == 0 and label in tripped:
                        outcome[i] = _SKIPPED
                        messages[i] = (
                            f"not run: {max_slow_calls} calls on class {label!r} took "
                            f"over {slow_call_s:g} s"
                        )
                    if slow[i] or outcome[i] == _SKIPPED:
                        if bar is not None:
                            bar.update(1)
                        continue
                    start = time.perf_counter()
                    try:
                        sol = _solve(backend, problem, config.options)
                        times[r, i] = time.perf_counter() - start
                        bad = _check(sol, problem)
                    except Exception as exc:  # recorded as a failure; the study goes on
                        times[r, i] = time.perf_counter() - start
                        sol, bad = None, f"raised {type(exc).__name__}: {exc}"
                    if bar is not None:
                        bar.update(1)
                    if r == 0 and times[r, i] > slow_call_s:
                        slow[i] = True
                        slow_calls[label] = slow_calls.get(label, 0) + 1
                        if slow_calls[label] >= max_slow_calls:
                            tripped.add(label)
                    if sol is not None and not bad:
                        btimes[r, i] = float(sol.solve_time)
                    if r > 0:
                        continue
                    if bad:
                        outcome[i] = _RAISED if sol is None else _GARBAGE
                        messages[i] = bad[:300]
                        continue
                    outcome[i] = OUTCOMES.index(sol.status.value)
                    messages[i] = str(sol.message)[:300]
                    v = np.asarray(sol.v, float)
                    violation[i] = problem.violation(v, problem.minimal_slack(v))
                    if refs["feasible"][i]:
                        v_ref = refs["v"][ref_off[i] : ref_off[i + 1]]
                        if np.all(np.isfinite(v_ref)):
                            scale = max(1.0, float(np.abs(v_ref).max()))
                            error[i] = float(np.abs(v - v_ref).max()) / scale
                            obj = problem.objective(v, problem.minimal_slack(v))
                            ref_obj = float(refs["objective"][i])
                            gap[i] = (obj - ref_obj) / (1.0 + abs(ref_obj))
    finally:
        if bar is not None:
            bar.close()
    success = _success(outcome, error, violation, refs)
    return {
        "time": _nanmedian0(times),
        "backend_time": _nanmedian0(btimes),
        "outcome": outcome,
        "error": error,
        "violation": violation,
        "objective_gap": gap,
        "success": success,
        "applies": applies,
        "messages": np.array(messages, dtype=np.str_),
    }


def _nanmedian0(a: np.ndarray) -> np.ndarray:
    out = np.full(a.shape[1], np.nan)
    ok = ~np.isnan(a).all(0)
    if ok.any():
        out[ok] = np.nanmedian(a[:, ok], axis=0)
    return out


def _success(
    outcome: np.ndarray, error: np.ndarray, violation: np.ndarray, refs: dict[str, np.ndarray]
) -> np.ndarray:
    """Infeasible reference: the infeasible status. Feasible: optimal and accurate."""
    feasible = refs["feasible"]
    trusted = refs["trusted"]
    optimal = np.isin(outcome, list(_OPTIMAL_CODES))
    accurate = np.where(trusted, np.nan_to_num(error, nan=np.inf) <= ACCURACY_TOL, True)
    return np.where(feasible, optimal & accurate, outcome == _INFEASIBLE_CODE)


def _progress(total: int, name: str, set_name: str, enabled: bool) -> Any:
    if not enabled or total == 0:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=f"{set_name}: {name}", leave=False, mininterval=0.5)
