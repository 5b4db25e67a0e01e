"""The 12-state quadrotor of Beard (2008), its high-order analytic ICBF and a nominal controller.

State ``x = (p, v_b, η, ω)`` (12,):

- ``p = (p_x, p_y, p_z)`` inertial position (m), **z up** (Beard uses north-east-down;
  we flip the vertical axis so that the goal and the starts of docs/design.md §4 read naturally);
- ``v_b = (u, v, w)`` velocity in the body frame (m/s), body axes forward-left-up;
- ``η = (φ, θ, ψ)`` roll, pitch, yaw (rad), Z-Y-X Euler angles, body-to-inertial
  rotation ``R = R_z(ψ) R_y(θ) R_x(φ)``;
- ``ω = (p, q, r)`` body angular rates (rad/s).

Equations (Beard 2008, eqs. 2–5, with z up)::

    ṗ   = R v_b
    v̇_b = −ω × v_b − g Rᵀe₃ + (F/m) e₃
    η̇   = W(φ, θ) ω,      W = [[1, sφ tθ, cφ tθ], [0, cφ, −sφ], [0, sφ/cθ, cφ/cθ]]
    ω̇   = J⁻¹(τ − ω × Jω),  J = diag(J_x, J_y, J_z)

Inputs are **normalized deviations from hover**, ``u = (u_F, u_x, u_y, u_z)`` (4,), all
dimensionless::

    F = m g (1 + u_F)   (N),        τ_i = s_i u_i   (N·m),  s = torque_scale

so ``u = 0`` is hover and the goal state (hover at the origin) is ``x = 0``. With the
default ``s = (0.25, 0.25, 0.1)`` N·m, the input set U = {‖u‖ ≤ 0.5} allows thrust between
0.5 and 1.5 times the weight and roll/pitch accelerations up to 2.3 rad/s².
Euler angles are singular at θ = ±π/2; trajectories that tumble there are outside the model.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any

import numpy as np

from solvers.exceptions import ProblemError

from ..protocols import BarrierRows
from ..sets import Ball, Box
from .obstacles import Obstacles, random_layout
from .quadrotor_control import QuadrotorGoToGoal

__all__ = [
    "Quadrotor",
    "HighOrderObstacleBarrier",
    "QuadrotorGoToGoal",
    "quadrotor_terms",
    "rotation_terms",
]


def rotation_terms(phi: Any, theta: Any, psi: Any, ops: ModuleType) -> list[list[Any]]:
    """Body-to-inertial rotation ``R = R_z(ψ) R_y(θ) R_x(φ)`` as a nested 3×3 list.

    ``ops`` is ``numpy`` (entries broadcast over ``(...)``) or ``casadi`` (SX/MX scalars),
    so the numeric and the symbolic dynamics are the same code.
    """
    cf, sf = ops.cos(phi), ops.sin(phi)
    ct, st = ops.cos(theta), ops.sin(theta)
    cp, sp = ops.cos(psi), ops.sin(psi)
    return [
        [ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp],
        [ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp],
        [-st, sf * ct, cf * ct],
    ]


def _matvec(R: list[list[Any]], v: Sequence[Any]) -> list[Any]:
    return [R[i][0] * v[0] + R[i][1] * v[1] + R[i][2] * v[2] for i in range(3)]


def _rmatvec(R: list[list[Any]], v: Sequence[Any]) -> list[Any]:
    """Rᵀ v."""
    return [R[0][i] * v[0] + R[1][i] * v[1] + R[2][i] * v[2] for i in range(3)]


def _cross(a: Sequence[Any], b: Sequence[Any]) -> list[Any]:
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def quadrotor_terms(
    xs: Sequence[Any],
    thrust: Any,
    torque: Sequence[Any],
    inertia: tuple[float, float, float],
    ops: ModuleType,
    force: Sequence[Any] | None = None,
    mass: float = 1.0,
    gravity: float = 9.81,
) -> list[Any]:
    """The 12 right-hand sides of Beard's model, component by component.

    Parameters
    ----------
    xs : 12 components ``(p, v_b, η, ω)``, each an array ``(...)`` or a CasADi scalar
    thrust : F (N), ``(...)``
    torque : 3 components of τ (N·m)
    inertia : (J_x, J_y, J_z) (kg·m²)
    ops : ``numpy`` or ``casadi``
    force : optional extra inertial force on the airframe (3 components, N), e.g. a cable
    mass : airframe mass m (kg) the thrust and ``force`` accelerate
    gravity : g (m/s²)
    """
    vb = xs[3:6]
    phi, theta, psi = xs[6:9]
    om = xs[9:12]
    R = rotation_terms(phi, theta, psi, ops)
    pdot = _matvec(R, vb)
    coriolis = _cross(om, vb)
    # −g Rᵀe₃ is −g times the third row of R
    vdot = [-coriolis[i] - gravity * R[2][i] for i in range(3)]
    vdot[2] = vdot[2] + thrust / mass
    if force is not None:
        fb = _rmatvec(R, force)
        vdot = [vdot[i] + fb[i] / mass for i in range(3)]
    p, q, r = om
    cf, sf = ops.cos(phi), ops.sin(phi)
    ct, tt = ops.cos(theta), ops.tan(theta)
    etadot = [p + (sf * q + cf * r) * tt, cf * q - sf * r, (sf * q + cf * r) / ct]
    jx, jy, jz = inertia
    omdot = [
        ((jy - jz) * q * r + torque[0]) / jx,
        ((jz - jx) * p * r + torque[1]) / jy,
        ((jx - jy) * p * q + torque[2]) / jz,
    ]
    return pdot + vdot + etadot + omdot


def _check_xu(x: Any, u: Any, n: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    x = np.asarray(x)
    u = np.asarray(u)
    if x.shape[-1:] != (n,):
        raise ProblemError(f"x must have shape (..., {n}), got {x.shape}")
    if u.shape[-1:] != (m,):
        raise ProblemError(f"u must have shape (..., {m}), got {u.shape}")
    return x, u


def _stack(terms: list[Any]) -> np.ndarray:
    return np.stack(np.broadcast_arrays(*terms), axis=-1)


def _sample_rest_starts(
    system: Any, count: int, rng: np.random.Generator, clearance: float = 0.05
) -> np.ndarray:
    """Positions uniform in [0,1]³, everything else zero; redrawn within ``clearance`` (m)
    of an obstacle or within 0.1 m of the goal."""
    if count < 0:
        raise ProblemError(f"count must be a non-negative int, got {count}")
    out = np.zeros((count, system.state_dim))
    i = 0
    while i < count:
        p = rng.uniform(size=3)
        if system.obstacles.clearance(p) > clearance and np.linalg.norm(p - system.goal) > 0.1:
            out[i, :3] = p
            i += 1
    return out


def _check_obstacles(obstacles: Any) -> None:
    if not isinstance(obstacles, Obstacles) or obstacles.dim != 3:
        raise ProblemError(f"obstacles must be an Obstacles with d=3 (spheres), got {obstacles!r}")


def _check_airframe(system: Any, positive: tuple[str, ...]) -> None:
    """The checks both airframes share (the ``positive`` fields, inertia, torque scale,
    obstacles); stores the goal as a (3,) float array."""
    _check_obstacles(system.obstacles)
    for name in positive:
        value = getattr(system, name)
        if not (math.isfinite(value) and value > 0):
            raise ProblemError(f"{name} must be a finite positive float, got {value}")
    inertia, scale = system.inertia, system.torque_scale
    if len(inertia) != 3 or not all(math.isfinite(j) and j > 0 for j in inertia):
        raise ProblemError(f"inertia must be 3 positive floats (kg·m²), got {inertia}")
    if len(scale) != 3 or not all(s > 0 for s in scale):
        raise ProblemError(f"torque_scale must be 3 positive floats (N·m), got {scale}")
    goal = np.asarray(system.goal, dtype=float).reshape(-1)
    if goal.shape != (3,):
        raise ProblemError(f"goal must have shape (3,), got {goal.shape}")
    object.__setattr__(system, "goal", goal)


RANDOM_INPUT_SCALE = 0.25
"""[choice] Both airframes' random-input data use ``scale·[−1, 1]^m``: full-range
normalized deviations tumble the airframe past the Euler singularity within a second."""
RANDOM_FEEDBACK = True
"""[choice] Both airframes' random-input data add the noise to the go-to-goal PD law
aimed at random waypoints (``learning.draws``). With open-loop noise (scale 0.1) the
airframe drifts out of the box and F_θ never sees the states the closed loop visits
(measured on the ``small`` run: median 10 s rollout position error 348 m)."""


QUADROTOR_STATE_LABELS = (
    "p_x (m)", "p_y (m)", "p_z (m)", "body velocity u (m/s)", "body velocity v (m/s)",
    "body velocity w (m/s)", "roll φ (rad)", "pitch θ (rad)", "yaw ψ (rad)",
    "roll rate p (rad/s)", "pitch rate q (rad/s)", "yaw rate r (rad/s)",
)  # fmt: skip
"""Names and units of the quadrotor's 12 states, in order."""

QUADROTOR_INPUT_LABELS = (
    "thrust u_F (mg, from hover)", "torque u_x (normalized)", "torque u_y (normalized)",
    "torque u_z (normalized)",
)  # fmt: skip
"""The quadrotor's normalized inputs (F = mg(1 + u_F), τ_i = s_i u_i)."""


@dataclass(frozen=True, eq=False)
class Quadrotor:
    """Beard's quadrotor (12 states, 4 normalized inputs) among spherical obstacles.

    Parameters
    ----------
    mass : m (kg), default 1.4
    inertia : (J_x, J_y, J_z) (kg·m²), default (0.054, 0.054, 0.104)
    gravity : g (m/s²)
    torque_scale : s (N·m) with τ_i = s_i u_i
    obstacles : M spheres (d = 3); default 3 seeded random spheres (``random_layout``, seed 0)
    input_radius : U = {‖u‖ ≤ input_radius}
    goal : goal position (3,) (m); the goal state is hover there
    """

    mass: float = 1.4
    inertia: tuple[float, float, float] = (0.054, 0.054, 0.104)
    gravity: float = 9.81
    torque_scale: tuple[float, float, float] = (0.25, 0.25, 0.1)
    obstacles: Obstacles = field(
        default_factory=lambda: random_layout(3, 3, np.random.default_rng(0))
    )
    input_radius: float = 0.5
    goal: np.ndarray = field(default_factory=lambda: np.zeros(3))
    name: str = "quadrotor"
    random_input_scale: float = RANDOM_INPUT_SCALE  # D_F noise scale (see the constant)
    random_feedback: bool = RANDOM_FEEDBACK  # D_F exploration with feedback (ditto)
    state_dim: int = 12
    input_dim: int = 4

    @property
    def state_labels(self) -> tuple[str, ...]:
        """Names of x's coordinates with their units (axis labels of figures, reports)."""
        return QUADROTOR_STATE_LABELS

    @property
    def input_labels(self) -> tuple[str, ...]:
        """Names of u's coordinates with their units."""
        return QUADROTOR_INPUT_LABELS

    def __post_init__(self) -> None:
        _check_airframe(self, ("mass",))

    @property
    def hover_thrust(self) -> float:
        """m g (N): the thrust at u_F = 0."""
        return self.mass * self.gravity

    @property
    def input_set(self) -> Ball:
        """U = {‖u‖ ≤ input_radius}."""
        return Ball(np.zeros(4), self.input_radius)

    def _terms(self, xs: Sequence[Any], us: Sequence[Any], ops: ModuleType) -> list[Any]:
        thrust = self.hover_thrust * (1.0 + us[0])
        torque = [self.torque_scale[i] * us[i + 1] for i in range(3)]
        return quadrotor_terms(xs, thrust, torque, self.inertia, ops, None, self.mass, self.gravity)

    def dynamics(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """ẋ (..., 12) for x (..., 12), u (..., 4); broadcasts over the leading axes."""
        x, u = _check_xu(x, u, 12, 4)
        return _stack(
            self._terms([x[..., i] for i in range(12)], [u[..., j] for j in range(4)], np)
        )

    def casadi_dynamics(self, x: Any, u: Any) -> Any:
        """The same ẋ for CasADi column vectors x (12×1) and u (4×1), SX or MX."""
        import casadi as ca

        return ca.vertcat(*self._terms([x[i] for i in range(12)], [u[j] for j in range(4)], ca))

    def position(self, x: np.ndarray) -> np.ndarray:
        """p (..., 3) (m)."""
        return np.asarray(x)[..., :3]

    def velocity(self, x: np.ndarray) -> np.ndarray:
        """Inertial velocity ṗ = R v_b (..., 3) (m/s)."""
        x = np.asarray(x)
        R = rotation_terms(x[..., 6], x[..., 7], x[..., 8], np)
        return _stack(_matvec(R, [x[..., 3], x[..., 4], x[..., 5]]))

    def state_box(self) -> Box:
        """X: p ∈ [−0.2, 1.2]³, v_b ∈ [−1, 1]³, φ, θ ∈ [−0.5, 0.5], ψ ∈ [−π, π], ω ∈ [−1, 1]³."""
        lo = [-0.2] * 3 + [-1.0] * 3 + [-0.5, -0.5, -math.pi] + [-1.0] * 3
        hi = [1.2] * 3 + [1.0] * 3 + [0.5, 0.5, math.pi] + [1.0] * 3
        return Box(lo, hi)

    def analytic_barrier(
        self, alpha: float | Sequence[float] = 2.0, margin: float = 1e-4
    ) -> HighOrderObstacleBarrier:
        """The high-order obstacle chain ``h = b₂`` plus the input row (docs/design.md §4)."""
        return HighOrderObstacleBarrier(self, alpha=alpha, margin=margin)

    def nominal(self, **gains: float) -> QuadrotorGoToGoal:
        """The go-to-goal PD controller for this quadrotor (keyword gains override)."""
        return QuadrotorGoToGoal(self, **gains)

    def sample_initial_states(self, count: int, rng: np.random.Generator) -> np.ndarray:
        """(count, 12): positions uniform in [0,1]³, at rest, level; redrawn within 0.05 m
        of an obstacle or 0.1 m of the goal."""
        return _sample_rest_starts(self, count, rng)


class HighOrderObstacleBarrier:
    """Analytic ICBF rows for a system whose position is the first d states (h ≥ 0 safe).

    For each obstacle (c_i, r_i) the chain of docs/design.md §4::

        b₀ = ‖p − c_i‖² − (r_i + margin)²,    b_{k+1} = (∂b_k/∂x) F(x, u) + α_k b_k

    is differentiated symbolically (CasADi) along the true F, with u held constant, up
    to the first order where u appears; that order is the row ``h_i``. For the quadrotors
    it is ``h_i = b₂``, which depends on the thrust alone (``∂h_i/∂τ = 0``): the filter
    can brake along the thrust axis but not tilt away. The last row is the input set,
    ``h_U = r_U² − ‖u‖²``.

    Parameters
    ----------
    system : object with ``casadi_dynamics``, ``obstacles`` (d-dimensional), ``input_radius``,
        ``state_dim``, ``input_dim``
    alpha : float or sequence of floats
        α_k (1/s); a float is used at every order.
    margin : float
        Added to every radius (m), so that h ≥ 0 keeps strictly clear.
    max_order : int
        Give up (``ProblemError``) if u has not appeared by this order.

    The CasADi function is built at the first call and cached; it is not pickled (it is
    rebuilt in the receiving process).
    """

    def __init__(
        self,
        system: Any,
        alpha: float | Sequence[float] = 2.0,
        margin: float = 1e-4,
        max_order: int = 6,
    ) -> None:
        if isinstance(alpha, (int, float, np.integer, np.floating)):
            alphas = [float(alpha)] * max_order
        else:
            alphas = [float(a) for a in alpha]
        if not alphas or not all(math.isfinite(a) and a > 0 for a in alphas):
            raise ProblemError(f"alpha must be positive finite float(s) (1/s), got {alpha!r}")
        if not (math.isfinite(margin) and margin >= 0):
            raise ProblemError(f"margin must be a finite float >= 0 (m), got {margin}")
        self.system = system
        self.alpha = tuple(alphas)
        self.margin = float(margin)
        self.max_order = int(max_order)
        self._cache: dict[str, Any] = {}

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_cache"] = {}
        return state

    @property
    def count(self) -> int:
        """k = M + 1 rows."""
        return self.system.obstacles.count + 1

    def _build(self) -> dict[str, Any]:
        if self._cache:
            return self._cache
        import casadi as ca

        sysm = self.system
        n, m = sysm.state_dim, sysm.input_dim
        obs = sysm.obstacles
        d = obs.dim
        x = ca.SX.sym("x", n)
        u = ca.SX.sym("u", m)
        f = sysm.casadi_dynamics(x, u)
        rows = []
        order = 0
        for i in range(obs.count):
            e = x[0:d] - ca.DM(obs.centers[i])
            b = ca.dot(e, e) - (obs.radii[i] + self.margin) ** 2
            k = 0
            while not ca.depends_on(b, u):
                if k >= min(self.max_order, len(self.alpha)):
                    raise ProblemError(
                        f"u does not appear in the obstacle chain up to order {k}; "
                        "raise max_order or give more alpha values"
                    )
                b = ca.jtimes(b, x, f) + self.alpha[k] * b
                k += 1
            order = k
            rows.append(b)
        rows.append(sysm.input_radius**2 - ca.dot(u, u))
        h = ca.vertcat(*rows)
        self._cache.update(
            order=order,
            rows=ca.Function("icbf_rows", [x, u], [h, ca.jacobian(h, x), ca.jacobian(h, u)]),
            values=ca.Function("icbf_values", [x, u], [h]),
        )
        return self._cache

    @property
    def order(self) -> int:
        """The chain order at which u appears (2 for the quadrotors)."""
        return int(self._build()["order"])

    def rows(self, x: np.ndarray, u: np.ndarray) -> BarrierRows:
        """h (M+1,), dh_dx (M+1, n), dh_du (M+1, m) at one x (n,), u (m,)."""
        n, m = self.system.state_dim, self.system.input_dim
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        if x.shape != (n,) or u.shape != (m,):
            raise ProblemError(f"x must have shape ({n},) and u ({m},), got {x.shape}, {u.shape}")
        h, hx, hu = self._build()["rows"](x, u)
        return BarrierRows(
            np.asarray(h).reshape(-1), np.asarray(hx).reshape(-1, n), np.asarray(hu).reshape(-1, m)
        )

    def values(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Batched h (..., M+1) for x (..., n), u (..., m) (same leading shape)."""
        n, m = self.system.state_dim, self.system.input_dim
        x, u = _check_xu(np.asarray(x, dtype=float), np.asarray(u, dtype=float), n, m)
        lead = np.broadcast_shapes(x.shape[:-1], u.shape[:-1])
        xb = np.broadcast_to(x, (*lead, n)).reshape(-1, n)
        ub = np.broadcast_to(u, (*lead, m)).reshape(-1, m)
        if xb.shape[0] == 0:
            return np.zeros((*lead, self.count))
        h = np.asarray(self._build()["values"](xb.T, ub.T))
        return h.T.reshape(*lead, self.count)
