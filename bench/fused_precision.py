"""The compiled learned step (learning.fused_filter) in float64 and float32 against the
numpy step, side by side: how far each moves the next input, and how long a step takes.

    python bench/fused_precision.py runs/vehicle-paper [--points 2000] [--seed 0]

States: the system's own initial-state sampler plus N(0, 0.05²) noise; inputs uniform in
the input set's bounding box, scaled by 0.6. For each point the closed-form learned filter
(``learned-cf``'s guards) steps once in numpy, compiled float64 and compiled float32; the
table gives the largest |Δu_next| against numpy, the steps whose guard decision differs,
and the mean time per step of each (one process, interleaved, after a warm-up pass).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from learning.fused_filter import fuse, fused_available
from safefilter.experiments.methods import build


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path, help="trained run folder (runs/SYSTEM-PRESET)")
    ap.add_argument("--points", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if not fused_available():
        raise SystemExit("the compiled step is not built: reinstall with a C compiler")
    system_name = args.run.name.split("-")[0]
    system, ref = build(
        "learned-cf-numpy",
        system_name=system_name,
        obstacles=None,
        seed=0,
        run_dir=str(args.run),
        dt=0.1,
    )
    steps = {"numpy": ref.step, "float64": fuse(ref).step, "float32": fuse(ref, "float32").step}
    rng = np.random.default_rng(args.seed)
    x0 = system.sample_initial_states(args.points, rng)
    xs = x0 + 0.05 * rng.standard_normal(x0.shape)
    radius = float(system.input_set.radius)
    us = np.asarray(system.input_set.center) + 0.6 * radius * rng.uniform(
        -1.0, 1.0, (args.points, system.input_dim)
    )
    for step in steps.values():  # warm-up
        step(xs[0], us[0])
    times = {k: 0.0 for k in steps}
    worst = {k: 0.0 for k in steps if k != "numpy"}
    flips = {k: 0 for k in worst}
    for x, u in zip(xs, us):
        out = {}
        for name, step in steps.items():
            t0 = time.perf_counter()
            out[name] = step(x, u)
            times[name] += time.perf_counter() - t0
        base, base_res = out["numpy"]
        for name in worst:
            u_next, res = out[name]
            worst[name] = max(worst[name], float(np.max(np.abs(u_next - base))))
            flips[name] += res.guarded != base_res.guarded
    print(f"{args.run}: {args.points} points, input radius {radius}")
    print("| step | max abs du_next vs numpy | guard decisions differing | mean step (us) |")
    print("|---|---:|---:|---:|")
    for name in steps:
        dev = "-" if name == "numpy" else f"{worst[name]:.2e}"
        flip = "-" if name == "numpy" else str(flips[name])
        print(f"| {name} | {dev} | {flip} | {times[name] / args.points * 1e6:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
