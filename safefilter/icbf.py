"""The ICBF condition's data p and q (Zinage et al. 2024, §3; docs/design.md §1).

For the augmented state z = (x, u) with ``u̇ = φ(x, u) + v``::

    ḣ = ∂h/∂x·F(x,u) + ∂h/∂u·(φ(x,u) + v)
    p = (∂h/∂u)ᵀ                                     (m,)
    q = −(∂h/∂x·F(x,u) + ∂h/∂u·φ(x,u) + γ(h))        scalar

and the filter row is ``pᵀv ≥ q`` (i.e. ḣ ≥ −γ(h)). ``h ≥ 0`` is safe.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .protocols import BarrierRows

__all__ = ["p_q", "soft_min"]


def p_q(
    rows: BarrierRows, f: np.ndarray, phi: np.ndarray, gamma: Any
) -> tuple[np.ndarray, np.ndarray]:
    """p (k, m) and q (k,) for every barrier row at one point."""
    p = rows.dh_du
    q = -(rows.dh_dx @ f + p @ phi + gamma(rows.h))
    return p, q


def _soft_min_parts(h: np.ndarray, beta: float) -> tuple[float, np.ndarray]:
    """The soft-min value and its weights ``softmax(−β h)`` of a (k,) array."""
    a = [-beta * hi for hi in np.asarray(h, dtype=float).reshape(-1).tolist()]
    amax = max(a)
    e = [math.exp(ai - amax) for ai in a]
    total = sum(e)
    return -(amax + math.log(total)) / beta, np.array(e) / total


def soft_min_value(h: np.ndarray, beta: float) -> float:
    """``−(1/β) log Σ exp(−β h_i)`` of a (k,) array (``soft_min`` without gradients)."""
    return _soft_min_parts(h, beta)[0]


def soft_min(rows: BarrierRows, beta: float) -> BarrierRows:
    """Smooth minimum ``h = −(1/β) log Σ exp(−β h_i)`` of k rows, with its gradient.

    It lies below every h_i (by at most log(k)/β), so ``h ≥ 0`` still
    implies every ``h_i ≥ 0``. The gradient is ``Σ w_i ∇h_i`` with
    ``w = softmax(−β h)``. Never compose barriers by product (docs/design.md §2).
    """
    h = rows.h
    if h.shape[0] == 1:
        return rows
    value, w = _soft_min_parts(h, beta)
    return BarrierRows(
        h=np.array([value]), dh_dx=(w @ rows.dh_dx)[None, :], dh_du=(w @ rows.dh_du)[None, :]
    )
