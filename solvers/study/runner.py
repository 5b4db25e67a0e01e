"""Run every configuration on every instance set, resuming from stored results.

The study loop: for each set, the references (``solvers.study.reference``)
and then each configuration's per-instance results (``solvers.study.measure``).
Results are stored per (configuration, set) as ``.npz`` + ``.json`` under
``out/results/<set>/``; a rerun with the same set (same fingerprint) and
repeat count loads them instead of solving again.

With an executor (``solvers.executors``) the (configuration, set) pairs still to run
are its tasks: a default configuration travels by name (its factory may be a
lambda) and is rebuilt in the worker, and the parent stores each result as it
arrives. Concurrent configurations share the machine, so their timings are noisier
than in the default serial run.
"""

from __future__ import annotations

import json
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..atomic_io import atomic_savez, atomic_write_text
from ..exceptions import ProblemError
from ..executors import Executor, ExecutorOptions, use_executor
from .configs import SolverConfig, default_configs, jsonable
from .instances import InstanceSet
from .measure import MAX_SLOW_CALLS, SLOW_CALL_S, run_config
from .reference import compute_references

__all__ = ["StudyResult", "load_or_compute_references", "run_study"]

_FORMAT = "safefilter-solver-study-results/1"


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
class _Task:
    """One (configuration, set) pair for a worker: the configuration by name when it is
    a default one, else the object itself."""

    config: SolverConfig | str
    iset: InstanceSet
    refs: dict[str, np.ndarray]
    repeats: int
    slow_call_s: float
    max_slow_calls: int


def _run_task(task: _Task) -> dict[str, np.ndarray]:
    config = task.config
    if isinstance(config, str):
        config = _by_name(config)
    return run_config(
        config, task.iset, task.refs, task.repeats, False, task.slow_call_s, task.max_slow_calls
    )


def _by_name(name: str) -> SolverConfig:
    """The default configuration called exactly ``name``."""
    for config in default_configs([name.split("[")[0]]):
        if config.name == name:
            return config
    raise ProblemError(f"no default solver configuration is named {name!r}")


def _portable(config: SolverConfig) -> SolverConfig | str:
    """``config.name`` when ``default_configs`` rebuilds the same configuration by name."""
    try:
        rebuilt = _by_name(config.name)
    except ProblemError:
        return config
    if rebuilt.settings == config.settings and rebuilt.options == config.options:
        return config.name
    return config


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
    executor: Executor | ExecutorOptions | None = None,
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
    executor : Executor, ExecutorOptions or None
        Runs the (configuration, set) pairs as tasks (one progress bar over them); an
        Executor is left open. None: one after another in this process.
    """
    start = time.perf_counter()
    configs = list(default_configs() if configs is None else configs)
    names = [c.name for c in configs]
    if len(set(names)) != len(names):
        raise ProblemError(f"configuration names must be unique, got {names}")
    root = None if out is None else Path(out) / "results"
    all_refs: dict[str, dict[str, np.ndarray]] = {}
    all_results: dict[str, dict[str, dict[str, np.ndarray]]] = {}
    todo: list[tuple[InstanceSet, SolverConfig]] = []
    for iset in sets:
        folder = None if root is None else root / iset.name
        all_refs[iset.name] = load_or_compute_references(iset, folder)
        all_results[iset.name] = {}
        for config in configs:
            cached = None
            if folder is not None and resume:
                cached = _load_if_current(folder / config.slug, iset.fingerprint(), repeats)
            if cached is None:
                todo.append((iset, config))
            else:
                all_results[iset.name][config.name] = cached

    def store(iset: InstanceSet, config: SolverConfig, result: dict[str, np.ndarray]) -> None:
        all_results[iset.name][config.name] = result
        if root is not None:
            meta = {
                "format": _FORMAT,
                "fingerprint": iset.fingerprint(),
                "repeats": repeats,
                "slow_call_s": slow_call_s,
                "max_slow_calls": max_slow_calls,
                "config": config.name,
                "settings": config.settings,
                "options": jsonable(config.options),
            }
            _save_npz_json(root / iset.name / config.slug, result, meta)

    if executor is None:
        for iset, config in todo:
            refs = all_refs[iset.name]
            result = run_config(config, iset, refs, repeats, progress, slow_call_s, max_slow_calls)
            store(iset, config, result)
    elif todo:
        tasks = [
            _Task(
                _portable(config),
                iset,
                all_refs[iset.name],
                repeats,
                slow_call_s,
                max_slow_calls,
            )
            for iset, config in todo
        ]
        with use_executor(executor) as runner:
            done = runner.map_unordered(
                _run_task, tasks, progress=progress, desc="solver study", unit="config"
            )
            for index, result in done:
                store(*todo[index], result)
    for iset in sets:  # the configurations' order, whatever order they finished in
        per = all_results[iset.name]
        all_results[iset.name] = {c.name: per[c.name] for c in configs}
    return StudyResult(
        {s.name: s for s in sets},
        all_refs,
        all_results,
        configs,
        repeats,
        time.perf_counter() - start,
    )
