"""The study's report: Markdown and CSV tables, and three figures.

Per set and configuration: success rate, status counts, primal error against
the reference, constraint violation and median / p90 / p99 time of the whole
``solve`` call. Figures (matplotlib, Agg): a performance profile (Dolan &
Moré, *Math. Program.* 91, 2002: the fraction of instances a solver solves
within τ× the best solver's time on that instance; a failure never counts),
time against accuracy, and failure rates by instance class. The report
states the machine, the package versions and every configuration's settings.
"""

from __future__ import annotations

import csv
import io
import json
import os
import platform
import sys
from collections.abc import Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from ..atomic_io import atomic_write_bytes, save_figure
from .measure import ACCURACY_TOL, OUTCOMES, STUDY_TIME_LIMIT
from .runner import StudyResult

_OPTIMAL = [OUTCOMES.index(s) for s in ("solved", "bound-active", "relaxed")]

__all__ = ["summarize", "class_table", "machine_info", "write_report", "CSV_COLUMNS"]

CSV_COLUMNS = (
    "solver",
    "n",
    "success_rate",
    "optimal_rate",
    "failure_rate",
    "median_error",
    "p99_error",
    "max_error",
    "max_violation",
    "median_time_us",
    "p90_time_us",
    "p99_time_us",
    "median_backend_time_us",
    "ratio_to_closed_form",
    "status_counts",
)

_PACKAGES = (
    "numpy",
    "scipy",
    "qpsolvers",
    "osqp",
    "daqp",
    "quadprog",
    "piqp",
    "proxsuite",
    "clarabel",
    "highspy",
    "scs",
    "cvxpy",
    "matplotlib",
)


def machine_info() -> dict[str, Any]:
    """Platform, CPU count, Python and the versions of the solver packages."""
    versions = {}
    for name in _PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": sys.version.split()[0],
        "versions": versions,
    }


def _pct(x: np.ndarray, q: float) -> float:
    x = x[np.isfinite(x)]
    return float(np.percentile(x, q)) if x.size else float("nan")


def summarize(result: StudyResult, set_name: str) -> list[dict[str, Any]]:
    """One row per configuration for ``set_name`` (keys ``CSV_COLUMNS``).

    ``max_violation`` is over the points the back-end returned as optimal (a
    fallback on an infeasible instance violates by design).
    ``ratio_to_closed_form`` is the configuration's median time over the
    instances where the closed form applies, divided by the closed form's
    median there (NaN when the set has none).
    """
    per = result.results[set_name]
    refs = result.references[set_name]
    cf = per.get("closed_form")
    cf_mask = cf["applies"].astype(bool) if cf is not None else None
    cf_median = np.nan
    if cf is not None and cf_mask is not None and cf_mask.any():
        cf_median = float(np.nanmedian(cf["time"][cf_mask]))
    rows = []
    for config in result.configs:
        r = per[config.name]
        app = r["applies"].astype(bool)
        n = int(app.sum())
        outcome = r["outcome"][app]
        counts = {OUTCOMES[c]: int(k) for c, k in zip(*np.unique(outcome, return_counts=True))}
        optimal = sum(counts.get(s, 0) for s in ("solved", "bound-active", "relaxed"))
        ok = refs["feasible"][app] & refs["trusted"][app]
        # violation of the points the back-end called optimal (a fallback may violate)
        viol = r["violation"][app][np.isin(outcome, list(_OPTIMAL))]
        err = r["error"][app][ok]
        t = r["time"][app]
        ratio = np.nan
        if cf_mask is not None and cf_mask.any() and np.isfinite(cf_median):
            both = cf_mask & app
            if both.any():
                ratio = float(np.nanmedian(r["time"][both])) / cf_median
        success = float(r["success"][app].mean()) if n else np.nan
        rows.append(
            {
                "solver": config.name,
                "n": n,
                "success_rate": success,
                "optimal_rate": optimal / n if n else np.nan,
                "failure_rate": 1.0 - success if n else np.nan,
                "median_error": _pct(err, 50),
                "p99_error": _pct(err, 99),
                "max_error": float(np.nanmax(err)) if np.isfinite(err).any() else np.nan,
                "max_violation": float(np.nanmax(viol)) if np.isfinite(viol).any() else np.nan,
                "median_time_us": 1e6 * _pct(t, 50),
                "p90_time_us": 1e6 * _pct(t, 90),
                "p99_time_us": 1e6 * _pct(t, 99),
                "median_backend_time_us": 1e6 * _pct(r["backend_time"][app], 50),
                "ratio_to_closed_form": ratio,
                "status_counts": counts,
            }
        )
    return rows


def class_table(
    result: StudyResult, set_name: str
) -> dict[str, dict[str, tuple[int, float, float]]]:
    """config → class → (instances, failure rate, median time in µs)."""
    iset = result.sets[set_name]
    labels = np.array(iset.labels)
    out: dict[str, dict[str, tuple[int, float, float]]] = {}
    for config in result.configs:
        r = result.results[set_name][config.name]
        app = r["applies"].astype(bool)
        row = {}
        for cls in iset.classes:
            mask = app & (labels == cls)
            if mask.any():
                row[cls] = (
                    int(mask.sum()),
                    float(1.0 - r["success"][mask].mean()),
                    1e6 * float(np.nanmedian(r["time"][mask])),
                )
        out[config.name] = row
    return out


def _profile(result: StudyResult, set_name: str, names: Sequence[str]) -> tuple[np.ndarray, dict]:
    per = result.results[set_name]
    T = np.vstack([np.where(per[n]["success"].astype(bool), per[n]["time"], np.inf) for n in names])
    best = T.min(axis=0)
    keep = np.isfinite(best)
    ratios = T[:, keep] / best[keep]
    taus = np.logspace(0, 3, 300)
    return taus, {n: (ratios[i][:, None] <= taus).mean(axis=0) for i, n in enumerate(names)}


def _style(name: str, families: list[str]) -> tuple[Any, str]:
    """One colour per back-end, a line style per variant (dense, sparse, default tolerances)."""
    import matplotlib

    cmap = matplotlib.colormaps["tab20"]
    color = cmap((families.index(name.split("[")[0]) * 2 % 20) / 20 + 0.01)
    style = ":" if "default-tol" in name else "--" if "sparse" in name else "-"
    return color, style


def _figures(result: StudyResult, out: Path) -> dict[str, Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths: dict[str, Path] = {}
    qp_names = [c.name for c in result.configs if c.applies is None]
    families = list(dict.fromkeys(c.name.split("[")[0] for c in result.configs))
    for set_name in result.sets:
        if not qp_names:
            break
        taus, prof = _profile(result, set_name, qp_names)
        fig, ax = plt.subplots(figsize=(7, 4.2), dpi=90)
        for name in qp_names:
            color, style = _style(name, families)
            ax.step(taus, prof[name], where="post", label=name, lw=1.3, color=color, ls=style)
        ax.set_xscale("log")
        ax.set_xlabel("τ (time / best time on the instance)")
        ax.set_ylabel("fraction solved within τ")
        ax.set_ylim(0, 1.02)
        ax.set_title(f"Performance profile, {set_name} set (QP back-ends)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, ncol=2, loc="lower right")
        fig.tight_layout()
        paths[f"profile_{set_name}"] = out / f"profile_{set_name}.png"
        save_figure(fig, paths[f"profile_{set_name}"], dpi=90, bbox_inches=None)
        plt.close(fig)

        rows = summarize(result, set_name)
        fig, ax = plt.subplots(figsize=(7, 4.2), dpi=90)
        for row in rows:
            x, y = row["median_time_us"], row["p99_error"]
            if not (np.isfinite(x) and np.isfinite(y)):
                continue
            y = max(y, 1e-17)
            color, _ = _style(row["solver"], families)
            ax.scatter(x, y, s=20 + 80 * row["success_rate"], color=color)
            ax.annotate(
                row["solver"], (x, y), fontsize=6, xytext=(3, 2), textcoords="offset points"
            )
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.axhline(ACCURACY_TOL, color="k", lw=0.8, ls="--")
        ax.set_xlabel("median time per solve call (µs)")
        ax.set_ylabel("p99 relative primal error")
        ax.set_title(f"Time vs accuracy, {set_name} set (marker size = success rate)")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        paths[f"scatter_{set_name}"] = out / f"scatter_{set_name}.png"
        save_figure(fig, paths[f"scatter_{set_name}"], dpi=90, bbox_inches=None)
        plt.close(fig)

    columns: list[tuple[str, str]] = []
    for set_name, iset in result.sets.items():
        columns += [(set_name, c) for c in iset.classes]
    names = [c.name for c in result.configs]
    F = np.full((len(names), len(columns)), np.nan)
    for j, (set_name, cls) in enumerate(columns):
        table = class_table(result, set_name)
        for i, name in enumerate(names):
            if cls in table[name]:
                F[i, j] = table[name][cls][1]
    fig, ax = plt.subplots(figsize=(1.2 + 0.75 * len(columns), 1.0 + 0.28 * len(names)), dpi=90)
    im = ax.imshow(np.ma.masked_invalid(F), vmin=0, vmax=1, cmap="Reds", aspect="auto")
    for i in range(len(names)):
        for j in range(len(columns)):
            if np.isfinite(F[i, j]):
                ax.text(j, i, f"{100 * F[i, j]:.0f}", ha="center", va="center", fontsize=6)
    ax.set_xticks(range(len(columns)), [f"{c}\n({s})" for s, c in columns], fontsize=6, rotation=45)
    ax.set_yticks(range(len(names)), names, fontsize=6)
    ax.set_title("Failure rate (%) by instance class", fontsize=9)
    fig.colorbar(im, ax=ax, fraction=0.03)
    fig.tight_layout()
    paths["failures"] = out / "failures.png"
    save_figure(fig, paths["failures"], dpi=90, bbox_inches=None)
    plt.close(fig)
    return paths


def _fmt(x: Any, kind: str = "g") -> str:
    if isinstance(x, dict):
        return ", ".join(f"{k} {v}" for k, v in sorted(x.items()))
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    x = float(x)
    if not np.isfinite(x):
        return "–"
    if kind == "pct":
        return f"{100 * x:.1f}%"
    if kind == "time":
        return f"{x:.1f}"
    if kind == "ratio":
        return f"{x:.1f}×"
    return f"{x:.1e}"


def _markdown_table(rows: list[dict[str, Any]]) -> str:
    head = (
        "| solver | n | success | optimal | median err | p99 err | max viol | "
        "median µs | p90 µs | p99 µs | ÷ closed form | statuses |"
    )
    lines = [head, "|" + "---|" * 12]
    for r in rows:
        lines.append(
            "| "
            + " | ".join(
                [
                    r["solver"],
                    _fmt(r["n"]),
                    _fmt(r["success_rate"], "pct"),
                    _fmt(r["optimal_rate"], "pct"),
                    _fmt(r["median_error"]),
                    _fmt(r["p99_error"]),
                    _fmt(r["max_violation"]),
                    _fmt(r["median_time_us"], "time"),
                    _fmt(r["p90_time_us"], "time"),
                    _fmt(r["p99_time_us"], "time"),
                    _fmt(r["ratio_to_closed_form"], "ratio"),
                    _fmt(r["status_counts"]),
                ]
            )
            + " |"
        )
    return "\n".join(lines)


def _csv_bytes(rows: list[dict[str, Any]]) -> bytes:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(CSV_COLUMNS))
    writer.writeheader()
    for r in rows:
        writer.writerow({**r, "status_counts": json.dumps(r["status_counts"], sort_keys=True)})
    return buf.getvalue().encode()


def write_report(
    result: StudyResult, out: str | Path, command: str = "", figures: bool = True
) -> dict[str, Path]:
    """Write ``report.md``, ``study_<set>.csv`` (one row per configuration),
    ``by_class.csv`` and the figures into ``out``; return the paths by key.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {}
    info = machine_info()
    md = ["# QP solver study", ""]
    if command:
        md += ["Command:", "", f"    {command}", ""]
    md += [
        f"Machine: {info['platform']} ({info['processor']}), {info['cpu_count']} CPUs, "
        f"Python {info['python']}.",
        "",
        "Versions: " + ", ".join(f"{k} {v}" for k, v in info["versions"].items()) + ".",
        "",
        f"Repeats: {result.repeats} passes per configuration, median time per instance; "
        f"study wall time {result.wall_time:.0f} s. Time is the whole `solve` call "
        "(matrix build, back-end, result check), in µs. As in `solvers.solve`, hard rows "
        "with ‖p‖² ≤ P_NORM_EPS are read as p = 0 and a back-end with a native time limit "
        f"gets {STUDY_TIME_LIMIT:g} s per call; no thread or worker process is used.",
        "",
        f"Success: optimal status and relative primal error ≤ {ACCURACY_TOL:g} against the "
        "reference (closed form where it applies, else the tight quadprog/daqp/clarabel "
        "solve with the smallest KKT residual); on an infeasible instance, the infeasible "
        "status. ‘÷ closed form’: median time over the closed form's instances (the plain "
        "class) divided by the closed form's.",
        "",
    ]
    by_class = io.StringIO()
    bc = csv.writer(by_class)
    bc.writerow(["set", "solver", "class", "n", "failure_rate", "median_time_us"])
    for set_name, iset in result.sets.items():
        refs = result.references[set_name]
        rows = summarize(result, set_name)
        paths[f"csv_{set_name}"] = out / f"study_{set_name}.csv"
        atomic_write_bytes(paths[f"csv_{set_name}"], _csv_bytes(rows))
        n_inf = int((~refs["feasible"].astype(bool)).sum())
        n_untrusted = int((~refs["trusted"].astype(bool)).sum())
        md += [
            f"## Set `{set_name}`: {len(iset)} instances",
            "",
            "Classes: "
            + ", ".join(f"{k} {v}" for k, v in iset.counts().items())
            + f". Infeasible (reference): {n_inf}. References with KKT residual above "
            f"tolerance: {n_untrusted}.",
            "",
        ]
        notes = iset.meta.get("notes")
        if notes:
            md += ["Notes: " + "; ".join(map(str, notes)), ""]
        md += [_markdown_table(rows), ""]
        table = class_table(result, set_name)
        md += [
            "Failure rate by class:",
            "",
            "| solver | " + " | ".join(iset.classes) + " |",
            "|---|" + "---|" * len(iset.classes),
        ]
        for name, row in table.items():
            cells = [_fmt(row[c][1], "pct") if c in row else "–" for c in iset.classes]
            md.append(f"| {name} | " + " | ".join(cells) + " |")
            for cls, (n, fail, med) in row.items():
                bc.writerow([set_name, name, cls, n, f"{fail:.6g}", f"{med:.6g}"])
        md.append("")
        if "slack" in iset.classes:
            osqp_rows = [n for n in table if n.startswith("osqp")]
            md += [
                "OSQP on the slack class, tightened vs default tolerances:",
                "",
                "| configuration | failure | median err | max err | median µs |",
                "|---|---|---|---|---|",
            ]
            labels = np.array(iset.labels)
            for name in osqp_rows:
                r = result.results[set_name][name]
                mask = labels == "slack"
                err = r["error"][mask]
                worst = np.nanmax(err) if np.isfinite(err).any() else np.nan
                md.append(
                    f"| {name} | {_fmt(1 - r['success'][mask].mean(), 'pct')} | "
                    f"{_fmt(_pct(err, 50))} | {_fmt(worst)} | "
                    f"{_fmt(1e6 * _pct(r['time'][mask], 50), 'time')} |"
                )
            md.append("")
    atomic_write_bytes(out / "by_class.csv", by_class.getvalue().encode())
    paths["by_class"] = out / "by_class.csv"
    md += ["## Settings", ""]
    for config in result.configs:
        md.append(f"- `{config.name}`: `{json.dumps(config.settings, sort_keys=True)}`")
    md.append("")
    if figures:
        fig_paths = _figures(result, out)
        paths.update(fig_paths)
        md += ["## Figures", ""] + [f"![{k}]({p.name})" for k, p in fig_paths.items()] + [""]
    paths["report"] = out / "report.md"
    atomic_write_bytes(paths["report"], "\n".join(md).encode())
    paths["machine"] = out / "machine.json"
    atomic_write_bytes(paths["machine"], json.dumps(info, indent=2).encode())
    return paths
