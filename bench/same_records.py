"""The same records on every executor: datagen, benchmark and verify, CLI as a user runs it.

Starts a two-node Ray cluster on 127.0.0.1 (one CPU each, dashboard and usage
statistics off), then runs

    safefilter datagen vehicle --preset small
    safefilter benchmark vehicle --preset small --run RUN --starts 10
    safefilter verify RUN --resolution 10

with ``--executor local --workers 1``, ``--executor local --workers 2`` and
``--executor ray --address 127.0.0.1:PORT``, stops the cluster, and compares every
output with the ``local --workers 1`` one: each data set's arrays, every benchmark
record field by field, and the verification report.json key by key. It prints the
fields that differ (the wall-clock ones are expected to) and writes them as JSON.

Usage: ``python bench/same_records.py RUN [--port 6391] [--out out/bench/same_records]``
(RUN: a trained vehicle run folder, e.g. ``runs/vehicle-small``). Needs Ray
(``pip install 'safefilter[distributed]'``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from solvers.atomic_io import atomic_write_json

WALL_CLOCK = (
    "controller_time",
    "plant_time",
    "check_seconds",
    "total_seconds",
    "command",
    "generation_seconds",
)
"""Fields that measure time or name the command: expected to differ."""


def _differences(a: Any, b: Any, path: str = "") -> list[str]:
    """Paths (``/key[index]...``) where the JSON values a and b differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = [f"{path}/{k}" for k in sorted(set(a) ^ set(b))]
        for k in sorted(set(a) & set(b)):
            out += _differences(a[k], b[k], f"{path}/{k}")
        return out
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [path]
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in _differences(x, y, f"{path}[{i}]")]
    both_nan = isinstance(a, float) and isinstance(b, float) and np.isnan(a) and np.isnan(b)
    return [] if a == b or both_nan else [path]


def _fields(paths: list[str]) -> list[str]:
    """The field names of difference paths, without indices and repeats."""
    return sorted({p.rsplit("/", 1)[-1].split("[")[0] for p in paths})


def compare(base: Path, other: Path) -> dict[str, Any]:
    """What differs between the outputs in folder ``other`` and those in ``base``."""
    data = {}
    for npz in sorted((base / "run" / "data").glob("*.npz")):
        with np.load(npz) as a, np.load(other / "run" / "data" / npz.name) as b:
            data[npz.stem] = [
                k for k in a.files if not np.array_equal(a[k], b[k], equal_nan=True)
            ] + sorted(set(a.files) ^ set(b.files))
    records = sorted((base / "bench").glob("*/start_*.json"))
    record_diffs: list[str] = []
    for record in records:
        twin = other / "bench" / record.relative_to(base / "bench")
        if not twin.exists():
            record_diffs.append(f"{record.relative_to(base)} missing")
            continue
        record_diffs += _differences(json.loads(record.read_text()), json.loads(twin.read_text()))
    report = _differences(
        json.loads((base / "verify" / "report.json").read_text()),
        json.loads((other / "verify" / "report.json").read_text()),
    )
    return {
        "data_arrays_differing": data,
        "benchmark_records": len(records),
        "benchmark_fields_differing": _fields(record_diffs),
        "verify_fields_differing": _fields(report),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path, help="a trained vehicle run folder")
    ap.add_argument("--port", type=int, default=6391)
    ap.add_argument("--out", type=Path, default=Path("out/bench/same_records"))
    args = ap.parse_args(argv)
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "OMP_NUM_THREADS": "1"}
    bin_dir = Path(sys.executable).parent
    ray = str(bin_dir / "ray")
    cli = [sys.executable, "-m", "safefilter.cli"]
    address = f"127.0.0.1:{args.port}"
    executors = {
        "local-1": ["--executor", "local", "--workers", "1"],
        "local-2": ["--executor", "local", "--workers", "2"],
        "ray-2-nodes": ["--executor", "ray", "--address", address],
    }
    shutil.rmtree(args.out, ignore_errors=True)
    head = [ray, "start", "--head", "--node-ip-address", "127.0.0.1", "--port", str(args.port),
            "--num-cpus", "1", "--include-dashboard=false", "--disable-usage-stats"]  # fmt: skip
    node = [ray, "start", f"--address={address}", "--node-ip-address", "127.0.0.1",
            "--num-cpus", "1"]  # fmt: skip
    seconds: dict[str, float] = {}
    try:
        subprocess.run(head, env=env, check=True, capture_output=True)
        subprocess.run(node, env=env, check=True, capture_output=True)
        for name, executor in executors.items():
            out = args.out / name
            t0 = time.perf_counter()
            jobs = [
                ["datagen", "vehicle", "--preset", "small", "--out", str(out / "run")],
                [
                    "benchmark",
                    "vehicle",
                    "--preset",
                    "small",
                    "--run",
                    str(args.run),
                    "--starts",
                    "10",
                    "--out",
                    str(out / "bench"),
                ],  # fmt: skip
                ["verify", str(args.run), "--resolution", "10", "--out", str(out / "verify")],
            ]
            for job in jobs:
                log = out / f"{job[0]}.log"
                log.parent.mkdir(parents=True, exist_ok=True)
                with log.open("w") as fh:
                    subprocess.run(
                        [*cli, *job, *executor, "--no-progress"], env=env, check=True,
                        stdout=fh, stderr=subprocess.STDOUT,
                    )  # fmt: skip
            seconds[name] = time.perf_counter() - t0
            print(f"{name}: {seconds[name]:.0f} s", file=sys.stderr)
    finally:
        subprocess.run([ray, "stop", "--force"], env=env, capture_output=True)
    result = {
        "command": sys.argv,
        "seconds": seconds,
        "against_local_1": {
            name: compare(args.out / "local-1", args.out / name) for name in list(executors)[1:]
        },
    }
    for name, found in result["against_local_1"].items():
        arrays = {k: v for k, v in found["data_arrays_differing"].items() if v}
        print(
            f"{name} vs local-1: data arrays differing {arrays or 'none'}; "
            f"{found['benchmark_records']} benchmark records, fields differing "
            f"{found['benchmark_fields_differing'] or 'none'}; verify report fields "
            f"differing {found['verify_fields_differing'] or 'none'}"
        )
    atomic_write_json(args.out / "same_records.json", result)
    unexpected = [
        f
        for found in result["against_local_1"].values()
        for f in found["benchmark_fields_differing"] + found["verify_fields_differing"]
        if f not in WALL_CLOCK
    ] + [
        k
        for found in result["against_local_1"].values()
        for k, v in found["data_arrays_differing"].items()
        if v
    ]
    return 1 if unexpected else 0


if __name__ == "__main__":
    raise SystemExit(main())
