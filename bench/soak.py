"""Soak the filter: many steps in one process, resident memory sampled as it goes.

A filter that leaks (a growing cache, a back-end workspace made per call, a thread
left behind per solve) shows as resident memory (RSS) that keeps growing after the
first samples. For each back-end named, one ``ICBFFilter`` on the vehicle (analytic
barrier, tracking law, input-set and barrier guards) steps a closed loop on the
true plant (RK4); each episode of 400 steps starts from a seeded random state and
ends with ``reset()``. RSS is read from ``/proc/self/statm`` (else
``resource.getrusage``'s peak) every ``--every`` steps; the growth reported is the
last sample minus the one after the first ``--every`` steps (the warm-up, in which
imports, JIT-free caches and workspaces settle), in MiB and in bytes per step.

Usage: ``python bench/soak.py --steps 1000000 --every 50000 --solvers default osqp_direct
--out out/bench/soak.json`` (the JSON is written atomically by ``solvers.atomic_io``).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

import safefilter as sf
from solvers import available_solvers, default_solver
from solvers.atomic_io import atomic_write_json

EPISODE = 400
"""Steps per episode (20 s at Δt = 0.05 s)."""


def rss_bytes() -> int:
    """Resident memory of this process (bytes): ``/proc/self/statm``'s second field
    times the page size, else the peak from ``resource.getrusage`` (kB on Linux)."""
    try:
        with open("/proc/self/statm") as fh:
            pages = int(fh.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return int(peak) * (1 if sys.platform == "darwin" else 1024)


def soak(solver: str, steps: int, every: int, seed: int) -> dict[str, Any]:
    """``steps`` filter steps with back-end ``solver``; RSS every ``every`` steps."""
    vehicle = sf.Vehicle()
    filt = sf.ICBFFilter(
        vehicle.dynamics,
        vehicle.analytic_barrier(),
        vehicle.tracking_law(),
        dt=0.05,
        gamma=5.0,
        solver=solver,
        guards=[sf.InputSetGuard(vehicle.input_set), sf.BarrierGuard()],
    )
    rng = np.random.default_rng(seed)
    statuses: Counter[str] = Counter()
    samples: list[dict[str, float]] = []
    start = time.perf_counter()
    x = u = np.zeros(0)
    non_finite = 0
    for k in range(steps):
        if k % EPISODE == 0:
            filt.reset()
            x = vehicle.sample_initial_states(1, rng)[0]
            u = np.zeros(2)
        u, result = filt.step(x, u)
        statuses[str(result.status)] += 1
        non_finite += int(not np.all(np.isfinite(u)))
        x = sf.rk4_step(vehicle.dynamics, x, u, filt.dt)
        if (k + 1) % every == 0:
            samples.append(
                {
                    "step": k + 1,
                    "rss_mib": rss_bytes() / 2**20,
                    "seconds": time.perf_counter() - start,
                }
            )
    growth = samples[-1]["rss_mib"] - samples[0]["rss_mib"] if len(samples) > 1 else 0.0
    span = samples[-1]["step"] - samples[0]["step"] if len(samples) > 1 else 0
    return {
        "solver": solver,
        "steps": steps,
        "every": every,
        "samples": samples,
        "rss_growth_after_first_sample_mib": round(growth, 3),
        "rss_growth_bytes_per_step": round(growth * 2**20 / span, 4) if span else 0.0,
        "microseconds_per_step": round(1e6 * (time.perf_counter() - start) / steps, 2),
        "statuses": dict(statuses),
        "non_finite_inputs": non_finite,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=1_000_000, help="steps per back-end")
    parser.add_argument("--every", type=int, default=50_000, help="steps between RSS samples")
    parser.add_argument(
        "--solvers",
        nargs="+",
        default=["default", "osqp_direct"],
        help="back-ends to soak ('default' is solvers.default_solver())",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("out/bench/soak.json"))
    args = parser.parse_args(argv)
    if args.steps < 1 or args.every < 1:
        parser.error("--steps and --every must be >= 1")
    names = [default_solver() if s == "default" else s for s in args.solvers]
    missing = [s for s in names if s not in available_solvers()]
    if missing:
        parser.error(f"not installed here: {missing}; installed: {available_solvers()}")
    runs = [soak(name, args.steps, args.every, args.seed) for name in names]
    report = {
        "command": (
            f"python bench/soak.py --steps {args.steps} --every {args.every} "
            f"--solvers {' '.join(args.solvers)} --seed {args.seed} --out {args.out}"
        ),
        "runs": runs,
    }
    atomic_write_json(args.out, report)
    for run in runs:
        keys = ("solver", "steps", "rss_growth_after_first_sample_mib", "microseconds_per_step")
        print(json.dumps({k: run[k] for k in keys}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
