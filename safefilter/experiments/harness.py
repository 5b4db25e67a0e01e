"""The benchmark harness of docs/design.md §5: same starts and layout for every method,
per-start records (so a rerun resumes), a paper-style table, a CSV and figures.

Methods are built by a picklable ``builder(method) -> controller`` so that the
starts can run on any executor (``solvers.executors``: serial, local processes or
Ray); each task gets a small spec (builder, method, start index, x0) and returns the
record, which this process writes. Each record holds docs/design.md §5's metrics of
one (method, start) and the planar positions for the trajectory figure.
"""

from __future__ import annotations

import csv
import io
import json
import math
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

import solvers
from safefilter.simulation import simulate, trajectory_metrics
from safefilter.systems.base import position_index
from solvers.atomic_io import atomic_write_text, save_figure
from solvers.executors import Executor, ExecutorOptions, use_executor

from .outcomes import OUTCOMES, classify_outcome, count_outcomes

__all__ = [
    "PAPER_TABLES",
    "run_method",
    "run_methods",
    "summarize",
    "write_report",
    "load_records",
]

PAPER_TABLES: dict[str, dict[str, tuple[float, float]]] = {
    "vehicle": {
        "NMPC": (5.562, 4.583),
        "ORCA-MAPF": (1.373, 6.839),
        "CADRL": (0.837, 5.683),
        "Ours": (0.736, 4.631),
    },
    "quadrotor_pendulum": {
        "NMPC": (10.242, 15.232),
        "ORCA-MAPF": (2.328, 21.281),
        "CADRL": (2.181, 19.283),
        "Ours": (1.550, 15.672),
    },
}
"""The paper's Tables 1–2: (computation time per trajectory s, cost) per method."""


def _record(
    system: Any, controller: Any, x0: np.ndarray, horizon: float, dt: float, goal_tolerance: float
) -> dict[str, Any]:
    if hasattr(controller, "reset"):
        controller.reset()
    controller(np.asarray(x0, dtype=float), np.zeros(system.input_dim))  # warm-up, not timed
    if hasattr(controller, "reset"):
        controller.reset()
    traj = simulate(system, controller, x0, horizon=horizon, dt=dt, goal_tolerance=goal_tolerance)
    met = trajectory_metrics(system, traj).as_dict()
    met["x0"] = np.asarray(x0, dtype=float).tolist()
    met["steps"] = len(traj.inputs)
    met["finite"] = bool(np.isfinite(traj.states).all())
    met["max_input_norm"] = (
        float(np.linalg.norm(traj.inputs - system.input_set.center, axis=-1).max())
        if len(traj.inputs)
        else 0.0
    )
    positions = system.position(traj.states)
    met["outcome"] = classify_outcome(system, positions, bool(met["success"]), dt)
    met["positions"] = np.round(positions, 5).tolist()
    return met


def _worker(args: tuple) -> tuple[int, dict[str, Any]]:
    builder, method, index, x0, horizon, dt, tol = args
    # A back-end with process-wide state (osqp_direct's warm start) would make a record
    # depend on which starts ran before it in the same worker: every start begins cold.
    solvers.reset_solver_state()
    system, controller = builder(method)
    return index, _record(system, controller, x0, horizon, dt, tol)


def run_method(
    builder: Callable[[str], tuple[Any, Any]],
    method: str,
    starts: np.ndarray,
    out_dir: Path,
    *,
    horizon: float = 10.0,
    dt: float = 0.1,
    goal_tolerance: float = 0.05,
    workers: int = 1,
    progress: bool = True,
    config: dict[str, Any] | None = None,
    executor: Executor | ExecutorOptions | None = None,
) -> list[dict[str, Any]]:
    """Run ``method`` from every start; records already in ``out_dir`` are reused.

    ``run_methods`` for one method (``config`` is its configuration).
    """
    return run_methods(
        builder,
        [method],
        starts,
        out_dir,
        horizon=horizon,
        dt=dt,
        goal_tolerance=goal_tolerance,
        workers=workers,
        progress=progress,
        configs={method: config or {}},
        executor=executor,
    )[method]


def run_methods(
    builder: Callable[[str], tuple[Any, Any]],
    methods: Sequence[str],
    starts: np.ndarray,
    out_dir: Path,
    *,
    horizon: float = 10.0,
    dt: float = 0.1,
    goal_tolerance: float = 0.05,
    workers: int = 1,
    progress: bool = True,
    configs: dict[str, dict[str, Any]] | None = None,
    executor: Executor | ExecutorOptions | None = None,
) -> dict[str, list[dict[str, Any]]]:
    """Run every method from every start as one job; records already in ``out_dir`` are
    reused.

    Parameters
    ----------
    builder : callable
        ``builder(method) -> (system, controller)``; picklable unless the run is serial
        (a module-level function, or a ``functools.partial`` of one).
    methods : sequence of str
    starts : array (N, n)
        Initial states; record ``i`` of every method starts at ``starts[i]``.
    out_dir : path
        Records go to ``out_dir/<method>/start_<i>.json``, written atomically by this
        process as the starts finish.
    horizon, dt, goal_tolerance : float
        T (s), Δt (s) and the success radius (m).
    workers : int
        Used when ``executor`` is None: local processes (1: this process).
    progress : bool
        One tqdm bar over every (method, start).
    configs : dict of method -> JSON-able dict, or None
        The layout, seed, horizon, a fingerprint of the trained run, ..., stored in
        ``out_dir/<method>/config.json``; records made under another config are stale
        and are deleted (with a warning) instead of being reused.
    executor : Executor, ExecutorOptions or None
        Runs the starts (``solvers.executors``); an Executor is left open, and its
        ``retries`` counts the starts rerun after their worker died. The records are
        the same on every executor.

    Returns
    -------
    dict of method -> its records for starts 0..N-1.
    """
    configs = configs or {}
    fixed = {"horizon": horizon, "dt": dt, "goal_tolerance": goal_tolerance}
    jobs = []
    for method in methods:
        folder = Path(out_dir) / method
        _drop_stale(folder, {**fixed, **configs.get(method, {})})
        jobs += [
            (builder, method, i, np.asarray(starts[i], dtype=float), horizon, dt, goal_tolerance)
            for i in range(len(starts))
            if not _reusable(folder / f"start_{i:04d}.json", starts[i])
        ]
    if executor is None and len(jobs) <= 1:
        workers = 1  # one start: spawning a process would only add its start-up
    if jobs:
        total = len(methods) * len(starts)
        with use_executor(executor, workers) as runner:
            done = runner.map_unordered(
                _worker,
                jobs,
                progress=progress,
                desc="benchmark",
                unit="start",
                total=total,
                initial=total - len(jobs),
            )
            for job, (index, rec) in done:
                path = Path(out_dir) / jobs[job][1] / f"start_{index:04d}.json"
                atomic_write_text(path, json.dumps(rec))
    return {method: load_records(out_dir, method, len(starts)) for method in methods}


def _reusable(path: Path, x0: np.ndarray) -> bool:
    """A saved record for this start index exists and was made from this same x0."""
    if not path.exists():
        return False
    try:
        saved = json.loads(path.read_text()).get("x0")
    except (OSError, ValueError):
        return False
    return saved is not None and np.allclose(saved, x0, rtol=0.0, atol=1e-12)


def _drop_stale(folder: Path, config: dict[str, Any]) -> None:
    """Delete ``folder``'s records if they were made under another ``config``."""
    path = folder / "config.json"
    text = json.dumps(config, sort_keys=True)
    old = path.read_text() if path.exists() else None
    records = sorted(folder.glob("start_*.json")) if folder.exists() else []
    if records and old != text:
        warnings.warn(
            f"{folder}: {len(records)} records were made under another configuration "
            "(layout, horizon or trained run); rerunning them",
            stacklevel=3,
        )
        for rec in records:
            rec.unlink()
    if old != text:
        atomic_write_text(path, text)


def load_records(out_dir: Path, method: str, count: int) -> list[dict[str, Any]]:
    """The saved records of ``method`` for starts 0..count-1."""
    folder = Path(out_dir) / method
    return [json.loads((folder / f"start_{i:04d}.json").read_text()) for i in range(count)]


def summarize(
    records: dict[str, list[dict[str, Any]]], reference: str | None = None
) -> list[dict[str, Any]]:
    """One row per method; costs also on the starts both it and ``reference`` complete."""
    ref = records.get(reference) if reference else None
    rows = []
    for method, recs in records.items():
        t = np.array([r["controller_time"] for r in recs])
        ok = np.array([r["success"] for r in recs])
        cost = np.array([r["cost"] for r in recs])
        row: dict[str, Any] = {
            "method": method,
            "starts": len(recs),
            "time_mean_s": float(t.mean()),
            "time_std_s": float(t.std()),
            "time_per_step_ms": 1e3 * float(t.sum() / max(1, sum(r["steps"] for r in recs))),
            "success": int(ok.sum()),
            "success_rate": float(ok.mean()),
            "collision_steps": int(sum(r["collisions"] for r in recs)),
            "collision_trajectories": int(sum(r["collisions"] > 0 for r in recs)),
            "input_violation_steps": int(sum(r["input_violations"] for r in recs)),
            "min_clearance": float(
                np.nanmin([r["min_clearance"] for r in recs])
                if any(np.isfinite(r["min_clearance"]) for r in recs)
                else math.nan
            ),
            "cost_mean_successful": float(cost[ok].mean()) if ok.any() else math.nan,
            "cost_mean_all": float(cost.mean()),
            "plant_time_mean_s": float(np.mean([r["plant_time"] for r in recs])),
            "fallback_steps": int(sum(r["fallbacks"] for r in recs)),
            "non_finite": int(sum(not r["finite"] for r in recs)),
            "outcomes": count_outcomes([r.get("outcome", "unclassified") for r in recs]),
        }
        if ref is not None:
            both = ok & np.array([r["success"] for r in ref])
            ref_cost = np.array([r["cost"] for r in ref])
            ref_t = np.array([r["controller_time"] for r in ref])
            row["both_complete"] = int(both.sum())
            row["cost_ratio_both"] = (
                float(cost[both].mean() / ref_cost[both].mean()) if both.any() else math.nan
            )
            row["time_ratio"] = float(t.mean() / ref_t.mean()) if ref_t.mean() > 0 else math.nan
        rows.append(row)
    return rows


def _fmt(x: Any, spec: str = ".3f") -> str:
    if isinstance(x, float):
        return "—" if math.isnan(x) else format(x, spec)
    return str(x)


def to_markdown(
    rows: Sequence[dict[str, Any]], system: str, reference: str | None, paper_names: dict[str, str]
) -> str:
    """The paper-style table plus safety columns and the paper's ratios to NMPC."""
    paper = PAPER_TABLES.get(system, {})
    nmpc = paper.get("NMPC")
    head = (
        "| method | comp. time / traj (s) | cost (successful) | success | collisions "
        "(steps / traj) | input viol. | min clearance | non-finite | time ÷ NMPC | cost ÷ NMPC "
        "(both complete, n) | paper time ÷ NMPC | paper cost ÷ NMPC |"
    )
    lines = [head, "|" + "---|" * 12]
    for r in rows:
        pname = paper_names.get(r["method"])
        pt = pc = "—"
        if nmpc and pname in paper:
            pt = f"{paper[pname][0] / nmpc[0]:.3f}"
            pc = f"{paper[pname][1] / nmpc[1]:.3f}"
        lines.append(
            f"| {r['method']} | {r['time_mean_s']:.4f} ± {r['time_std_s']:.4f} | "
            f"{_fmt(r['cost_mean_successful'], '.2f')} | {r['success']}/{r['starts']} | "
            f"{r['collision_steps']} / {r['collision_trajectories']} | "
            f"{r['input_violation_steps']} | {r['min_clearance']:.4f} | {r['non_finite']} | "
            f"{_fmt(r.get('time_ratio', math.nan))} | "
            f"{_fmt(r.get('cost_ratio_both', math.nan))} ({r.get('both_complete', '—')}) | "
            f"{pt} | {pc} |"
        )
    if reference:
        lines.append("")
        lines.append(
            f"Ratios are to `{reference}` measured in the same run; costs in the ratio "
            "column use only the starts that both methods complete."
        )
    return "\n".join(lines)


def outcomes_markdown(rows: Sequence[dict[str, Any]]) -> str:
    """One row per method: how many trajectories ended in each class of
    ``safefilter.experiments.outcomes`` (collision first: a collision that later reaches the goal
    counts as a collision)."""
    extra = sorted({k for r in rows for k in r.get("outcomes", {})} - set(OUTCOMES))
    names = [*OUTCOMES, *extra]
    lines = ["| method | " + " | ".join(names) + " |", "|" + "---|" * (len(names) + 1)]
    for r in rows:
        counts = r.get("outcomes", {})
        lines.append(
            f"| {r['method']} | " + " | ".join(str(counts.get(n, 0)) for n in names) + " |"
        )
    return "\n".join(lines)


def _flat(row: dict[str, Any]) -> dict[str, Any]:
    out = {k: v for k, v in row.items() if k != "outcomes"}
    out.update({f"outcome_{k}": v for k, v in row.get("outcomes", {}).items()})
    return out


def to_csv(rows: Sequence[dict[str, Any]]) -> str:
    """All summary columns as CSV (outcome counts as ``outcome_<class>``)."""
    flat = [_flat(r) for r in rows]
    buf = io.StringIO()
    keys = sorted({k for r in flat for k in r}, key=lambda k: (k != "method", k))
    w = csv.DictWriter(buf, fieldnames=keys)
    w.writeheader()
    for r in flat:
        w.writerow(r)
    return buf.getvalue()


def write_figures(
    system: Any,
    records: dict[str, list[dict[str, Any]]],
    rows: Sequence[dict[str, Any]],
    out_dir: Path,
    start: int = 0,
) -> list[Path]:
    """All methods' trajectories from one start on the layout, and time vs cost."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    fig, ax = plt.subplots(figsize=(6.5, 6))
    for c, r in zip(system.obstacles.centers, system.obstacles.radii):
        ax.add_patch(plt.Circle(c[:2], r, color="tab:red", alpha=0.3, lw=0))
    box = system.state_box()
    index = np.asarray(position_index(system)[:2])
    lo, hi = box.lo[index] - 0.1, box.hi[index] + 0.1
    for method, recs in records.items():
        pos = np.asarray(recs[start]["positions"], dtype=float)
        escaped = not np.all(np.isfinite(pos)) or np.any(pos[:, :2] < lo) or np.any(pos[:, :2] > hi)
        ax.plot(
            pos[:, 0],
            pos[:, 1],
            lw=1.3,
            label=f"{method} (left the workspace)" if escaped else method,
        )
    pos0 = np.asarray(next(iter(records.values()))[start]["positions"])[0]
    ax.plot(pos0[0], pos0[1], "ko", ms=4)
    ax.plot(*np.asarray(system.goal)[:2], "*", ms=14, color="tab:green")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("X (m)")
    ax.set_ylabel("Y (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper right")
    ax.set_title(f"{system.name}: every method from start {start} (X–Y projection)")
    paths.append(save_figure(fig, out_dir / "trajectories.png"))
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    plotted = [
        r
        for r in rows
        if r["time_mean_s"] > 0 and np.isfinite([r["time_mean_s"], r["cost_mean_successful"]]).all()
    ]  # a method with no successful start has no cost to place
    for r in plotted:
        ax.scatter(r["time_mean_s"], r["cost_mean_successful"], s=30)
        ax.annotate(r["method"], (r["time_mean_s"], r["cost_mean_successful"]), fontsize=7)
    if plotted:
        ax.set_xscale("log")
    ax.set_xlabel("controller time per trajectory (s, log)")
    ax.set_ylabel("mean cost (successful starts)")
    ax.grid(alpha=0.3)
    paths.append(save_figure(fig, out_dir / "time_vs_cost.png"))
    plt.close(fig)
    failures = write_failure_figure(system, records, out_dir)
    if failures is not None:
        paths.append(failures)
    return paths


_OUTCOME_COLORS = {
    "collision": "tab:red",
    "deadlock": "tab:orange",
    "stall": "tab:purple",
    "time-out": "tab:blue",
    "diverged": "tab:gray",
}


def write_failure_figure(
    system: Any, records: dict[str, list[dict[str, Any]]], out_dir: Path, max_methods: int = 9
) -> Path | None:
    """failures.png: per method with failures (up to ``max_methods``), every failed
    trajectory in the X–Y projection, coloured by its outcome class; None if no method
    failed: where and how each failure ended."""
    failed = {
        m: [r for r in recs if r.get("outcome", "success") not in ("success", "unclassified")]
        for m, recs in records.items()
    }
    failed = {m: f for m, f in failed.items() if f}
    if not failed:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    methods = list(failed)[:max_methods]
    cols = min(3, len(methods))
    rows_n = -(-len(methods) // cols)
    fig, axes = plt.subplots(rows_n, cols, figsize=(4.2 * cols, 4.0 * rows_n), squeeze=False)
    box = system.state_box()
    index = np.asarray(position_index(system)[:2])
    lo, hi = box.lo[index] - 0.1, box.hi[index] + 0.1
    for ax, method in zip(axes.flat, methods):
        for c, r in zip(system.obstacles.centers, system.obstacles.radii):
            ax.add_patch(plt.Circle(c[:2], r, color="tab:red", alpha=0.25, lw=0))
        counts: dict[str, int] = {}
        for rec in failed[method]:
            pos = np.asarray(rec["positions"], dtype=float)
            kind = rec["outcome"]
            counts[kind] = counts.get(kind, 0) + 1
            ax.plot(pos[:, 0], pos[:, 1], lw=0.8, alpha=0.7, color=_OUTCOME_COLORS.get(kind, "k"))
            ax.plot(pos[-1, 0], pos[-1, 1], ".", ms=4, color=_OUTCOME_COLORS.get(kind, "k"))
        ax.plot(*np.asarray(system.goal)[:2], "*", ms=12, color="tab:green")
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        summary = ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))
        ax.set_title(f"{method}: {summary}", fontsize=8)
    for ax in list(axes.flat)[len(methods) :]:
        ax.axis("off")
    handles = [Line2D([], [], color=c, label=k) for k, c in _OUTCOME_COLORS.items()]
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=8)
    fig.suptitle(f"{system.name}: failed trajectories by outcome (X–Y projection)", fontsize=10)
    fig.tight_layout(rect=(0, 0.05, 1, 0.96))
    path = save_figure(fig, out_dir / "failures.png")
    plt.close(fig)
    return path


def write_report(
    system: Any,
    records: dict[str, list[dict[str, Any]]],
    out_dir: Path,
    reference: str | None,
    paper_names: dict[str, str],
    notes: Sequence[str],
    command: str,
) -> dict[str, Any]:
    """report.md, summary.csv, summary.json and the figures in ``out_dir``."""
    rows = summarize(records, reference)
    md = [
        f"# Benchmark: {system.name}",
        "",
        f"Command: `{command}`",
        "",
        to_markdown(rows, system.name, reference, paper_names),
        "",
        "Outcome of every trajectory (`safefilter.experiments.outcomes`: deadlock = stopped "
        "with an "
        "obstacle within 0.1 m; stall = stopped elsewhere; time-out = still moving at T; "
        "diverged = left the state box by 0.5 m or non-finite):",
        "",
        outcomes_markdown(rows),
        "",
    ]
    md += [f"- {n}" for n in notes]
    figs = write_figures(system, records, rows, out_dir)
    md += ["", *[f"![{p.stem}]({p.name})" for p in figs]]
    atomic_write_text(out_dir / "report.md", "\n".join(md) + "\n")
    atomic_write_text(out_dir / "summary.csv", to_csv(rows))
    atomic_write_text(out_dir / "summary.json", json.dumps(rows, indent=2))
    return {"rows": rows, "markdown": "\n".join(md)}
