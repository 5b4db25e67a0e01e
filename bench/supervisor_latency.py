"""Per-call latency of the supervised learned filter, with its rollout search in one call
or spread over several (``EscapeRule(rollouts_per_call=...)``).

The supervisor's default runs every escape candidate's rollout in the call that
detects a stall: a latency spike. ``rollouts_per_call = k`` runs k per call and starts
the escape when the search ends, which bounds the spike and delays the escape. For
each setting, from the vehicle benchmark's seeded starts (``default_rng([seed,
0xBE7C])``) on the true plant, this prints success and the distribution of per-call
controller times (mean, 99th percentile, max, calls over one 0.1 s control period),
all settings in one run.

Usage: ``python bench/supervisor_latency.py RUN [--starts 100] [--seed 0] [--out DIR]``
(RUN: a vehicle run folder such as ``runs/vehicle-paper``). Writes
``supervisor_latency.md`` and ``supervisor_latency.json`` to DIR (atomically).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

import learning
import safefilter as sf
from safefilter.navigation.supervisor import EscapeRule
from solvers.atomic_io import atomic_write_bytes, atomic_write_json

SETTINGS: tuple[int | None, ...] = (None, 2, 1)
"""``rollouts_per_call`` values compared (None: the whole search in one call)."""


def measure(run: Any, starts: np.ndarray, per_call: int | None) -> dict:
    """Success and per-call controller times (s) of the supervised learned filter."""
    sup = learning.supervised_filter_from_run(run, escape=EscapeRule(rollouts_per_call=per_call))
    system = run.system
    times: list[np.ndarray] = []
    success = 0
    sup(starts[0], np.zeros(system.input_dim))  # warm-up: the filter's one-time binding
    for x0 in tqdm(starts, desc=f"rollouts_per_call={per_call}", leave=False):
        sup.reset()
        traj = sf.simulate(system, sup, x0, horizon=10.0, dt=run.dt)
        success += bool(sf.trajectory_metrics(system, traj).success)
        times.append(np.asarray(traj.controller_times, dtype=float))
    t = np.concatenate(times)
    return {
        "rollouts_per_call": per_call,
        "success": success,
        "starts": len(starts),
        "calls": int(t.size),
        "mean_ms": float(t.mean() * 1e3),
        "p99_ms": float(np.percentile(t, 99) * 1e3),
        "max_ms": float(t.max() * 1e3),
        "over_period": int((t > run.dt).sum()),
    }


def to_markdown(rows: list[dict], command: str) -> str:
    lines = [
        f"Command: `{command}`",
        "",
        "| rollouts per call | success | calls | mean (ms) | 99th pct (ms) | max (ms) "
        "| calls over 0.1 s |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        k = "all (default)" if r["rollouts_per_call"] is None else str(r["rollouts_per_call"])
        lines.append(
            f"| {k} | {r['success']}/{r['starts']} | {r['calls']} | {r['mean_ms']:.2f} "
            f"| {r['p99_ms']:.1f} | {r['max_ms']:.0f} | {r['over_period']} |"
        )
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--starts", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("out/supervisor_latency"))
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    run = learning.load_run(args.run)
    starts = run.system.sample_initial_states(
        args.starts, np.random.default_rng([args.seed, 0xBE7C])
    )
    rows = [measure(run, starts, k) for k in SETTINGS]
    command = (
        f"python bench/supervisor_latency.py {args.run} --starts {args.starts} --seed {args.seed}"
    )
    md = to_markdown(rows, command)
    atomic_write_bytes(args.out / "supervisor_latency.md", md.encode())
    atomic_write_json(args.out / "supervisor_latency.json", rows)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
