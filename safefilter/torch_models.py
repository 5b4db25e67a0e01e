"""The torch autograd path: any torch module ``h(x, u)`` gives p and q.

Three layers:

- ``icbf_pq_torch``: batched torch tensors in, ``(h, p, q)`` out, differentiable
  (``create_graph=True``) so training and verification share one formula;
- torch building blocks: ``soft_min_torch`` (the soft-min of barrier rows) and
  ``TorchTrackingLaw`` (the tracking integral law ``φ = (∂π/∂x)·F − K(u − π(x))``
  of docs/design.md §1 for torch π and F);
- ``TorchBarrier`` / ``TorchDynamics`` / ``TorchPolicy``: numpy adapters that make
  torch modules fit the filter's protocols (``Barrier.rows``, ``Dynamics``,
  ``Policy`` with ``jacobian``), so a user's own trained networks plug into
  ``ICBFFilter`` without our training code.

torch is imported inside this module only; ``import safefilter`` does not load it.
With ``p = (∂h/∂u)ᵀ`` and ``q = −(∂h/∂x·F + ∂h/∂u·φ + γ(h))`` (docs/design.md §1).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from solvers.exceptions import ProblemError

from .protocols import BarrierRows

__all__ = [
    "icbf_pq_torch",
    "soft_min_torch",
    "TorchTrackingLaw",
    "TorchBarrier",
    "TorchDynamics",
    "TorchPolicy",
    "apply_gamma",
    "jvp",
]


def jvp(fn: Any, x: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``fn(x)`` (N, m) and ``(∂fn/∂x)(x)·v`` (N, m) for x, v (N, n), by two reverse passes.

    With y = fn(x) and a dummy cotangent g (N, m): ``w = (∂y/∂x)ᵀ g`` is linear in g, so
    ``∂(wᵀv)/∂g = (∂y/∂x) v``, the Jacobian-vector product (the double-backward trick).
    ``fn`` maps rows to rows (they do not interact), so each row's product is its own
    ``J_i v_i``; no Jacobian is formed.

    [choice] Not ``torch.func.jvp``: on the verifier's 10⁶-point sweeps this is about
    1.2× faster on the CPU, and ``torch.func`` imports ``torch._dynamo`` on its first
    call (over 1 s), which a short ``safefilter verify`` pays each run; nor does it
    keep global forward-AD state, so one law may be called from several threads.

    Both results are part of the graph (differentiable) when grad mode is on and x or
    v requires grad; otherwise they are detached, as ``torch.func.jvp`` returns them.
    """
    outer = torch.is_grad_enabled() and (x.requires_grad or v.requires_grad)
    with torch.enable_grad():
        xr = x if x.requires_grad else x.detach().requires_grad_(True)
        y = fn(xr)
        g = torch.zeros_like(y, requires_grad=True)
        # scalar outputs (Σ y·g, Σ w·v) rather than grad_outputs: the same products, and a
        # tensor grad_outputs makes autograd import sympy on its first call (0.5 s)
        (w,) = torch.autograd.grad(
            (y * g).sum(), xr, create_graph=True, allow_unused=True, materialize_grads=True
        )
        if not w.requires_grad:  # y does not depend on x: the product is 0
            tangent = torch.zeros_like(y)
        else:
            (tangent,) = torch.autograd.grad(
                (w * v).sum(), g, create_graph=outer, allow_unused=True, materialize_grads=True
            )
    if not outer:
        return y.detach(), tangent.detach()
    return y, tangent


def apply_gamma(gamma: Any, h: torch.Tensor) -> torch.Tensor:
    """γ(h) for a float γ₀ (linear) or a callable on tensors."""
    return gamma(h) if callable(gamma) else float(gamma) * h


def _scalar_output(h: torch.Tensor, n: int) -> torch.Tensor:
    if h.dim() == 2 and h.shape[1] == 1:
        h = h[:, 0]
    if tuple(h.shape) != (n,):
        raise ProblemError(
            f"h(x, u) must return shape (N,) or (N, 1) with N={n}, got {tuple(h.shape)}"
        )
    return h


def icbf_pq_torch(
    h_fn: Any,
    F_fn: Any,
    phi_fn: Any,
    x: torch.Tensor,
    u: torch.Tensor,
    gamma: Any = 1.0,
    create_graph: bool = False,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Batched ``h`` (N,), ``p`` (N, m), ``q`` (N,) at x (N, n), u (N, m).

    ``h_fn(x, u) -> (N,)``, ``F_fn(x, u) -> (N, n)``, ``phi_fn(x, u) -> (N, m)``:
    torch modules or plain functions of tensors. ``create_graph=True`` keeps the
    graph so a loss on p and q can be back-propagated to the parameters of h.
    """
    x = x.detach().requires_grad_(True)
    u = u.detach().requires_grad_(True)
    h = _scalar_output(h_fn(x, u), x.shape[0])
    # allow_unused + materialize_grads: a barrier that ignores u (p ≡ 0) or x gets a
    # zero gradient, not an error; the verifier must report exactly that case.
    dh_dx, dh_du = torch.autograd.grad(
        h.sum(), (x, u), create_graph=create_graph, allow_unused=True, materialize_grads=True
    )
    if not create_graph:
        x, u = x.detach(), u.detach()
    f = F_fn(x, u)
    phi = phi_fn(x, u)
    q = -((dh_dx * f).sum(-1) + (dh_du * phi).sum(-1) + apply_gamma(gamma, h))
    if not create_graph:
        h, dh_du, q = h.detach(), dh_du.detach(), q.detach()
    return h, dh_du, q


def soft_min_torch(rows: torch.Tensor, beta: float, dim: int = -1) -> torch.Tensor:
    """Soft-min ``−(1/β) log Σ_i exp(−β rows_i)`` over ``dim`` (differentiable).

    Parameters
    ----------
    rows : tensor (..., M, ...)
        Barrier rows h_i (units of h), reduced over ``dim``.
    beta : float
        Sharpness β > 0 (1/units of h): the value lies below ``min_i rows_i`` by at
        most ``log(M)/β`` and tends to it as β → ∞.
    dim : int
        The axis of the M rows.

    Returns
    -------
    tensor
        ``rows`` with ``dim`` removed; computed with ``torch.logsumexp`` (no overflow).
    """
    return -torch.logsumexp(-beta * rows, dim=dim) / beta


class TorchTrackingLaw(torch.nn.Module):
    """The tracking integral law ``φ(x, u) = (∂π/∂x)(x) F(x, u) − K (u − π(x))`` (N, m).

    u̇ = φ makes the input follow the policy: ``d/dt (u − π(x)) = −K (u − π(x))``
    along ẋ = F(x, u) (docs/design.md §1). Units of u per second.

    Parameters
    ----------
    policy : callable x (N, n) -> (N, m)
        The policy π, a torch module or function of tensors, differentiable in x.
    dynamics : callable x (N, n), u (N, m) -> (N, n)
        ẋ = F(x, u), units of x per second.
    gain : float
        K (1/s).

    Notes
    -----
    ``(∂π/∂x) F`` is a Jacobian-vector product (``jvp``), one per row, so no
    Jacobian is formed.
    """

    def __init__(self, policy: Any, dynamics: Any, gain: float = 10.0) -> None:
        super().__init__()
        self.policy = policy
        self.dynamics = dynamics
        self.gain = float(gain)

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        f = self.dynamics(x, u)
        pi, dpi = jvp(self.policy, x, f)
        return dpi - self.gain * (u - pi)


class TorchBarrier:
    """A torch module ``h(x (N,n), u (N,m)) -> (N,)`` as a one-row ``Barrier``."""

    def __init__(self, module: Any, dtype: torch.dtype = torch.float32) -> None:
        self.module = module
        self.dtype = dtype

    def rows(self, x: np.ndarray, u: np.ndarray) -> BarrierRows:
        """h (1,), dh_dx (1, n), dh_du (1, m) by autograd."""
        xt = torch.as_tensor(np.asarray(x)[None, :], dtype=self.dtype).requires_grad_(True)
        ut = torch.as_tensor(np.asarray(u)[None, :], dtype=self.dtype).requires_grad_(True)
        h = _scalar_output(self.module(xt, ut), 1)
        gx, gu = torch.autograd.grad(h.sum(), (xt, ut), allow_unused=True, materialize_grads=True)
        return BarrierRows(h.detach().double().numpy(), gx.double().numpy(), gu.double().numpy())

    def values(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """h (N,) for x (N, n), u (N, m), or h (1,) for one point x (n,), u (m,); no
        gradients."""
        x, u = np.asarray(x), np.asarray(u)
        single = x.ndim == 1
        xb, ub = (x[None, :], u[None, :]) if single else (x, u)
        with torch.no_grad():
            h = self.module(
                torch.as_tensor(xb, dtype=self.dtype), torch.as_tensor(ub, dtype=self.dtype)
            )
        return _scalar_output(h, len(xb)).double().numpy()


class TorchDynamics:
    """A torch module ``F(x, u) -> ẋ`` as a numpy ``Dynamics`` (single or batched)."""

    def __init__(self, module: Any, dtype: torch.dtype = torch.float32) -> None:
        self.module = module
        self.dtype = dtype

    def __call__(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        x = np.asarray(x)
        single = x.ndim == 1
        with torch.no_grad():
            xt = torch.as_tensor(np.atleast_2d(x), dtype=self.dtype)
            ut = torch.as_tensor(np.atleast_2d(np.asarray(u)), dtype=self.dtype)
            f = self.module(xt, ut).double().numpy()
        return f[0] if single else f


class TorchPolicy:
    """A torch module ``π(x) -> u`` as a numpy ``Policy`` with an autograd ``jacobian``."""

    def __init__(self, module: Any, dtype: torch.dtype = torch.float32) -> None:
        self.module = module
        self.dtype = dtype

    def __call__(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x)
        single = x.ndim == 1
        with torch.no_grad():
            u = self.module(torch.as_tensor(np.atleast_2d(x), dtype=self.dtype)).double().numpy()
        return u[0] if single else u

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """∂π/∂x (m, n) at one x (n,)."""
        xt = torch.as_tensor(np.asarray(x), dtype=self.dtype)
        jac = torch.autograd.functional.jacobian(lambda z: self.module(z[None, :])[0], xt)
        return jac.double().numpy()
