"""Torch versions of analytic barriers, dynamics and integral laws, for tests and docs.

The vehicle of docs/design.md §4 (``x = (X, Y, ψ)`` in m, m, rad; ``u = (v, δ)`` in m/s, rad)::

    F(x, u) = (v cos ψ, v sin ψ, (v/L) tan δ)
    h_i = 2 (p − c_i)·ṗ + α (‖p − c_i‖² − (r_i + margin)²),  ṗ = v (cos ψ, sin ψ)
    h_U = r_U² − ‖u‖²
    h   = −(1/β) log(Σ_i exp(−β h_i) + exp(−β h_U))        (soft-min, below every row)

and the tracking integral law ``φ = (∂π/∂x) F − K (u − π(x))``
(``safefilter.torch_models.TorchTrackingLaw``) with the go-to-goal policy of
``safefilter.systems.VehicleGoToGoal`` (docs/design.md §1).
These mirror ``safefilter.systems.vehicle`` row by row (a test compares them).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from safefilter.systems.vehicle import Vehicle, VehicleGoToGoal
from safefilter.torch_models import TorchTrackingLaw, soft_min_torch

__all__ = [
    "VehicleDynamicsTorch",
    "VehicleGoToGoalTorch",
    "VehicleSoftMinBarrier",
    "VehicleExample",
    "vehicle_example",
]


class VehicleDynamicsTorch(torch.nn.Module):
    """``F(x (N,3), u (N,2)) -> (N,3)`` of the kinematic vehicle (wheelbase L in m)."""

    def __init__(self, wheelbase: float = 0.1) -> None:
        super().__init__()
        self.wheelbase = float(wheelbase)

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        psi, v = x[:, 2], u[:, 0]
        return torch.stack(
            [v * torch.cos(psi), v * torch.sin(psi), v * torch.tan(u[:, 1]) / self.wheelbase], -1
        )


class VehicleGoToGoalTorch(torch.nn.Module):
    """``π(x (N,3)) -> (N,2)``: ``v = v_max tanh(k_d‖e‖) cos e_ψ``, ``δ = δ_max sin e_ψ``."""

    def __init__(self, policy: VehicleGoToGoal | None = None) -> None:
        super().__init__()
        policy = policy or VehicleGoToGoal()
        self.register_buffer("goal", torch.as_tensor(np.asarray(policy.goal, dtype=float)))
        self.v_max, self.delta_max, self.k_d = policy.v_max, policy.delta_max, policy.k_d

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        goal: torch.Tensor = self.goal  # type: ignore[assignment]
        e = goal.to(x.dtype) - x[:, :2]
        dist = torch.sqrt((e * e).sum(-1).clamp(min=1e-12))
        e_psi = torch.atan2(e[:, 1], e[:, 0]) - x[:, 2]
        return torch.stack(
            [
                self.v_max * torch.tanh(self.k_d * dist) * torch.cos(e_psi),
                self.delta_max * torch.sin(e_psi),
            ],
            -1,
        )


class VehicleSoftMinBarrier(torch.nn.Module):
    """Soft-min of the vehicle's analytic rows: ``h(x (N,3), u (N,2)) -> (N,)``, h ≥ 0 safe.

    Parameters
    ----------
    vehicle : Vehicle
    alpha : float
        α of the obstacle rows (1/s).
    beta : float
        Soft-min sharpness β (1/h); the soft-min lies below every row by at most log(M+1)/β.
    margin : float
        Added to every obstacle radius (m).
    """

    def __init__(
        self,
        vehicle: Vehicle | None = None,
        alpha: float = 5.0,
        beta: float = 20.0,
        margin: float = 1e-4,
    ) -> None:
        super().__init__()
        vehicle = vehicle or Vehicle()
        obs = vehicle.obstacles
        self.register_buffer("centers", torch.as_tensor(obs.centers, dtype=torch.float64))
        self.register_buffer("radii", torch.as_tensor(obs.radii + margin, dtype=torch.float64))
        self.input_radius = float(vehicle.input_radius)
        self.alpha, self.beta = float(alpha), float(beta)

    def rows(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """All rows (N, M + 1): the M obstacle rows, then the input row."""
        centers: torch.Tensor = self.centers  # type: ignore[assignment]
        radii: torch.Tensor = self.radii  # type: ignore[assignment]
        c = centers.to(x.dtype)
        r = radii.to(x.dtype)
        d = x[:, None, :2] - c[None, :, :]
        heading = torch.stack([torch.cos(x[:, 2]), torch.sin(x[:, 2])], -1)[:, None, :]
        h_obs = 2.0 * u[:, None, 0] * (d * heading).sum(-1) + self.alpha * ((d * d).sum(-1) - r * r)
        h_u = self.input_radius**2 - (u * u).sum(-1)
        return torch.cat([h_obs, h_u[:, None]], -1)

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return soft_min_torch(self.rows(x, u), self.beta, dim=-1)


@dataclass(frozen=True)
class VehicleExample:
    """Everything ``verify_icbf`` needs for the analytic vehicle."""

    h: Any
    F: Any
    phi: Any
    policy: Any
    x_box: tuple[np.ndarray, np.ndarray]
    u_box: tuple[np.ndarray, np.ndarray]
    safe: Any
    vehicle: Vehicle


def vehicle_example(
    alpha: float = 5.0,
    beta: float = 20.0,
    gain: float = 10.0,
    state_pad: float = 0.0,
    input_pad: float = 0.1,
) -> VehicleExample:
    """The analytic vehicle ICBF, its dynamics, the tracking φ, the boxes and the labels.

    The state box is ``Vehicle.state_box()`` grown by ``state_pad``; the input box
    is U's bounding box grown by ``input_pad``. Labels: safe iff the position is
    outside every obstacle and ``‖u‖ ≤ 0.5``.
    """
    from .api import system_labels

    vehicle = Vehicle()
    F = VehicleDynamicsTorch(vehicle.wheelbase)
    policy = VehicleGoToGoalTorch()
    phi = TorchTrackingLaw(policy, F, gain)
    xb = vehicle.state_box().padded(state_pad) if state_pad > 0 else vehicle.state_box()
    ub = vehicle.input_set.bounding_box().padded(input_pad)
    return VehicleExample(
        h=VehicleSoftMinBarrier(vehicle, alpha, beta),
        F=F,
        phi=phi,
        policy=policy,
        x_box=(xb.lo, xb.hi),
        u_box=(ub.lo, ub.hi),
        safe=system_labels(vehicle),
        vehicle=vehicle,
    )
