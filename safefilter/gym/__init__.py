"""Gymnasium integration: a safety-filter action wrapper and the built-in systems as envs.

Importing this subpackage imports gymnasium (``import safefilter`` alone does not)
and registers ``safefilter/Vehicle-v0`` and ``safefilter/DoubleIntegrator-v0``
(``max_episode_steps=100``, Δt = 0.1 s)::

    import gymnasium as gym
    import safefilter as sf
    from safefilter.gym import SafeActionWrapper

    vehicle = sf.Vehicle()
    filt = sf.ICBFFilter(vehicle.dynamics, vehicle.analytic_barrier(), dt=0.1, gamma=5.0,
                         guards=[sf.InputSetGuard(vehicle.input_set)])
    env = SafeActionWrapper(gym.make("safefilter/Vehicle-v0"), filt)
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    info["safefilter"].status

For a vector env, ``SafeVectorActionWrapper`` filters all sub-envs' actions in one
call (``safefilter.batch.filter_batch``), each sub-env with its own held input::

    from safefilter.gym import SafeVectorActionWrapper

    envs = SafeVectorActionWrapper(gym.make_vec("safefilter/Vehicle-v0", num_envs=8), filt)
    obs, info = envs.reset(seed=0)
    obs, reward, terminated, truncated, info = envs.step(envs.action_space.sample())
    info["safefilter_status"]           # (8,)
"""

from __future__ import annotations

try:
    import gymnasium
except ImportError as exc:  # pragma: no cover - depends on the environment
    raise ImportError("safefilter.gym needs gymnasium>=1.0: pip install 'gymnasium>=1.0'") from exc

from .envs import DoubleIntegratorEnv, SystemEnv, VehicleEnv
from .vector import SafeVectorActionWrapper, vector_env_states
from .wrapper import SafeActionWrapper, env_state

__all__ = [
    "DoubleIntegratorEnv",
    "ENV_IDS",
    "MAX_EPISODE_STEPS",
    "SafeActionWrapper",
    "SafeVectorActionWrapper",
    "SystemEnv",
    "VehicleEnv",
    "env_state",
    "register_envs",
    "vector_env_states",
]

MAX_EPISODE_STEPS = 100
"""Truncation of the registered envs: 100 steps of Δt = 0.1 s."""

ENV_IDS = ("safefilter/Vehicle-v0", "safefilter/DoubleIntegrator-v0")
"""The ids ``register_envs`` registers."""

_ENTRY_POINTS = {
    "safefilter/Vehicle-v0": "safefilter.gym.envs:VehicleEnv",
    "safefilter/DoubleIntegrator-v0": "safefilter.gym.envs:DoubleIntegratorEnv",
}


def register_envs() -> None:
    """Register ``ENV_IDS`` with ``gymnasium.register`` (ids already registered are
    left as they are). Called when ``safefilter.gym`` is imported."""
    for env_id, entry_point in _ENTRY_POINTS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id, entry_point=entry_point, max_episode_steps=MAX_EPISODE_STEPS
            )


register_envs()
