"""The draws of the three data sets: D_F, D_c and D_h (docs/design.md §3).

Each function draws one shard from a given generator; ``learning.data`` seeds,
shards, writes and merges them. f is the true dynamics, Δt = ``settings.dt``,
``RK4(f, x, u, Δt)`` one zero-order-hold step, p(x) the position and g the goal.

- **D_F** (``random_input_trajectories``): K = round(``random_horizon``/Δt) steps
  ``x_{k+1} = RK4(f, x_k, u_k, Δt)`` with ``u_k = ν_k + π(x_k − s_j(k))``,
  ``ν_k ~ U([−b, b]^m)`` drawn afresh every step and
  ``b = random_input_bound · system.random_input_scale``. Without feedback the
  π term is absent and x_0 ~ U(``system.state_box()``); with feedback
  (``random_feedback``, default the system's), π is the go-to-goal law
  (``nominal_policy``), ``s_j(k) = w_j(⌊k/H⌋) − g`` shifts the position so that π
  aims at waypoint w_j, drawn uniformly over the box's positions and redrawn every
  H = max(1, round(``waypoint_period``/Δt)) steps, and x_0 is drawn by
  ``system.sample_initial_states``. A step whose result is not finite or has
  ``‖x‖_∞ ≥ 10⁶`` ends the trajectory: the state is held, the inputs are zero and
  ``valid`` is false from there on.
- **D_c** (``expert_trajectories``): closed-loop pairs (x_k, u_k = κ(x_k)),
  ``x_{k+1} = RK4(f, x_k, u_k, Δt)``, from x_0 drawn by
  ``system.sample_initial_states``, for at most round(``expert_horizon``/Δt)
  steps and until x or u is not finite. κ is the NMPC (goal cost only, no
  obstacles; with ``expert_input_set`` also u ∈ U; terminal weight 10; reset at
  every start) or, with ``expert="nominal"``, the go-to-goal law. The
  goal counts as reached at the first k with ``‖p(x_{k+1}) − g‖ ≤ 0.05``; with
  ``expert_stop_at_goal`` the trajectory stops ``expert_extra_steps`` steps later.
- **D_h** (``labelled_samples``): x ~ U(B_X padded by ``state_pad``), u ~ U(the
  bounding box of U padded by ``input_pad``); with d ~ U(0, 1), a sample is of kind
  1 if d < f_o (``near_obstacle_fraction``), of kind 2 if f_o ≤ d < f_o + f_u
  (``near_input_fraction``), else kind 0. Kind 1 sets
  ``p(x) = c_i + |r_i + w ε| e`` (obstacle i uniform, ε ~ N(0, 1), e uniform on
  the unit sphere, w = ``near_width``); kind 2 sets ``u = c_U + |r_U + w ε| e``.
  The label (``label_safe``) is ``clearance(p(x)) > state_margin`` and
  ``‖u − c_U‖ ≤ r_U − input_margin``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from safefilter.integrators import rk4_step
from safefilter.systems.base import position_index
from solvers.exceptions import ProblemError

from .presets import DataSettings

__all__ = [
    "nominal_policy",
    "label_safe",
    "exploration_spec",
    "random_input_trajectories",
    "expert_trajectories",
    "labelled_samples",
]


def nominal_policy(system: Any) -> Any:
    """The system's hand-written go-to-goal law (``system.nominal()``, or the vehicle's)."""
    make = getattr(system, "nominal", None)
    if callable(make):
        return make()
    if system.name == "vehicle":
        from safefilter.systems.vehicle import VehicleGoToGoal

        return VehicleGoToGoal(goal=np.asarray(system.goal, dtype=float))
    raise ProblemError(f"system {system.name!r} has no nominal policy; use expert='nmpc'")


def label_safe(system: Any, x: np.ndarray, u: np.ndarray, settings: DataSettings) -> np.ndarray:
    """Labels (N,) bool: position clearance > state_margin and ‖u − c_U‖ ≤ r_U − input_margin."""
    clear = np.asarray(system.obstacles.clearance(system.position(x))) > settings.state_margin
    ball = system.input_set
    inside = np.linalg.norm(u - ball.center, axis=-1) <= ball.radius - settings.input_margin
    return clear & inside


def _uses_feedback(system: Any, settings: DataSettings) -> bool:
    use = settings.random_feedback
    return bool(getattr(system, "random_feedback", False)) if use is None else bool(use)


def _noise_bound(system: Any, settings: DataSettings) -> float:
    """b of D_F's noise: a system may scale the range to its own input normalization
    (the quadrotors: ±1 tumbles the airframe within a second)."""
    return settings.random_input_bound * float(getattr(system, "random_input_scale", 1.0))


def exploration_spec(system: Any, settings: DataSettings) -> dict[str, Any]:
    """What D_F's inputs are, resolved for this system: recorded with the data set, so
    a change of the system's defaults (feedback, noise scale) regenerates it."""
    return {
        "feedback": _uses_feedback(system, settings),
        "noise_bound": _noise_bound(system, settings),
    }


def _exploration_feedback(
    system: Any, settings: DataSettings, count: int, steps: int, rng: np.random.Generator
) -> Callable[[np.ndarray, int], np.ndarray] | None:
    """The stabilising part of D_F's inputs, or None for pure open-loop noise.

    With feedback (``settings.random_feedback``, default the system's
    ``random_feedback``), trajectory j applies ``π(x − w_j(k)) + noise``: the
    system's go-to-goal law aimed at waypoint w_j(k), drawn uniformly over the
    state box's positions and redrawn every ``settings.waypoint_period`` seconds.
    π aims at the goal, so the waypoint enters as a position shift.
    """
    if not _uses_feedback(system, settings):
        return None
    law = nominal_policy(system)
    index = np.asarray(position_index(system))
    box = system.state_box()
    lo, hi = np.asarray(box.lo)[index], np.asarray(box.hi)[index]
    hold = max(1, int(round(settings.waypoint_period / settings.dt)))
    waypoints = rng.uniform(lo, hi, size=(count, -(-steps // hold), len(index)))
    shift = waypoints - np.asarray(system.goal, dtype=float)

    def feedback(x: np.ndarray, k: int) -> np.ndarray:
        out = np.zeros((len(x), system.input_dim))
        for j, xj in enumerate(x):
            if np.all(np.isfinite(xj)):
                xs = xj.copy()
                xs[index] -= shift[j, k // hold]
                out[j] = law(xs)
        return out

    return feedback


def random_input_trajectories(
    system: Any,
    count: int,
    settings: DataSettings,
    rng: np.random.Generator,
    step: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
) -> dict[str, np.ndarray]:
    """``count`` random-input trajectories: states (count, K+1, n), inputs (count, K, m).

    A trajectory that leaves the reals (a model singularity) is cut where it
    does and padded with its last finite state and zero inputs; ``valid``
    (count, K) marks the steps that are real transitions. ``step(x (N,n), u (N,m))``
    is the transition over Δt (default: RK4 of the true system); with a learned
    model's step and a generator of the same seed, the same starts, noise and
    waypoints give that model's prediction, in closed loop where the exploration
    has feedback.
    """
    steps = int(round(settings.random_horizon / settings.dt))
    n, m = system.state_dim, system.input_dim
    b = _noise_bound(system, settings)
    feedback = _exploration_feedback(system, settings, count, steps, rng)
    # with feedback, start where the closed loop starts (at rest): the go-to-goal law
    # does not recover every state of the box (e.g. yawed and spinning)
    x = (
        system.state_box().sample(count, rng)
        if feedback is None
        else system.sample_initial_states(count, rng)
    )
    inputs = rng.uniform(-b, b, size=(count, steps, m))
    states = np.empty((count, steps + 1, n))
    valid = np.ones((count, steps), dtype=bool)
    states[:, 0] = x
    alive = np.ones(count, dtype=bool)
    with np.errstate(all="ignore"):
        for k in range(steps):
            if feedback is not None:
                inputs[:, k] += feedback(x, k)
            nxt = (
                rk4_step(system.dynamics, x, inputs[:, k], settings.dt)
                if step is None
                else np.asarray(step(x, inputs[:, k]), dtype=float)
            )
            ok = alive & np.all(np.isfinite(nxt), axis=-1) & (np.abs(nxt).max(axis=-1) < 1e6)
            valid[:, k] = ok
            alive = ok
            x = np.where(ok[:, None], nxt, x)
            states[:, k + 1] = x
    inputs = np.where(valid[..., None], inputs, 0.0)
    return {"states": states, "inputs": inputs, "valid": valid}


def _expert_controller(system: Any, settings: DataSettings) -> Callable[[np.ndarray], np.ndarray]:
    if settings.expert == "nominal":
        nominal = nominal_policy(system)
        return lambda x: np.asarray(nominal(x), dtype=float)
    try:
        from safefilter.navigation.nmpc import NMPC
    except ImportError as err:
        raise ProblemError(
            "expert='nmpc' needs safefilter.navigation.nmpc (CasADi); install the 'learning' "
            "extra, "
            "or use a preset with expert='nominal'"
        ) from err
    ctrl = NMPC(
        system,
        dt=settings.dt,
        horizon=settings.nmpc_horizon,
        constraints="input" if settings.expert_input_set else "expert",
        solver=settings.nmpc_solver,
        terminal_weight=10.0,
    )
    state = {"u": np.zeros(system.input_dim)}

    def policy(x: np.ndarray) -> np.ndarray:
        u, _info = ctrl(x, state["u"])
        state["u"] = np.asarray(u, dtype=float)
        return state["u"]

    policy.reset = ctrl.reset  # type: ignore[attr-defined]
    return policy


def expert_trajectories(
    system: Any, count: int, settings: DataSettings, rng: np.random.Generator
) -> dict[str, np.ndarray]:
    """``count`` expert closed-loop trajectories as (x, u) pairs, from seeded starts."""
    policy = _expert_controller(system, settings)
    steps = int(round(settings.expert_horizon / settings.dt))
    starts = system.sample_initial_states(count, rng)
    goal = np.asarray(system.goal, dtype=float)
    xs, us, traj, step, reached = [], [], [], [], []
    for j, x0 in enumerate(starts):
        reset = getattr(policy, "reset", None)
        if reset is not None:
            reset()
        x = np.asarray(x0, dtype=float)
        goal_step = None
        for k in range(steps):
            u = policy(x)
            if not (np.all(np.isfinite(u)) and np.all(np.isfinite(x))):
                break
            xs.append(x.copy())
            us.append(u.copy())
            traj.append(j)
            step.append(k)
            x = rk4_step(system.dynamics, x, u, settings.dt)
            if goal_step is None and np.linalg.norm(system.position(x) - goal) <= 0.05:
                goal_step = k
            if (
                settings.expert_stop_at_goal
                and goal_step is not None
                and k - goal_step >= settings.expert_extra_steps
            ):
                break
        reached.append(goal_step is not None)
    n, m = system.state_dim, system.input_dim
    return {
        "states": np.asarray(xs, dtype=float).reshape(-1, n),
        "inputs": np.asarray(us, dtype=float).reshape(-1, m),
        "trajectory": np.asarray(traj, dtype=np.int64),
        "step": np.asarray(step, dtype=np.int64),
        "starts": starts,
        "reached": np.asarray(reached, dtype=bool),
    }


def labelled_samples(
    system: Any, count: int, settings: DataSettings, rng: np.random.Generator
) -> dict[str, np.ndarray]:
    """``count`` labelled (x, u) samples over the padded box around X × U.

    A share ``near_obstacle_fraction`` has the position at ``r_i + N(0, w²)`` from a
    random obstacle's center, a share ``near_input_fraction`` has ``‖u‖ = r_U + N(0, w²)``;
    the rest (and every coordinate not set so) is uniform in the padded box.
    """
    box = system.state_box().padded(settings.state_pad)
    ubox = system.input_set.bounding_box().padded(settings.input_pad)
    x = box.sample(count, rng)
    u = ubox.sample(count, rng)
    draw = rng.uniform(size=count)
    kind = np.zeros(count, dtype=np.int8)
    kind[draw < settings.near_obstacle_fraction] = 1
    kind[
        (draw >= settings.near_obstacle_fraction)
        & (draw < settings.near_obstacle_fraction + settings.near_input_fraction)
    ] = 2
    w = settings.near_width
    obs = system.obstacles
    near_obs = np.flatnonzero(kind == 1)
    if obs.count and near_obs.size:
        which = rng.integers(obs.count, size=near_obs.size)
        direction = rng.standard_normal((near_obs.size, obs.dim))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        radius = obs.radii[which] + w * rng.standard_normal(near_obs.size)
        pos = obs.centers[which] + np.abs(radius)[:, None] * direction
        x[np.ix_(near_obs, np.asarray(position_index(system)))] = pos
    near_u = np.flatnonzero(kind == 2)
    if near_u.size:
        ball = system.input_set
        direction = rng.standard_normal((near_u.size, ball.dim))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        radius = np.abs(ball.radius + w * rng.standard_normal(near_u.size))
        u[near_u] = ball.center + radius[:, None] * direction
    return {"states": x, "inputs": u, "safe": label_safe(system, x, u, settings), "kind": kind}
