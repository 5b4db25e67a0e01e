"""Fuzz every installed QP back-end at scale and write the failure counts as JSON.

The same checks as ``tests/test_solver_fuzz.py`` (``solvers.study.fuzz``): each
seeded random filter QP (every tenth a bad-input trial with NaN, ±inf, huge or
tiny values in one argument) is solved by every back-end through
``solvers.solve`` and compared with the exact reference; counted per back-end
are NaN outputs, dishonest optimal claims, disagreements with the reference
(1e-8 for daqp_direct / quadprog / closed_form, 1e-6 otherwise), optimal claims
on infeasible problems, undocumented exceptions and calls that returned more
than ``--grace`` (default ``TIME_LIMIT_GRACE``, 0.25 s) after their time limit.
All should be zero.

Usage::

    python bench/fuzz_solvers.py --problems 100000 --out out/fuzz/solvers.json

The trials are split into chunks of ``--chunk`` (chunk ``c`` draws from
``default_rng([seed, c])``), run on the ``solvers.executors`` pool
(``--workers``, default one per core; 1 runs them in this process), under one
progress bar. After
every chunk the JSON is rewritten atomically with each finished chunk's counts;
a rerun with the same ``--out`` and plan (seed, chunk size, bad-input rate,
time limit and grace, back-ends) keeps the chunks on disk and runs only the rest
(``--no-resume`` starts over). The JSON holds the command line, the plan, the
wall time (s) of this invocation and the summed chunk times, the installed
back-ends, the counts per back-end, their totals, the longest call per back-end
and up to 20 failing examples.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from solvers import available_solvers
from solvers.atomic_io import atomic_write_json
from solvers.study.fuzz import TIME_LIMIT_GRACE, FuzzCounts, fuzz_chunk

PLAN_KEYS = (
    "seed",
    "chunk_size",
    "bad_input_every",
    "time_limit_s",
    "time_limit_grace_s",
    "solvers",
)
"""What must match for a rerun to keep the chunks on disk."""


def _plan(args: argparse.Namespace, names: list[str]) -> dict[str, Any]:
    return {
        "seed": args.seed,
        "chunk_size": args.chunk,
        "bad_input_every": args.bad_input_every,
        "time_limit_s": args.time_limit,
        "time_limit_grace_s": args.grace,
        "solvers": names,
    }


def _specs(args: argparse.Namespace, names: list[str]) -> list[dict[str, Any]]:
    """One spec per chunk of the plan (the last one may be shorter)."""
    specs = []
    for chunk, start in enumerate(range(0, args.problems, args.chunk)):
        specs.append(
            {
                "seed": args.seed,
                "chunk": chunk,
                "start": start,
                "size": min(args.chunk, args.problems - start),
                "solvers": names,
                "bad_input_every": args.bad_input_every,
                "time_limit": args.time_limit,
                "grace": args.grace,
            }
        )
    return specs


def _on_disk(path: Path, plan: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The finished chunks in ``path`` (by chunk index as a string), if its plan matches.

    Raises SystemExit naming the differing keys when the file holds another plan.
    """
    if not path.exists():
        return {}
    try:
        old = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise SystemExit(
            f"--out {path}: cannot read it to resume ({exc}); pass --no-resume"
        ) from exc
    differ = [k for k in PLAN_KEYS if old.get(k) != plan[k]]
    if differ:
        raise SystemExit(
            f"--out {path} holds another plan (differs in {differ}); "
            "pass the same arguments, another --out, or --no-resume"
        )
    chunks = old.get("chunks", {})
    return dict(chunks) if isinstance(chunks, dict) else {}


def _payload(
    args: argparse.Namespace,
    plan: dict[str, Any],
    chunks: dict[str, dict[str, Any]],
    wall: float,
    executor: dict[str, Any],
) -> dict[str, Any]:
    counts = FuzzCounts()
    for key in sorted(chunks, key=int):
        counts.merge(FuzzCounts.from_dict(chunks[key]))
    return {
        "command": " ".join(["python", *sys.argv]),
        **plan,
        "problems_requested": args.problems,
        "problems_done": sum(int(c["size"]) for c in chunks.values()),
        "chunks_done": len(chunks),
        "wall_s": round(wall, 2),
        "chunk_wall_s_sum": round(sum(float(c.get("wall_s", 0.0)) for c in chunks.values()), 2),
        "executor": executor,
        "failures": counts.failures(),
        **counts.as_dict(),
        "chunks": {k: chunks[k] for k in sorted(chunks, key=int)},
    }


def main(argv: list[str] | None = None) -> int:
    """Run the fuzz; exit status 1 when any failure was counted."""
    from solvers.executors import ExecutorOptions, available_cores, make_executor

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--problems", type=int, default=10_000, help="number of trials")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--solvers", default="", help="comma-separated (default: all installed)")
    parser.add_argument("--bad-input-every", type=int, default=10)
    parser.add_argument("--time-limit", type=float, default=1.0, help="seconds per solve call")
    parser.add_argument(
        "--grace",
        type=float,
        default=TIME_LIMIT_GRACE,
        help="seconds a call may return after its limit before it counts as over it",
    )
    parser.add_argument("--chunk", type=int, default=500, help="trials per task (and per save)")
    parser.add_argument(
        "--workers",
        type=int,
        default=available_cores(),
        help="processes (default: one per core; 1: this process, no pool)",
    )
    parser.add_argument("--no-resume", action="store_true", help="ignore chunks on disk")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--out", type=Path, default=Path("out/fuzz/solvers.json"))
    args = parser.parse_args(argv)
    for name in ("problems", "chunk", "workers"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be a positive int, got {getattr(args, name)}")
    if args.bad_input_every < 0:
        parser.error(f"--bad-input-every must be >= 0, got {args.bad_input_every}")
    if not args.time_limit > 0:
        parser.error(f"--time-limit must be a positive number of seconds, got {args.time_limit}")
    if not args.grace >= 0:
        parser.error(f"--grace must be a number of seconds >= 0, got {args.grace}")
    names = args.solvers.split(",") if args.solvers else available_solvers()
    unknown = sorted(set(names) - set(available_solvers()))
    if unknown:
        parser.error(f"--solvers: not installed here: {unknown}; installed: {available_solvers()}")
    plan = _plan(args, names)
    specs = _specs(args, names)
    chunks = {} if args.no_resume else _on_disk(args.out, plan)
    # keep only the chunks of this plan (a larger --problems reruns a chunk that grew)
    chunks = {
        str(s["chunk"]): chunks[str(s["chunk"])]
        for s in specs
        if str(s["chunk"]) in chunks and int(chunks[str(s["chunk"])]["size"]) == s["size"]
    }
    todo = [s for s in specs if str(s["chunk"]) not in chunks]
    kind = "serial" if args.workers == 1 else "local"
    start = time.perf_counter()
    with make_executor(ExecutorOptions(kind=kind, workers=args.workers)) as executor:
        about = {"kind": kind, "workers": executor.workers}
        atomic_write_json(args.out, _payload(args, plan, chunks, 0.0, about))
        results = executor.map_unordered(
            fuzz_chunk,
            todo,
            progress=not args.no_progress,
            desc=f"fuzz ({args.chunk} problems per chunk)",
            unit="chunk",
            total=len(specs),
            initial=len(specs) - len(todo),
        )
        for index, result in results:
            chunks[str(todo[index]["chunk"])] = result
            wall = time.perf_counter() - start
            atomic_write_json(args.out, _payload(args, plan, chunks, wall, about))
    wall = time.perf_counter() - start
    payload = _payload(args, plan, chunks, wall, about)
    atomic_write_json(args.out, payload)
    print(
        f"{payload['problems_done']} trials ({len(todo)} chunks run now, {wall:.1f} s); "
        f"totals: {payload['totals']}"
    )
    print(f"wrote {args.out}")
    return 1 if payload["failures"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
