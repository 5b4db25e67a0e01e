"""How often ``finalize`` refines a loose answer, per back-end, on the solver study's QPs.

``solvers._finalize.finalize`` polishes an accepted point whose hard-row or bound
violation or KKT residual exceeds ``REFINE_TOL`` (docs/reliability.md "Loose
answers"). This counts, for each back-end named, how many ``solvers.solve`` calls
on each stored instance set (``out/study/instances/*.npz``, written by
``safefilter solvers``) ended optimal, and how many of them asked for the polish —
the extra work the refinement costs on the filter's own problems.

Usage: ``python bench/refine_rate.py --instances out/study/instances --solvers daqp_direct
daqp osqp_direct`` (prints one line per set and back-end; ``--out`` also writes JSON).
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path
from typing import Any

import solvers._finalize as finalize_module
from solvers import available_solvers, solve
from solvers.atomic_io import atomic_write_json
from solvers.study.instances import load_instances
from solvers.study.measure import silenced_c_stdout


def count(instances: Path, names: list[str]) -> list[dict[str, Any]]:
    """One row per (instance set, back-end): instances, optimal answers, polishes asked."""
    asked = [0]
    real = finalize_module._polished

    def counted(problem: Any, w: Any) -> Any:
        asked[0] += 1
        return real(problem, w)

    rows = []
    finalize_module._polished = counted
    try:
        for path in sorted(instances.glob("*.npz")):
            problems = load_instances(path).problems
            for name in names:
                asked[0], optimal = 0, 0
                with silenced_c_stdout(), warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    for problem in problems:
                        optimal += bool(solve(problem, name).optimal)
                rows.append(
                    {
                        "set": path.stem,
                        "solver": name,
                        "instances": len(problems),
                        "optimal": optimal,
                        "polished": asked[0],
                    }
                )
    finally:
        finalize_module._polished = real
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--instances", type=Path, default=Path("out/study/instances"))
    parser.add_argument("--solvers", nargs="+", default=["daqp_direct", "daqp", "osqp_direct"])
    parser.add_argument("--out", type=Path, default=None, help="also write the rows as JSON")
    args = parser.parse_args(argv)
    missing = [n for n in args.solvers if n not in available_solvers()]
    if missing:
        parser.error(f"--solvers: not installed: {missing}; available: {available_solvers()}")
    if not any(args.instances.glob("*.npz")):
        parser.error(f"--instances: no *.npz in {args.instances} (run `safefilter solvers` first)")
    rows = count(args.instances, args.solvers)
    for row in rows:
        print(
            f"{row['set']:10s} {row['solver']:12s} {row['instances']:6d} instances, "
            f"{row['optimal']:6d} optimal, {row['polished']:6d} refined"
        )
    if args.out is not None:
        atomic_write_json(args.out, {"command": " ".join(sys.argv), "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
