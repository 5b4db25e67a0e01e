"""The non-control-affine kinematic vehicle of docs/design.md §4 and its analytic ICBF.

State ``x = (X, Y, ψ)`` (m, m, rad), input ``u = (v, δ)`` (m/s, rad)::

    Ẋ = v cos ψ,   Ẏ = v sin ψ,   ψ̇ = (v / L) tan δ

U is the ball ‖u‖ ≤ 0.5 (the paper's Fig. 3); reversing (v < 0) is allowed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..integral_law import TrackingLaw
from ..protocols import BarrierRows
from ..sets import Ball, Box
from .obstacles import PAPER_VEHICLE_OBSTACLES, Obstacles

__all__ = ["Vehicle", "VehicleBarrier", "VehicleGoToGoal"]


@dataclass(frozen=True, eq=False)
class Vehicle:
    """Kinematic vehicle with steering through tan δ (wheelbase L = 0.1 m by default)."""

    wheelbase: float = 0.1
    obstacles: Obstacles = field(default_factory=lambda: PAPER_VEHICLE_OBSTACLES)
    input_radius: float = 0.5
    goal: np.ndarray = field(default_factory=lambda: np.zeros(2))
    name: str = "vehicle"
    state_dim: int = 3
    input_dim: int = 2
    saturation_priority: tuple[int, ...] = (1,)
    """Inputs a saturation into U keeps first (``learning.networks.priority_saturation``):
    the steering δ, which alone sets the path's curvature tan δ / L; the speed gives way."""

    @property
    def state_labels(self) -> tuple[str, ...]:
        """Names of x's coordinates with their units (axis labels of figures, reports)."""
        return ("X (m)", "Y (m)", "heading ψ (rad)")

    @property
    def input_labels(self) -> tuple[str, ...]:
        """Names of u's coordinates with their units."""
        return ("speed v (m/s)", "steering δ (rad)")

    @property
    def input_set(self) -> Ball:
        """U = {‖u‖ ≤ input_radius}."""
        return Ball(np.zeros(2), self.input_radius)

    def dynamics(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """ẋ (..., 3) for x (..., 3), u (..., 2)."""
        if x.ndim == 1 and u.ndim == 1:  # the control-loop call: scalar math is 3x faster
            sp, hd, steer = float(u[0]), float(x[2]), float(u[1])
            if math.isfinite(hd) and math.isfinite(steer):  # math.cos(±inf) raises
                return np.array(
                    [sp * math.cos(hd), sp * math.sin(hd), sp * math.tan(steer) / self.wheelbase]
                )
        psi = x[..., 2]
        v = u[..., 0]
        with np.errstate(invalid="ignore"):  # NaN out for a non-finite angle: no warning
            return np.stack(
                [v * np.cos(psi), v * np.sin(psi), v * np.tan(u[..., 1]) / self.wheelbase],
                axis=-1,
            )

    def position(self, x: np.ndarray) -> np.ndarray:
        """(X, Y), (..., 2)."""
        return x[..., :2]

    def rotate_about_goal(self, x: np.ndarray, angle: Any) -> np.ndarray:
        """x (..., 3) with the world rotated by ``angle`` (rad, scalar or (...,)) about the
        goal: positions rotate, the heading turns by the angle (wrapped to [−π, π)).
        The dynamics and any goal-only cost are invariant, and u = (v, δ) is unchanged."""
        x = np.asarray(x, dtype=float)
        a = np.asarray(angle, dtype=float)
        c, s = np.cos(a), np.sin(a)
        g = np.asarray(self.goal, dtype=float)
        dx, dy = x[..., 0] - g[0], x[..., 1] - g[1]
        out = np.array(x, copy=True)
        out[..., 0] = g[0] + c * dx - s * dy
        out[..., 1] = g[1] + s * dx + c * dy
        out[..., 2] = (x[..., 2] + a + math.pi) % (2.0 * math.pi) - math.pi
        return out

    def state_box(self) -> Box:
        """X = [−0.2, 1.2]² × [−π, π]: the region starts and goal live in, padded."""
        return Box([-0.2, -0.2, -math.pi], [1.2, 1.2, math.pi])

    def analytic_barrier(self, alpha: float = 5.0, margin: float = 1e-4) -> VehicleBarrier:
        """Obstacle rows and the input-ball row (docs/design.md §4)."""
        return VehicleBarrier(self, alpha=alpha, margin=margin)

    def nominal(self) -> VehicleGoToGoal:
        """The go-to-goal nominal policy π(x) (obstacles ignored)."""
        return VehicleGoToGoal(goal=self.goal)

    def tracking_law(self, gain: float = 10.0) -> TrackingLaw:
        """``u̇ = φ(x,u) + v`` with φ tracking the go-to-goal nominal ``VehicleGoToGoal``."""
        return TrackingLaw(VehicleGoToGoal(goal=self.goal), self.dynamics, gain=gain)

    def sample_initial_states(self, count: int, rng: np.random.Generator) -> np.ndarray:
        """Positions uniform in [0,1]², heading in [−π, π); redrawn within 0.05 of an obstacle."""
        out = np.empty((count, 3))
        i = 0
        while i < count:
            x = np.array([rng.uniform(), rng.uniform(), rng.uniform(-math.pi, math.pi)])
            if self.obstacles.clearance(x[:2]) > 0.05 and np.linalg.norm(x[:2] - self.goal) > 0.1:
                out[i] = x
                i += 1
        return out


@dataclass(frozen=True, eq=False)
class VehicleBarrier:
    """Analytic ICBF rows for the vehicle, h ≥ 0 safe::

        h_i = 2(p − c_i)·ṗ(x,u) + α(‖p − c_i‖² − (r_i + margin)²),  ṗ = v(cos ψ, sin ψ)
        h_U = r_U² − ‖u‖²

    ``∂h_i/∂δ = 0``: obstacle rows can only act through the speed (docs/design.md §4).
    """

    vehicle: Vehicle
    alpha: float = 5.0
    margin: float = 1e-4

    def rows(self, x: np.ndarray, u: np.ndarray) -> BarrierRows:
        """h (M+1,), dh_dx (M+1, 3), dh_du (M+1, 2) at one (x, u)."""
        obs = self.vehicle.obstacles
        X, Y, psi = float(x[0]), float(x[1]), float(x[2])
        v, delta = float(u[0]), float(u[1])
        # math.cos(±inf) raises: a non-finite heading gives NaN rows instead
        c, s = (math.cos(psi), math.sin(psi)) if math.isfinite(psi) else (math.nan, math.nan)
        a = self.alpha
        h, gx, gu = [], [], []
        # Scalar loop: M is small, and per-element numpy calls cost more than the math.
        for (cx, cy), r in zip(obs.centers.tolist(), obs.radii.tolist()):
            dx, dy = X - cx, Y - cy
            radial = dx * c + dy * s  # (p − c)·(cos ψ, sin ψ)
            rr = r + self.margin
            h.append(2.0 * v * radial + a * (dx * dx + dy * dy - rr * rr))
            gx.append(
                (
                    2.0 * v * c + 2.0 * a * dx,
                    2.0 * v * s + 2.0 * a * dy,
                    2.0 * v * (dy * c - dx * s),
                )
            )
            gu.append((2.0 * radial, 0.0))
        h.append(self.vehicle.input_radius**2 - v * v - delta * delta)
        gx.append((0.0, 0.0, 0.0))
        gu.append((-2.0 * v, -2.0 * delta))
        return BarrierRows(np.array(h), np.array(gx), np.array(gu))

    def values(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Batched h (..., M+1) for x (..., 3), u (..., 2)."""
        obs = self.vehicle.obstacles
        d = x[..., None, :2] - obs.centers
        heading = np.stack([np.cos(x[..., 2]), np.sin(x[..., 2])], axis=-1)[..., None, :]
        r = obs.radii + self.margin
        h_obs = 2.0 * u[..., None, 0] * (d * heading).sum(-1) + self.alpha * (
            (d * d).sum(-1) - r * r
        )
        h_u = self.vehicle.input_radius**2 - (u * u).sum(-1)
        return np.concatenate([h_obs, h_u[..., None]], axis=-1)


@dataclass(frozen=True, eq=False)
class VehicleGoToGoal:
    """A simple nominal controller that drives (or reverses) towards the goal.

    With ``e = g − p``, ``θ = atan2(e_y, e_x)`` and heading error ``e_ψ = θ − ψ``::

        v = v_max tanh(k_d ‖e‖) cos e_ψ,     δ = δ_max sin e_ψ

    Forward when the goal is ahead, reversing when it is behind; on each branch
    the steering turns the front (or the back) towards the goal.
    ‖π(x)‖ ≤ √(v_max² + δ_max²) < 0.5 with the defaults. Obstacles are ignored:
    they are the filter's job. ``jacobian`` is exact (for φ's ∂π/∂x·F).

    A car-like vehicle cannot turn without moving (ψ̇ ∝ v), and no continuous
    static feedback brings it to a point from every heading (Brockett's
    condition): with the goal abeam and closer than the turning radius this
    law stalls. ``safefilter.navigation.supervisor.DeadlockSupervisor`` detects such stalls
    and steers out of them.
    """

    goal: np.ndarray = field(default_factory=lambda: np.zeros(2))
    v_max: float = 0.35
    delta_max: float = 0.35
    k_d: float = 6.0

    def _parts(self, x: np.ndarray) -> tuple:
        ex, ey = float(self.goal[0] - x[0]), float(self.goal[1] - x[1])
        d2 = max(ex * ex + ey * ey, 1e-12)
        d = math.sqrt(d2)
        e_psi = math.atan2(ey, ex) - float(x[2])
        if not math.isfinite(e_psi):  # math.cos(±inf) raises: NaN says "no input here"
            return ex, ey, d2, d, math.nan, math.nan, math.tanh(self.k_d * d)
        return ex, ey, d2, d, math.cos(e_psi), math.sin(e_psi), math.tanh(self.k_d * d)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        _, _, _, _, ce, se, th = self._parts(x)
        return np.array([self.v_max * th * ce, self.delta_max * se])

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """∂π/∂x (2, 3)."""
        ex, ey, d2, d, ce, se, th = self._parts(x)
        dd = (-ex / d, -ey / d)  # ∂‖e‖/∂p
        dtheta = (ey / d2, -ex / d2)  # ∂θ/∂p; ∂e_ψ/∂ψ = −1
        sech2 = 1.0 - th * th
        jv = [self.v_max * (self.k_d * sech2 * dd[i] * ce - th * se * dtheta[i]) for i in range(2)]
        jd = [self.delta_max * ce * dtheta[i] for i in range(2)]
        return np.array(
            [[jv[0], jv[1], self.v_max * th * se], [jd[0], jd[1], -self.delta_max * ce]]
        )
