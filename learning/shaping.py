"""A structured target that gives h_θ the shape an ICBF needs (our [choice]).

Trained on the hinge terms alone, h_θ settles just above zero on the whole
safe set and drops to negative in a thin wall at the obstacle boundary: ∂h/∂x·F
is ~0 until the wall, so q = −(∂h/∂x·F + ∂h/∂u·φ + γh) < 0 and the filter does
nothing until the state is inside the wall, which one Δt step crosses
(measured on the vehicle's ``small`` run: h_θ ≈ 0.038 constant up to the
collision). The obstacles and U are known even when F is not, so we add a
distillation term towards the ICBF built from the known geometry and the
*learned* dynamics::

    h_i = 2(p − c_i)·ṗ_θ(x,u) + α(‖p − c_i‖² − r_i²),   ṗ_θ = position part of F_θ
    h_U = r_U² − ‖u − c_U‖²,                           target = softmin_β(h_1..h_M, h_U)

(docs/design.md §4's analytic rows with F_θ in place of F). It applies where the
position derivative depends on u (the vehicle); for systems of higher relative
degree the target has ∂/∂u = 0 near obstacles and the term is off by default.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from safefilter.systems.base import position_index
from safefilter.torch_models import soft_min_torch
from solvers.exceptions import ProblemError

__all__ = ["structured_target", "StructuredBarrier"]


def structured_target(
    system: Any, alpha: float = 5.0, beta: float = 15.0, inflate: float = 0.0
) -> Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]:
    """``target(x (N,n), u (N,m), f (N,n)) -> (N,)`` for ``system``'s obstacles and U.

    The StructuredBarrier formula evaluated on a given F(x, u) (the training data's
    F_θ values); ``inflate`` (m) grows every obstacle radius: a margin for h_θ's fit
    error.
    """
    barrier = StructuredBarrier(
        None, system, alpha=alpha, beta=beta, inflate=inflate, input_margin=0.0
    )
    return barrier.from_derivative


class StructuredBarrier(torch.nn.Module):
    """An ICBF built from the known geometry and the *learned* dynamics F_θ::

        h(x, u) = softmin_β( 2(p − c_i)·ṗ_θ(x,u) + α(‖p − c_i‖² − (r_i + inflate)²),
                             (r_U − input_margin)² − ‖u − c_U‖² )

    A torch module ``h(x (N,n), u (N,m)) -> (N,)``, h ≥ 0 safe, that plugs into
    ``TorchBarrier`` and the verifier like the neural h_θ. It needs position
    derivatives that depend on u (relative degree 1, as for the vehicle).
    ``inflate`` (m) and ``input_margin`` absorb F_θ's error: without them the QP's
    separate rows let the state creep ~1 mm inside an obstacle (measured).
    """

    index: torch.Tensor
    centers: torch.Tensor
    radii: torch.Tensor
    u_center: torch.Tensor

    def __init__(
        self,
        dynamics: torch.nn.Module | None,
        system: Any,
        alpha: float = 5.0,
        beta: float = 15.0,
        inflate: float = 0.01,
        input_margin: float = 0.01,
    ) -> None:
        super().__init__()
        self.dynamics = dynamics
        self.alpha, self.beta = float(alpha), float(beta)
        self.register_buffer("index", torch.as_tensor(position_index(system)))
        self.register_buffer(
            "centers", torch.as_tensor(system.obstacles.centers, dtype=torch.float32)
        )
        self.register_buffer(
            "radii", torch.as_tensor(system.obstacles.radii + inflate, dtype=torch.float32)
        )
        ball = system.input_set
        self.register_buffer("u_center", torch.as_tensor(ball.center, dtype=torch.float32))
        self.r_u = float(ball.radius) - float(input_margin)

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        if self.dynamics is None:
            raise ProblemError("this StructuredBarrier has no dynamics: use from_derivative")
        return self.from_derivative(x, u, self.dynamics(x, u))

    def from_derivative(self, x: torch.Tensor, u: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
        """h at x (N,n), u (N,m) given ẋ = f (N,n)."""
        p, pdot = x[:, self.index], f[:, self.index]
        d = p[:, None, :] - self.centers.to(x)
        h_obs = 2.0 * (d * pdot[:, None, :]).sum(-1) + self.alpha * (
            (d * d).sum(-1) - self.radii.to(x) ** 2
        )
        h_u = self.r_u**2 - ((u - self.u_center.to(u)) ** 2).sum(-1)
        rows = torch.cat([h_obs, h_u[:, None]], dim=1)
        return soft_min_torch(rows, self.beta, dim=1)
