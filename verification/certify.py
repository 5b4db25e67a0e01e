"""Lipschitz-certified coverage of a grid: from samples to a statement about every point.

Statement certified for a cell
------------------------------
Let the grid sampler tile the box into cells ``C_k`` with centres ``z_k`` and
cell radius ``r = ½‖δ‖₂`` (every point of ``C_k`` is within r of ``z_k``). Let
``g`` be a margin with ``|g(z) − g(z')| ≤ L ‖z − z'‖₂`` on the box. If::

    g(z_k) > L · r

then ``g(z) ≥ g(z_k) − L r > 0`` for **every** ``z ∈ C_k``: the cell is certified.

With ``g = v_max‖p‖ − q`` (the bounded-ICBF margin) a certified cell is one on
which the bounded ICBF condition ``q < v_max‖p‖`` holds everywhere, hence also
``p = 0 ⇒ q < 0``. With ``g = h`` (resp. ``−h``) a certified cell lies wholly
inside (resp. outside) ``{h > 0}``.

Assumptions: the margin's samples are exact (floating-point evaluation error of
h, p, q is not bounded here), and L holds on the box. With the weight-norm
bound (``method = "weight-norm"``) the certificate is a proof under the
assumptions it lists; with the empirical estimate it is a heuristic, reported
apart and never called certified without that qualifier.

"Certified fraction of S" counts cells whose centre lies in S (the set the
checks apply to): the certified ones among them, divided by their number.

``certify_grid`` is the verifier's certification step: the bounded-ICBF margin
with the weight-norm and with the (scaled) empirical constant, and the sign of h.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from solvers.exceptions import ProblemError

from .lipschitz import LipschitzBound

__all__ = ["CellCertificate", "certify_cells", "certify_grid"]


@dataclass(frozen=True)
class CellCertificate:
    """Per-cell certificate of one margin on a grid.

    Attributes
    ----------
    quantity : str
        The margin certified (e.g. ``"bounded_icbf_margin"``).
    lipschitz : LipschitzBound
        The constant used.
    cell_radius : float
        r (units of z).
    cells_in_S : int
        Cells whose centre lies in S.
    certified : int
        Cells of S with ``margin > L r``.
    fraction : float or None
        certified / cells_in_S (None when S has no cell).
    uncertified_index : array (K,)
        Flat indices of the uncertified S cells, worst (smallest margin − L r) first,
        at most ``max_listed``.
    uncertified_count : int
    certified_mask : array bool (N,) or None
        Per-cell flag over the whole grid (False outside S), kept for figures.
    """

    quantity: str
    lipschitz: LipschitzBound
    cell_radius: float
    cells_in_S: int
    certified: int
    fraction: float | None
    uncertified_index: np.ndarray
    uncertified_count: int
    certified_mask: np.ndarray | None = field(default=None, repr=False)

    @property
    def statement(self) -> str:
        """The sentence the certificate supports."""
        kind = "proved" if self.lipschitz.method != "empirical" else "estimated (no proof)"
        if not self.lipschitz.finite:
            return (
                f"no cell certified: no finite Lipschitz constant of {self.quantity} "
                f"({self.lipschitz.method}: {self.lipschitz.assumptions})"
            )
        return (
            f"{self.certified} of {self.cells_in_S} grid cells of S have {self.quantity} > "
            f"L*r = {self.lipschitz.value:.4g}*{self.cell_radius:.4g} at their centre, so "
            f"{self.quantity} > 0 on the whole cell ({kind}; L {self.lipschitz.method})"
        )

    def to_json(self, max_listed: int = 1000) -> dict[str, Any]:
        """JSON-friendly dict (at most ``max_listed`` uncertified cells listed)."""
        return {
            "quantity": self.quantity,
            "lipschitz": self.lipschitz.to_json(),
            "cell_radius": self.cell_radius,
            "cells_in_S": self.cells_in_S,
            "certified": self.certified,
            "fraction": self.fraction,
            "uncertified_count": self.uncertified_count,
            "uncertified_index": self.uncertified_index[:max_listed].tolist(),
            "statement": self.statement,
        }


def certify_cells(
    margin: np.ndarray,
    in_S: np.ndarray,
    lipschitz: LipschitzBound,
    cell_radius: float,
    quantity: str,
    max_listed: int = 1000,
) -> CellCertificate:
    """Certify every grid cell whose centre margin exceeds ``L · cell_radius``.

    Parameters
    ----------
    margin : array (N,)
        The margin at the N cell centres (NaN counts as not certified).
    in_S : array bool (N,)
        Centres in S.
    lipschitz : LipschitzBound
    cell_radius : float
        ½‖δ‖₂ of the grid.
    quantity : str
    max_listed : int
        Uncertified cells listed (worst first).
    """
    margin = np.asarray(margin, dtype=float).reshape(-1)
    in_S = np.asarray(in_S, dtype=bool).reshape(-1)
    if margin.shape != in_S.shape:
        raise ProblemError(f"margin {margin.shape} and in_S {in_S.shape} must have equal shape")
    if not np.isfinite(cell_radius) or cell_radius < 0:
        raise ProblemError(f"cell_radius must be a finite float >= 0, got {cell_radius}")
    slack = (
        margin - lipschitz.value * cell_radius
        if lipschitz.finite
        else np.full_like(margin, -np.inf)
    )
    with np.errstate(invalid="ignore"):
        ok = in_S & (slack > 0)
    cells = int(in_S.sum())
    cert = int(ok.sum())
    bad = np.flatnonzero(in_S & ~ok)
    keyed = np.where(np.isnan(slack[bad]), -np.inf, slack[bad])
    order = np.argsort(keyed, kind="stable")[:max_listed]
    return CellCertificate(
        quantity=quantity,
        lipschitz=lipschitz,
        cell_radius=float(cell_radius),
        cells_in_S=cells,
        certified=cert,
        fraction=cert / cells if cells else None,
        uncertified_index=bad[order],
        uncertified_count=int(bad.size),
        certified_mask=ok,
    )


def certify_grid(
    margin: np.ndarray,
    h: np.ndarray,
    in_S: np.ndarray,
    safe: np.ndarray | None,
    lipschitz: dict[str, LipschitzBound],
    cell_radius: float,
    safety: float,
) -> dict[str, CellCertificate]:
    """Every certificate of a grid pass.

    Parameters
    ----------
    margin : float array (N,)
        Bounded-ICBF margin ``g = v_max‖p‖ − q`` (units of h/s) at the N cell centres.
    h : float array (N,)
        h at the cell centres (units of h).
    in_S : bool array (N,)
        Centres in S.
    safe : bool array (N,) or None
        Centre labels (None without labels).
    lipschitz : dict[str, LipschitzBound]
        ``margin_constants``' result (keys ``"bounded_icbf_margin/weight-norm"``,
        ``"bounded_icbf_margin/empirical"``, ``"h/weight-norm"``).
    cell_radius : float
        r = ½‖δ‖₂ of the grid (units of z).
    safety : float
        Factor applied to the empirical constant.

    Returns
    -------
    dict[str, CellCertificate]
        ``"bounded_icbf_margin"``: g > L r with the weight-norm L (a proof);
        ``"bounded_icbf_margin/empirical"``: g > (safety · L_emp) r (no proof);
        ``"h_sign"`` (with labels): h > L_h r on safe centres and −h > L_h r on unsafe
        ones, over all N cells; ``"h_sign_S"``: h > L_h r on the centres of S ∩ {h ≥ 0}.
    """
    emp = lipschitz["bounded_icbf_margin/empirical"]
    emp_scaled = LipschitzBound(
        emp.value * safety,
        emp.quantity,
        "empirical",
        f"{safety} x the empirical estimate ({emp.assumptions})",
    )
    wn_h = lipschitz["h/weight-norm"]
    out = {
        "bounded_icbf_margin": certify_cells(
            margin,
            in_S,
            lipschitz["bounded_icbf_margin/weight-norm"],
            cell_radius,
            "bounded_icbf_margin",
        ),
        "bounded_icbf_margin/empirical": certify_cells(
            margin, in_S, emp_scaled, cell_radius, "bounded_icbf_margin"
        ),
    }
    if safe is not None:
        # h's sign on labelled cells: margin h where the centre is safe, −h where unsafe.
        sign_margin = np.where(safe, h, -h).astype(np.float32)
        out["h_sign"] = certify_cells(
            sign_margin, np.ones(len(h), dtype=bool), wn_h, cell_radius, "h_sign_margin"
        )
    out["h_sign_S"] = certify_cells(h, in_S & (h >= 0), wn_h, cell_radius, "h")
    return out
