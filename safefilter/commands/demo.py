"""``safefilter demo``: the analytic vehicle filter from seeded starts, then (when the
learning extra is installed) the learned pipeline on the ``small`` preset.

Prints a metrics table and writes ``trajectories.png`` and ``metrics.json`` to
the output folder it names.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

from solvers import DEFAULT_SOLVER
from solvers.atomic_io import atomic_write_json

from ..cli import (
    add_out_option,
    add_progress_option,
    add_seed_option,
    add_workers_option,
    command_parser,
)
from ..experiments.figures import plot_trajectories
from ..filter import ICBFFilter
from ..integral_law import TrackingLaw
from ..simulation import simulate, trajectory_metrics
from ..systems import Vehicle, VehicleGoToGoal

__all__ = ["main", "build_parser", "run_analytic_demo", "format_table"]


def run_analytic_demo(
    starts: int = 20, seed: int = 0, mode: str = "qp", solver: str | None = None
) -> tuple[Vehicle, list, list]:
    """Vehicle + analytic ICBF (true model, α = γ₀ = 5) from ``starts`` seeded starts."""
    vehicle = Vehicle()
    barrier = vehicle.analytic_barrier(alpha=5.0)
    law = TrackingLaw(VehicleGoToGoal(), vehicle.dynamics, gain=10.0)
    filt = ICBFFilter(vehicle.dynamics, barrier, law, dt=0.1, gamma=5.0, mode=mode, solver=solver)
    x0s = vehicle.sample_initial_states(starts, np.random.default_rng(seed))
    trajs = [simulate(vehicle, filt.step, x0, horizon=10.0, dt=0.1) for x0 in x0s]
    metrics = [trajectory_metrics(vehicle, t) for t in trajs]
    return vehicle, trajs, metrics


def format_table(rows: list[dict[str, Any]]) -> str:
    """A fixed-width text table of summary rows."""
    cols = list(rows[0])
    width = {c: max(len(c), *(len(str(r[c])) for r in rows)) for c in cols}
    line = "  ".join(c.ljust(width[c]) for c in cols)
    out = [line, "  ".join("-" * width[c] for c in cols)]
    out += ["  ".join(str(r[c]).ljust(width[c]) for c in cols) for r in rows]
    return "\n".join(out)


def summarize(name: str, metrics: list) -> dict[str, Any]:
    """Aggregate per-trajectory metrics into one table row."""
    n = len(metrics)
    ctrl = np.array([m.controller_time for m in metrics])
    return {
        "method": name,
        "success": f"{sum(m.success for m in metrics)}/{n}",
        "collisions": sum(m.collisions for m in metrics),
        "input_violations": sum(m.input_violations for m in metrics),
        "min_clearance_m": f"{min(m.min_clearance for m in metrics):.4f}",
        "mean_cost": f"{np.mean([m.cost for m in metrics]):.2f}",
        "ctrl_ms_per_traj": f"{1e3 * ctrl.mean():.2f} ± {1e3 * ctrl.std():.2f}",
        "fallbacks": sum(m.fallbacks for m in metrics),
    }


def build_parser() -> argparse.ArgumentParser:
    """The command's argument parser."""
    ap = command_parser("demo", __doc__)
    add_out_option(ap, Path("out/demo"), "output folder")
    ap.add_argument("--starts", type=int, default=20, help="seeded initial states")
    add_seed_option(ap)
    ap.add_argument(
        "--solver",
        default=None,
        help=f"QP back-end (default: solvers.default_solver(), {DEFAULT_SOLVER} where installed)",
    )
    ap.add_argument(
        "--analytic-only",
        action="store_true",
        help="skip the learned pipeline even when torch and casadi are installed",
    )
    add_workers_option(ap, "the learned pipeline's data generation")
    add_progress_option(ap)
    return ap


def main(argv: list[str] | None = None) -> int:
    """Run the demo; see ``safefilter demo --help``."""
    args = build_parser().parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rows = []
    record: dict[str, Any] = {
        "command": "safefilter demo",
        "starts": args.starts,
        "seed": args.seed,
    }
    for mode in ("qp", "closed_form"):
        vehicle, trajs, metrics = run_analytic_demo(args.starts, args.seed, mode, args.solver)
        name = f"analytic ICBF ({mode})"
        rows.append(summarize(name, metrics))
        record[name] = [m.as_dict() for m in metrics]
        if mode == "qp":
            png = plot_trajectories(
                vehicle,
                trajs,
                args.out / "trajectories.png",
                success=[m.success for m in metrics],
                title=f"Vehicle, analytic ICBF filter (QP), {args.starts} seeded starts",
            )
    print("Vehicle among 2 obstacles, true model and analytic ICBF (docs/design.md §4):")
    print(format_table(rows))
    print("Failures to reach the goal are deadlocks in front of an obstacle (docs/design.md §4);")
    print("collisions and input-set violations must be 0.")
    if not args.analytic_only:
        try:
            from learning.pipeline import run_pipeline
        except ImportError as exc:
            print(f"\nlearned pipeline skipped ({exc}); install the 'learning' extra for it")
        else:
            print("\nLearned pipeline (small preset): data, training, closed loop, figures")
            record["learned"] = run_pipeline(
                system="vehicle",
                preset="small",
                out=args.out / "vehicle-small",
                seed=args.seed,
                workers=args.workers,
                progress=not args.no_progress,
            )
    atomic_write_json(args.out / "metrics.json", record, sort_keys=False, default=str)
    print(f"\nwrote {png} and {args.out / 'metrics.json'} ({time.perf_counter() - t0:.1f} s)")
    return 0
