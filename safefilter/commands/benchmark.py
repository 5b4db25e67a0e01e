"""``safefilter benchmark SYSTEM``: the paper's Tables 1–2, reproduced and extended.

Every method runs from the same seeded starts on the same obstacle layout;
the starts come from a random stream disjoint from every training draw
(``numpy.random.default_rng([seed, 0xBE7C])``). Per-start records are saved,
so an interrupted run resumes. Methods (``--methods``, default all available):

- ``oracle`` / ``oracle+sup``: ICBF filter, true model, analytic barrier,
  the system's go-to-goal nominal (QP, the default back-end); ``+sup`` adds the
  deadlock supervisor (``safefilter.navigation.supervisor``);
- ``oracle-pi`` (and ``+sup``): the same with the trained run's π_θ as the
  nominal: the learned rows' like-for-like reference;
- ``learned-cf``, ``learned-qp``, ``learned-qp-osqp``, ``learned-paper`` (and
  ``+sup`` each): the learned filter (the paper's neural h_θ) from ``--run``
  (closed form; QP with the default back-end, daqp_direct; QP with OSQP
  direct; the paper's literal input update), with the look-ahead guard
  (``ICBFFilter(lookahead_guard=True)``). The closed-form rows (``learned-cf``,
  ``learned-paper``, ± sup) run the compiled step (the generated C of
  ``learning.export.compile_filter``) where casadi and a C compiler are available,
  else the numpy one (the report's notes say which);
- ``learned-cf-numpy``: ``learned-cf`` on the numpy step, beside the compiled one;
- ``learned-struct-cf``, ``learned-struct-qp`` (and ``+sup``): the same with
  the structured barrier built from the geometry and F_θ
  (``learning.shaping.StructuredBarrier``, γ₀ = 5);
- ``nmpc``: CasADi NMPC with obstacle and input-set constraints (baseline);
- ``orca-mapf``, ``cadrl``: the baselines of ``safefilter.navigation.baselines``.

Every (method, start) still to run is one task of one job (``--executor``: local
processes, a Ray cluster with ``--address``, or this process); the records are the
same on every executor, and the report says how many starts were rerun because their
worker died.
"""

from __future__ import annotations

import argparse
import functools
import shlex
import sys
import time
from pathlib import Path

import numpy as np

from solvers.executors import make_executor

from ..cli import (
    add_executor_options,
    add_out_option,
    add_progress_option,
    add_seed_option,
    command_parser,
    executor_options,
)
from ..experiments.harness import run_methods, write_report
from ..experiments.methods import (
    ALL_METHODS,
    COMPILED_VARIANTS,
    PAPER_NAMES,
    SUPERVISOR_SETTINGS,
    available_methods,
    build,
    compiled_precision,
    learned_step,
    run_fingerprint,
)
from ..systems.registry import make_system

__all__ = ["main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    """The command's argument parser."""
    ap = command_parser("benchmark", __doc__)
    ap.add_argument("system", choices=["vehicle", "quadrotor", "quadrotor_pendulum"])
    ap.add_argument(
        "--preset",
        default="paper",
        choices=["small", "paper", "paper-input"],
        help="which trained run to use for the learned rows (runs/SYSTEM-PRESET)",
    )
    ap.add_argument("--run", default=None, help="trained run folder (default: runs/SYSTEM-PRESET)")
    ap.add_argument(
        "--methods", nargs="+", default=list(ALL_METHODS), help="methods to run (when available)"
    )
    ap.add_argument("--starts", type=int, default=100, help="seeded initial states")
    ap.add_argument(
        "--obstacles",
        type=int,
        default=None,
        help="M random obstacles (default: the system's default layout)",
    )
    add_seed_option(ap, "seed of the starts and of a random layout")
    ap.add_argument("--horizon", type=float, default=10.0, help="T (s)")
    add_executor_options(ap, "the closed loops")
    add_out_option(ap, None, "output folder (default: out/benchmark/SYSTEM-PRESET-seedSEED)")
    add_progress_option(ap)
    return ap


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; see ``safefilter benchmark --help``."""
    args = build_parser().parse_args(argv)
    run_dir = args.run or f"runs/{args.system}-{args.preset}"
    out = args.out or Path("out/benchmark") / f"{args.system}-{args.preset}-seed{args.seed}"
    dt = 0.1
    system = make_system(args.system, obstacles=args.obstacles, seed=args.seed)
    starts = system.sample_initial_states(args.starts, np.random.default_rng([args.seed, 0xBE7C]))
    methods, skipped = available_methods(args.methods, run_dir, args.system)
    for s in skipped:
        print(f"skipped {s}", file=sys.stderr)
    builder = functools.partial(
        build,
        system_name=args.system,
        obstacles=args.obstacles,
        seed=args.seed,
        run_dir=run_dir,
        dt=dt,
    )
    t0 = time.perf_counter()
    layout = {
        "system": args.system,
        "obstacles": np.asarray(system.obstacles.centers).tolist(),
        "radii": np.asarray(system.obstacles.radii).tolist(),
    }
    trained = run_fingerprint(run_dir)
    configs = {}
    for method in methods:
        uses_run = method.startswith(("learned", "oracle-pi"))
        config = {**layout, "run": trained} if uses_run else dict(layout)
        if method.endswith("+sup"):
            config["supervisor"] = SUPERVISOR_SETTINGS
        if method.startswith(("learned", "oracle")):  # the filter rows' guards
            config["guards"] = "warm-start"
        if learned_step(method) == "compiled":  # numpy-step records are not reused for these
            config["step"] = f"compiled-{compiled_precision(args.system)}"
        configs[method] = config
    with make_executor(executor_options(args)) as executor:
        records = run_methods(
            builder,
            methods,
            starts,
            out,
            horizon=args.horizon,
            dt=dt,
            progress=not args.no_progress,
            configs=configs,
            executor=executor,
        )
        ran = executor.describe()
    print(
        f"{len(methods)} methods × {args.starts} starts: done ({time.perf_counter() - t0:.0f} s; "
        f"{ran['tasks']} run, {ran['retries']} rerun after a lost worker)",
        file=sys.stderr,
    )
    if "learned-cf" in records:
        system = build(
            "learned-cf",
            system_name=args.system,
            obstacles=args.obstacles,
            seed=args.seed,
            run_dir=run_dir,
            dt=dt,
        )[0]
    notes = [
        f"{args.starts} starts from `default_rng([{args.seed}, 0xBE7C])`, disjoint from training "
        f"draws; T = {args.horizon} s, Δt = {dt} s, success = position within 0.05 m.",
        "Computation time: controller calls only, summed per trajectory, warm-up call excluded; "
        "plant integration is reported apart (summary.csv).",
        "ORCA-MAPF and CADRL plan for a holonomic disc; their velocity commands are tracked on "
        "the system's own model (safefilter.navigation.baselines.tracking), so costs are "
        "comparable.",
        *[f"not run: {s}" for s in skipped],
        f"Executor: {ran['executor']}"
        + (f" at {ran['address']}" if ran["address"] else "")
        + f", {ran['workers']} workers; {ran['tasks']} starts run here, {ran['retries']} "
        "rerun because their worker died (records are the same on every executor).",
    ]
    compiled = [m for m in methods if learned_step(m) == "compiled"]
    numpy_only = [
        m for m in methods if m.removesuffix("+sup") in COMPILED_VARIANTS and m not in compiled
    ]
    if compiled:
        precision = compiled_precision(args.system)
        notes.append(
            f"{', '.join(compiled)}: the compiled step (learning.export.compile_filter: the "
            f"numpy step's math and guards generated as C by CasADi, one call, every quantity "
            f"in {precision}); learned-cf-numpy is learned-cf on the numpy step."
        )
    if numpy_only:
        notes.append(
            f"{', '.join(numpy_only)}: numpy step (the compiled step needs casadi and a C "
            "compiler: install the 'learning' extra and cc or gcc)."
        )
    if args.system != "vehicle":
        notes.append("CADRL in 3-D is planar CADRL plus an altitude loop.")
    command = "safefilter benchmark " + " ".join(
        shlex.quote(a) for a in (argv if argv is not None else sys.argv[2:])
    )
    rep = write_report(
        system, records, out, "nmpc" if "nmpc" in records else None, PAPER_NAMES, notes, command
    )
    print(rep["markdown"])
    print(f"\nwrote {out / 'report.md'}, {out / 'summary.csv'} and figures")
    return 0
