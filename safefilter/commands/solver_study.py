"""``safefilter solvers``: the QP solver comparison study.

    safefilter solvers [--set {harvested,hard,all}] [--solvers NAME ...]
                       [--repeats R] [--out DIR] [--instances N]
                       [--executor {serial,local,ray}] [--address ADDR] [--workers N]

Harvests the filter QPs of seeded closed loops (``safefilter.experiments.harvest``; stored
as ``DIR/instances/harvested.npz`` and reused when present), builds the hard
set (``solvers.study.hard``), runs every installed back-end configuration on
every instance (``solvers.study.runner``; results under ``DIR/results``, so a
rerun resumes) and writes ``DIR/report.md``, the CSV tables and the figures.
The (configuration, set) pairs run one after another in this process by default;
``--executor local|ray`` runs them as parallel tasks, whose timings then share the
machine with each other (the outcomes and errors are the same).
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

from solvers.exceptions import SafeFilterError
from solvers.study import (
    InstanceSet,
    default_configs,
    hard_instances,
    load_instances,
    run_study,
    save_instances,
    write_report,
)
from solvers.study.report import summarize

from ..cli import (
    add_executor_options,
    add_out_option,
    add_progress_option,
    add_seed_option,
    command_parser,
    executor_options,
)
from ..experiments.harvest import harvest

__all__ = ["main", "build_parser"]

SETS = ("harvested", "hard", "all")


def build_parser() -> argparse.ArgumentParser:
    """The command's argument parser."""
    parser = command_parser(
        "solvers", "Run every installed QP back-end on harvested and hard filter QPs."
    )
    parser.add_argument("--set", choices=SETS, default="harvested", help="instance set to run")
    parser.add_argument(
        "--solvers",
        nargs="+",
        default=None,
        help="configurations or back-ends to run (default: every installed one)",
    )
    parser.add_argument("--repeats", type=int, default=3, help="passes per configuration")
    add_out_option(parser, Path("out/study"), "output folder")
    parser.add_argument(
        "--instances", type=int, default=None, help="use only the first N instances of each set"
    )
    add_seed_option(parser, "seed of the harvest and hard set")
    parser.add_argument("--hard-per-class", type=int, default=100, help="hard instances per class")
    parser.add_argument(
        "--vehicle-starts", type=int, default=16, help="vehicle closed loops to harvest"
    )
    parser.add_argument(
        "--double-integrator-starts",
        type=int,
        default=10,
        help="double-integrator closed loops to harvest",
    )
    parser.add_argument(
        "--quadrotor-starts",
        type=int,
        default=4,
        help="quadrotor-pendulum closed loops to harvest (skipped if the system is absent)",
    )
    parser.add_argument("--no-resume", action="store_true", help="ignore stored results")
    add_executor_options(parser, "the solver configurations", default="serial")
    add_progress_option(parser)
    return parser


def _harvested(args: argparse.Namespace) -> InstanceSet:
    path = args.out / "instances" / "harvested.npz"
    want = {
        "seed": args.seed,
        "vehicle": args.vehicle_starts,
        "double_integrator": args.double_integrator_starts,
        "quadrotor_pendulum": args.quadrotor_starts,
    }
    if path.exists():
        iset = load_instances(path)
        starts = iset.meta.get("starts", {})
        have = {
            "seed": iset.meta.get("seed"),
            "vehicle": starts.get("vehicle"),
            "double_integrator": starts.get("double_integrator"),
            "quadrotor_pendulum": starts.get("quadrotor_pendulum"),
        }
        if have == want:
            print(f"loaded {len(iset)} harvested instances from {path}")
            return iset
    t0 = time.perf_counter()
    iset = harvest(
        vehicle_starts=args.vehicle_starts,
        double_integrator_starts=args.double_integrator_starts,
        quadrotor_starts=args.quadrotor_starts,
        seed=args.seed,
    )
    save_instances(iset, path)
    print(
        f"harvested {len(iset)} instances {iset.counts()} in {time.perf_counter() - t0:.1f} s "
        f"-> {path}"
    )
    for note in iset.meta.get("notes", []):
        print(f"note: {note}")
    return iset


def _hard(args: argparse.Namespace) -> InstanceSet:
    iset = hard_instances(per_class=args.hard_per_class, seed=args.seed)
    save_instances(iset, args.out / "instances" / "hard.npz")
    return iset


def main(argv: list[str]) -> int:
    """Run the study; 0 on success, 2 on bad arguments or input."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error(f"--repeats must be >= 1, got {args.repeats}")
    if args.instances is not None and args.instances < 1:
        parser.error(f"--instances must be >= 1, got {args.instances}")
    command = "safefilter solvers " + " ".join(shlex.quote(a) for a in argv)
    try:
        configs = default_configs(args.solvers)
        sets = []
        if args.set in ("harvested", "all"):
            sets.append(_harvested(args))
        if args.set in ("hard", "all"):
            sets.append(_hard(args))
        if args.instances is not None:
            sets = [s.head(args.instances) for s in sets]
        result = run_study(
            sets,
            configs,
            out=args.out,
            repeats=args.repeats,
            progress=not args.no_progress,
            resume=not args.no_resume,
            executor=None if args.executor == "serial" else executor_options(args),
        )
        paths = write_report(result, args.out, command=command)
    except SafeFilterError as exc:
        print(f"safefilter solvers: {exc}", file=sys.stderr)
        return 2
    for iset in sets:
        print(f"\n{iset.name}: {len(iset)} instances {iset.counts()}")
        print(f"{'solver':28s} {'success':>8s} {'median µs':>10s} {'p99 µs':>9s} {'÷ cf':>7s}")
        for row in summarize(result, iset.name):
            print(
                f"{row['solver']:28s} {100 * row['success_rate']:7.1f}% "
                f"{row['median_time_us']:10.1f} {row['p99_time_us']:9.1f} "
                f"{row['ratio_to_closed_form']:7.1f}"
            )
    print(f"\nreport: {paths['report']}  (study {result.wall_time:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
