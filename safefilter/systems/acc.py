"""Adaptive cruise control with Ames et al. (2014)'s parameters, and its ICBF.

State ``x = (v, z)``: own speed (m/s) and distance to the lead car (m);
input u: wheel force (N). With rolling resistance ``F_r = f0 + f1 v + f2 v²``::

    v̇ = (u − F_r(v)) / M,     ż = v_lead − v

Safety: keep the time headway, ``b = z − T_h v ≥ 0``. b has relative degree
1, so the ICBF is ``h = ḃ + α b = (v_lead − v) − T_h (u − F_r)/M + α b``
(∂h/∂u = −T_h/M). Input set: ``|u| ≤ c M g`` (``c_a = c_d = 0.3``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..protocols import BarrierRows
from ..sets import Ball, Box

__all__ = ["AdaptiveCruiseControl", "ACCBarrier"]


@dataclass(frozen=True, eq=False)
class AdaptiveCruiseControl:
    """Ames, Grizzle & Tabuada, CDC 2014: M = 1650 kg, f = (0.1, 5, 0.25), v_lead = 13.89."""

    mass: float = 1650.0
    f0: float = 0.1
    f1: float = 5.0
    f2: float = 0.25
    v_lead: float = 13.89
    v_desired: float = 24.0
    gravity: float = 9.81
    force_ratio: float = 0.3
    headway: float = 1.8
    name: str = "acc"
    state_dim: int = 2
    input_dim: int = 1

    @property
    def max_force(self) -> float:
        """c M g (N)."""
        return self.force_ratio * self.mass * self.gravity

    @property
    def input_set(self) -> Ball:
        """|u| ≤ c M g."""
        return Ball(np.zeros(1), self.max_force)

    def resistance(self, v: Any) -> Any:
        """F_r(v) (N)."""
        return self.f0 + self.f1 * v + self.f2 * v * v

    def dynamics(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """ẋ (..., 2)."""
        v = x[..., 0]
        return np.stack([(u[..., 0] - self.resistance(v)) / self.mass, self.v_lead - v], axis=-1)

    def state_box(self) -> Box:
        """Speeds 0–30 m/s, distances 0–200 m."""
        return Box([0.0, 0.0], [30.0, 200.0])

    def analytic_barrier(self, alpha: float = 1.0) -> ACCBarrier:
        """Headway row and input row."""
        return ACCBarrier(self, alpha)

    def nominal(self, x: np.ndarray, gain: float = 2000.0) -> np.ndarray:
        """Cruise at v_desired: ``u = F_r(v) − K (v − v_d)``, saturated to U."""
        u = self.resistance(x[0]) - gain * (x[0] - self.v_desired)
        return np.array([np.clip(u, -0.9 * self.max_force, 0.9 * self.max_force)])


@dataclass(frozen=True, eq=False)
class ACCBarrier:
    """``h_b = (v_lead − v) − T_h (u − F_r(v))/M + α(z − T_h v)``; ``h_U = 1 − (u/u_max)²``."""

    system: AdaptiveCruiseControl
    alpha: float = 1.0

    def rows(self, x: np.ndarray, u: np.ndarray) -> BarrierRows:
        s = self.system
        v, z = float(x[0]), float(x[1])
        T, M, a = s.headway, s.mass, self.alpha
        fr = float(s.resistance(v))
        dfr = s.f1 + 2 * s.f2 * v
        umax = s.max_force
        h = np.array(
            [
                (s.v_lead - v) - T * (float(u[0]) - fr) / M + a * (z - T * v),
                1.0 - (u[0] / umax) ** 2,
            ]
        )
        dh_dx = np.array([[-1.0 + T * dfr / M - a * T, a], [0.0, 0.0]])
        dh_du = np.array([[-T / M], [-2.0 * u[0] / umax**2]])
        return BarrierRows(h, dh_dx, dh_du)
