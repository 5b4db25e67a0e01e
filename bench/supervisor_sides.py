"""The deadlock supervisor's escape rules, side by side, on the analytic vehicle.

The oracle filter (true model, analytic ICBF rows, QP, the benchmark's settings)
with the go-to-goal nominal, from ``--starts`` seeded starts among the two
the default obstacles (docs/design.md §4): the plain filter, then the supervisor with
each escape rule of
``safefilter.navigation.escape.SIDES`` (``EscapeRule(side=...)``, its other fields
the defaults). Per row: success, collisions, input-set
violations, escapes per trajectory and controller time per trajectory (all
methods in one run on the same starts: compare the ratios).

Usage: ``python bench/supervisor_sides.py [--starts 100] [--seed 1] [--out DIR]``.
Writes ``supervisor_sides.md`` and ``supervisor_sides.json`` to DIR (atomically).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

import safefilter as sf
from safefilter.navigation.supervisor import (
    SIDES,
    DeadlockSupervisor,
    EscapeRule,
    GoalSwitchingPolicy,
)
from safefilter.oracle import oracle_filter
from solvers.atomic_io import atomic_write_text


def run_row(side: str | None, starts: np.ndarray, dt: float = 0.1) -> dict[str, Any]:
    """One row: the plain oracle filter (``side=None``) or the supervisor with ``side``."""
    veh = sf.Vehicle()
    policy = GoalSwitchingPolicy(veh.nominal())
    filt = oracle_filter(veh, policy, dt=dt, gamma=5.0)
    sup = (
        None
        if side is None
        else DeadlockSupervisor(veh, filt, policy, dt=dt, escape=EscapeRule(side=side))
    )
    ok = coll = viol = escapes = 0
    times = []
    for x0 in tqdm(starts, desc=side or "plain", leave=False):
        if sup is not None:
            sup.reset()
        traj = sf.simulate(veh, sup if sup is not None else filt.step, x0, horizon=10.0, dt=dt)
        m = sf.trajectory_metrics(veh, traj)
        ok += bool(m.success)
        coll += m.collisions > 0
        viol += m.input_violations
        escapes += 0 if sup is None else sup.escapes
        times.append(m.controller_time)
    n = len(starts)
    return {
        "rule": "plain filter" if side is None else side,
        "success": ok,
        "starts": n,
        "colliding_trajectories": coll,
        "input_violations": viol,
        "escapes_per_trajectory": escapes / n,
        "controller_s_per_trajectory": float(np.mean(times)),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--starts", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1, help="starts from default_rng(seed)")
    ap.add_argument("--out", type=Path, default=Path("out/supervisor_sides"))
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    starts = sf.Vehicle().sample_initial_states(args.starts, np.random.default_rng(args.seed))
    rows = [run_row(side, starts) for side in (None, *SIDES)]
    base = rows[0]["controller_s_per_trajectory"]
    lines = [
        f"# Deadlock supervisor escape rules (analytic vehicle, {args.starts} starts, "
        f"default_rng({args.seed}))",
        "",
        f"Command: `python bench/supervisor_sides.py --starts {args.starts} --seed {args.seed}`",
        "",
        "| rule | success | colliding traj. | input viol. | escapes / traj | "
        "controller s / traj | × plain |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['rule']} | {r['success']}/{r['starts']} | {r['colliding_trajectories']} | "
            f"{r['input_violations']} | {r['escapes_per_trajectory']:.2f} | "
            f"{r['controller_s_per_trajectory']:.4f} | "
            f"{r['controller_s_per_trajectory'] / base:.1f} |"
        )
    md = "\n".join(lines) + "\n"
    atomic_write_text(args.out / "supervisor_sides.md", md)
    atomic_write_text(args.out / "supervisor_sides.json", json.dumps(rows, indent=2))
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
