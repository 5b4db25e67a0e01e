"""Per-call latency of the filter's QP paths, measured side by side in one run.

Rows: the closed form through the public API; every installed back-end through
``solvers.solve`` on the plain QP (one hard row) and the extended QP (3 rows,
one soft with ρ = 1e4, rate bounds and next-input bounds, penalty slack mode),
for m = 2 and m = 4; OSQP direct warm-started along a slowly varying sequence
(the control-loop pattern) with its error against a tight reference; and one
``ICBFFilter`` step on the analytic vehicle (closed form and QP).

Usage: ``python bench/run.py [--out DIR] [--calls N]`` (``make bench``).
Writes ``bench.md`` and ``bench.json`` to DIR. Machines are shared and noisy:
compare the ratios, which are measured in the same run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

import safefilter as sf
import solvers
from solvers import ICBFProblem, closed_form, solve
from solvers.atomic_io import atomic_write_text


def sequence(m: int, extended: bool, n: int, seed: int = 0) -> list[ICBFProblem]:
    """A slowly varying sequence of problems, like consecutive filter steps."""
    rng = np.random.default_rng(seed)
    k = 3 if extended else 1
    # Rows near an orthonormal set keep the hard rows jointly feasible within the bounds.
    p0 = np.linalg.qr(rng.standard_normal((m, m)))[0][:k] if k <= m else rng.standard_normal((k, m))
    if k > m:
        p0[:m] = np.linalg.qr(rng.standard_normal((m, m)))[0]
    out = []
    for t in range(n):
        p = p0 + 0.05 * np.sin(0.02 * t + np.arange(k * m).reshape(k, m))
        q = 0.5 * np.sin(0.03 * t + np.arange(k)) + 0.1
        if not extended:
            out.append(ICBFProblem(p, q))
            continue
        u = 0.2 * np.sin(0.01 * t + np.arange(m))
        out.append(
            ICBFProblem(
                p,
                q,
                soft=[False, False, True],
                v_lb=-2 * np.ones(m),
                v_ub=2 * np.ones(m),
                u=u,
                phi=0.1 * np.cos(0.01 * t + np.arange(m)),
                dt=0.1,
                u_lb=-0.5 * np.ones(m),
                u_ub=0.5 * np.ones(m),
                slack_weight=1e4,
                slack_mode="penalty",
            )
        )
    return out


def time_calls(fn, args: list, repeats: int = 1) -> np.ndarray:
    """Per-call wall-clock seconds (median over repeats of each call's time)."""
    times = np.empty((repeats, len(args)))
    for r in range(repeats):
        for i, a in enumerate(args):
            t0 = time.perf_counter()
            fn(a)
            times[r, i] = time.perf_counter() - t0
    return np.median(times, axis=0)


def bench(calls: int) -> dict:
    rows = []
    names = [s for s in solvers.available_solvers() if s != "closed_form"]
    ref_name = "quadprog" if "quadprog" in names else "daqp" if "daqp" in names else None
    cases = [(m, ext) for m in (2, 4) for ext in (False, True)]
    for m, ext in tqdm(cases, desc="QP cases"):
        probs = sequence(m, ext, calls)
        ref = [solve(pr, ref_name) for pr in probs] if ref_name else None
        infeasible = sum(not r.optimal for r in ref) if ref else 0
        label = f"{'extended' if ext else 'plain'} m={m}"
        if not ext:
            ps = [(pr.p[0], float(pr.q[0])) for pr in probs]
            t = time_calls(lambda a: closed_form(a[0], a[1]), ps, repeats=5)
            rows.append(
                dict(
                    case=label,
                    solver="closed_form (public API)",
                    median_us=1e6 * float(np.median(t)),
                    p90_us=1e6 * float(np.percentile(t, 90)),
                    max_err=0.0,
                    failures=0,
                )
            )
        for name in names:
            n_calls = (
                calls if name in ("osqp_direct", "daqp", "quadprog", "proxqp") else min(calls, 300)
            )
            sub = probs[:n_calls]
            sols = []
            t = time_calls(lambda pr: sols.append(solve(pr, name)), sub)
            errs = [np.abs(s.v - r.v).max() for s, r in zip(sols, ref or []) if r.optimal]
            errs = errs or [np.nan]
            rows.append(
                dict(
                    case=label,
                    solver=name,
                    median_us=1e6 * float(np.median(t)),
                    p90_us=1e6 * float(np.percentile(t, 90)),
                    max_err=float(np.max(errs)),
                    failures=int(sum(not s.optimal for s in sols)),
                    reference_not_optimal=int(infeasible),
                )
            )
    # One filter step on the analytic vehicle, along a real closed-loop trajectory.
    veh = sf.Vehicle()
    law = sf.TrackingLaw(sf.VehicleGoToGoal(), veh.dynamics, gain=10.0)
    for mode in ("closed_form", "qp"):
        filt = sf.ICBFFilter(
            veh.dynamics, veh.analytic_barrier(), law, dt=0.1, gamma=5.0, mode=mode
        )
        traj = sf.simulate(
            veh, filt.step, np.array([0.7, 0.8, -2.5]), horizon=10.0, dt=0.1, stop_at_goal=False
        )
        pairs = list(zip(traj.states[:-1], np.vstack([np.zeros(2), traj.inputs[:-1]])))
        t = time_calls(lambda a: filt.step(a[0], a[1]), pairs, repeats=5)
        rows.append(
            dict(
                case="ICBFFilter step, analytic vehicle",
                solver=mode,
                median_us=1e6 * float(np.median(t)),
                p90_us=1e6 * float(np.percentile(t, 90)),
                max_err=0.0,
                failures=0,
            )
        )
    base = {
        r["case"].split(" ")[1]: r["median_us"]
        for r in rows
        if r["solver"].startswith("closed_form (public")
    }
    for r in rows:
        key = r["case"].split(" ")[1] if r["case"].startswith(("plain", "extended")) else "m=2"
        r["ratio_to_closed_form"] = r["median_us"] / base.get(key, base["m=2"])
    return dict(
        rows=rows,
        reference=ref_name,
        calls=calls,
        machine=dict(
            platform=platform.platform(), python=platform.python_version(), cpus=os.cpu_count()
        ),
        versions={
            n: _version(n)
            for n in (
                "numpy",
                "scipy",
                "osqp",
                "qpsolvers",
                "daqp",
                "quadprog",
                "proxsuite",
                "clarabel",
                "piqp",
                "highspy",
                "scs",
                "cvxpy",
            )
        },
    )


def _version(name: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(name)
    except PackageNotFoundError:
        return "absent"


def to_markdown(result: dict) -> str:
    lines = [
        "| case | solver | median µs | p90 µs | × closed form | max error vs reference "
        "| failures |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for r in result["rows"]:
        lines.append(
            f"| {r['case']} | {r['solver']} | {r['median_us']:.1f} | {r['p90_us']:.1f} | "
            f"{r['ratio_to_closed_form']:.1f} | {r['max_err']:.1e} | {r['failures']} |"
        )
    lines.append("")
    lines.append(
        f"Reference: {result['reference']}; {result['calls']} calls per case "
        f"(slow back-ends: 300); machine: {result['machine']}."
    )
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=Path("out/bench"))
    ap.add_argument("--calls", type=int, default=2000)
    args = ap.parse_args()
    result = bench(args.calls)
    md = to_markdown(result)
    atomic_write_text(args.out / "bench.json", json.dumps(result, indent=2))
    atomic_write_text(args.out / "bench.md", md + "\n")
    print(md)
    print(f"\nwrote {args.out / 'bench.md'} and {args.out / 'bench.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
