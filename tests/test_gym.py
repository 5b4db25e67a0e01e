"""safefilter.gym: the safety-filter action wrapper and the registered envs."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

import safefilter as sf  # noqa: E402
from safefilter.gym import SafeActionWrapper, VehicleEnv  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "gym_random_policy.py"

VEHICLE_COLLIDING_SEEDS = (16, 22, 27, 52)
"""Seeds (start and random actions, ``run``) on which the unfiltered random policy
collides on safefilter/Vehicle-v0 (measured: 4 of seeds 0–59)."""


def _example():
    spec = importlib.util.spec_from_file_location("gym_random_policy", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


ex = _example()


class RecordActions(gym.Wrapper):
    """Records the actions that reach the env it wraps."""

    def __init__(self, env):
        super().__init__(env)
        self.actions = []

    def step(self, action):
        self.actions.append(np.array(action, copy=True))
        return self.env.step(action)


def di_filter(system: sf.DoubleIntegrator) -> sf.ICBFFilter:
    return sf.ICBFFilter(
        system.dynamics,
        system.analytic_barrier(),
        dt=0.1,
        gamma=2.0,
        guards=[sf.InputSetGuard(system.input_set)],
    )


def run(env, seed: int, options=None, steps: int | None = None):
    """One episode of uniformly random actions; returns the states (T+1, n) and infos."""
    rng = np.random.default_rng(seed)
    env.reset(seed=seed, options=options)
    states, infos = [np.array(env.unwrapped.state, dtype=float)], []
    space = env.action_space
    while steps is None or len(infos) < steps:
        action = rng.uniform(space.low, space.high).astype(space.dtype)
        _, _, terminated, truncated, info = env.step(action)
        states.append(np.array(env.unwrapped.state, dtype=float))
        infos.append(info)
        if terminated or truncated:
            break
    return np.array(states), infos


# ---------------------------------------------------------------------- envs
@pytest.mark.parametrize("env_id", ["safefilter/Vehicle-v0", "safefilter/DoubleIntegrator-v0"])
def test_registered_env_passes_check_env(env_id: str) -> None:
    from gymnasium.utils.env_checker import check_env

    env = gym.make(env_id)
    assert env.spec.max_episode_steps == 100
    with np.errstate(all="raise"):
        check_env(env.unwrapped)
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    np.testing.assert_array_equal(obs, env.unwrapped.state)
    assert {"collision", "clearance", "goal_reached", "distance"} <= set(info)


def test_env_reset_is_seeded_and_takes_a_start() -> None:
    env = gym.make("safefilter/Vehicle-v0")
    a, _ = env.reset(seed=5)
    b, _ = env.reset(seed=5)
    np.testing.assert_array_equal(a, b)
    x0 = np.array([0.8, 0.8, 0.0])
    obs, _ = env.reset(options={"state": x0})
    np.testing.assert_array_equal(obs, x0)
    with pytest.raises(sf.ProblemError, match="options"):
        env.reset(options={"state": [0.0, 0.0]})


def test_env_integrates_rk4_and_rewards_progress() -> None:
    env = VehicleEnv()
    x0 = np.array([0.8, 0.0, 3.1])  # facing (nearly) the goal at the origin
    env.reset(options={"state": x0})
    u = np.array([0.3, 0.0])
    obs, reward, terminated, truncated, info = env.step(u)
    np.testing.assert_allclose(obs, sf.rk4_step(env.system.dynamics, x0, u, env.dt))
    assert reward == pytest.approx(0.8 - info["distance"]) and reward > 0
    assert not terminated and not truncated


def test_env_terminates_on_collision_and_goal() -> None:
    env = VehicleEnv()
    env.reset(options={"state": np.array([0.37, 0.55, np.pi])})  # 2 cm from an obstacle
    _, reward, terminated, _, info = env.step(np.array([0.5, 0.0]))
    assert terminated and info["collision"] and info["clearance"] < 0
    assert reward < -0.5  # the collision penalty
    env.reset(options={"state": np.array([0.08, 0.0, np.pi])})
    _, _, terminated, _, info = env.step(np.array([0.5, 0.0]))
    assert terminated and info["goal_reached"] and not info["collision"]


def test_env_projects_actions_onto_its_input_ball() -> None:
    env = VehicleEnv()
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([0.5, 0.5]))
    assert np.linalg.norm(info["applied_action"]) == pytest.approx(0.5)


# ------------------------------------------------------------------- wrapper
@pytest.mark.parametrize("env_id", ["safefilter/Vehicle-v0", "safefilter/DoubleIntegrator-v0"])
def test_wrapper_puts_a_filter_result_in_every_info(env_id: str) -> None:
    inner = RecordActions(gym.make(env_id))
    system = inner.unwrapped.system
    filt = ex.vehicle_filter(system) if env_id.endswith("Vehicle-v0") else di_filter(system)
    env = SafeActionWrapper(inner, filt)
    _, infos = run(env, seed=1, steps=30)
    assert len(infos) > 0
    for info in infos:
        assert isinstance(info["safefilter"], sf.FilterResult)
        assert not info["safefilter_clipped"]
    for action in inner.actions:
        assert env.action_space.contains(action) and np.all(np.isfinite(action))


def test_wrapper_resets_the_filter_on_env_reset() -> None:
    filt = ex.vehicle_filter(sf.Vehicle())
    env = SafeActionWrapper(gym.make("safefilter/Vehicle-v0"), filt)
    env.reset(seed=0)
    env.step(np.array([0.2, 0.1]))
    assert filt.applied_input is not None
    env.reset(seed=1)
    assert filt.applied_input is None
    # the next filter() starts from the new nominal (inside U): no memory of the episode
    action = np.array([-0.1, 0.2])
    _, _, _, _, info = env.step(action)
    assert info["safefilter"].status is not None
    assert env.last_result is info["safefilter"]


def test_filtered_random_policy_on_the_vehicle_never_collides() -> None:
    vehicle = sf.Vehicle()
    for seed in VEHICLE_COLLIDING_SEEDS:
        _, infos = run(gym.make("safefilter/Vehicle-v0"), seed)
        assert infos[-1]["collision"], f"the unfiltered run of seed {seed} no longer collides"
        env = SafeActionWrapper(gym.make("safefilter/Vehicle-v0"), ex.vehicle_filter(vehicle))
        states, infos = run(env, seed)
        assert not any(i["collision"] for i in infos)
        assert vehicle.obstacles.clearance(states[:, :2]).min() > 0
        assert min(float(i["safefilter"].h.min()) for i in infos) >= -1e-9


def test_filtered_random_policy_on_the_double_integrator_never_collides() -> None:
    system = sf.DoubleIntegrator()
    for seed in (16, 23, 26):  # each collides unfiltered
        _, infos = run(gym.make("safefilter/DoubleIntegrator-v0"), seed)
        assert infos[-1]["collision"]
        env = SafeActionWrapper(gym.make("safefilter/DoubleIntegrator-v0"), di_filter(system))
        _, infos = run(env, seed)
        assert not any(i["collision"] for i in infos)


def test_pendulum_filtered_keeps_the_angle_limit() -> None:
    options = {"x_init": 0.1, "y_init": 0.1}
    tol = 1e-3
    unfiltered_left = False
    for seed in range(3):
        states, _ = run(gym.make("Pendulum-v1"), seed, options)
        unfiltered_left |= bool(np.abs(states[:, 0]).max() > ex.THETA_MAX + 0.1)
        inner = RecordActions(gym.make("Pendulum-v1"))
        env = SafeActionWrapper(inner, ex.pendulum_filter())
        states, infos = run(env, seed, options)
        assert len(infos) == 200  # Pendulum-v1's TimeLimit
        assert np.abs(states[:, 0]).max() <= ex.THETA_MAX + tol
        assert all(isinstance(i["safefilter"], sf.FilterResult) for i in infos)
        assert not any(i["safefilter"].fallback for i in infos)
        for action in inner.actions:
            assert action.dtype == np.float32 and inner.action_space.contains(action)
    assert unfiltered_left


def test_wrapper_clips_a_filter_without_an_input_guard_and_says_so() -> None:
    filt = sf.ICBFFilter(
        ex.pendulum_dynamics, sf.FunctionBarrier(ex.pendulum_barrier), dt=0.05, gamma=5.0
    )
    inner = RecordActions(gym.make("Pendulum-v1"))
    env = SafeActionWrapper(inner, filt)
    env.reset(seed=0, options={"x_init": 0.0, "y_init": 0.0})
    _, _, _, _, info = env.step(np.array([5.0], dtype=np.float32))  # beyond the box
    assert info["safefilter_clipped"]
    assert inner.action_space.contains(inner.actions[-1])
    assert inner.actions[-1][0] == pytest.approx(2.0)


def test_wrapper_refuses_a_discrete_action_space() -> None:
    env = gym.make("CartPole-v1")
    filt = ex.vehicle_filter(sf.Vehicle())
    with pytest.raises(sf.ProblemError, match=r"env\.action_space.*Discrete"):
        SafeActionWrapper(env, filt)


def test_wrapper_explains_a_missing_state() -> None:
    class NoState(gym.Env):
        observation_space = gym.spaces.Box(-1.0, 1.0, (1,))
        action_space = gym.spaces.Box(-1.0, 1.0, (1,))

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            return np.zeros(1, dtype=np.float32), {}

        def step(self, action):
            return np.zeros(1, dtype=np.float32), 0.0, False, False, {}

    filt = sf.ICBFFilter(lambda x, u: u, sf.FunctionBarrier(lambda x, u: 1.0 - x * x), dt=0.1)
    env = SafeActionWrapper(NoState(), filt)
    env.reset(seed=0)
    with pytest.raises(sf.ProblemError, match="state_fn"):
        env.step(np.zeros(1, dtype=np.float32))
    # a state_fn makes it work
    env = SafeActionWrapper(NoState(), filt, state_fn=lambda e: np.zeros(1))
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([0.5], dtype=np.float32))
    assert isinstance(info["safefilter"], sf.FilterResult)


def test_import_safefilter_does_not_import_gymnasium() -> None:
    code = "import sys, safefilter; print('gymnasium' in sys.modules)"
    out = subprocess.run(
        [sys.executable, "-c", code], check=True, capture_output=True, text=True, cwd=ROOT
    ).stdout
    assert out.strip() == "False"


# ------------------------------------------------------------------ examples
def test_gym_random_policy_example_runs_and_prints_its_summary() -> None:
    out = subprocess.run(
        [sys.executable, str(EXAMPLE)], check=True, capture_output=True, text=True, cwd=ROOT
    ).stdout
    assert "safefilter/Vehicle-v0" in out and "Pendulum-v1" in out
    lines = out.splitlines()
    filtered = [line for line in lines if line.strip().startswith("filtered")]
    assert "collisions 0," in filtered[0]
    assert "limit violations 0 steps" in filtered[1]
    assert "statuses solved" in out
