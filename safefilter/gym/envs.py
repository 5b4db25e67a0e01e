"""Gymnasium environments around the built-in obstacle systems.

``safefilter/Vehicle-v0`` (``VehicleEnv``) and ``safefilter/DoubleIntegrator-v0``
(``DoubleIntegratorEnv``) put a built-in system, its obstacles and its goal in a
``gymnasium.Env``: the observation is the state, the action is the system's input,
and one step holds the action over Δt and integrates the dynamics with RK4
(``safefilter.integrators.rk4_step``). Both are registered when ``safefilter.gym``
is imported, with ``max_episode_steps=100`` (10 s at Δt = 0.1 s).
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from solvers.exceptions import ProblemError

from ..integrators import rk4_step
from ..sets import Ball, Box
from ..systems import DoubleIntegrator, Vehicle

__all__ = ["SystemEnv", "VehicleEnv", "DoubleIntegratorEnv"]


class SystemEnv(gymnasium.Env):
    """A built-in position-goal system with obstacles as a ``gymnasium.Env``.

    Parameters
    ----------
    system : Vehicle or DoubleIntegrator (or any system with ``dynamics(x, u)``,
        ``input_set``, ``obstacles``, ``goal``, ``position(x)``, ``state_box()`` and
        ``sample_initial_states(count, rng)``)
    dt : float
        Control period Δt (s): the action is held over one step.
    goal_tolerance : float
        The episode terminates when the position is within this distance of the
        goal (m).
    collision_penalty : float
        Subtracted from the reward of the step that collides (units of reward, m).
    bounds_pad : float
        The observation space is the system's state box padded by this much on every
        side (units of the state); the episode terminates when the state leaves the
        unpadded state box, and one step cannot carry it past the padding.
    render_mode : None
        Rendering is not implemented; only ``None`` is accepted.

    Notes
    -----
    Spaces
        ``observation_space`` is ``Box`` (float64) over the padded state box (n,);
        ``action_space`` is ``Box`` (float64) over the bounding box of the system's
        input set U (m,). An action inside the box but outside U (a ball) is
        projected radially onto U before it is applied, as a saturating actuator
        would; ``info["applied_action"]`` is what was applied.
    Reward
        Progress toward the goal, ``r = ‖p_t − g‖ − ‖p_{t+1} − g‖`` (m), minus
        ``collision_penalty`` on a collision. The return of an episode is the
        distance it closed, so ending an episode early by colliding never pays.
    Termination
        Checked on the state at the end of each step: ``terminated`` when
        ``‖p − g‖ ≤ goal_tolerance`` (``info["goal_reached"]``), on a collision, a
        positive penetration of an obstacle, clearance < 0 (``info["collision"]``), or
        when the state leaves the state box (``info["out_of_bounds"]``).
        ``info["clearance"]`` is the signed distance to the nearest obstacle surface
        (m). Truncation is the ``TimeLimit`` wrapper's (``max_episode_steps`` of the
        registration).
    State
        ``state`` (n,) float64 is the system's state; the vehicle's heading is
        wrapped to [−π, π) after each step (the dynamics are 2π-periodic in it).
    Reset
        ``reset(seed=...)`` draws a start from ``system.sample_initial_states`` with
        the env's ``np_random``; ``options={"state": x0}`` starts at x0 (n,) instead.
    """

    metadata: dict[str, Any] = {"render_modes": [], "render_fps": 10}

    def __init__(
        self,
        system: Any,
        dt: float = 0.1,
        goal_tolerance: float = 0.05,
        collision_penalty: float = 1.0,
        bounds_pad: float = 0.5,
        render_mode: str | None = None,
    ) -> None:
        if render_mode is not None:
            raise ProblemError(
                f"render_mode must be None (rendering is not implemented), got {render_mode!r}"
            )
        for name, value in (
            ("dt", dt),
            ("goal_tolerance", goal_tolerance),
            ("bounds_pad", bounds_pad),
        ):
            if not (math.isfinite(float(value)) and float(value) > 0):
                raise ProblemError(f"{name} must be a finite positive float, got {value!r}")
        if not (math.isfinite(float(collision_penalty)) and float(collision_penalty) >= 0):
            raise ProblemError(
                f"collision_penalty must be a finite float >= 0, got {collision_penalty!r}"
            )
        self.system = system
        self.dt = float(dt)
        self.goal_tolerance = float(goal_tolerance)
        self.collision_penalty = float(collision_penalty)
        self.render_mode = render_mode
        self.state_bounds: Box = system.state_box()
        padded = self.state_bounds.padded(float(bounds_pad))
        self.observation_space = spaces.Box(padded.lo, padded.hi, dtype=np.float64)
        self.input_set = system.input_set
        box = self.input_set.bounding_box()
        self.action_space = spaces.Box(box.lo, box.hi, dtype=np.float64)
        self._n, self._m = padded.dim, box.dim
        self._action_lo, self._action_hi = box.lo, box.hi
        self.goal = np.asarray(system.goal, dtype=float)
        self.state = np.asarray(self.state_bounds.lo + self.state_bounds.hi, dtype=float) / 2.0

    # ------------------------------------------------------------------ helpers
    def _distance(self, x: np.ndarray) -> float:
        return float(np.linalg.norm(self.system.position(x) - self.goal))

    def _clearance(self, x: np.ndarray) -> float:
        return float(self.system.obstacles.clearance(self.system.position(x)))

    def _wrap(self, x: np.ndarray) -> np.ndarray:
        """The state as stored: unchanged here (the vehicle wraps its heading)."""
        return x

    def _apply(self, u: np.ndarray) -> np.ndarray:
        """The action projected into U (a Ball: radially; a Box: clipped)."""
        s = self.input_set
        if isinstance(s, Ball):
            d = u - s.center
            norm = float(np.linalg.norm(d))
            if norm > s.radius:
                return s.center + d * (s.radius / norm)
            return u
        box = s.bounding_box()
        return np.clip(u, box.lo, box.hi)

    def _info(self, x: np.ndarray) -> dict[str, Any]:
        clearance = self._clearance(x)
        return {
            "distance": self._distance(x),
            "clearance": clearance,
            "collision": clearance < 0.0,
            "goal_reached": self._distance(x) <= self.goal_tolerance,
            "out_of_bounds": not bool(self.state_bounds.contains(x)),
        }

    # --------------------------------------------------------------------- API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode; returns the observation (n,) and the info dict."""
        super().reset(seed=seed)
        n = self._n
        if options is not None and options.get("state") is not None:
            x0 = np.asarray(options["state"], dtype=float).reshape(-1)
            if x0.shape != (n,) or not np.all(np.isfinite(x0)):
                raise ProblemError(
                    f"options['state'] must be a finite ({n},) array, got {options['state']!r}"
                )
        else:
            x0 = np.asarray(self.system.sample_initial_states(1, self.np_random)[0], dtype=float)
        self.state = self._wrap(x0.copy())
        return self.state.copy(), self._info(self.state)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Hold ``action`` (m,) over Δt and integrate (RK4); see the class doc."""
        u = np.asarray(action, dtype=float).reshape(-1)
        m = self._m
        if u.shape != (m,) or not np.all(np.isfinite(u)):
            raise ProblemError(f"action must be a finite ({m},) array, got {action!r}")
        u = self._apply(np.clip(u, self._action_lo, self._action_hi))
        before = self._distance(self.state)
        x = self._wrap(rk4_step(self.system.dynamics, self.state, u, self.dt))
        self.state = x
        info = self._info(x)
        info["applied_action"] = u
        reward = before - info["distance"]
        if info["collision"]:
            reward -= self.collision_penalty
        terminated = info["goal_reached"] or info["collision"] or info["out_of_bounds"]
        return x.copy(), float(reward), bool(terminated), False, info


class VehicleEnv(SystemEnv):
    """``safefilter/Vehicle-v0``: the kinematic vehicle (``safefilter.Vehicle``).

    State and observation ``x = (X, Y, ψ)`` (m, m, rad), action ``u = (v, δ)``
    (m/s, rad) in the box [−0.5, 0.5]², applied in the ball ‖u‖ ≤ 0.5. The two
    obstacles of docs/design.md §4, goal at the origin; see ``SystemEnv``.

    Parameters
    ----------
    system : Vehicle or None
        None is ``Vehicle()``.
    **kwargs
        Passed to ``SystemEnv`` (``dt``, ``goal_tolerance``, ...).
    """

    def __init__(self, system: Vehicle | None = None, **kwargs: Any) -> None:
        super().__init__(Vehicle() if system is None else system, **kwargs)

    def _wrap(self, x: np.ndarray) -> np.ndarray:
        x = np.array(x, dtype=float)
        x[2] = (x[2] + math.pi) % (2.0 * math.pi) - math.pi
        return x


class DoubleIntegratorEnv(SystemEnv):
    """``safefilter/DoubleIntegrator-v0``: the planar double integrator p̈ = u.

    State and observation ``x = (p, ṗ)`` (m, m/s), action ``u`` (m/s²) in the box
    [−1, 1]², applied in the ball ‖u‖ ≤ 1. One obstacle at (0.5, 0.5) of radius
    0.15 m, goal at the origin; see ``SystemEnv``.

    Parameters
    ----------
    system : DoubleIntegrator or None
        None is ``DoubleIntegrator()``.
    **kwargs
        Passed to ``SystemEnv``.
    """

    def __init__(self, system: DoubleIntegrator | None = None, **kwargs: Any) -> None:
        super().__init__(DoubleIntegrator() if system is None else system, **kwargs)
