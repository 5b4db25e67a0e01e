"""The classic (non-integral) CBF-QP for control-affine systems, in the same QP form.

For ``ẋ = f(x) + g(x)u`` and a barrier h(x), the filter
``min ‖u − u_nom‖² s.t. L_f h + L_g h·u + α h ≥ 0`` is, with ``v = u − u_nom``,
the row ``pᵀv ≥ q`` with ``p = (L_g h)ᵀ`` and ``q = −(L_f h + L_g h·u_nom + α h)``
(Ames et al. 2017). Useful to compare against, and for textbook examples.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["cbf_row"]


def cbf_row(lf_h: float, lg_h: Any, h: float, u_nom: Any, alpha: float) -> tuple[np.ndarray, float]:
    """p (m,) and q for the CBF-QP row; the filtered input is ``u_nom + v*``."""
    lg = np.atleast_1d(np.asarray(lg_h, dtype=float))
    un = np.atleast_1d(np.asarray(u_nom, dtype=float))
    return lg, -(float(lf_h) + float(lg @ un) + alpha * float(h))
