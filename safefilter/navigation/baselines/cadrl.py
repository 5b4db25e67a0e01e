"""CADRL baseline: the pretrained SA-CADRL value network of ``gym-collision-avoidance``.

The wheel of ``gym-collision-avoidance`` ships the 4-agent SA-CADRL network (Chen et al.,
IROS 2017; file ``4_agents_policy_iter_1000.p``, mode ``no_constr``, no passing-side
preference) and the package's own NumPy code that evaluates it; both are used as they
are (no tensorflow, no download). Each step:

1. The scene is mapped into CADRL's units by a similarity transform: lengths are
   multiplied by ``length_scale`` and velocities by ``pref_speed / max_speed``, so the
   robot's top speed becomes CADRL's preferred speed and the obstacles' sizes fall in
   the range the network was trained on (agent radii about 0.35 m, speeds about 1 m/s).
2. The robot is the host agent (radius ``agent_radius``, goal the system's goal); each
   obstacle is a static agent at its centre, of its radius, with zero velocity and a
   tiny preferred speed (``obstacle_pref_speed``), as docs/design.md §6 asks. CADRL sees at most
   three other agents: the three nearest obstacles.
3. ``NN_navigation_value.find_next_action`` picks the (speed, heading) action of highest
   value; mapped back, it is the velocity command, slowed on the last stretch as
   ``goal_gain · ‖p − goal‖`` (CADRL stops by switching itself off at the goal, which the
   plant does not do).
4. The tracking law of :mod:`safefilter.navigation.baselines.tracking` maps the command to inputs.

In 3-D CADRL is planar: it plans in (X, Y) with every sphere whose altitude band
``|z − c_z| < r + vertical_margin`` contains the robot seen as a circle of radius
``r`` (a vertical cylinder, conservative), and an **altitude loop**
``v_z = clip(k_z (z_goal − z), ±max_climb)`` drives the height, held back so that the
robot does not enter the band of a sphere above whose footprint it is. The label says
so: ``"CADRL (planar + altitude loop)"``.

Differences from the paper's setting: CADRL was trained for holonomic disc agents that
react to each other; here the agents are static obstacles, the scene is rescaled, and
the command is tracked by a car or a quadrotor, so CADRL's avoidance is approximate.
"""

from __future__ import annotations

import contextlib
import functools
import io
import math
import os
import time
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

from solvers.exceptions import ProblemError, SolverError

from .tracking import (
    BaselineInfo,
    import_optional,
    make_tracker,
    planar_velocity,
)

__all__ = ["CADRL", "CADRLSettings", "load_sa_cadrl"]

_NETWORK_FILE = "4_agents_policy_iter_1000.p"


@functools.lru_cache(maxsize=1)
def load_sa_cadrl() -> Any:
    """The shipped SA-CADRL value network (``NN_navigation_value``), loaded once.

    Built as the package's ``CADRLPolicy`` builds it, except that the package's loader
    (which writes a training-parameter pickle into site-packages) is bypassed.

    Raises
    ------
    MissingDependencyError
        When ``gym-collision-avoidance`` (or ``gym``) is not installed.
    SolverError
        When the shipped network file is missing or cannot be read.
    """
    with warnings.catch_warnings(), contextlib.redirect_stderr(io.StringIO()):
        # gym 0.26 prints a NumPy-2 notice to stderr at import: keep the library quiet.
        warnings.simplefilter("ignore")
        import_optional("gym", "CADRL")
        nav_mod = import_optional(
            "gym_collision_avoidance.envs.policies.CADRL.scripts.multi.nn_navigation_value_multi",
            "CADRL",
        )
        nn_mod = import_optional(
            "gym_collision_avoidance.envs.policies.CADRL.scripts.neural_networks."
            "neural_network_regr_multi",
            "CADRL",
        )
    path = os.path.join(
        os.path.dirname(str(nav_mod.__file__)),
        "..", "..", "pickle_files", "multi", "no_constr_none", "RL_selfplay", _NETWORK_FILE,
    )  # fmt: skip
    path = os.path.normpath(path)
    if not os.path.isfile(path):
        raise SolverError(f"the SA-CADRL network file is missing from the wheel: {path}")
    # The training parameters the package's CADRLPolicy uses (they do not affect inference).
    params = nn_mod.NN_training_param(0.5, 0.001, 1000, 500, 0.1)
    nav = nav_mod.NN_navigation_value(4, params, mode="no_constr", passing_side="none")
    try:
        nav.nn.load_neural_network(path)
    except Exception as exc:
        raise SolverError(f"could not load the SA-CADRL network {path}: {exc}") from exc
    return nav


@dataclass(frozen=True)
class CADRLSettings:
    """Settings of the CADRL baseline.

    Attributes
    ----------
    length_scale : float
        CADRL metres per system metre.
    pref_speed : float
        CADRL's preferred speed (CADRL m/s) that the robot's ``max_speed`` maps to.
    max_speed : float or None
        The robot's top speed (m/s); None takes the tracking law's.
    agent_radius : float
        Radius of the host agent (system m): the clearance CADRL tries to keep.
    obstacle_pref_speed : float
        Preferred speed (CADRL m/s) of the static obstacle agents: tiny, not zero.
    goal_gain : float
        Braking gain (1/s) near the goal: speed ≤ goal_gain · distance.
    k_z : float
        3-D altitude loop gain (1/s).
    max_climb : float
        3-D altitude loop speed limit (m/s).
    vertical_margin : float
        3-D: half-height (m) added to a sphere's radius for its altitude band.
    """

    length_scale: float = 5.0
    pref_speed: float = 1.0
    max_speed: float | None = None
    agent_radius: float = 0.05
    obstacle_pref_speed: float = 0.01
    goal_gain: float = 1.0
    k_z: float = 0.625
    max_climb: float = 0.25
    vertical_margin: float = 0.05

    def __post_init__(self) -> None:
        for name in (
            "length_scale",
            "pref_speed",
            "agent_radius",
            "obstacle_pref_speed",
            "goal_gain",
            "k_z",
            "max_climb",
        ):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ProblemError(f"{name} must be a finite positive float, got {value!r}")
        if not (math.isfinite(self.vertical_margin) and self.vertical_margin >= 0):
            raise ProblemError(f"vertical_margin must be >= 0 (m), got {self.vertical_margin}")
        if self.max_speed is not None and not self.max_speed > 0:
            raise ProblemError(f"max_speed must be None or > 0 (m/s), got {self.max_speed}")


class CADRL:
    """CADRL controller ``(x, u_prev) -> (u_next, BaselineInfo)`` (module docstring).

    Parameters
    ----------
    system : the vehicle (2-D), quadrotor or quadrotor_pendulum (3-D: planar CADRL plus
        an altitude loop)
    settings : CADRLSettings or None (defaults)

    Attributes
    ----------
    name : str
        ``"CADRL"`` in 2-D, ``"CADRL (planar + altitude loop)"`` in 3-D.

    Raises
    ------
    MissingDependencyError
        When ``gym-collision-avoidance`` or ``gym`` is not installed.
    """

    def __init__(self, system: Any, settings: CADRLSettings | None = None) -> None:
        self.system = system
        self.settings = settings or CADRLSettings()
        self.tracker = make_tracker(system)
        self.dim = int(np.asarray(system.goal).size)
        if self.dim not in (2, 3):
            raise ProblemError(f"CADRL supports 2-D and 3-D positions, got d={self.dim}")
        obs = system.obstacles
        if obs.count and obs.dim != self.dim:
            raise ProblemError(
                f"obstacles have dimension {obs.dim} but the goal has {self.dim} coordinates"
            )
        self.centers = np.asarray(obs.centers, dtype=float).reshape(-1, self.dim)
        self.radii = np.asarray(obs.radii, dtype=float).reshape(-1)
        self.goal = np.asarray(system.goal, dtype=float).reshape(self.dim)
        s = self.settings
        self.max_speed = float(s.max_speed if s.max_speed is not None else self.tracker.max_speed)
        self.name = "CADRL" if self.dim == 2 else "CADRL (planar + altitude loop)"
        self._nav = load_sa_cadrl()

    def reset(self) -> None:
        """Nothing to forget (CADRL is reactive); present for a uniform interface."""

    # ----------------------------------------------------------------- pieces
    def _planar_obstacles(self, p: np.ndarray) -> list[tuple[np.ndarray, float]]:
        """(center (2,), radius) of the obstacles CADRL sees from position p (d,)."""
        if self.dim == 2:
            return [(c, float(r)) for c, r in zip(self.centers, self.radii)]
        z = float(p[2])
        out = []
        for c, r in zip(self.centers, self.radii):
            if abs(z - float(c[2])) < r + self.settings.vertical_margin:
                out.append((c[:2], float(r)))
        return out

    def _climb(self, p: np.ndarray) -> float:
        """Altitude loop v_z (m/s), held out of the band of a sphere overhead/underneath."""
        s = self.settings
        vz = min(max(s.k_z * (float(self.goal[2]) - float(p[2])), -s.max_climb), s.max_climb)
        horizon = 1.0  # s: look-ahead of the guard
        for c, r in zip(self.centers, self.radii):
            if np.linalg.norm(p[:2] - c[:2]) >= r + s.agent_radius:
                continue
            top = float(c[2]) + r + s.vertical_margin
            bottom = float(c[2]) - r - s.vertical_margin
            z = float(p[2])
            if z >= top:
                vz = max(vz, (top - z) / horizon)
            elif z <= bottom:
                vz = min(vz, (bottom - z) / horizon)
        return vz

    def _heading(self, x: np.ndarray, u_prev: np.ndarray, v_xy: np.ndarray) -> float:
        """Direction of motion (rad) CADRL assumes its host faces."""
        if hasattr(self.system, "wheelbase"):
            psi = float(x[2])
            return psi + math.pi if float(u_prev[0]) < 0 else psi
        if float(np.linalg.norm(v_xy)) > 1e-3:
            return math.atan2(float(v_xy[1]), float(v_xy[0]))
        e = self.goal[:2] - np.asarray(self.system.position(x), dtype=float)[:2]
        return math.atan2(float(e[1]), float(e[0]))

    def planar_command(
        self, p_xy: np.ndarray, v_xy: np.ndarray, heading: float, obstacles: list
    ) -> tuple[np.ndarray, bool]:
        """CADRL's planar velocity (2,) (m/s) and whether the host is inside an obstacle."""
        s = self.settings
        k_len = s.length_scale
        k_vel = s.pref_speed / self.max_speed
        goal = self.goal[:2]
        e = goal - p_xy
        dist = float(np.linalg.norm(e))
        if not obstacles:
            direction = e / dist if dist > 1e-12 else np.zeros(2)
            return direction * self.max_speed, False
        host = np.array([
            k_len * p_xy[0], k_len * p_xy[1], k_vel * v_xy[0], k_vel * v_xy[1], heading,
            s.pref_speed, k_len * goal[0], k_len * goal[1], k_len * s.agent_radius, 0.0,
        ])  # fmt: skip
        nearest = sorted(obstacles, key=lambda o: float(np.linalg.norm(p_xy - o[0])) - o[1])[:3]
        others, actions = [], []
        inside = False
        for c, r in nearest:
            others.append(np.array([
                k_len * c[0], k_len * c[1], 0.0, 0.0, 0.0, s.obstacle_pref_speed,
                k_len * c[0], k_len * c[1], k_len * r, 0.0,
            ]))  # fmt: skip
            actions.append(np.zeros(2))  # filtered (speed, angle) of a static agent
            inside |= float(np.linalg.norm(p_xy - c)) < r + s.agent_radius
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                action = self._nav.find_next_action(host, others, actions)
        except Exception as exc:
            raise SolverError(f"SA-CADRL failed at host state {host}: {exc}") from exc
        speed = float(action[0]) / k_vel
        return speed * np.array([math.cos(float(action[1])), math.sin(float(action[1]))]), inside

    # ------------------------------------------------------------------- step
    def __call__(self, x: np.ndarray, u_prev: np.ndarray) -> tuple[np.ndarray, BaselineInfo]:
        """u_next (m,) and the step's ``BaselineInfo`` for state x (n,), last input u_prev (m,)."""
        t0 = time.perf_counter()
        x = np.asarray(x, dtype=float)
        u_prev = np.asarray(u_prev, dtype=float)
        p = np.asarray(self.system.position(x), dtype=float).reshape(self.dim)
        v = planar_velocity(self.system, x, u_prev)
        heading = self._heading(x, u_prev, v[:2])
        w_xy, inside = self.planar_command(p[:2], v[:2], heading, self._planar_obstacles(p))
        dist = float(np.linalg.norm(self.goal - p))
        cap = min(self.max_speed, self.settings.goal_gain * dist)
        norm = float(np.linalg.norm(w_xy))
        if norm > cap:
            w_xy = w_xy * (cap / norm)
        e = self.goal - p
        pref = e * (min(self.max_speed, self.settings.goal_gain * dist) / max(dist, 1e-12))
        w = w_xy if self.dim == 2 else np.array([w_xy[0], w_xy[1], self._climb(p)])
        u = self.tracker(x, w)
        info = BaselineInfo(
            status="collision-state" if inside else "ok",
            solve_time=time.perf_counter() - t0,
            velocity_command=w,
            preferred_velocity=pref,
        )
        return u, info
