"""Adaptive cruise control with Ames et al. (2014)'s parameters, and its ICBF.

State ``x = (v, z)``: own speed (m/s) and distance to the lead car (m);
input u: wheel force (N). With rolling resistance ``F_r = f0 + f1 v + f2 v²``::

    v̇ = (u − F_r(v)) / M,     ż = v_lead − v

Safety: keep the time headway, ``b = z − T_h v ≥ 0``. b has relative degree
1, so the ICBF is ``h = ḃ + α b = (v_lead − v) − T_h (u − F_r)/M + α b``
(∂h/∂u = −T_h/M). Input set: ``|u| ≤ c M g`` (``c_a = c_d = 0.3``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from solvers.exceptions import ProblemError

from ..protocols import BarrierRows
from ..sampled_data import SampledDataMargin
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
    def state_labels(self) -> tuple[str, ...]:
        """Names of x's coordinates with their units (axis labels of figures, reports)."""
        return ("speed v (m/s)", "gap z (m)")

    @property
    def input_labels(self) -> tuple[str, ...]:
        """Names of u's coordinates with their units."""
        return ("wheel force u (N)",)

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

    def sampled_data_margin(
        self, gamma: float, input_rate: float, speeds: tuple[float, float] | None = None
    ) -> SampledDataMargin:
        """Bounds ``L`` (2, 3), ``R`` (3,) and ``H`` (2, 1) of ``safefilter.sampled_data``.

        With z = (v, z, u), ``ψ_w = ḣ + γ₀ h`` for a linear γ(h) = γ₀ h and the input
        rate w = u̇ held, and ``a(v) = ∂h_b/∂v = −1 + T_h F_r′(v)/M − α T_h``::

            ∂ψ_b/∂v = (2 f₂ T_h/M)(u − F_r)/M − a F_r′/M − α + γ₀ a
            ∂ψ_b/∂z = γ₀ α,                ∂ψ_b/∂u = (a − γ₀ T_h)/M
            ∂ψ_U/∂u = −2(w + γ₀ u)/u_max²

        bounded over ``speeds`` (m/s), |u| ≤ u_max and |w| ≤ ``input_rate``; the
        rates are ``|v̇| ≤ (u_max + F_r)/M``, ``|ż| = |v_lead − v|`` and ``|u̇| ≤
        input_rate`` (N/s); ``|∂h_b/∂u| = T_h/M`` and ``|∂h_U/∂u| ≤ 2/u_max``. The
        bound holds while the loop stays in that region.

        Parameters
        ----------
        gamma : float
            γ₀ > 0 (1/s) of the filter's linear γ.
        input_rate : float
            The largest |u̇| (N/s) of the loop (its nominal and correction together).
        speeds : (v_min, v_max) or None
            The speeds the loop keeps to (m/s); None is the state box's [0, 30].
        """
        s = self.system
        gamma, rate = float(gamma), float(input_rate)
        if not (math.isfinite(gamma) and gamma > 0):
            raise ProblemError(f"gamma must be a finite positive float (1/s), got {gamma!r}")
        if not (math.isfinite(rate) and rate >= 0):
            raise ProblemError(f"input_rate must be a finite float >= 0 (N/s), got {input_rate!r}")
        box = s.state_box()
        lo, hi = (float(box.lo[0]), float(box.hi[0])) if speeds is None else map(float, speeds)
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo <= hi):
            raise ProblemError(
                f"speeds must be finite (v_min, v_max), 0 <= v_min <= v_max, got {speeds!r}"
            )
        T, M, a_gain, umax = s.headway, s.mass, self.alpha, s.max_force
        fr_max = float(s.resistance(hi))  # F_r and F_r′ increase with v >= 0
        dfr_max = s.f1 + 2.0 * s.f2 * hi
        a_abs = max(abs(-1.0 + T * (s.f1 + 2.0 * s.f2 * v) / M - a_gain * T) for v in (lo, hi))
        l_v = (2.0 * s.f2 * T / M) * (umax + fr_max) / M + a_abs * dfr_max / M + a_gain
        l_v += gamma * a_abs
        lipschitz = np.array(
            [
                [l_v, gamma * a_gain, (a_abs + gamma * T) / M],
                [0.0, 0.0, 2.0 * (rate + gamma * umax) / umax**2],
            ]
        )
        rates = np.array([(umax + fr_max) / M, max(abs(s.v_lead - lo), abs(s.v_lead - hi)), rate])
        input_gradient = np.array([[T / M], [2.0 / umax]])  # sup |∂h/∂u| on |u| ≤ u_max
        return SampledDataMargin(lipschitz=lipschitz, rates=rates, input_gradient=input_gradient)
