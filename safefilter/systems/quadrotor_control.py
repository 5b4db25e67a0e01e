"""The quadrotor's nominal controller: a cascaded PD go-to-goal law and its inner loop.

``QuadrotorGoToGoal`` (π(x), obstacles ignored) and ``attitude_inputs``, the attitude
loop that turns an inertial acceleration demand (m/s²) into the normalized inputs
of ``safefilter.systems.quadrotor.Quadrotor`` (also used by the baselines' velocity
tracker).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from solvers.exceptions import ProblemError

__all__ = ["INNER_LOOP_GAINS", "QuadrotorGoToGoal", "attitude_inputs"]


def _smooth_radial_saturation(v: np.ndarray, radius: float) -> np.ndarray:
    """``v·radius/√(radius² + ‖v‖²)``: smooth, ≈ v near 0, norm strictly below ``radius``."""
    return v * (radius / math.sqrt(radius * radius + float(v @ v)))


INNER_LOOP_GAINS = ("k_a", "k_w", "k_y", "k_r", "thrust_max", "u_max")
"""The keyword arguments of ``attitude_inputs``: controllers that use it carry them as fields."""


def attitude_inputs(
    system: Any,
    x: np.ndarray,
    a: np.ndarray,
    *,
    k_a: float,
    k_w: float,
    k_y: float,
    k_r: float,
    thrust_max: float,
    u_max: float,
) -> np.ndarray:
    """Normalized inputs (4,) that realise an inertial acceleration demand a (3,) (m/s²).

    The inner loop of ``QuadrotorGoToGoal`` (and of the baselines' velocity tracker):
    thrust ``u_F = (g + a_z)/(g cos φ cos θ) − 1``; desired tilt from the horizontal
    demand in the yaw frame; PD torques on the Euler angles and rates (yaw to 0); u_F
    squashed to ±thrust_max, the torques radially into the ball left over (‖u‖ < u_max).
    """
    g = float(system.gravity)
    phi, theta, psi = float(x[6]), float(x[7]), float(x[8])
    if not (math.isfinite(phi) and math.isfinite(theta) and math.isfinite(psi)):
        return np.full(4, math.nan)  # math.cos(±inf) raises; NaN says "no input here"
    tilt = max(math.cos(phi) * math.cos(theta), 0.5)
    u_f = (g + float(a[2])) / (g * tilt) - 1.0
    cp, sp = math.cos(psi), math.sin(psi)
    ax, ay = cp * a[0] + sp * a[1], -sp * a[0] + cp * a[1]
    phi_d, theta_d = -ay / g, ax / g
    jx, jy, jz = system.inertia
    om = x[9:12]
    tau = np.array(
        [
            jx * (k_a * (phi_d - phi) - k_w * om[0]),
            jy * (k_a * (theta_d - theta) - k_w * om[1]),
            jz * (-k_y * math.atan2(math.sin(psi), math.cos(psi)) - k_r * om[2]),
        ]
    )
    u_f = thrust_max * math.tanh(u_f / thrust_max)
    rest = math.sqrt(u_max**2 - u_f * u_f)
    u_tau = _smooth_radial_saturation(tau / np.asarray(system.torque_scale, dtype=float), rest)
    return np.concatenate([[u_f], u_tau])


@dataclass(frozen=True, eq=False)
class QuadrotorGoToGoal:
    """Cascaded PD go-to-goal controller π(x) for the quadrotor (obstacles ignored).

    Outer loop, on inertial position and velocity (e = p − p_goal, ṗ = R v_b)::

        a_d = −k_p e − k_d ṗ            (m/s², each axis clipped smoothly to a_max)
        u_F = F/(m g) − 1,  F = m (g + a_dz)/(cos φ cos θ)

    Desired tilt, with the horizontal demand rotated into the yaw frame
    (a' = R_z(ψ)ᵀ a_d): θ_d = a'_x/g, φ_d = −a'_y/g. Inner loop, on the Euler angles::

        τ_x = J_x(k_a(φ_d − φ) − k_w p),  τ_y = J_y(k_a(θ_d − θ) − k_w q),
        τ_z = J_z(−k_y ψ − k_r r),         u_i = τ_i / s_i

    Saturation: u_F is squashed to ±thrust_max by tanh and the torque part is radially
    squashed (smoothly) into the ball left over, so ‖π(x)‖ < u_max < 0.5 everywhere.
    ``jacobian`` is central finite differences (for φ's ∂π/∂x·F).

    Parameters
    ----------
    system : the Quadrotor (or QuadrotorPendulum: the load is ignored, the hover thrust
        is the system's)
    k_p (1/s²), k_d (1/s), a_max (m/s²): outer loop
    k_a (1/s²), k_w (1/s), k_y (1/s²), k_r (1/s): inner loop
    thrust_max, u_max : saturation levels (dimensionless)
    """

    system: Any
    k_p: float = 1.0
    k_d: float = 1.6
    a_max: float = 2.0
    k_a: float = 16.0
    k_w: float = 6.0
    k_y: float = 2.0
    k_r: float = 2.0
    thrust_max: float = 0.3
    u_max: float = 0.45

    def __post_init__(self) -> None:
        if not 0 < self.thrust_max < self.u_max:
            raise ProblemError(
                f"need 0 < thrust_max < u_max, got thrust_max={self.thrust_max}, u_max={self.u_max}"
            )

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """π(x) (4,) for x (n,)."""
        sysm = self.system
        x = np.asarray(x, dtype=float)
        if x.shape != (sysm.state_dim,):
            raise ProblemError(f"x must have shape ({sysm.state_dim},), got {x.shape}")
        e = x[:3] - sysm.goal
        pd = sysm.velocity(x)
        a = self.a_max * np.tanh((-self.k_p * e - self.k_d * pd) / self.a_max)
        return attitude_inputs(sysm, x, a, **{k: getattr(self, k) for k in INNER_LOOP_GAINS})

    def jacobian(self, x: np.ndarray, eps: float = 1e-6) -> np.ndarray:
        """∂π/∂x (4, n) by central differences (step ``eps``)."""
        x = np.asarray(x, dtype=float)
        cols = []
        for j in range(x.size):
            dx = np.zeros_like(x)
            dx[j] = eps
            cols.append((self(x + dx) - self(x - dx)) / (2 * eps))
        return np.stack(cols, axis=-1)
