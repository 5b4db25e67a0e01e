"""``CertifiedRegion``: the certified cells of a barrier certificate, as a set the
filter looks a point up in (docs/design.md §7.2).

A certificate (``verification.certify_icbf``) splits X × U into boxes and proves on
each *certified* box the bounded ICBF condition (or h < 0, or q < 0). Given
``ICBFFilter(..., certified_region=region)``, every ``FilterResult`` says in
``certified`` whether the step's (x, u) lies in one of those boxes: the filter's
closed-form or QP step there has the certificate's proof behind it, not only the
networks' measured behaviour.

The region holds the certified boxes only, as ``lo`` and ``hi`` arrays (K, n + m); a
lookup compares the point with all K boxes (about 2·K·(n + m) comparisons: a few
tens of µs for K = 10⁴). It lives in the filter core and reads the certificate's
JSON itself, so the filter needs nothing from ``verification``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from solvers.exceptions import ProblemError

__all__ = ["CertifiedRegion"]

CERTIFIED = "certified"
"""The cell status the region keeps."""


class CertifiedRegion:
    """The union of K certified boxes of X × U.

    Parameters
    ----------
    lo, hi : (K, n + m) arrays
        The boxes' corners, state coordinates first.
    n : int
        The state dimension (the first n coordinates are x, the rest u).
    """

    def __init__(self, lo: Any, hi: Any, n: int) -> None:
        lo = np.asarray(lo, dtype=float)
        hi = np.asarray(hi, dtype=float)
        if lo.ndim != 2 or lo.shape != hi.shape:
            raise ProblemError(
                f"lo and hi must be (K, n + m) arrays of one shape, got {lo.shape}, {hi.shape}"
            )
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 0 < n < lo.shape[1]:
            raise ProblemError(f"n must be an int in [1, {lo.shape[1] - 1}], got {n!r}")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo <= hi)):
            raise ProblemError("the boxes must be finite with lo <= hi")
        self.lo, self.hi, self.n = lo, hi, int(n)

    @classmethod
    def from_certificate(cls, certificate: Any) -> CertifiedRegion:
        """The certified cells of a ``verification.Certificate`` (its ``cells``
        (N, 2, n + m), ``status`` (N,) and ``n``)."""
        cells = np.asarray(certificate.cells, dtype=float)
        keep = np.asarray(certificate.status) == CERTIFIED
        return cls(cells[keep, 0].reshape(-1, cells.shape[-1]),
                   cells[keep, 1].reshape(-1, cells.shape[-1]), certificate.n)  # fmt: skip

    @classmethod
    def read(cls, path: str | os.PathLike[str]) -> CertifiedRegion:
        """The certified cells of a ``certificate.json`` that ``Certificate.write`` wrote
        (its cells inline, or in the ``cells.npz`` beside it)."""
        path = Path(path)
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
            statuses = list(data["statuses"])
            n = int(data["domain"]["n"])
            cells = data["cells"]
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise ProblemError(f"{path} is not a certificate.json: {err}") from err
        code = statuses.index(CERTIFIED) if CERTIFIED in statuses else -1
        if isinstance(cells, str):
            with np.load(path.parent / cells, allow_pickle=False) as npz:
                boxes, codes = np.asarray(npz["cells"], float), np.asarray(npz["status"])
            keep = codes == code
            return cls(boxes[keep, 0], boxes[keep, 1], n)
        rows = np.asarray(cells, dtype=float).reshape(len(cells), -1)
        d = (rows.shape[1] - 1) // 2
        keep = rows[:, 0] == code
        return cls(rows[keep, 1 : 1 + d], rows[keep, 1 + d :], n)

    def __len__(self) -> int:
        return len(self.lo)

    def contains(self, x: Any, u: Any) -> bool:
        """Whether (x (n,), u (m,)) lies in a certified box (faces included)."""
        z = np.concatenate([np.asarray(x, float).reshape(-1), np.asarray(u, float).reshape(-1)])
        if z.shape != (self.lo.shape[1],):
            raise ProblemError(
                f"(x, u) must have {self.n} + {self.lo.shape[1] - self.n} entries, got {z.size}"
            )
        return bool(np.any(np.all((self.lo <= z) & (z <= self.hi), axis=1)))

    def __repr__(self) -> str:
        return f"CertifiedRegion({len(self)} boxes, n={self.n}, m={self.lo.shape[1] - self.n})"
