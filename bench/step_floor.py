"""Where a learned filter step's time goes, against the step budget of a 20× NMPC target.

Rolls the learned closed-form filter (``learning.filter_from_run``: neural h_θ,
F_θ, π_θ in numpy, with the guards) out from the vehicle benchmark's starts on the
true plant, then, on the recorded (x, u) sequence and in one process:

- times whole filter steps (µs per step);
- counts the network passes each step makes (values and value-and-Jacobian passes
  per network) and times each kind of pass alone on the same inputs, so
  ``network floor = Σ count × time`` is what one step costs in network arithmetic
  even with no other Python;
- with ``--benchmark DIR`` (a ``safefilter benchmark vehicle`` output), reads NMPC's
  controller time per trajectory and the learned closed form's mean steps per
  trajectory from its records and prints the per-step budget that a 20× faster
  controller time per trajectory would need: ``t_NMPC / (20 · steps)``.

Usage: ``python bench/step_floor.py RUN [--benchmark DIR] [--starts 20] [--repeats 5]``
(RUN: a vehicle run folder such as ``runs/vehicle-paper``). Prints a Markdown table.
Machines are shared and noisy: the shares and ratios are measured in one run.
"""

from __future__ import annotations

import argparse
import json
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

import learning
import learning.fast_inference as fi
import safefilter as sf


def _trajectory_inputs(filt: Any, system: Any, starts: np.ndarray) -> list[tuple]:
    """(x, u) at every step of the filter's closed loop from each start (true plant)."""
    pairs = []
    for x0 in starts:
        traj = sf.simulate(system, filt.step, x0, horizon=10.0, dt=0.1)
        # the filter is called with the state and the input that is applied now
        held = np.vstack([np.zeros((1, system.input_dim)), traj.inputs[:-1]])
        pairs += [(x, u) for x, u in zip(traj.states[:-1], held)]
    return pairs


def _time_steps(filt: Any, pairs: list[tuple], repeats: int) -> float:
    """Mean seconds per filter step over ``pairs`` (best of ``repeats`` sweeps)."""
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for x, u in pairs:
            filt.step(x, u)
        best = min(best, (time.perf_counter() - t0) / len(pairs))
    return best


def _count_passes(filt: Any, pairs: list[tuple]) -> tuple[Counter, dict]:
    """Passes per step by (network, kind), and one raw feature vector per network."""
    counts: Counter = Counter()
    inputs: dict = {}
    original = fi._MLP._forward

    def counted(self: Any, r: np.ndarray, derivs: Any) -> np.ndarray:
        key = (id(self), "value + Jacobian" if derivs is not None else "value")
        counts[key] += 1
        inputs.setdefault(id(self), (self, r.copy()))
        return original(self, r, derivs)

    fi._MLP._forward = counted  # type: ignore[method-assign]
    try:
        for x, u in pairs:
            filt.step(x, u)
    finally:
        fi._MLP._forward = original  # type: ignore[method-assign]
    per_step = Counter({k: v / len(pairs) for k, v in counts.items()})
    return per_step, inputs


def _time_pass(mlp: Any, r: np.ndarray, kind: str, calls: int = 5000) -> float:
    fn = mlp.value if kind == "value" else mlp.value_and_jacobian
    for _ in range(100):
        fn(r)
    t0 = time.perf_counter()
    for _ in range(calls):
        fn(r)
    return (time.perf_counter() - t0) / calls


def _budget(benchmark: Path) -> tuple[float, float]:
    """(NMPC's mean controller time per trajectory (s), learned-cf's mean steps)."""

    def records(method: str) -> list[dict]:
        files = sorted((benchmark / method).glob("start_*.json"))
        if not files:
            raise SystemExit(f"{benchmark / method}: no records")
        return [json.loads(f.read_text()) for f in files]

    t_nmpc = float(np.mean([r["controller_time"] for r in records("nmpc")]))
    steps = float(np.mean([r["steps"] for r in records("learned-cf")]))
    return t_nmpc, steps


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--benchmark", type=Path, default=None)
    ap.add_argument("--starts", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    run = learning.load_run(args.run)
    filt = learning.filter_from_run(run)
    system = run.system
    starts = system.sample_initial_states(args.starts, np.random.default_rng([0, 0xBE7C]))
    pairs = _trajectory_inputs(filt, system, starts)
    step = _time_steps(filt, pairs, args.repeats)
    per_step, inputs = _count_passes(filt, pairs)
    names = {
        id(filt.dynamics.mlp): "F_θ",
        id(filt.barrier.mlp): "h_θ",
        id(filt.law.policy.mlp): "π_θ",
    }
    rows, floor = [], 0.0
    for (key, kind), count in sorted(per_step.items(), key=lambda kv: names.get(kv[0][0], "")):
        mlp, r = inputs[key]
        t = _time_pass(mlp, r, kind)
        floor += count * t
        rows.append(f"| {names.get(key, '?')} {kind} | {count:.2f} | {t * 1e6:.1f} |")
    print(f"{len(pairs)} steps from {args.starts} benchmark starts ({args.run})\n")
    print("| network pass | per step | µs per pass |\n|---|---|---|")
    print("\n".join(rows))
    print(
        f"\nfilter step: {step * 1e6:.0f} µs; network passes alone: {floor * 1e6:.0f} µs "
        f"({floor / step:.0%} of the step)"
    )
    if args.benchmark is not None:
        t_nmpc, steps = _budget(args.benchmark)
        budget = t_nmpc / (20.0 * steps)
        print(
            f"20× below NMPC's {t_nmpc * 1e3:.1f} ms per trajectory at the learned filter's "
            f"{steps:.1f} steps per trajectory ({args.benchmark}): {budget * 1e6:.0f} µs per "
            f"step, {budget / floor:.2f}× the network floor"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
