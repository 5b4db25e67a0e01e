"""The verification report: counts, rates, worst margins, certificates; JSON and HTML.

``VerificationReport.write(out_dir)`` writes, each atomically with mode 0644
(``solvers.atomic_io``: a temporary file in the same folder, then ``os.replace``):

- ``report.json``: every count, rate and margin, the settings, the Lipschitz
  constants with their assumptions, the certificates, the worst counterexamples,
  the package version and the command line;
- ``report.html``: self-contained (figures as base64 PNG): h over an x-plane and
  over the u-plane with violations marked, histograms of margins, certified cells;
- ``counterexamples.npz``: every kept counterexample (x, u, margin, index) per check.
"""

from __future__ import annotations

import base64
import html
import io
import json
import os
import platform
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from solvers.atomic_io import atomic_savez, atomic_write_bytes

from .checks import CHECK_DESCRIPTIONS
from .lipschitz import LipschitzBound, _jsonable

__all__ = ["VerificationReport", "read_report", "REPORT_SCHEMA"]

REPORT_SCHEMA = "safefilter.verification/1"
"""The ``schema`` field of report.json."""

_JSON_CEX = 50


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("safefilter")
    except Exception:  # noqa: BLE001 - metadata missing in a bare checkout
        import safefilter

        return str(getattr(safefilter, "__version__", "unknown"))


@dataclass(eq=False)
class VerificationReport:
    """What ``verify_icbf`` found.

    Attributes
    ----------
    points_checked : int
        Number of points evaluated.
    violations : dict[str, int]
        Check name -> number of violating points.
    rates : dict[str, float | None]
        Check name -> violating fraction of the points it applies to (None if none).
    worst : dict[str, dict]
        Check name -> ``{"margin", "index", "x", "u"}`` at the smallest margin.
    applicable : dict[str, int]
        Check name -> number of points it applies to.
    points_in_S : int
        Points where the ICBF checks apply.
    max_correction : float
        ``max over S of ‖v*‖ = max(q, 0)/‖p‖`` (units of u/s): the smallest v_max for
        which ``bounded_icbf_condition`` holds at every checked point (inf where p = 0
        and q > 0).
    settings : dict
        Every setting (tolerances, bounds, sampler, dtype, seeds).
    lipschitz : dict[str, LipschitzBound]
    certificates : dict[str, CellCertificate]
        Per-cell certificates (grids only).
    counterexamples : dict[str, dict[str, array]]
        Check name -> worst violating points ``index (K,), margin (K,), x (K, n), u (K, m)``.
    qp_crosscheck : dict
        Exact box test against ``solvers.solve`` at some points.
    timing : dict
        Seconds spent checking and in total.
    command : list of str
    figure_data : dict
        Arrays behind the HTML figures (not in report.json).
    """

    points_checked: int
    violations: dict[str, int]
    rates: dict[str, float | None]
    worst: dict[str, dict[str, Any]]
    applicable: dict[str, int]
    points_in_S: int
    max_correction: float
    settings: dict[str, Any]
    lipschitz: dict[str, LipschitzBound]
    certificates: dict[str, Any]
    counterexamples: dict[str, dict[str, np.ndarray]]
    qp_crosscheck: dict[str, Any]
    timing: dict[str, float]
    command: list[str]
    figure_data: dict[str, Any] = field(default_factory=dict, repr=False)

    # ------------------------------------------------------------------ views
    @property
    def certified_fraction(self) -> float | None:
        """Fraction of S's grid cells certified for the bounded ICBF condition by the
        weight-norm Lipschitz bound (a proof); None without a grid or when S is empty."""
        cert = self.certificates.get("bounded_icbf_margin")
        return None if cert is None else cert.fraction

    @property
    def certified_fraction_empirical(self) -> float | None:
        """The same with the (safety-factor times) empirical Lipschitz estimate: no proof."""
        cert = self.certificates.get("bounded_icbf_margin/empirical")
        return None if cert is None else cert.fraction

    def counterexample_points(
        self, checks: tuple[str, ...] = ("icbf_condition", "bounded_icbf_condition")
    ) -> tuple[np.ndarray, np.ndarray]:
        """Kept counterexamples of the given checks, deduplicated: x (K, n), u (K, m)."""
        xs, us, idx = [], [], []
        for c in checks:
            cex = self.counterexamples.get(c)
            if cex is None or len(cex["index"]) == 0:
                continue
            xs.append(cex["x"])
            us.append(cex["u"])
            idx.append(cex["index"])
        if not xs:
            n = len(self.settings["sampler"]["box"]["x_lo"])
            m = len(self.settings["sampler"]["box"]["u_lo"])
            return np.zeros((0, n)), np.zeros((0, m))
        _, first = np.unique(np.concatenate(idx), return_index=True)
        return np.concatenate(xs)[first], np.concatenate(us)[first]

    def summary(self) -> str:
        """A few lines for a terminal."""
        lines = [
            f"points checked: {self.points_checked} ({self.settings['sampler']['kind']}), "
            f"in S: {self.points_in_S}, {self.timing['check_seconds']:.1f} s checking; "
            f"max ||v*|| on S = {self.max_correction:.4g} (v_max = {self.settings['v_max']})"
        ]
        for c in self.violations:
            rate = self.rates[c]
            w = self.worst[c]["margin"]
            lines.append(
                f"  {c:<24} violations {self.violations[c]:>9} / {self.applicable[c]:<9} "
                f"rate {format(rate, '.3e') if rate is not None else '   n/a   '}  "
                f"worst margin {format(w, '.4g') if w is not None else 'n/a'}"
            )
        for key, cert in self.certificates.items():
            frac = "n/a" if cert.fraction is None else f"{cert.fraction:.4f}"
            lines.append(
                f"  certified [{key}]: {frac} of {cert.cells_in_S} cells "
                f"(L={cert.lipschitz.value:.4g}, {cert.lipschitz.method})"
            )
        qp = self.qp_crosscheck
        lines.append(
            f"  qp cross-check ({qp.get('solver')}): {qp.get('agreed')}/{qp.get('checked')} agree"
        )
        return "\n".join(lines)

    # ------------------------------------------------------------------- JSON
    def to_json(self) -> dict[str, Any]:
        """The machine-readable report (what report.json holds)."""
        cex_json = {}
        for c, cex in self.counterexamples.items():
            k = min(_JSON_CEX, len(cex["index"]))
            cex_json[c] = {
                "kept": int(len(cex["index"])),
                "points": [
                    {
                        "index": int(cex["index"][i]),
                        "margin": float(cex["margin"][i]),
                        "x": cex["x"][i].tolist(),
                        "u": cex["u"][i].tolist(),
                    }
                    for i in range(k)
                ],
            }
        out = {
            "schema": REPORT_SCHEMA,
            "package": "safefilter",
            "version": _version(),
            "python": platform.python_version(),
            "command": self.command,
            "points_checked": int(self.points_checked),
            "points_in_S": int(self.points_in_S),
            "max_correction": self.max_correction,
            "checks": {c: CHECK_DESCRIPTIONS[c] for c in self.violations},
            "violations": {c: int(v) for c, v in self.violations.items()},
            "applicable": {c: int(v) for c, v in self.applicable.items()},
            "rates": dict(self.rates),
            "worst": self.worst,
            "settings": self.settings,
            "lipschitz": {k: v.to_json() for k, v in self.lipschitz.items()},
            "certificates": {k: v.to_json() for k, v in self.certificates.items()},
            "certified_fraction": self.certified_fraction,
            "certified_fraction_empirical": self.certified_fraction_empirical,
            "counterexamples": cex_json,
            "qp_crosscheck": self.qp_crosscheck,
            "timing": self.timing,
        }
        return _jsonable(out)

    # ------------------------------------------------------------------ write
    def write(self, out_dir: str | os.PathLike[str]) -> dict[str, Path]:
        """Write report.json, report.html and counterexamples.npz into ``out_dir``.

        Returns the three paths. Each file is written atomically, mode 0644.
        """
        out = Path(out_dir)
        paths = {
            "json": out / "report.json",
            "html": out / "report.html",
            "npz": out / "counterexamples.npz",
        }
        data = json.dumps(self.to_json(), indent=2, allow_nan=False).encode()
        atomic_write_bytes(paths["json"], data)
        arrays: dict[str, np.ndarray] = {}
        for c, cex in self.counterexamples.items():
            for k, v in cex.items():
                arrays[f"{c}.{k}"] = np.asarray(v)
        atomic_savez(paths["npz"], **arrays)
        atomic_write_bytes(paths["html"], self.to_html().encode())
        return paths

    # ------------------------------------------------------------------- HTML
    def figures(self) -> dict[str, str]:
        """Figure name -> base64 PNG (matplotlib, Agg back-end)."""
        import matplotlib

        matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt

        figs: dict[str, str] = {}

        def encode(fig: Any) -> str:
            # fixed margins (set at creation): a layout engine or bbox_inches="tight"
            # measures every text extent and draws again, most of the figures' time
            buf = io.BytesIO()
            fig.savefig(buf, format="png", dpi=90)
            plt.close(fig)
            return base64.b64encode(buf.getvalue()).decode()

        fd = self.figure_data
        box = self.settings["sampler"]["box"]
        names = self.settings.get("axis_labels") or (
            [f"x{j}" for j in range(len(box["x_lo"]))] + [f"u{j}" for j in range(len(box["u_lo"]))]
        )
        for key, title in (("x", "h over an x-plane"), ("u", "h over the u-plane")):
            pl = fd.get("planes", {}).get(key)
            if pl is None:
                continue
            fig, ax = plt.subplots(figsize=(5.6, 4.6))
            fig.subplots_adjust(left=0.13, right=0.95, bottom=0.11, top=0.93)
            a, b, hv = np.asarray(pl["a"]), np.asarray(pl["b"]), np.asarray(pl["h"])
            lim = float(np.nanmax(np.abs(hv))) or 1.0
            im = ax.pcolormesh(a, b, hv, cmap="RdBu", vmin=-lim, vmax=lim, shading="auto")
            fig.colorbar(im, ax=ax, label="h")
            if np.nanmin(hv) < 0 < np.nanmax(hv):
                ax.contour(a, b, hv, levels=[0.0], colors="k", linewidths=1.2)
            A, B = np.meshgrid(a, b, indexing="xy")
            vb = np.asarray(pl["bounded_violation"])
            if vb.any():
                ax.scatter(A[vb], B[vb], s=4, c="orange", marker="s", label="bounded ICBF violated")
            vi = np.asarray(pl["icbf_violation"])
            if vi.any():
                ax.scatter(A[vi], B[vi], s=10, c="red", marker="x", label="ICBF condition violated")
            if "label_violation" in pl:
                vl = np.asarray(pl["label_violation"])
                if vl.any():
                    ax.scatter(A[vl], B[vl], s=3, c="magenta", marker=".", label="label disagrees")
                ax.contour(
                    a,
                    b,
                    np.asarray(pl["safe"]).astype(float),
                    levels=[0.5],
                    colors="green",
                    linewidths=1.0,
                    linestyles="--",
                )
            d0, d1 = pl["dims"]
            base = ", ".join(
                f"{names[j]}={pl['base'][j]:.3g}" for j in range(len(names)) if j not in (d0, d1)
            )
            ax.set_xlabel(names[d0])
            ax.set_ylabel(names[d1])
            ax.set_title(f"{title} ({base})", fontsize=8)
            if vb.any() or vi.any():
                ax.legend(loc="upper right", fontsize=7)
            figs[f"plane_{key}"] = encode(fig)

        hg = np.asarray(fd.get("hist_bounded_margin", np.zeros(0)))
        hh = np.asarray(fd.get("hist_h", np.zeros(0)))
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.4))
        fig.subplots_adjust(left=0.07, right=0.98, bottom=0.16, top=0.95, wspace=0.22)
        for ax, vals, label in (
            (axes[0], hg, "bounded-ICBF margin v_max||p|| - q on S"),
            (axes[1], hh, "h (all points)"),
        ):
            vals = vals[np.isfinite(vals)]
            if vals.size:
                ax.hist(vals, bins=100, color="steelblue")
                ax.axvline(0.0, color="red", lw=1)
                ax.set_yscale("log")
            ax.set_xlabel(label)
            ax.set_ylabel("points (subsample)")
        figs["histograms"] = encode(fig)

        proj = fd.get("certified_projection")
        if proj is not None:
            frac = np.asarray(proj["fraction"], dtype=float)
            fig, ax = plt.subplots(figsize=(5.6, 4.6))
            fig.subplots_adjust(left=0.13, right=0.95, bottom=0.11, top=0.93)
            extent = (proj["x_lo"][0], proj["x_hi"][0], proj["x_lo"][1], proj["x_hi"][1])
            img = ax.imshow(
                frac.T, origin="lower", extent=extent, vmin=0, vmax=1, cmap="viridis", aspect="auto"
            )
            fig.colorbar(img, ax=ax, label="certified fraction of S cells (empirical L)")
            ax.set_xlabel(names[0])
            ax.set_ylabel(names[1])
            ax.set_title(
                f"certified cells, projected on ({names[0]}, {names[1]}); grey = no S cell",
                fontsize=8,
            )
            ax.set_facecolor("0.8")
            figs["certified"] = encode(fig)
        return figs

    def to_html(self) -> str:
        """A self-contained HTML page: tables and embedded PNG figures."""
        esc = html.escape
        js = self.to_json()
        rows = []
        for c in self.violations:
            rate = self.rates[c]
            w = self.worst[c]
            where = (
                ""
                if w["x"] is None
                else f"x={np.round(w['x'], 4).tolist()}, u={np.round(w['u'], 4).tolist()}"
            )
            rows.append(
                "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>".format(
                    esc(c),
                    esc(CHECK_DESCRIPTIONS[c]),
                    self.violations[c],
                    self.applicable[c],
                    "n/a" if rate is None else f"{rate:.3e}",
                    "n/a" if w["margin"] is None else f"{w['margin']:.4g}",
                    esc(where),
                )
            )
        cert_rows = []
        for key, cert in self.certificates.items():
            cert_rows.append(
                "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>".format(
                    esc(key),
                    "n/a" if cert.fraction is None else f"{cert.fraction:.4f}",
                    cert.certified,
                    cert.cells_in_S,
                    esc(f"{cert.lipschitz.value:.4g} ({cert.lipschitz.method})"),
                    esc(cert.statement),
                )
            )
        lip_rows = [
            "<tr><td>{}</td><td>{}</td><td>{}</td></tr>".format(
                esc(k), esc(str(v["value"])), esc(v["assumptions"])
            )
            for k, v in js["lipschitz"].items()
        ]
        uncert = ""
        cert = self.certificates.get("bounded_icbf_margin/empirical")
        if cert is not None:
            uncert = (
                f"<p>{cert.uncertified_count} uncertified S cells (empirical L); the worst "
                f"{min(len(cert.uncertified_index), 20)} by flat grid index: "
                f"{esc(str(cert.uncertified_index[:20].tolist()))} (full list of up to 1000 in "
                "report.json).</p>"
            )
        figs = self.figures()
        captions = {
            "plane_x": "h over the plane of the first two state coordinates (other coordinates "
            "at the box centre). Black: h = 0; green dashed: label boundary; orange squares: "
            "bounded ICBF condition violated; red crosses: ICBF condition (p = 0 => q <= 0) "
            "violated.",
            "plane_u": "h over the input plane, at the state of the worst bounded-condition "
            "counterexample (or the box centre).",
            "histograms": "Histograms of margins (random subsample of the checked points).",
            "certified": "Fraction of S cells certified, per (x0, x1) column of the grid.",
        }
        fig_html = "".join(
            f'<figure><img alt="{esc(k)}" src="data:image/png;base64,{v}"/>'
            f"<figcaption>{esc(captions.get(k, k))}</figcaption></figure>"
            for k, v in figs.items()
        )
        settings = esc(json.dumps(js["settings"], indent=1))
        qp = self.qp_crosscheck
        return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>ICBF verification report</title>
<style>
body {{ font-family: sans-serif; margin: 1.5em; max-width: 1150px; }}
table {{ border-collapse: collapse; font-size: 12px; margin-bottom: 1em; }}
td, th {{ border: 1px solid #bbb; padding: 3px 6px; vertical-align: top; }}
th {{ background: #eee; }}
figure {{ display: inline-block; margin: 0.5em; vertical-align: top; max-width: 560px; }}
figure img {{ max-width: 100%; }}
figcaption {{ font-size: 11px; color: #333; }}
pre {{ font-size: 11px; background: #f6f6f6; padding: 0.5em; overflow-x: auto; }}
</style></head><body>
<h1>ICBF verification report</h1>
<p>{self.points_checked} points ({esc(self.settings["sampler"]["kind"])}), {self.points_in_S} in S,
checked in {self.timing["check_seconds"]:.1f} s. safefilter {esc(js["version"])}.
Largest correction needed on S: max ||v*|| = {self.max_correction:.4g} (v_max =
{self.settings["v_max"]}).
Command: <code>{esc(" ".join(self.command))}</code></p>
<p><b>Certified fraction of S</b> (bounded ICBF condition on whole cells): weight-norm bound
(proof): {esc(str(self.certified_fraction))}; empirical Lipschitz estimate (no proof):
{esc(str(self.certified_fraction_empirical))}.</p>
<h2>Checks</h2>
<table><tr><th>check</th><th>statement</th><th>violations</th><th>applies to</th><th>rate</th>
<th>worst margin</th><th>where</th></tr>{"".join(rows)}</table>
<h2>Figures</h2>{fig_html}
<h2>Certificates</h2>
<table><tr><th>certificate</th><th>fraction</th><th>certified</th><th>cells in S</th><th>L</th>
<th>statement</th></tr>{"".join(cert_rows)}</table>{uncert}
<h2>Lipschitz constants</h2>
<table><tr><th>quantity</th><th>value</th><th>assumptions</th></tr>{"".join(lip_rows)}</table>
<h2>QP cross-check</h2><p>{qp.get("agreed")} of {qp.get("checked")} points agree between the
exact box test and <code>solvers.solve</code> ({esc(str(qp.get("solver")))}).</p>
<h2>Settings</h2><pre>{settings}</pre>
</body></html>
"""


def read_report(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Load a report.json (or the folder holding it) as a dict."""
    p = Path(path)
    if p.is_dir():
        p = p / "report.json"
    with open(p, encoding="utf-8") as fh:
        return json.load(fh)
