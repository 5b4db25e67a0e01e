"""``Certificate``: the cells of X × U with their status, the fractions, and the report files.

``cert.write(out_dir)`` writes ``certificate.json`` (the verdict, fractions, cell
counts, budget, the statement and its assumptions, and every cell's box and
status; above ``JSON_CELL_LIMIT`` cells the boxes go to ``cells.npz`` beside it,
named in the JSON), ``counterexamples.npz`` and a self-contained ``report.html``
with the certified / falsified / undecided regions on two planes through the
domain's centre (cells that contain the plane, drawn in the plane's axes).
"""

from __future__ import annotations

import base64
import html
import io
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from safefilter.certified_region import CertifiedRegion
from solvers.atomic_io import atomic_savez, atomic_write_bytes, atomic_write_json

__all__ = ["Certificate", "JSON_CELL_LIMIT", "STATUS_NAMES"]

STATUS_NAMES = ("outside", "certified", "falsified", "undecided")
"""Cell statuses, in the order of their integer codes."""

JSON_CELL_LIMIT = 200_000
"""Above this many cells the boxes are written to cells.npz instead of the JSON."""

_COLOURS = {
    "outside": "#d9d9d9",
    "certified": "#1a9850",
    "falsified": "#d73027",
    "undecided": "#fee08b",
}


def _percent(f: float | None) -> str:
    if f is None:
        return "n/a"
    if 0 < f < 0.001 or 0.999 < f < 1:
        return f"{100 * f:.3g} %"  # "0.0 %" or "100.0 %" would hide cells
    return f"{100 * f:.1f} %"


@dataclass(frozen=True)
class Certificate:
    """The result of ``certify_icbf``.

    Attributes
    ----------
    cells : array (N, 2, n + m)
        Each cell's lower and upper corner; together they tile the domain.
    status : array (N,) of str
        One of ``STATUS_NAMES`` per cell.
    volume : array (N,)
        Each cell's volume as a fraction of the domain's.
    counterexamples : array (K, n + m)
        Points (x, u) with h ≥ 0 that violate the bounded condition.
    n : int
        State dimension.
    domain : (lo, hi)
        The box X × U, arrays (n + m,).
    search : dict
        How the branch-and-bound ran: its order, cells a round, first grid, depth of
        back-substitution, falsification points and split (``CertifySettings``).
    barrier_cap : float, optional
        The cap c of a capped barrier h = min(ĥ, c) (``BarrierNet.cap``), named in the
        assumptions.
    """

    cells: np.ndarray
    status: np.ndarray
    volume: np.ndarray
    counterexamples: np.ndarray
    n: int
    domain: tuple[np.ndarray, np.ndarray]
    gamma: Any
    v_max: float
    model_error: float
    model_error_source: str | None
    budget_s: float
    elapsed_s: float
    cells_bounded: int
    out_of_budget: bool
    max_splits: int
    search: dict[str, Any] = field(default_factory=dict)
    names: tuple[str, ...] | None = None
    counterexamples_labelled_safe: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    barrier_cap: float | None = None

    # -- fractions -------------------------------------------------------------------
    def _volume_of(self, name: str) -> float:
        return float(self.volume[self.status == name].sum()) if len(self.volume) else 0.0

    @property
    def outside_fraction(self) -> float:
        """Volume proven outside S, as a fraction of the whole domain."""
        return self._volume_of("outside")

    def _of_relevant(self, name: str) -> float:
        rest = 1.0 - self.outside_fraction
        if rest <= 0:
            return 0.0
        return self._volume_of(name) / rest

    @property
    def certified_fraction(self) -> float:
        """Certified volume over the volume not proven outside S (a lower bound for S)."""
        return self._of_relevant("certified")

    @property
    def falsified_fraction(self) -> float:
        return self._of_relevant("falsified")

    @property
    def undecided_fraction(self) -> float:
        return self._of_relevant("undecided")

    def status_at(self, x: Any, u: Any) -> np.ndarray:
        """The status of the cell holding each point (x (K, n), u (K, m)); points outside the
        domain get ``"outside-domain"``. A point on a shared face gets the first cell's."""
        z = np.concatenate(
            [np.atleast_2d(np.asarray(x, float)), np.atleast_2d(np.asarray(u, float))], 1
        )
        out = np.full(len(z), "outside-domain", dtype=object)
        found = np.zeros(len(z), dtype=bool)
        for start in range(0, len(self.cells), 65536):
            cells = self.cells[start : start + 65536]
            inside = np.all(
                (z[:, None] >= cells[None, :, 0]) & (z[:, None] <= cells[None, :, 1]), axis=-1
            )
            hit = inside.any(1) & ~found
            out[hit] = self.status[start + inside[hit].argmax(1)]
            found |= hit
        return out

    def certified_region(self) -> CertifiedRegion:
        """The certified cells as a ``safefilter.CertifiedRegion``: give it to the filter
        (``ICBFFilter(..., certified_region=...)``) and each ``FilterResult.certified``
        says whether the step's (x, u) lies in one."""
        return CertifiedRegion.from_certificate(self)

    def counts(self) -> dict[str, int]:
        """Cells per status."""
        return {s: int((self.status == s).sum()) for s in STATUS_NAMES}

    @property
    def statement(self) -> str:
        eps = f" + {self.model_error:g}·‖∂h/∂x‖" if self.model_error else ""
        return (
            "for every (x, u) in a certified cell with h(x, u) >= 0: q(x, u)"
            f"{eps} <= v_max ||p(x, u)|| with v_max = {self.v_max:g}, "
            "p = dh/du, q = -(dh/dx F + dh/du phi + gamma(h)); so wherever h >= 0 some v "
            "with ||v|| <= v_max satisfies p.v >= q"
            + (f" for every dynamics within {self.model_error:g} of F" if self.model_error else "")
        )

    @property
    def assumptions(self) -> list[str]:
        out = [
            "h, F and phi are the real-valued functions their torch code defines with the "
            "weights taken exactly; bounds are computed in float64 interval arithmetic rounded "
            "outward (verification.bounds)",
            "ReLU's derivative on a box holding its kink is the interval [0, 1] (Clarke's "
            "generalized gradient); the mean-value form uses Clarke's mean-value theorem",
            "fractions are of the volume not proven outside S = {h >= 0}, a superset of S",
        ]
        if self.model_error:
            src = self.model_error_source or "given by the caller"
            out.append(f"the true dynamics are within {self.model_error:g} of F (eps: {src})")
        else:
            out.append("the dynamics are exactly F (no model error)")
        if self.barrier_cap is not None:
            c = f"{self.barrier_cap:g}"
            out.append(
                f"h is capped: h = min(h_raw, {c}), the same S = {{h_raw >= 0}}; where "
                f"h_raw >= {c} on a cell, h is the constant {c} and q = -gamma({c})"
            )
        return out

    def verdict(self) -> str:
        """One line: certified, falsified and undecided fractions."""
        k = len(self.counterexamples)
        return (
            f"certified on {_percent(self.certified_fraction)} of S, falsified on "
            f"{_percent(self.falsified_fraction)} ({k} counterexamples), undecided "
            f"{_percent(self.undecided_fraction)}"
        )

    def summary(self) -> str:
        c = self.counts()
        return (
            self.verdict()
            + f"\n  cells: {sum(c.values())} ({', '.join(f'{k} {v}' for k, v in c.items())}); "
            f"{self.cells_bounded} bounded in {self.elapsed_s:.1f} s of {self.budget_s:g} s"
            + (" (budget spent)" if self.out_of_budget else "")
            + f"\n  outside S: {_percent(self.outside_fraction)} of the domain"
        )

    # -- files -----------------------------------------------------------------------
    def to_json(self, cells_file: str | None = None) -> dict[str, Any]:
        lo, hi = self.domain
        out: dict[str, Any] = {
            "verdict": self.verdict(),
            "fractions": {
                "certified": self.certified_fraction,
                "falsified": self.falsified_fraction,
                "undecided": self.undecided_fraction,
                "outside_of_domain": self.outside_fraction,
            },
            "cell_counts": self.counts(),
            "counterexamples": len(self.counterexamples),
            "counterexamples_labelled_safe": self.counterexamples_labelled_safe,
            "statement": self.statement,
            "assumptions": self.assumptions,
            "gamma": self.gamma,
            "v_max": self.v_max,
            "model_error": self.model_error,
            "model_error_source": self.model_error_source,
            "budget": {
                "budget_s": self.budget_s,
                "elapsed_s": self.elapsed_s,
                "cells_bounded": self.cells_bounded,
                "out_of_budget": self.out_of_budget,
                "max_splits": self.max_splits,
            },
            "search": self.search,
            "domain": {"lo": lo.tolist(), "hi": hi.tolist(), "n": self.n, "names": self.names},
            "statuses": list(STATUS_NAMES),
        }
        codes = np.array([STATUS_NAMES.index(s) for s in self.status], dtype=int)
        if cells_file is None:
            out["cells"] = [
                [int(c), *b[0].tolist(), *b[1].tolist()] for c, b in zip(codes, self.cells)
            ]
            out["cells_format"] = "[status code, lo (n+m)..., hi (n+m)...]"
        else:
            out["cells"] = cells_file
        out.update(self.extra)
        return out

    def write(self, out_dir: str | os.PathLike[str]) -> dict[str, Path]:
        """Write certificate.json, counterexamples.npz and report.html into ``out_dir``."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        paths = {
            "json": out / "certificate.json",
            "html": out / "report.html",
            "counterexamples": out / "counterexamples.npz",
        }
        cells_file = None
        if len(self.cells) > JSON_CELL_LIMIT:
            codes = np.array([STATUS_NAMES.index(s) for s in self.status], dtype=np.int8)
            paths["cells"] = out / "cells.npz"
            atomic_savez(paths["cells"], cells=self.cells, status=codes)
            cells_file = "cells.npz"
        atomic_write_json(paths["json"], self.to_json(cells_file), sort_keys=False)
        atomic_savez(paths["counterexamples"], points=self.counterexamples)
        atomic_write_bytes(paths["html"], self.to_html().encode())
        return paths

    def _labels(self) -> list[str]:
        if self.names is not None:
            return list(self.names)
        m = len(self.domain[0]) - self.n
        return [f"x{j}" for j in range(self.n)] + [f"u{j}" for j in range(m)]

    def planes(self) -> list[tuple[int, int]]:
        """The figure planes: (x₀, x₁) and (u₀, u₁) (or (x₀, u₀) when m = 1)."""
        d = len(self.domain[0])
        m = d - self.n
        out = []
        if self.n >= 2:
            out.append((0, 1))
        if m >= 2:
            out.append((self.n, self.n + 1))
        elif m == 1 and self.n >= 1:
            out.append((0, self.n))
        return out

    def figures(self) -> dict[str, str]:
        """Plane name -> base64 PNG of the cells' statuses on that plane."""
        import matplotlib

        matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt
        from matplotlib.patches import Patch, Rectangle

        lo, hi = self.domain
        centre = (lo + hi) / 2
        labels = self._labels()
        figs: dict[str, str] = {}
        for a, b in self.planes():
            others = [k for k in range(len(lo)) if k not in (a, b)]
            inside = np.ones(len(self.cells), dtype=bool)
            for k in others:
                inside &= (self.cells[:, 0, k] <= centre[k]) & (centre[k] <= self.cells[:, 1, k])
            fig, ax = plt.subplots(figsize=(5.6, 4.8))
            for box, st in zip(self.cells[inside], self.status[inside]):
                ax.add_patch(
                    Rectangle(
                        (box[0, a], box[0, b]),
                        box[1, a] - box[0, a],
                        box[1, b] - box[0, b],
                        facecolor=_COLOURS[st],
                        edgecolor="none",
                    )
                )
            ax.set_xlim(lo[a], hi[a])
            ax.set_ylim(lo[b], hi[b])
            ax.set_xlabel(labels[a])
            ax.set_ylabel(labels[b])
            fixed = ", ".join(f"{labels[k]} = {centre[k]:.3g}" for k in others)
            ax.set_title(f"cell status, plane through {fixed}", fontsize=8)
            ax.legend(
                handles=[Patch(color=c, label=s) for s, c in _COLOURS.items()],
                loc="upper right",
                fontsize=7,
            )
            buf = io.BytesIO()
            fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
            plt.close(fig)
            figs[f"{labels[a]} / {labels[b]}"] = base64.b64encode(buf.getvalue()).decode()
        return figs

    def to_html(self) -> str:
        esc = html.escape
        c = self.counts()
        rows = "".join(
            f"<tr><td>{esc(k)}</td><td>{v}</td></tr>"
            for k, v in [
                ("certified (of S)", _percent(self.certified_fraction)),
                ("falsified (of S)", _percent(self.falsified_fraction)),
                ("undecided (of S)", _percent(self.undecided_fraction)),
                ("outside S (of the domain)", _percent(self.outside_fraction)),
                ("cells", " · ".join(f"{k} {v}" for k, v in c.items())),
                ("cells bounded", str(self.cells_bounded)),
                ("time", f"{self.elapsed_s:.1f} s of {self.budget_s:g} s"),
                ("counterexamples", str(len(self.counterexamples))),
            ]
        )
        assumptions = "".join(f"<li>{esc(a)}</li>" for a in self.assumptions)
        figs = "".join(
            f'<figure><img alt="{esc(k)}" src="data:image/png;base64,{v}">'
            f"<figcaption>{esc(k)}</figcaption></figure>"
            for k, v in self.figures().items()
        )
        return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>ICBF certificate</title>
<style>body{{font-family:sans-serif;max-width:60em;margin:2em auto}}
td{{padding:0.2em 1em}}figure{{display:inline-block;margin:0.5em}}</style></head>
<body><h1>ICBF certificate</h1>
<p><strong>{esc(self.verdict())}</strong></p>
<table>{rows}</table>
<h2>Statement</h2><p>{esc(self.statement)}</p>
<h2>Assumptions</h2><ul>{assumptions}</ul>
<h2>Cells on two planes</h2>{figs}
</body></html>
"""
