"""``safefilter export RUN --out DIR``: the learned filter step of a run as C code.

::

    safefilter export RUN [--out DIR] [--real double|float] [--states K] [--check]

Loads the run (``learning.checkpoints.load_run``), builds its closed-form learned filter
with the guards every learned filter runs with (``learning.learned_filter.filter_from_run``)
and writes, by CasADi code generation (``learning.export.export_filter``), a C source
and header (the step, F_θ and h_θ; weights embedded; libm only), a README with the
call signature, and an example program with a Makefile that steps through K states
drawn by the system's own initial-state sampler. ``--check`` then builds and runs the
example with the system's C compiler (``make run``): it exits non-zero when the C and
the numpy filter disagree.

This module is a composition root (it imports ``learning``).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import numpy as np

from ..cli import add_out_option, command_parser, positive_int

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    """The command's options."""
    ap = command_parser("export", __doc__)
    ap.add_argument("run", type=Path, help="run folder with run.json and models/")
    add_out_option(ap, None, "output folder (default: RUN/export)")
    ap.add_argument(
        "--real",
        choices=["double", "float"],
        default="double",
        help="C type of every quantity (float64 or float32 arithmetic)",
    )
    ap.add_argument(
        "--states", type=positive_int, default=5, help="(x, u) pairs of the example program"
    )
    ap.add_argument("--seed", type=int, default=0, help="seed of the example's states")
    ap.add_argument(
        "--check", action="store_true", help="build and run the example (needs cc and make)"
    )
    return ap


def main(argv: list[str] | None = None) -> int:
    """Export the run's filter; see ``safefilter export --help``."""
    args = build_parser().parse_args(argv)
    from learning.checkpoints import load_run
    from learning.export import export_filter
    from learning.learned_filter import filter_from_run

    run = load_run(args.run)
    filt = filter_from_run(run)
    rng = np.random.default_rng(args.seed)
    system = run.system
    states = system.sample_initial_states(args.states, rng)
    center = np.asarray(system.input_set.center, dtype=float).reshape(-1)
    radius = float(getattr(system.input_set, "radius", 0.5))
    inputs = center + 0.6 * radius * rng.uniform(-1.0, 1.0, (args.states, center.size))
    out = args.out if args.out is not None else args.run / "export"
    written = export_filter(
        filt, out, states=states, inputs=inputs, real=args.real, source=f"`{args.run}`"
    )
    for path in written:
        print(path)
    if not args.check:
        return 0
    done = subprocess.run(["make", "-s", "run"], cwd=out, capture_output=True, text=True)
    sys.stdout.write(done.stdout)
    sys.stderr.write(done.stderr)
    return int(done.returncode != 0)
