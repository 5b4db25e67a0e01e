"""Velocity-to-input tracking laws shared by the ORCA-MAPF and CADRL baselines.

ORCA and CADRL both plan for a holonomic point agent: they return a velocity
command ``w`` (m/s, inertial frame). To score every method's cost on the same
model (docs/design.md §6), that command is mapped onto the system's own inputs by one of
the laws below, and the result is always inside the input set U.

Vehicle (``x = (X, Y, ψ)``, ``u = (v, δ)``, U = {‖u‖ ≤ r_U})::

    e     = wrap(atan2(w_y, w_x) − ψ)                  heading error (rad)
    v_raw = ‖w‖ sgn(cos e) max(|cos e|, c)             projection on the heading (m/s),
                                                        floored at c‖w‖; v < 0 reverses
    δ     = clip(k_δ sin e, −δ_max, δ_max)              steering (rad)
    v     = clip(v_raw, −√(r² − δ²), √(r² − δ²))        speed, r = r_U (1 − 1e-6)

``sin e`` has the right sign both when driving forward (``e`` near 0) and in
reverse (``e`` near ±π, where ``ψ̇ = v tan δ / L`` with ``v < 0``): in both cases
it turns the axis of motion towards ``w``. The floor ``c`` (default 0.25) departs from
the pure projection ``w·(cos ψ, sin ψ) = ‖w‖ cos e``: without it, a command
perpendicular to the heading gives v = 0, and a kinematic car that does not move cannot
turn. Steering has priority over speed in the
saturation, so the curvature the law asks for is kept; the speed the vehicle can
realise is at most ``√(r² − δ_max²)`` (``max_speed``).

Quadrotor and quadrotor-pendulum (normalized inputs ``u = (u_F, u_x, u_y, u_z)``)::

    a_d   = a_max tanh(k_v (w − ṗ) / a_max)             desired acceleration (m/s²)
    u_F   = (g + a_d,z) / (g max(cos φ cos θ, 0.5)) − 1  thrust (F = M g (1 + u_F))
    θ_d   = a'_x / g,  φ_d = −a'_y / g,   a' = R_z(ψ)ᵀ a_d   desired tilt (rad)
    τ     = J (k_a (η_d − η) − k_w ω),  with ψ_d = 0        attitude loop (N·m)
    u_F  ← thrust_max tanh(u_F / thrust_max);   u_τ = τ / s, squashed radially into
           the ball of radius √(u_max² − u_F²)

so ‖u‖ < u_max < r_U. This is the inner loop of the library's quadrotor go-to-goal
controller (``QuadrotorGoToGoal``) with the position loop replaced by the velocity
command; the pendulum's load is ignored by the law (it is a disturbance, as in that
controller).
"""

from __future__ import annotations

import importlib
import math
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import numpy as np

from safefilter.systems.quadrotor_control import INNER_LOOP_GAINS, attitude_inputs
from solvers.exceptions import MissingDependencyError, ProblemError

__all__ = [
    "BaselineInfo",
    "VehicleVelocityTracker",
    "QuadrotorVelocityTracker",
    "make_tracker",
    "planar_velocity",
    "saturate_ball",
    "wrap_angle",
]

INSTALL_HINT = "pip install 'safefilter[baselines]'"
"""The pip command that installs every baseline package."""


@dataclass(frozen=True)
class BaselineInfo:
    """What a baseline controller returns beside the input, at one step.

    Attributes
    ----------
    status : str
        ``'ok'``; ``'no-path'`` (ORCA-MAPF: the global planner found no path, so the
        preferred velocity points straight at the goal); ``'collision-state'``
        (CADRL: the agent is already inside an inflated obstacle).
    solve_time : float
        Wall-clock seconds of this call (planning included on a step that plans).
    velocity_command : (d,) array
        The collision-avoiding velocity (m/s) that the tracking law was given.
    preferred_velocity : (d,) array
        The velocity (m/s) the agent would take with no obstacles around.
    waypoint : int
        Index of the waypoint being pursued (ORCA-MAPF), −1 where not applicable.
    """

    status: str
    solve_time: float
    velocity_command: np.ndarray
    preferred_velocity: np.ndarray
    waypoint: int = -1


def import_optional(module: str, baseline: str) -> ModuleType:
    """Import ``module`` or raise a ``MissingDependencyError`` naming the pip extra.

    Parameters
    ----------
    module : importable module name (e.g. ``"pyrvo"``)
    baseline : the baseline that needs it, for the message
    """
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise MissingDependencyError(
            f"the {baseline} baseline needs the package providing {module!r}, which is not "
            f"installed; install the baselines extra with: {INSTALL_HINT}"
        ) from exc


def wrap_angle(a: float) -> float:
    """Angle wrapped to (−π, π] (rad)."""
    return math.atan2(math.sin(a), math.cos(a))


def saturate_ball(u: np.ndarray, radius: float) -> np.ndarray:
    """Radial projection of ``u`` (m,) onto the ball ‖u‖ ≤ radius (a copy)."""
    u = np.array(u, dtype=float)
    n = float(np.linalg.norm(u))
    if n > radius:
        u *= radius / n
    return u


def _is_vehicle(system: Any) -> bool:
    return getattr(system, "state_dim", None) == 3 and hasattr(system, "wheelbase")


def _is_quadrotor(system: Any) -> bool:
    return all(hasattr(system, a) for a in ("inertia", "torque_scale", "gravity", "velocity"))


def planar_velocity(system: Any, x: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
    """The system's current inertial velocity ṗ (d,) (m/s).

    Vehicle: ``v (cos ψ, sin ψ)`` with v the speed applied last step (the model is
    kinematic, so that is its velocity); quadrotors: ``R v_b`` from the state.
    """
    if _is_vehicle(system):
        v = float(u_prev[0])
        return np.array([v * math.cos(float(x[2])), v * math.sin(float(x[2]))])
    if _is_quadrotor(system):
        return np.asarray(system.velocity(np.asarray(x, dtype=float)), dtype=float)
    raise ProblemError(
        f"no velocity model for system {getattr(system, 'name', system)!r}; "
        "the baselines support the vehicle, quadrotor and quadrotor_pendulum"
    )


@dataclass(frozen=True)
class VehicleVelocityTracker:
    """Velocity command → (v, δ) for the kinematic vehicle (law in the module docstring).

    Parameters
    ----------
    input_radius : r_U, the radius of U (the vehicle's ``input_radius``)
    delta_max : δ_max (rad), largest steering the law uses; must be below r_U
    k_delta : k_δ (rad), steering gain on sin e
    min_speed_fraction : c (dimensionless, in [0, 1)): floor on |v_raw| / ‖w‖, so that a
        command perpendicular to the heading still moves (and so turns) the vehicle
    """

    input_radius: float = 0.5
    delta_max: float = 0.3
    k_delta: float = 1.0
    min_speed_fraction: float = 0.25

    def __post_init__(self) -> None:
        if not (0 < self.delta_max < self.input_radius):
            raise ProblemError(
                f"need 0 < delta_max < input_radius, got delta_max={self.delta_max}, "
                f"input_radius={self.input_radius}"
            )
        if not (0 <= self.min_speed_fraction < 1):
            raise ProblemError(
                f"min_speed_fraction must be in [0, 1), got {self.min_speed_fraction}"
            )
        if not (math.isfinite(self.k_delta) and self.k_delta > 0):
            raise ProblemError(f"k_delta must be a finite positive float (rad), got {self.k_delta}")

    @property
    def _radius(self) -> float:
        return self.input_radius * (1.0 - 1e-6)

    @property
    def max_speed(self) -> float:
        """√(r² − δ_max²) (m/s): the speed available at full steering."""
        return math.sqrt(self._radius**2 - self.delta_max**2)

    def __call__(self, x: np.ndarray, w: np.ndarray) -> np.ndarray:
        """u = (v, δ) (2,) for state x (3,) and velocity command w (2,) (m/s); ‖u‖ < r_U."""
        wx, wy = float(w[0]), float(w[1])
        psi = float(x[2])
        speed = math.hypot(wx, wy)
        if speed < 1e-12:
            return np.zeros(2)
        e = wrap_angle(math.atan2(wy, wx) - psi)
        ce = math.cos(e)
        v_raw = speed * math.copysign(max(abs(ce), self.min_speed_fraction), ce)
        delta = min(max(self.k_delta * math.sin(e), -self.delta_max), self.delta_max)
        v_lim = math.sqrt(max(self._radius**2 - delta * delta, 0.0))
        return np.array([min(max(v_raw, -v_lim), v_lim), delta])


@dataclass(frozen=True, eq=False)
class QuadrotorVelocityTracker:
    """Velocity command → normalized (u_F, u_x, u_y, u_z) for the quadrotors.

    Law in the module docstring. Gains as ``QuadrotorGoToGoal``'s inner loop; ``k_v``
    equals its ``k_d``, so a command ``w = −(k_p/k_d)(p − p_goal)`` reproduces it.

    Parameters
    ----------
    system : Quadrotor or QuadrotorPendulum (reads gravity, inertia, torque_scale,
        input_radius and ``velocity(x)``)
    k_v (1/s), a_max (m/s²): velocity loop
    k_a (1/s²), k_w (1/s), k_y (1/s²), k_r (1/s): attitude loop
    thrust_max, u_max : saturation levels (dimensionless), 0 < thrust_max < u_max < r_U
    max_speed : the speed (m/s) planners should ask of this law
    """

    system: Any
    k_v: float = 1.6
    a_max: float = 2.0
    k_a: float = 16.0
    k_w: float = 6.0
    k_y: float = 2.0
    k_r: float = 2.0
    thrust_max: float = 0.3
    u_max: float = 0.45
    max_speed: float = 0.4

    def __post_init__(self) -> None:
        r_u = float(self.system.input_radius)
        if not (0 < self.thrust_max < self.u_max < r_u):
            raise ProblemError(
                "need 0 < thrust_max < u_max < input_radius, got "
                f"thrust_max={self.thrust_max}, u_max={self.u_max}, input_radius={r_u}"
            )
        if not (self.max_speed > 0 and self.k_v > 0 and self.a_max > 0):
            raise ProblemError("k_v, a_max and max_speed must be positive")

    def __call__(self, x: np.ndarray, w: np.ndarray) -> np.ndarray:
        """u (4,) for state x (n,) and inertial velocity command w (3,) (m/s); ‖u‖ < u_max."""
        sysm = self.system
        x = np.asarray(x, dtype=float)
        pdot = np.asarray(sysm.velocity(x), dtype=float)
        a = self.a_max * np.tanh(self.k_v * (np.asarray(w, dtype=float) - pdot) / self.a_max)
        return attitude_inputs(sysm, x, a, **{k: getattr(self, k) for k in INNER_LOOP_GAINS})


def make_tracker(system: Any) -> VehicleVelocityTracker | QuadrotorVelocityTracker:
    """The tracking law for ``system`` (vehicle, quadrotor or quadrotor_pendulum).

    Raises
    ------
    ProblemError
        For a system with neither the vehicle's nor a quadrotor's structure.
    """
    if _is_vehicle(system):
        return VehicleVelocityTracker(input_radius=float(system.input_radius))
    if _is_quadrotor(system):
        return QuadrotorVelocityTracker(system)
    raise ProblemError(
        f"no tracking law for system {getattr(system, 'name', system)!r}; "
        "the baselines support the vehicle, quadrotor and quadrotor_pendulum"
    )
