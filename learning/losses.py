"""Training losses of the three networks (docs/design.md §3).

Barrier loss over labelled samples (x_j, u_j, safe_j)::

    L_h = w_s Σ_safe (−h)_+  +  w_u Σ_unsafe (h)_+  +  w_c Σ_safe (q_θ + ε − v_max ‖p_θ‖)_+

The last term is the ICBF condition with a margin ε and a bounded correction
‖v‖ ≤ v_max (it says a v with ‖v‖ ≤ v_max satisfies pᵀv ≥ q + ε). It replaces
the paper's first term ``(−p_θᵀv* + q_θ − ε)_+``, which is identically zero for
the closed-form v*. Means are used instead of sums, so weights do not depend
on the batch size.
"""

from __future__ import annotations

from typing import Any

import torch

from safefilter.torch_models import icbf_pq_torch
from solvers.exceptions import ProblemError

__all__ = ["barrier_loss", "rk4_torch", "one_step_loss"]


def barrier_loss(
    h_fn: Any,
    x: torch.Tensor,
    u: torch.Tensor,
    safe: torch.Tensor,
    F_fn: Any,
    phi_fn: Any,
    gamma: Any = 1.0,
    eps: float = 0.01,
    v_max: float = 1.0,
    weights: tuple[float, float, float] = (1.0, 1.0, 1.0),
) -> tuple[torch.Tensor, dict[str, float]]:
    """The ICBF training loss and its parts (floats) on one batch.

    x (N, n), u (N, m), safe bool (N,); F_fn, phi_fn map (x, u) to (N, n), (N, m)
    and are treated as fixed (no gradient flows into them).
    """
    if safe.dtype != torch.bool or tuple(safe.shape) != (x.shape[0],):
        raise ProblemError(f"safe must be a bool tensor of shape ({x.shape[0]},)")
    h, p, q = icbf_pq_torch(h_fn, F_fn, phi_fn, x, u, gamma, create_graph=True)
    zero = h.new_zeros(())
    safe_f = safe.to(h.dtype)
    unsafe_f = 1.0 - safe_f
    n_safe = safe_f.sum().clamp(min=1.0)
    n_unsafe = unsafe_f.sum().clamp(min=1.0)
    l_safe = (torch.relu(-h) * safe_f).sum() / n_safe
    l_unsafe = (torch.relu(h) * unsafe_f).sum() / n_unsafe
    cond = torch.relu(q + eps - v_max * p.norm(dim=-1))
    l_cond = (cond * safe_f).sum() / n_safe if bool(safe.any()) else zero
    w_s, w_u, w_c = weights
    total = w_s * l_safe + w_u * l_unsafe + w_c * l_cond
    return total, {
        "safe": float(l_safe.detach()),
        "unsafe": float(l_unsafe.detach()),
        "icbf": float(l_cond.detach()),
        "total": float(total.detach()),
    }


def rk4_torch(F_fn: Any, x: torch.Tensor, u: torch.Tensor, dt: float) -> torch.Tensor:
    """One RK4 step of ``ẋ = F(x, u)`` with u held, batched (N, n)."""
    k1 = F_fn(x, u)
    k2 = F_fn(x + 0.5 * dt * k1, u)
    k3 = F_fn(x + 0.5 * dt * k2, u)
    k4 = F_fn(x + dt * k3, u)
    return x + (dt / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)


def one_step_loss(
    F_fn: Any, x: torch.Tensor, u: torch.Tensor, x_next: torch.Tensor, dt: float
) -> torch.Tensor:
    """Mean ``‖x_next − Φ_F(x, u, Δt)‖²`` (the neural-ODE one-step RK4 loss)."""
    return ((x_next - rk4_torch(F_fn, x, u, dt)) ** 2).sum(-1).mean()
