"""The learned integral law φ(x, u) in torch, batched (docs/design.md §1)::

    φ(x, u) = (∂π_θ/∂x)(x) · F_θ(x, u) − K (u − π_θ(x))

The first term is the time derivative of π_θ along the learned flow, computed
as one forward-mode Jacobian-vector product (no (m, n) Jacobian is formed), so
a batch costs about two policy evaluations. With ``e = u − π_θ(x)`` the law gives
``ė = −K e + v``: with v = 0 the input tracks π_θ at rate K (1/s).
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import nn

from safefilter.torch_models import jvp
from solvers.exceptions import ProblemError

from .networks import PolicyNet

__all__ = ["LearnedPhi", "policy_derivative"]


def policy_derivative(
    policy: Any, x: torch.Tensor, xdot: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``π(x)`` (N, m) and ``(∂π/∂x)(x)·ẋ`` (N, m) by a Jacobian-vector product:
    the tangent carried forward for a ``PolicyNet`` (``PolicyNet.jvp``), the
    double-backward product of ``safefilter.torch_models.jvp`` for any other policy.

    ``policy`` maps (N, n) to (N, m) row by row (rows do not interact), so the
    JVP of the batch with the tangent ẋ (N, n) is the per-row ``J_i ẋ_i``.
    """
    if not isinstance(x, torch.Tensor) and callable(getattr(type(x), "jvp", None)):
        # a bounded tensor of the verifier (verification.bounds.Jet) brings its own
        # Jacobian-vector product: torch.func cannot trace it
        return x.jvp(policy, xdot)  # type: ignore[attr-defined]
    if isinstance(policy, PolicyNet):
        return policy.jvp(x, xdot)
    return jvp(policy, x, xdot)


class LearnedPhi(nn.Module):
    """φ(x (N,n), u (N,m)) -> (N,m) from a policy π(x) and dynamics F(x, u) (torch modules).

    Parameters
    ----------
    policy : torch module or function, (N, n) -> (N, m)
    dynamics : torch module or function, ((N, n), (N, m)) -> (N, n)
    gain : float
        K > 0 (1/s).
    simple : bool
        Use the cruder ``φ = −K(u − π(x))`` (docs/design.md §1's option).
    """

    def __init__(self, policy: Any, dynamics: Any, gain: float = 10.0, simple: bool = False):
        super().__init__()
        gain = float(gain)
        if not math.isfinite(gain) or gain <= 0:
            raise ProblemError(f"gain must be a finite positive float (1/s), got {gain}")
        self.policy = policy
        self.dynamics = dynamics
        self.gain = gain
        self.simple = bool(simple)

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        if self.simple:
            return -self.gain * (u - self.policy(x))
        return self.with_flow(x, u, self.dynamics(x, u))

    def with_flow(self, x: torch.Tensor, u: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
        """φ(x, u) given f = F(x, u) (N, n) of this module's ``dynamics``, already
        computed (the verifier's bounds reuse F's enclosure this way)."""
        if self.simple:
            return -self.gain * (u - self.policy(x))
        pi, dpi = policy_derivative(self.policy, x, f)
        return dpi - self.gain * (u - pi)
