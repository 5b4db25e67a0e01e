"""Fuzz every installed QP back-end at scale and write the failure counts as JSON.

The same checks as ``tests/test_solver_fuzz.py`` (``solvers.study.fuzz``): each
seeded random filter QP (every tenth a bad-input trial with NaN, ±inf, huge or
tiny values in one argument) is solved by every back-end through
``solvers.solve`` and compared with the reference; counted per back-end are
NaN outputs, dishonest optimal claims, disagreements with the reference
(1e-8 for daqp_direct / quadprog / closed_form, 1e-6 otherwise), optimal claims
on infeasible problems and undocumented exceptions. All should be zero.

Usage::

    python bench/fuzz_solvers.py --problems 100000 --out out/fuzz/solvers.json

The JSON holds the command line, the seed, the wall time (s), the installed
back-ends, the counts per back-end, their totals and up to 20 failing examples.
It is written atomically, also every ``--checkpoint`` trials, so an interrupted
run leaves its counts so far.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from solvers import available_solvers
from solvers.atomic_io import atomic_write_json
from solvers.study.fuzz import FuzzCounts, bad_input_trial, random_problem, trial
from solvers.study.measure import silenced_c_stdout


def _payload(
    args: argparse.Namespace, names: list[str], counts: FuzzCounts, done: int, wall: float
) -> dict[str, Any]:
    return {
        "command": " ".join(["python", *sys.argv]),
        "seed": args.seed,
        "problems_requested": args.problems,
        "problems_done": done,
        "bad_input_every": args.bad_input_every,
        "time_limit_s": args.time_limit,
        "wall_s": round(wall, 2),
        "solvers": names,
        **counts.as_dict(),
    }


def main(argv: list[str] | None = None) -> int:
    """Run the fuzz; exit status 1 when any failure was counted."""
    import warnings

    import numpy as np
    from tqdm import tqdm

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--problems", type=int, default=10_000, help="number of trials")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--solvers", default="", help="comma-separated (default: all installed)")
    parser.add_argument("--bad-input-every", type=int, default=10)
    parser.add_argument("--time-limit", type=float, default=1.0, help="seconds per solve call")
    parser.add_argument("--checkpoint", type=int, default=1000, help="write the JSON every N")
    parser.add_argument("--out", type=Path, default=Path("out/fuzz/solvers.json"))
    args = parser.parse_args(argv)
    if args.problems < 1:
        parser.error(f"--problems must be a positive int, got {args.problems}")
    names = args.solvers.split(",") if args.solvers else available_solvers()
    unknown = sorted(set(names) - set(available_solvers()))
    if unknown:
        parser.error(f"--solvers: not installed here: {unknown}; installed: {available_solvers()}")
    rng = np.random.default_rng(args.seed)
    counts = FuzzCounts()
    start = time.perf_counter()
    done = 0
    with silenced_c_stdout(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        bar = tqdm(total=args.problems, desc="fuzz", mininterval=1.0)
        try:
            for i in range(args.problems):
                every = args.bad_input_every
                if every and i % every == every - 1:
                    bad_input_trial(rng, names, counts, args.time_limit)
                else:
                    trial(random_problem(rng), names, counts, args.time_limit)
                done += 1
                bar.update(1)
                if done % args.checkpoint == 0:
                    bar.set_postfix(failures=counts.failures())
                    wall = time.perf_counter() - start
                    atomic_write_json(args.out, _payload(args, names, counts, done, wall))
        finally:
            bar.close()
            wall = time.perf_counter() - start
            atomic_write_json(args.out, _payload(args, names, counts, done, wall))
    print(f"{done} trials in {wall:.1f} s; totals: {counts.as_dict()['totals']}")
    print(f"wrote {args.out}")
    return 1 if counts.failures() else 0


if __name__ == "__main__":
    raise SystemExit(main())
