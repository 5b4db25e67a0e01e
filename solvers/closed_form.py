"""The paper's closed-form filter, batched, for numpy arrays and torch tensors.

For one hard row ``pᵀv ≥ q`` the minimum-norm solution is (Zinage et al. 2024,
eq. for v*)::

    v* = max(q, 0) / ‖p‖² · p

Where ``‖p‖² ≤ eps`` and ``q > 0`` no v satisfies the row: the result is
``v = 0`` with the infeasible flag set, never a division by zero. Where ‖p‖²
overflows (‖p‖ ≳ 1e154 in float64) v is computed from ``p/‖p‖_∞`` instead, so
the answer stays right; where v itself is too large to represent (q/‖p‖ beyond
the float range) it is ``v = 0`` with the infeasible flag set, never inf or NaN.
Ordinary p take the plain formula, bit for bit. With a
slack of weight ρ (``min ‖v‖² + ρs²``, ``pᵀv + s ≥ q``, ``s ≥ 0``) the
solution is ``v = max(q,0) p / (‖p‖² + 1/ρ)``, ``s = max(q,0) / (ρ‖p‖² + 1)``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .exceptions import ProblemError

__all__ = ["closed_form", "closed_form_slack", "P_NORM_EPS"]

P_NORM_EPS = 1e-12
"""‖p‖² at or below which p counts as zero."""


def _is_torch(x: Any) -> bool:
    return type(x).__module__.startswith("torch")


def closed_form(p: Any, q: Any, *, return_info: bool = False, eps: float = P_NORM_EPS) -> Any:
    """Minimum-norm v with ``pᵀv ≥ q``, batched over leading dimensions.

    Parameters
    ----------
    p : array or tensor (..., m)
    q : array or tensor (...) (a Python float for unbatched p)
    return_info : bool
        Also return the infeasible mask (...) (``‖p‖² ≤ eps`` and ``q > 0``).
    eps : float
        Threshold on ‖p‖².

    Returns
    -------
    v : same type and dtype as p, shape (..., m); optionally ``(v, infeasible)``.
    """
    if _is_torch(p):
        return _closed_form_torch(p, q, return_info, eps)
    if type(p) is np.ndarray and p.ndim == 1:
        # Unbatched fast path: the control-loop call. pp is finite iff p is.
        pp = float(p @ p)
        qq = float(q)
        if not (math.isfinite(pp) and math.isfinite(qq)):
            _check_finite(np.asarray(p), np.asarray(q))
        if qq <= 0.0:
            v = np.zeros_like(p)
            infeasible = False
        elif pp <= eps:
            v = np.zeros_like(p)
            infeasible = True
        else:
            if pp == math.inf:  # p finite but ‖p‖² overflows: scale by ‖p‖_∞
                s = float(np.max(np.abs(p)))
                ps = p / s
                p, pp, qq = ps, float(ps @ ps), qq / s
            scale = qq / pp
            infeasible = not math.isfinite(scale)  # v beyond the float range
            v = np.zeros_like(p) if infeasible else p * scale
        return (v, np.bool_(infeasible)) if return_info else v
    return _closed_form_numpy(p, q, return_info, eps)


def _check_finite(p: np.ndarray, q: np.ndarray) -> None:
    if not np.all(np.isfinite(p)):
        raise ProblemError(f"p must be finite, got {p!r}")
    if not np.all(np.isfinite(q)):
        raise ProblemError(f"q must be finite, got {q!r}")


def _closed_form_numpy(p: Any, q: Any, return_info: bool, eps: float) -> Any:
    p = np.asarray(p)
    if p.dtype.kind not in "fc":
        p = p.astype(float)
    q = np.asarray(q, dtype=p.dtype)
    if p.ndim == 0:
        raise ProblemError(f"p must have shape (..., m), got a scalar {p!r}")
    if q.shape != p.shape[:-1]:
        raise ProblemError(f"q must have shape {p.shape[:-1]} to match p {p.shape}, got {q.shape}")
    _check_finite(p, q)
    pp = np.einsum("...i,...i->...", p, p)
    qpos = np.maximum(q, 0)
    infeasible = (pp <= eps) & (q > 0)
    scale = np.where(pp > eps, qpos / np.where(pp > eps, pp, 1), 0).astype(p.dtype)
    v = scale[..., None] * p
    big = np.isinf(pp)
    if np.any(big):  # p finite but ‖p‖² overflows: those rows use p / ‖p‖_∞
        s = np.where(big, np.max(np.abs(p), axis=-1), 1).astype(p.dtype)
        ps = p / s[..., None]
        pps = np.einsum("...i,...i->...", ps, ps)
        v_big = ((qpos / s) / pps).astype(p.dtype)[..., None] * ps
        v = np.where(big[..., None], v_big, v)
    over = ~np.all(np.isfinite(v), axis=-1)
    if np.any(over):  # v beyond the float range: flagged, never inf or NaN
        infeasible = infeasible | over
        v = np.where(over[..., None], 0, v).astype(p.dtype)
    return (v, infeasible) if return_info else v


def _closed_form_torch(p: Any, q: Any, return_info: bool, eps: float) -> Any:
    import torch

    q = torch.as_tensor(q, dtype=p.dtype, device=p.device)
    if p.dim() == 0:
        raise ProblemError(f"p must have shape (..., m), got a scalar {p!r}")
    if tuple(q.shape) != tuple(p.shape[:-1]):
        raise ProblemError(
            f"q must have shape {tuple(p.shape[:-1])} to match p {tuple(p.shape)}, "
            f"got {tuple(q.shape)}"
        )
    if not bool(torch.isfinite(p).all()) or not bool(torch.isfinite(q).all()):
        raise ProblemError("p and q must be finite")
    pp = (p * p).sum(-1)
    ok = pp > eps
    scale = torch.where(ok, torch.relu(q) / torch.where(ok, pp, torch.ones_like(pp)), 0.0)
    v = scale.unsqueeze(-1) * p
    infeasible = (~ok) & (q > 0)
    big = torch.isinf(pp)
    if bool(big.any()):  # p finite but ‖p‖² overflows: those rows use p / ‖p‖_∞
        s = torch.where(big, p.detach().abs().amax(-1), torch.ones_like(pp))
        ps = p / s.unsqueeze(-1)
        v_big = (torch.relu(q) / s / (ps * ps).sum(-1)).unsqueeze(-1) * ps
        v = torch.where(big.unsqueeze(-1), v_big, v)
    over = ~torch.isfinite(v).all(-1)
    if bool(over.any()):  # v beyond the float range: flagged, never inf or NaN
        infeasible = infeasible | over
        v = torch.where(over.unsqueeze(-1), torch.zeros_like(v), v)
    if return_info:
        return v, infeasible
    return v


def closed_form_slack(p: np.ndarray, q: float, slack_weight: float) -> tuple[np.ndarray, float]:
    """One soft row: ``v = max(q,0) p/(‖p‖² + 1/ρ)`` and ``s = max(q,0)/(ρ‖p‖² + 1)``."""
    pp = float(p @ p)
    qpos = max(float(q), 0.0)
    return p * (qpos / (pp + 1.0 / slack_weight)), qpos / (slack_weight * pp + 1.0)
