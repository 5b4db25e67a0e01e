"""Does the integral law's feed-forward ∂π_θ/∂x·F make π_θ diverge? Outcome classes of
the filter with ``TrackingLaw`` (φ = ∂π/∂x·F − K(u − π), the default of docs/design.md §1) against
``SimpleTrackingLaw`` (φ = −K(u − π)), from the benchmark's starts.

For a trained run folder, both laws drive (a) the oracle's filter (true model,
analytic barrier) and (b) the learned filter (F_θ, h_θ, closed form), each around
the run's π_θ, with the input-set and barrier guards, from the 100 starts of
``safefilter benchmark`` (``default_rng([0, 0xBE7C])``). Prints and writes
``OUT/<system>.json`` (atomically).

Usage: ``python bench/phi_law.py runs/quadrotor_pendulum-paper --out out/phi_law``
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from learning.checkpoints import load_run
from learning.learned_filter import numpy_adapters
from safefilter.experiments.outcomes import classify_outcome, count_outcomes
from safefilter.filter import ICBFFilter
from safefilter.guards import BarrierGuard, InputSetGuard
from safefilter.integral_law import SimpleTrackingLaw, TrackingLaw
from safefilter.simulation import simulate
from solvers.atomic_io import atomic_write_json


def outcomes(run_dir: Path, starts: int = 100) -> dict[str, Any]:
    """Outcome counts per (filter, law); see the module docstring."""
    run = load_run(run_dir)
    system = run.system
    x0s = system.sample_initial_states(starts, np.random.default_rng([0, 0xBE7C]))
    dyn, pi, barrier = numpy_adapters(run.dynamics, run.policy, run.barrier)
    filters = {
        "oracle-pi": (system.dynamics, system.analytic_barrier(), 5.0, "qp"),
        "learned-cf": (dyn, barrier, run.gamma, "closed_form"),
    }
    laws = {
        "TrackingLaw": lambda f: TrackingLaw(pi, f, run.gain),
        "SimpleTrackingLaw": lambda f: SimpleTrackingLaw(pi, run.gain),
    }
    result: dict[str, Any] = {}
    for fname, (f, h, gamma, mode) in filters.items():
        for lname, make_law in laws.items():
            classes = []
            for x0 in x0s:
                filt = ICBFFilter(
                    f,
                    h,
                    make_law(f),
                    dt=run.dt,
                    gamma=gamma,
                    mode=mode,
                    guards=[InputSetGuard(system.input_set), BarrierGuard()],
                )
                with np.errstate(all="ignore"):
                    traj = simulate(system, filt.step, x0, horizon=10.0, dt=run.dt)
                reached = traj.reached_step is not None
                classes.append(
                    classify_outcome(system, system.position(traj.states), reached, run.dt)
                )
            result[f"{fname}, {lname}"] = count_outcomes(classes)
            print(fname, lname, result[f"{fname}, {lname}"], flush=True)
    return result


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", type=Path)
    p.add_argument("--starts", type=int, default=100)
    p.add_argument("--out", type=Path, default=Path("out/phi_law"))
    opts = p.parse_args()
    result = outcomes(opts.run, opts.starts)
    name = load_run(opts.run).system.name
    opts.out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(opts.out / f"{name}.json", {"run": str(opts.run), "outcomes": result})
    print(json.dumps({"written": str(opts.out / f"{name}.json")}))


if __name__ == "__main__":
    main()
