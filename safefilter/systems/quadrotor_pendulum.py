"""Beard's quadrotor carrying a cable-suspended point-mass load (16 states, 4 inputs).

The airframe is the quadrotor of :mod:`safefilter.systems.quadrotor` (same parameters,
same normalized inputs); a load of mass m_L hangs from its centre of mass on a massless,
taut cable of length L, as in Sreenath, Lee & Kumar (CDC 2013). The cable direction (unit
vector from airframe to load) is parameterized by two swing angles (α, β)::

    s(α, β) = R_x(α) R_y(β) (0, 0, −1) = (−sin β, cos β sin α, −cos β cos α)

so α = β = 0 is the load hanging straight down; α swings it about the inertial x axis,
β about the rotated y axis. State ``x = (p, v_b, φ, θ, ψ, ω, α, β, α̇, β̇)`` (16,); units
as the quadrotor's, angles in rad, rates in rad/s. The position of the task (obstacles,
goal) is the airframe's ``p``; the load is at ``p_L = p + L s``.

Derivation (Newton, z up, f = F R e₃ the thrust vector, M = m_Q + m_L, T the cable
tension)::

    m_Q p̈   = f − m_Q g e₃ + T s            airframe
    m_L p̈_L = −T s − m_L g e₃               load,  p̈_L = p̈ + L s̈

Subtracting gives ``L s̈ = −T s M/(m_Q m_L) − f/m_Q`` (gravity cancels), and the cable
constraint ``s·s̈ = −‖ṡ‖²`` fixes the tension::

    T = (m_L / M) (m_Q L ‖ṡ‖² − s·f),      ‖ṡ‖² = cos²β α̇² + β̇²

(T = m_L g in hover). Projecting ``s̈`` on the orthogonal tangent vectors
``s_α = ∂s/∂α`` (norm cos β) and ``s_β = ∂s/∂β`` (norm 1), with the curvature terms of
``s̈ = S η̈ + Ṡ η̇``::

    α̈ = −(f·s_α)/(m_Q L cos²β) + 2 tan β α̇ β̇
    β̈ = −(f·s_β)/(m_Q L) − sin β cos β α̇²

The airframe's body-velocity equation is Beard's with the cable force T s added; its
attitude dynamics are untouched (the cable is attached at the centre of mass). The thrust
is normalized on the total weight, ``F = M g (1 + u_F)``, so u = 0 is hover with the load
at rest and x = 0 is an equilibrium. Valid while the cable is taut (T > 0, see
``tension``) and away from β = ±π/2 (cable horizontal, where the angles are singular).
The total energy obeys ``dE/dt = f·ṗ + ω·τ`` (the cable does no net work): tested.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any

import numpy as np

from ..sets import Ball, Box
from .obstacles import Obstacles, random_layout
from .quadrotor import (
    QUADROTOR_INPUT_LABELS,
    QUADROTOR_STATE_LABELS,
    RANDOM_FEEDBACK,
    RANDOM_INPUT_SCALE,
    HighOrderObstacleBarrier,
    QuadrotorGoToGoal,
    _check_airframe,
    _check_xu,
    _matvec,
    _sample_rest_starts,
    _stack,
    quadrotor_terms,
    rotation_terms,
)

__all__ = ["QuadrotorPendulum"]


@dataclass(frozen=True, eq=False)
class QuadrotorPendulum:
    """Quadrotor with a suspended point-mass load among spherical obstacles.

    Parameters
    ----------
    mass : airframe mass m_Q (kg), default 1.4 (the quadrotor's)
    load_mass : m_L (kg), default 0.2
    cable_length : L (m), default 0.5
    inertia : airframe (J_x, J_y, J_z) (kg·m²)
    gravity : g (m/s²)
    torque_scale : s (N·m), τ_i = s_i u_i
    obstacles : M spheres (d = 3) for the airframe position; default 3 seeded random spheres
    input_radius : U = {‖u‖ ≤ input_radius}
    goal : goal position of the airframe (3,) (m)
    """

    mass: float = 1.4
    load_mass: float = 0.2
    cable_length: float = 0.5
    inertia: tuple[float, float, float] = (0.054, 0.054, 0.104)
    gravity: float = 9.81
    torque_scale: tuple[float, float, float] = (0.25, 0.25, 0.1)
    obstacles: Obstacles = field(
        default_factory=lambda: random_layout(3, 3, np.random.default_rng(0))
    )
    input_radius: float = 0.5
    goal: np.ndarray = field(default_factory=lambda: np.zeros(3))
    name: str = "quadrotor_pendulum"
    random_input_scale: float = RANDOM_INPUT_SCALE  # D_F noise scale (see the constant)
    random_feedback: bool = RANDOM_FEEDBACK  # D_F exploration with feedback (ditto)
    state_dim: int = 16
    input_dim: int = 4

    @property
    def state_labels(self) -> tuple[str, ...]:
        """Names of x's coordinates with their units (axis labels of figures, reports)."""
        return QUADROTOR_STATE_LABELS + (
            "swing α (rad)",
            "swing β (rad)",
            "swing rate α̇ (rad/s)",
            "swing rate β̇ (rad/s)",
        )

    @property
    def input_labels(self) -> tuple[str, ...]:
        """Names of u's coordinates with their units."""
        return QUADROTOR_INPUT_LABELS

    def __post_init__(self) -> None:
        _check_airframe(self, ("mass", "load_mass", "cable_length"))

    @property
    def total_mass(self) -> float:
        """M = m_Q + m_L (kg)."""
        return self.mass + self.load_mass

    @property
    def hover_thrust(self) -> float:
        """M g (N): the thrust at u_F = 0."""
        return self.total_mass * self.gravity

    @property
    def input_set(self) -> Ball:
        """U = {‖u‖ ≤ input_radius}."""
        return Ball(np.zeros(4), self.input_radius)

    # ----------------------------------------------------------------- model
    def _cable(self, alpha: Any, beta: Any, ops: ModuleType) -> tuple[list, list, list]:
        ca_, sa = ops.cos(alpha), ops.sin(alpha)
        cb, sb = ops.cos(beta), ops.sin(beta)
        s = [-sb, cb * sa, -cb * ca_]
        s_a = [0.0 * alpha, cb * ca_, cb * sa]
        s_b = [-cb, -sb * sa, sb * ca_]
        return s, s_a, s_b

    def _terms(
        self, xs: Sequence[Any], us: Sequence[Any], ops: ModuleType
    ) -> tuple[list[Any], Any]:
        mq, ml, length = self.mass, self.load_mass, self.cable_length
        thrust = self.hover_thrust * (1.0 + us[0])
        torque = [self.torque_scale[i] * us[i + 1] for i in range(3)]
        R = rotation_terms(xs[6], xs[7], xs[8], ops)
        f = [R[i][2] * thrust for i in range(3)]
        alpha, beta, da, db = xs[12:16]
        s, s_a, s_b = self._cable(alpha, beta, ops)
        cb, sb = ops.cos(beta), ops.sin(beta)
        sdot2 = cb * cb * da * da + db * db
        s_f = s[0] * f[0] + s[1] * f[1] + s[2] * f[2]
        tension = ml / (mq + ml) * (mq * length * sdot2 - s_f)
        cable_force = [tension * s[i] for i in range(3)]
        quad = quadrotor_terms(
            xs[:12], thrust, torque, self.inertia, ops, cable_force, mq, self.gravity
        )
        fa = f[1] * s_a[1] + f[2] * s_a[2]
        fb = f[0] * s_b[0] + f[1] * s_b[1] + f[2] * s_b[2]
        dda = -fa / (mq * length * cb * cb) + 2.0 * (sb / cb) * da * db
        ddb = -fb / (mq * length) - sb * cb * da * da
        return quad + [da, db, dda, ddb], tension

    def dynamics(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """ẋ (..., 16) for x (..., 16), u (..., 4); broadcasts over the leading axes."""
        x, u = _check_xu(x, u, 16, 4)
        terms, _ = self._terms([x[..., i] for i in range(16)], [u[..., j] for j in range(4)], np)
        return _stack(terms)

    def casadi_dynamics(self, x: Any, u: Any) -> Any:
        """The same ẋ for CasADi column vectors x (16×1), u (4×1), SX or MX."""
        import casadi as ca

        terms, _ = self._terms([x[i] for i in range(16)], [u[j] for j in range(4)], ca)
        return ca.vertcat(*terms)

    def tension(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Cable tension T (...) (N); the model assumes T > 0 (taut cable)."""
        x, u = _check_xu(x, u, 16, 4)
        _, t = self._terms([x[..., i] for i in range(16)], [u[..., j] for j in range(4)], np)
        return np.asarray(t)

    # ------------------------------------------------------------ kinematics
    def position(self, x: np.ndarray) -> np.ndarray:
        """Airframe position p (..., 3) (m)."""
        return np.asarray(x)[..., :3]

    def velocity(self, x: np.ndarray) -> np.ndarray:
        """Airframe inertial velocity ṗ = R v_b (..., 3) (m/s)."""
        x = np.asarray(x)
        R = rotation_terms(x[..., 6], x[..., 7], x[..., 8], np)
        return _stack(_matvec(R, [x[..., 3], x[..., 4], x[..., 5]]))

    def load_position(self, x: np.ndarray) -> np.ndarray:
        """p_L = p + L s(α, β) (..., 3) (m)."""
        x = np.asarray(x)
        s, _, _ = self._cable(x[..., 12], x[..., 13], np)
        return x[..., :3] + self.cable_length * _stack(s)

    def load_velocity(self, x: np.ndarray) -> np.ndarray:
        """ṗ_L = ṗ + L (s_α α̇ + s_β β̇) (..., 3) (m/s)."""
        x = np.asarray(x)
        _, s_a, s_b = self._cable(x[..., 12], x[..., 13], np)
        sdot = _stack([s_a[i] * x[..., 14] + s_b[i] * x[..., 15] for i in range(3)])
        return self.velocity(x) + self.cable_length * sdot

    def energy(self, x: np.ndarray) -> np.ndarray:
        """Total mechanical energy E (...) (J): kinetic (airframe, rotation, load) + potential.

        Along the model, ``dE/dt = f·ṗ + ω·τ`` with f = F R e₃ (thrust power and torque
        power); with F = 0 and τ = 0 (free fall) E is conserved.
        """
        x = np.asarray(x)
        v, vl = self.velocity(x), self.load_velocity(x)
        om = x[..., 9:12]
        rot = 0.5 * (np.asarray(self.inertia) * om * om).sum(-1)
        kin = 0.5 * self.mass * (v * v).sum(-1) + 0.5 * self.load_mass * (vl * vl).sum(-1)
        pot = self.gravity * (
            self.mass * x[..., 2] + self.load_mass * self.load_position(x)[..., 2]
        )
        return kin + rot + pot

    def state_box(self) -> Box:
        """The quadrotor's box, then α, β ∈ [−0.5, 0.5] rad and α̇, β̇ ∈ [−1, 1] rad/s."""
        lo = [-0.2] * 3 + [-1.0] * 3 + [-0.5, -0.5, -math.pi] + [-1.0] * 3 + [-0.5] * 2
        hi = [1.2] * 3 + [1.0] * 3 + [0.5, 0.5, math.pi] + [1.0] * 3 + [0.5] * 2
        return Box(lo + [-1.0] * 2, hi + [1.0] * 2)

    def analytic_barrier(
        self, alpha: float | Sequence[float] = 2.0, margin: float = 1e-4
    ) -> HighOrderObstacleBarrier:
        """High-order obstacle chain on the airframe position (h = b₂, thrust only) plus
        the input row (docs/design.md §4)."""
        return HighOrderObstacleBarrier(self, alpha=alpha, margin=margin)

    def nominal(self, **gains: float) -> QuadrotorGoToGoal:
        """The quadrotor's go-to-goal PD controller (the load is ignored)."""
        return QuadrotorGoToGoal(self, **gains)

    def sample_initial_states(self, count: int, rng: np.random.Generator) -> np.ndarray:
        """(count, 16): positions uniform in [0,1]³, at rest, level, load hanging still;
        redrawn within 0.05 m of an obstacle or 0.1 m of the goal."""
        return _sample_rest_starts(self, count, rng)
