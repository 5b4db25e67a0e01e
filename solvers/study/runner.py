"""Run every installed back-end on every instance of a set, and store the results.

A *configuration* is one way of solving: a back-end, its settings and its
matrix format. The default configurations are each qpsolvers solver with
dense and with sparse input, OSQP direct warm-started (instances in their
recorded order), OSQP direct and qpsolvers' OSQP at OSQP's own default
tolerances (to show what the tightened ``SETTINGS`` buy), the cvxpy back-end,
and the closed form where it applies.

Each configuration makes ``repeats`` passes over the set, with a fresh
back-end per pass (so warm starts and cached workspaces only ever carry
from one instance to the next, never from a repeat of the same instance);
the time kept per instance is the median over passes, the accuracy and
status those of the first pass. A back-end that raises, or returns
something that is not a well-formed ``ICBFSolution`` (NaN, wrong size), is
recorded as a failure of that instance and the study goes on.

Results are stored per (configuration, set) as ``.npz`` + ``.json`` under
``out/results/<set>/``; a rerun with the same set (same fingerprint) and
repeat count loads them instead of solving again.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import sys
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from ..atomic_io import atomic_savez, atomic_write_text
from ..exceptions import ProblemError
from ..problem import ICBFProblem
from ..solution import ICBFSolution, Status
from .instances import InstanceSet
from .reference import compute_references

__all__ = [
    "ACCURACY_TOL",
    "OUTCOMES",
    "SolverConfig",
    "StudyResult",
    "default_configs",
    "run_config",
    "run_study",
    "load_or_compute_references",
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
_FORMAT = "safefilter-solver-study-results/1"

OSQP_TOLERANCE_KEYS = (
    "eps_abs",
    "eps_rel",
    "eps_prim_inf",
    "eps_dual_inf",
    "max_iter",
    "check_termination",
)
"""The settings the tightened OSQP ``SETTINGS`` change; dropping them gives OSQP's defaults."""


@dataclass(frozen=True, eq=False)
class SolverConfig:
    """One way of solving the study's instances.

    Parameters
    ----------
    name : str
        Label in the report (``"osqp[sparse]"``, ``"osqp_direct[default-tol]"``).
    factory : callable () -> back-end
        Makes a fresh back-end (an object with ``solve(problem, **options)``
        returning an ``ICBFSolution``); called once per pass.
    options : dict
        Keyword options passed to every ``solve`` call.
    applies : callable (ICBFProblem) -> bool, or None
        Instances the configuration is defined on (the closed form: one row,
        no bounds); None means all.
    settings : dict
        The solver settings in effect, for the report (JSON-serialisable).
    """

    name: str
    factory: Callable[[], Any]
    options: dict[str, Any] = field(default_factory=dict)
    applies: Callable[[ICBFProblem], bool] | None = None
    settings: dict[str, Any] = field(default_factory=dict)

    @property
    def slug(self) -> str:
        """A file-name-safe form of ``name``."""
        return re.sub(r"[^A-Za-z0-9_.-]+", "_", self.name).strip("_")


def _jsonable(d: dict[str, Any]) -> dict[str, Any]:
    return {
        k: (v if isinstance(v, (int, float, str, bool, type(None))) else repr(v))
        for k, v in d.items()
    }


def _returns(backend: Any) -> Callable[[], Any]:
    """A factory for a stateless back-end: every pass may share the registered instance."""
    return lambda: backend


def _closed_form_applies(problem: ICBFProblem) -> bool:
    return problem.closed_form_applies


def default_configs(only: Sequence[str] | None = None) -> list[SolverConfig]:
    """Every configuration installed here, optionally filtered.

    Parameters
    ----------
    only : sequence of str or None
        Keep configurations whose name, or whose back-end name (the part before
        ``[``), is listed. Unknown names raise ``ProblemError``.
    """
    from .. import registry
    from ..backends._qpsolvers_base import QpsolversBackend

    names = registry.available_solvers()
    configs: list[SolverConfig] = []
    if "closed_form" in names:
        cf = registry.get_backend("closed_form")
        configs.append(
            SolverConfig(
                "closed_form",
                _returns(cf),
                applies=_closed_form_applies,
                settings={"eps": 1e-12},
            )
        )
    if "osqp_direct" in names:
        from ..backends.osqp_direct_ import SETTINGS as OSQP_SETTINGS
        from ..backends.osqp_direct_ import OSQPDirectBackend

        tight = dict(OSQP_SETTINGS)
        loose = {k: v for k, v in tight.items() if k not in OSQP_TOLERANCE_KEYS}
        configs.append(
            SolverConfig(
                "osqp_direct", partial(OSQPDirectBackend, tight), settings=_jsonable(tight)
            )
        )
        configs.append(
            SolverConfig(
                "osqp_direct[default-tol]",
                partial(OSQPDirectBackend, loose),
                settings=_jsonable({**loose, "eps_abs": 1e-3, "eps_rel": 1e-3, "max_iter": 4000}),
            )
        )
    if "daqp_direct" in names:
        from ..backends.daqp_direct_ import SETTINGS as DAQP_SETTINGS
        from ..backends.daqp_direct_ import DAQPDirectBackend

        configs.append(
            SolverConfig(
                "daqp_direct",
                partial(DAQPDirectBackend, dict(DAQP_SETTINGS)),
                settings=_jsonable(DAQP_SETTINGS),
            )
        )
    for name in names:
        backend = registry.get_backend(name)
        if not isinstance(backend, QpsolversBackend):
            continue
        for sparse in (False, True):
            label = f"{name}[{'sparse' if sparse else 'dense'}]"
            configs.append(
                SolverConfig(
                    label,
                    _returns(backend),
                    options={"sparse": sparse},
                    settings=_jsonable(backend.settings),
                )
            )
        if name == "osqp":
            configs.append(
                SolverConfig(
                    "osqp[sparse,default-tol]",
                    partial(QpsolversBackend, "osqp", {}, True),
                    settings={"eps_abs": 1e-3, "eps_rel": 1e-3, "max_iter": 4000},
                )
            )
    if "cvxpy" in names:
        from ..backends.cvxpy_ import SETTINGS as CVXPY_SETTINGS
        from ..backends.cvxpy_ import CvxpyBackend

        configs.append(SolverConfig("cvxpy", CvxpyBackend, settings=_jsonable(CVXPY_SETTINGS)))
    if only:
        wanted = set(only)
        kept = [c for c in configs if c.name in wanted or c.name.split("[")[0] in wanted]
        known = {c.name for c in configs} | {c.name.split("[")[0] for c in configs}
        unknown = sorted(wanted - known)
        if unknown:
            raise ProblemError(
                f"unknown solver configuration(s) {unknown}; available: {sorted(known)}"
            )
        configs = kept
    return configs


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


def _solve(backend: Any, problem: ICBFProblem, options: dict[str, Any]) -> Any:
    """``solvers.solve`` for a back-end object (the exact slack mode's two phases)."""
    if problem.n_soft == 0 or problem.slack_mode == "penalty":
        return backend.solve(problem, **options)
    first = backend.solve(problem.hardened, **options)
    if getattr(first, "status", None) is not Status.INFEASIBLE:
        return first
    return backend.solve(problem, **options)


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


# ------------------------------------------------------------------ storage
def _save_npz_json(path: Path, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
    atomic_savez(path.with_suffix(".npz"), **arrays)
    atomic_write_text(path.with_suffix(".json"), json.dumps(meta, indent=2))


def _load_if_current(path: Path, fingerprint: str, repeats: int | None) -> dict | None:
    meta_path, npz_path = path.with_suffix(".json"), path.with_suffix(".npz")
    if not (meta_path.exists() and npz_path.exists()):
        return None
    try:
        meta = json.loads(meta_path.read_text())
        if meta.get("format") != _FORMAT or meta.get("fingerprint") != fingerprint:
            return None
        if repeats is not None and meta.get("repeats") != repeats:
            return None
        with np.load(npz_path, allow_pickle=False) as z:
            return {key: z[key] for key in z.files}
    except (OSError, ValueError, json.JSONDecodeError):
        return None  # unreadable or stale: solve again


def load_or_compute_references(iset: InstanceSet, folder: Path | None) -> dict[str, np.ndarray]:
    """The set's references, from ``folder/reference.npz`` when current, else computed."""
    fp = iset.fingerprint()
    if folder is not None:
        cached = _load_if_current(folder / "reference", fp, None)
        if cached is not None:
            return cached
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        refs = compute_references(iset.problems)
    if folder is not None:
        _save_npz_json(folder / "reference", refs, {"format": _FORMAT, "fingerprint": fp})
    return refs


@dataclass(frozen=True, eq=False)
class StudyResult:
    """Everything the report needs.

    ``sets`` name → InstanceSet; ``references`` name → reference arrays;
    ``results`` set name → config name → per-instance arrays (``run_config``);
    ``configs`` the configurations in order; ``repeats``; ``wall_time`` (s).
    """

    sets: dict[str, InstanceSet]
    references: dict[str, dict[str, np.ndarray]]
    results: dict[str, dict[str, dict[str, np.ndarray]]]
    configs: list[SolverConfig]
    repeats: int
    wall_time: float


def run_study(
    sets: Sequence[InstanceSet],
    configs: Sequence[SolverConfig] | None = None,
    out: str | Path | None = None,
    repeats: int = 3,
    progress: bool = True,
    resume: bool = True,
    slow_call_s: float = SLOW_CALL_S,
    max_slow_calls: int = MAX_SLOW_CALLS,
) -> StudyResult:
    """Run every configuration on every set (resuming from ``out/results`` when possible).

    Parameters
    ----------
    sets : sequence of InstanceSet
    configs : sequence of SolverConfig or None
        None means ``default_configs()``.
    out : path or None
        Output folder; per-(configuration, set) results go to ``out/results/<set>/``.
        None keeps everything in memory.
    repeats : int
        Passes per configuration; the reported time is the per-instance median.
    progress : bool
        Show a tqdm progress bar per configuration.
    resume : bool
        Reuse stored results whose set fingerprint and repeat count match.
    slow_call_s, max_slow_calls : float, int
        See ``run_config``.
    """
    start = time.perf_counter()
    configs = list(default_configs() if configs is None else configs)
    names = [c.name for c in configs]
    if len(set(names)) != len(names):
        raise ProblemError(f"configuration names must be unique, got {names}")
    root = None if out is None else Path(out) / "results"
    all_refs: dict[str, dict[str, np.ndarray]] = {}
    all_results: dict[str, dict[str, dict[str, np.ndarray]]] = {}
    for iset in sets:
        folder = None if root is None else root / iset.name
        fp = iset.fingerprint()
        refs = load_or_compute_references(iset, folder)
        all_refs[iset.name] = refs
        per: dict[str, dict[str, np.ndarray]] = {}
        for config in configs:
            cached = None
            if folder is not None and resume:
                cached = _load_if_current(folder / config.slug, fp, repeats)
            if cached is None:
                cached = run_config(
                    config, iset, refs, repeats, progress, slow_call_s, max_slow_calls
                )
                if folder is not None:
                    meta = {
                        "format": _FORMAT,
                        "fingerprint": fp,
                        "repeats": repeats,
                        "slow_call_s": slow_call_s,
                        "max_slow_calls": max_slow_calls,
                        "config": config.name,
                        "settings": config.settings,
                        "options": _jsonable(config.options),
                    }
                    _save_npz_json(folder / config.slug, cached, meta)
            per[config.name] = cached
        all_results[iset.name] = per
    return StudyResult(
        {s.name: s for s in sets},
        all_refs,
        all_results,
        configs,
        repeats,
        time.perf_counter() - start,
    )
