"""Tasks per second of each job that fans out, on 1 and 2 workers, local and Ray.

Four kinds of task, each run on ``local`` (spawned processes) and ``ray`` with 1 and
2 workers, side by side in one run:

- **empty**: a task that returns its spec: what the executor itself costs per task;
- **datagen shards**: ``learning.data.generate_data`` of the vehicle with the ``small``
  preset's settings: ``--shards`` shards each of D_F (30 ten-second random-input
  trajectories a shard) and D_h (300 labelled samples a shard), and
  ``--expert-shards`` shards of D_c (7 NMPC expert trajectories a shard, the part of
  a real datagen that takes the time), as one job with its merge;
- **benchmark starts**: ``safefilter.experiments.harness.run_methods``, the ``oracle``
  method from ``--starts`` seeded starts (T = ``--horizon`` s);
- **verification chunks**: ``verification.sweep.check_points`` on one chunk of
  ``--chunk`` uniform points (default the verifier's own chunk size, 65,536) of an
  analytic barrier (h = 1 − ‖x‖² − ‖u‖², ẋ = u,
  u̇ = −u) per task.

The executors take turns (local ×1, ray ×1, local ×2, ray ×2, ``--rounds`` times) and
each figure is the best of its rounds, so a load that drifts during the run (the
machine is shared) does not favour one column. Each executor is started and warmed
(one empty task per worker), and each job runs twice on it and is timed the second
time (when every worker has imported its code), so the figures are steady-state
rates; the start-up is reported apart. Ray runs on a private local instance with 2
CPUs (``ray.init(address="local")``), or on the cluster at ``--address``. Every
figure comes from the same run, on the same loaded machine.

Usage: ``python bench/scale_out.py [--address ADDR] [--shards 16] [--starts 16]
[--expert-shards 4] [--horizon 10] [--chunk 65536] [--chunks 16] [--empty 200] [--rounds 2]
[--out out/bench/scale_out.json]``
Needs Ray (``pip install 'safefilter[distributed]'``); prints a Markdown table.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from solvers.atomic_io import atomic_write_json
from solvers.executors import Executor, ExecutorOptions, make_executor
from verification.settings import SamplingSettings


def empty(spec: int) -> int:
    return spec


def _h(x: Any, u: Any) -> Any:
    return 1.0 - (x * x).sum(-1) - (u * u).sum(-1)


def _F(x: Any, u: Any) -> Any:
    return u.clone()


def _phi(x: Any, u: Any) -> Any:
    return -u


def verification_chunk(spec: tuple[int, int]) -> int:
    """``check_points`` on ``count`` uniform points of chunk ``index``; violations found."""
    import torch

    from verification.samplers import ProductBox, UniformSampler
    from verification.settings import ReportSettings, SamplingSettings, VerifySettings
    from verification.sweep import check_points

    index, count = spec
    box = ProductBox(([-1.0, -1.0], [1.0, 1.0]), ([-1.0, -1.0], [1.0, 1.0]))
    settings = VerifySettings(
        sampling=SamplingSettings(samples=count, method="uniform", chunk_size=count),
        report=ReportSettings(qp_crosscheck=0, figures=False),
        progress=False,
    )
    sweep = check_points(
        _h, _F, _phi, UniformSampler(box, count, seed=index), settings, None, torch.float64
    )
    return int(sum(acc.count for acc in sweep.accumulators.values()))


def _rate(executor: Executor, kind: str, args: argparse.Namespace) -> tuple[int, float]:
    """(tasks, seconds) of one job of ``kind`` on ``executor``."""
    t0 = time.perf_counter()
    if kind == "empty":
        tasks = sum(1 for _ in executor.map_unordered(empty, range(args.empty)))
        return tasks, time.perf_counter() - t0
    if kind == "verification chunks":
        specs = [(i, args.chunk) for i in range(args.chunks)]
        tasks = sum(1 for _ in executor.map_unordered(verification_chunk, specs))
        return tasks, time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        before = executor.tasks
        t0 = time.perf_counter()
        if kind == "datagen shards":
            from learning.data import generate_data
            from learning.presets import get_preset
            from safefilter import Vehicle

            small = get_preset("small")
            per = small.data.shard_size  # D_F: per trajectories a shard, D_h: 10 per samples
            data = {
                "n_random": per * args.shards,
                "n_labelled": 10 * per * args.shards,
                "n_expert": max(1, per // 4) * args.expert_shards,  # NMPC: per // 4 a shard
            }
            preset = small.replace(name="bench", data=data)
            datasets = ("D_F", "D_h") + (("D_c",) if args.expert_shards else ())
            generate_data(
                tmp, Vehicle(), preset, progress=False, datasets=datasets, executor=executor
            )
        else:
            from safefilter.experiments.harness import run_methods
            from safefilter.systems.registry import make_system

            system = make_system("vehicle")
            starts = system.sample_initial_states(args.starts, np.random.default_rng([0, 0xBE7C]))
            run_methods(
                _builder, ["oracle"], starts, Path(tmp), horizon=args.horizon, progress=False,
                executor=executor,
            )  # fmt: skip
        return executor.tasks - before, time.perf_counter() - t0


def _builder(method: str) -> Any:
    from safefilter.experiments.methods import build

    return build(method, system_name="vehicle", obstacles=None, seed=0, run_dir=None, dt=0.1)


KINDS = ("empty", "datagen shards", "benchmark starts", "verification chunks")


def main(argv: list[str] | None = None) -> int:
    """Run every kind of task on every executor; print and write the table."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--address", default=None, help="Ray cluster (default: a private one)")
    ap.add_argument("--shards", type=int, default=16, help="shards of D_F and of D_h each")
    ap.add_argument(
        "--expert-shards", type=int, default=4,
        help="shards of D_c (the NMPC expert's trajectories, the slow part of datagen)",
    )  # fmt: skip
    ap.add_argument("--starts", type=int, default=16, help="benchmark starts")
    ap.add_argument("--horizon", type=float, default=10.0, help="benchmark T (s)")
    ap.add_argument(
        "--chunk", type=int, default=SamplingSettings().chunk_size,
        help="points per verification chunk (default: the verifier's chunk size)",
    )  # fmt: skip
    ap.add_argument("--chunks", type=int, default=16, help="verification chunks")
    ap.add_argument("--empty", type=int, default=200, help="empty tasks")
    ap.add_argument("--rounds", type=int, default=2, help="interleaved rounds (best kept)")
    ap.add_argument(
        "--threads", type=int, default=1,
        help="torch/BLAS threads of every worker (0: cores ÷ workers)",
    )  # fmt: skip
    ap.add_argument("--out", type=Path, default=Path("out/bench/scale_out.json"))
    args = ap.parse_args(argv)
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    import ray

    t0 = time.perf_counter()
    if args.address is None:
        ray.init(
            address="local", num_cpus=2, include_dashboard=False, logging_level=logging.WARNING
        )
    else:
        ray.init(address=args.address, logging_level=logging.WARNING)
    ray_start = time.perf_counter() - t0
    rows: list[dict[str, Any]] = []
    try:
        for round_ in range(args.rounds):  # interleaved, so drifting load hits every column
            for workers in (1, 2):
                for kind_name in ("local", "ray"):
                    address = args.address if kind_name == "ray" else None
                    options = ExecutorOptions(
                        kind=kind_name,
                        workers=workers,
                        address=address,
                        threads_per_worker=args.threads or None,
                    )
                    with make_executor(options) as executor:
                        t0 = time.perf_counter()
                        list(executor.map_unordered(empty, range(workers)))  # start and warm
                        start = time.perf_counter() - t0
                        for kind in KINDS:
                            _rate(executor, kind, args)  # every worker has imported the code
                            tasks, seconds = _rate(executor, kind, args)
                            rows.append(
                                {
                                    "round": round_,
                                    "executor": kind_name,
                                    "workers": workers,
                                    "threads_per_worker": executor.threads,
                                    "task": kind,
                                    "tasks": tasks,
                                    "seconds": seconds,
                                    "tasks_per_s": tasks / seconds,
                                    "start_s": start,
                                    "retries": executor.retries,
                                }
                            )
                            rate = tasks / seconds
                            print(f"{kind_name} ×{workers} {kind}: {rate:.2f}/s", file=sys.stderr)
    finally:
        ray.shutdown()
    columns = [(e, w) for e in ("local", "ray") for w in (1, 2)]

    def best(kind: str, executor: str, workers: int, key: str = "tasks_per_s") -> float:
        values = [
            r[key]
            for r in rows
            if (r["task"], r["executor"], r["workers"]) == (kind, executor, workers)
        ]
        return max(values) if key == "tasks_per_s" else min(values)

    threads = {
        (r["executor"], r["workers"]): r["threads_per_worker"] for r in rows if r["round"] == 0
    }
    lines = [
        f"Ray instance start: {ray_start:.1f} s "
        f"({'private, 2 CPUs' if args.address is None else args.address}); best of "
        f"{args.rounds} interleaved rounds",
        "",
        "| task | " + " | ".join(f"{e} ×{w} ({threads[e, w]} thr)" for e, w in columns) + " |",
        "|---|" + "---:|" * len(columns),
    ]
    for kind in KINDS:
        if kind == "empty":
            values = [f"{1e3 / best(kind, e, w):.2f} ms/task" for e, w in columns]
        else:
            values = [f"{best(kind, e, w):.2f}/s" for e, w in columns]
        lines.append(f"| {kind} | " + " | ".join(values) + " |")
    for kind in KINDS[1:]:
        scale = best(kind, "ray", 2) / best(kind, "ray", 1)
        share = best(kind, "ray", 2) / best(kind, "local", 2)
        lines.append(
            f"{kind}: ray ×2 / ray ×1 = {scale:.2f}, ray ×2 / local ×2 = {share:.2f}, "
            f"local ×2 / local ×1 = {best(kind, 'local', 2) / best(kind, 'local', 1):.2f}"
        )
    lines += [
        "",
        "Executor start and warm-up (s): "
        + ", ".join(f"{e} ×{w} {best('empty', e, w, 'start_s'):.2f}" for e, w in columns),
    ]
    print("\n".join(lines))
    atomic_write_json(args.out, {"command": sys.argv, "ray_start_s": ray_start, "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
