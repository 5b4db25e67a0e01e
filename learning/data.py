"""Data generation: D_F (random inputs), D_c (expert NMPC) and D_h (labelled samples).

docs/design.md §3. Every data set is generated in shards, each from its own seed
``SeedSequence([seed, stream, shard])``, so the result is the same for a seed
whatever the number of worker processes. Shards are ``.npz`` files written
atomically (``solvers.atomic_io``) under ``DATA_DIR/shards/NAME/``; a rerun
skips the shards already on disk and the merged file when its metadata match
and it reads back in full with the recorded array shapes (a truncated or
corrupt file, shard or merged, is made again).
How each shard is drawn is ``learning.draws``. The shards of every data set still to
make run as one job on an executor (``solvers.executors``: serial, local processes or
Ray); each task gets a small spec (system, settings, seed, shard index) and returns
the arrays, which this process writes.

- **D_F** ``states`` (N, K+1, n), ``inputs`` (N, K, m), ``valid`` (N, K): the true
  system integrated with RK4 (zero-order hold, Δt) under inputs uniform in
  [−b, b]^m, drawn afresh every step; starts uniform in ``system.state_box()``.
  Systems that cannot survive open-loop noise (the quadrotors) add it to a
  stabilising go-to-goal law aimed at random waypoints (``random_feedback``).
- **D_c** ``states`` (N, n), ``inputs`` (N, m), ``trajectory`` (N,), ``step`` (N,):
  closed-loop (x, u) pairs of the expert (NMPC with ``constraints="expert"``:
  goal cost only, no obstacles and no input set — they are the ICBF's job).
- **D_h** ``states`` (N, n), ``inputs`` (N, m), ``safe`` bool (N,), ``kind`` (N,)
  (0 uniform, 1 near an obstacle surface, 2 near the boundary of U): samples of a
  padded box around X × U; safe iff the position is outside every obstacle
  **and** u ∈ U (each with an optional margin, see ``DataSettings``).
"""

from __future__ import annotations

import io
import json
import math
import time
import warnings
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from safefilter.systems.base import position_index
from safefilter.systems.obstacles import Obstacles
from safefilter.systems.registry import make_system
from solvers.atomic_io import atomic_savez, atomic_write_bytes, atomic_write_json
from solvers.exceptions import ProblemError
from solvers.executors import Executor, ExecutorOptions, use_executor

from .draws import (
    expert_trajectories,
    exploration_spec,
    labelled_samples,
    random_input_trajectories,
)
from .presets import DataSettings, Preset, get_preset

__all__ = [
    "DATASETS",
    "DataWarning",
    "system_spec",
    "system_from_spec",
    "angle_indices",
    "position_indices",
    "rng_for",
    "rng_seed",
    "generate_data",
    "load_dataset",
    "package_version",
]

DATASETS = ("D_F", "D_c", "D_h", "D_h_test")
"""The data sets of a run folder's ``data/``."""

STREAMS = {"D_F": 1, "D_c": 2, "D_h": 3, "D_h_test": 4, "D_F_test": 5, "eval": 6, "train": 7}
"""Seed streams: each purpose draws from its own ``SeedSequence([seed, stream, ...])``."""

_ANGLES = {"vehicle": (2,), "quadrotor": (6, 7, 8), "quadrotor_pendulum": (6, 7, 8)}


class DataWarning(UserWarning):
    """Something in data generation went wrong but the data set is still usable."""


def package_version() -> str:
    """safefilter's version string."""
    from safefilter import __version__

    return __version__


def rng_seed(seed: int, stream: str, *index: int) -> np.random.SeedSequence:
    """The seed of one purpose (``STREAMS``) and shard; ``rng_for`` makes its generator."""
    return np.random.SeedSequence([int(seed), STREAMS[stream], *index])


def rng_for(seed: int, stream: str, *index: int) -> np.random.Generator:
    """The generator of one purpose (``STREAMS``) and shard: independent streams per seed."""
    return np.random.default_rng(rng_seed(seed, stream, *index))


# ----------------------------------------------------------------------------- systems
def system_spec(system: Any) -> dict[str, Any]:
    """JSON description of a system: name and obstacle layout."""
    return {
        "name": str(system.name),
        "state_dim": int(system.state_dim),
        "input_dim": int(system.input_dim),
        "obstacles": {
            "centers": np.asarray(system.obstacles.centers).tolist(),
            "radii": np.asarray(system.obstacles.radii).tolist(),
        },
    }


def system_from_spec(spec: dict[str, Any], seed: int = 0) -> Any:
    """Rebuild the system of ``system_spec`` (same name, same obstacles)."""
    try:
        obs = Obstacles(spec["obstacles"]["centers"], spec["obstacles"]["radii"])
        system = make_system(spec["name"], obstacles=obs, seed=seed)
    except (KeyError, TypeError) as err:
        raise ProblemError(f"not a valid system spec: {err}") from err
    if system.state_dim != spec.get("state_dim", system.state_dim):
        raise ProblemError(
            f"system {spec['name']!r} has state_dim {system.state_dim}, the spec says "
            f"{spec['state_dim']}"
        )
    return system


def angle_indices(system: Any) -> tuple[int, ...]:
    """State coordinates that are angles (the networks see them as cos and sin)."""
    explicit = getattr(system, "angle_indices", None)
    if explicit is not None:
        return tuple(int(i) for i in explicit)
    return _ANGLES.get(str(system.name), ())


def position_indices(system: Any) -> tuple[int, ...]:
    """The state coordinates that ``system.position`` reads."""
    return position_index(system)


# ----------------------------------------------------------------------------- files
def load_dataset(path: Path | str) -> dict[str, np.ndarray]:
    """The arrays of a data set ``.npz``; a missing or corrupt file raises ProblemError."""
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_suffix(".npz")
    if not path.exists():
        raise ProblemError(f"data set {path} not found; run `safefilter datagen` first")
    try:
        with np.load(path, allow_pickle=False) as npz:
            return {k: npz[k] for k in npz.files}
    except Exception as err:  # zipfile.BadZipFile, ValueError, OSError, EOFError
        raise ProblemError(f"data set {path} is corrupt ({err}); delete it and rerun") from err


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


@dataclass(frozen=True)
class _Shard:
    dataset: str
    index: int
    count: int
    path: str
    spec: dict[str, Any]
    settings: dict[str, Any]
    seed: int


def _make_shard(shard: _Shard) -> bytes:
    """One shard as the bytes of its ``.npz`` file (runs in a worker; the parent writes
    them atomically). The worker compresses: on one machine the compression runs on
    every worker's core instead of the parent's alone, and on a cluster less data
    travels."""
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **_shard_arrays(shard))  # type: ignore[arg-type]
    return buffer.getvalue()


def _shard_arrays(shard: _Shard) -> dict[str, np.ndarray]:
    """The arrays of one shard."""
    system = system_from_spec(shard.spec, seed=shard.seed)
    settings = DataSettings(**shard.settings)
    rng = rng_for(shard.seed, shard.dataset, shard.index)
    if shard.dataset == "D_F":
        arrays = random_input_trajectories(system, shard.count, settings, rng)
    elif shard.dataset == "D_c":
        arrays = expert_trajectories(system, shard.count, settings, rng)
    else:
        if shard.dataset == "D_h_test" and settings.test_uniform:
            settings = replace(settings, near_obstacle_fraction=0.0, near_input_fraction=0.0)
        arrays = labelled_samples(system, shard.count, settings, rng)
    return arrays


def _sizes(settings: DataSettings) -> dict[str, tuple[int, int]]:
    """(total, per shard) per data set."""
    s = settings.shard_size
    return {
        "D_F": (settings.n_random, s),
        "D_c": (settings.n_expert, max(1, s // 4) if settings.expert == "nmpc" else s),
        "D_h": (settings.n_labelled, 10 * s),
        "D_h_test": (settings.n_labelled_test, 10 * s),
    }


def _merge(dataset: str, paths: list[Path]) -> dict[str, np.ndarray]:
    parts = [load_dataset(p) for p in paths]
    out: dict[str, np.ndarray] = {}
    if dataset == "D_c":
        offset = 0
        trajs = []
        for part in parts:
            trajs.append(part["trajectory"] + offset)
            offset += len(part["starts"])
        out["trajectory"] = np.concatenate(trajs)
        for key in ("states", "inputs", "step", "starts", "reached"):
            out[key] = np.concatenate([p[key] for p in parts])
        return out
    for key in parts[0]:
        out[key] = np.concatenate([p[key] for p in parts])
    return out


def generate_data(
    run_dir: Path | str,
    system: Any,
    preset: Preset | str = "small",
    seed: int = 0,
    workers: int = 2,
    progress: bool = True,
    datasets: tuple[str, ...] = DATASETS,
    executor: Executor | ExecutorOptions | None = None,
) -> dict[str, Path]:
    """Generate D_F, D_c, D_h, D_h_test into ``run_dir/data`` (resumable, deterministic).

    Parameters
    ----------
    run_dir : path of the run folder
    system : a PositionGoalSystem (its name and obstacles are recorded)
    preset : Preset or name
    seed : int
    workers : int
        Used when ``executor`` is None: local worker processes (spawned); 1 runs in
        this process. The data are the same for every count.
    progress : bool
        Show one tqdm bar over the shards of every data set.
    datasets : tuple of str
        Which of ``DATASETS`` to make.
    executor : Executor, ExecutorOptions or None
        Where the shards run (``solvers.executors``); an Executor is left open. The
        data are the same on every executor. Each data set's metadata record how many
        shard attempts were rerun after a worker died (``retries``).

    Returns
    -------
    dict of data set name -> path of its ``.npz``.
    """
    preset = get_preset(preset)
    settings = preset.data
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ProblemError(f"workers must be an int >= 1, got {workers!r}")
    for dataset in datasets:
        if dataset not in DATASETS:
            raise ProblemError(f"unknown data set {dataset!r}; expected one of {DATASETS}")
    data_dir = Path(run_dir) / "data"
    spec = system_spec(system)
    out: dict[str, Path] = {}
    plans: dict[str, tuple[dict[str, Any], list[_Shard]]] = {}
    for dataset in datasets:
        total, per = _sizes(settings)[dataset]
        meta = {
            "dataset": dataset,
            "system": spec,
            "seed": int(seed),
            "size": int(total),
            "shard_size": int(per),
            "settings": settings.__dict__,
            "exploration": exploration_spec(system, settings) if dataset == "D_F" else None,
            "version": package_version(),
        }
        final = data_dir / f"{dataset}.npz"
        old = _read_json(final.with_suffix(".json"))
        if old is not None and _same(old, meta) and _npz_ok(final, old.get("arrays")):
            out[dataset] = final
            continue
        shard_dir = data_dir / "shards" / dataset
        shard_dir.mkdir(parents=True, exist_ok=True)
        shard_meta = shard_dir / "meta.json"
        old_shards = _read_json(shard_meta)
        if old_shards is not None and not _same(old_shards, meta):
            for stale in shard_dir.glob("shard_*.npz"):
                stale.unlink()
        atomic_write_json(shard_meta, meta)
        shards = [
            _Shard(
                dataset,
                i,
                min(per, total - i * per),
                str(shard_dir / f"shard_{i:05d}.npz"),
                spec,
                settings.__dict__,
                int(seed),
            )
            for i in range(math.ceil(total / per))
        ]
        plans[dataset] = (meta, shards)
    if not plans:
        return out
    start = time.perf_counter()
    retries = _run_shards(plans, workers, progress, executor)
    seconds = time.perf_counter() - start
    for dataset, (meta, shards) in plans.items():
        final = data_dir / f"{dataset}.npz"
        arrays = _merge(dataset, [Path(s.path) for s in shards])
        if dataset == "D_c" and not bool(np.all(arrays["reached"])):
            warnings.warn(
                f"D_c: the expert reached the goal on {int(arrays['reached'].sum())} of "
                f"{arrays['reached'].size} trajectories",
                DataWarning,
                stacklevel=2,
            )
        atomic_savez(final, **arrays)
        meta["generation_seconds"] = seconds
        meta["retries"] = retries.get(dataset, 0)
        meta["arrays"] = {k: list(v.shape) for k, v in arrays.items()}
        atomic_write_json(final.with_suffix(".json"), meta)
        out[dataset] = final
    return {d: out[d] for d in datasets}


_LABELLED_FIELDS = (
    "state_pad",
    "input_pad",
    "near_obstacle_fraction",
    "near_input_fraction",
    "near_width",
    "state_margin",
    "input_margin",
)
SETTINGS_OF = {
    "D_F": ("dt", "random_horizon", "random_input_bound", "random_feedback", "waypoint_period"),
    "D_c": (
        "dt",
        "expert_horizon",
        "expert_stop_at_goal",
        "expert_extra_steps",
        "expert",
        "expert_input_set",
        "nmpc_horizon",
        "nmpc_solver",
    ),
    "D_h": _LABELLED_FIELDS,
    "D_h_test": (*_LABELLED_FIELDS, "test_uniform"),
}
"""The DataSettings fields each data set depends on (besides its size and shard size):
a change elsewhere (e.g. more labelled samples) leaves the other data sets valid."""


def _relevant_settings(dataset: str, settings: dict[str, Any] | None) -> dict[str, Any]:
    """``settings`` restricted to ``SETTINGS_OF[dataset]``; a field missing from an older
    metadata file reads as its default."""
    defaults = DataSettings()
    given = settings or {}
    return {k: given.get(k, getattr(defaults, k)) for k in SETTINGS_OF[dataset]}


def _same(old: dict[str, Any], new: dict[str, Any]) -> bool:
    keys = ("dataset", "system", "seed", "size", "shard_size", "exploration")
    dataset = str(new["dataset"])

    def dump(value: Any) -> str:
        return json.dumps(value, sort_keys=True)

    return all(dump(old.get(k)) == dump(new.get(k)) for k in keys) and dump(
        _relevant_settings(dataset, old.get("settings"))
    ) == dump(_relevant_settings(dataset, new.get("settings")))


def _npz_ok(path: Path, shapes: dict[str, Any] | None = None) -> bool:
    """True when ``path`` (a shard or a merged data set) reads back in full and, when
    ``shapes`` (its metadata's ``arrays``) is given, holds exactly those arrays."""
    if not path.exists():
        return False
    try:
        arrays = load_dataset(path)
    except ProblemError:
        return False
    if shapes is None:
        return True
    try:
        want = {str(k): [int(n) for n in v] for k, v in dict(shapes).items()}
    except (TypeError, ValueError):
        return False
    return {k: list(v.shape) for k, v in arrays.items()} == want


def _run_shards(
    plans: dict[str, tuple[dict[str, Any], list[_Shard]]],
    workers: int,
    progress: bool,
    executor: Executor | ExecutorOptions | None,
) -> dict[str, int]:
    """Make and write every shard of ``plans`` not yet on disk, as one job; returns the
    reruns per data set."""
    every = [shard for _, shards in plans.values() for shard in shards]
    todo = [shard for shard in every if not _npz_ok(Path(shard.path))]
    retries: dict[str, int] = {}
    if not todo:
        return retries
    if executor is None and len(todo) == 1:
        workers = 1  # one shard: spawning a process would only add its start-up
    with use_executor(executor, workers) as runner:
        done = runner.map_unordered(
            _make_shard,
            todo,
            progress=progress,
            desc="datagen",
            unit="shard",
            total=len(every),
            initial=len(every) - len(todo),
        )
        for index, data in done:
            atomic_write_bytes(Path(todo[index].path), data)
        for index, count in runner.last_retries.items():
            retries[todo[index].dataset] = retries.get(todo[index].dataset, 0) + count
    return retries
