"""safefilter.gym.SafeVectorActionWrapper and safefilter.batch.filter_batch: a vector env
filtered in one call per step gives each sub-env what its own SafeActionWrapper gives,
across episode ends, in every autoreset mode."""

from __future__ import annotations

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

from gymnasium.vector import AutoresetMode  # noqa: E402

import safefilter as sf  # noqa: E402
from safefilter.batch import filter_batch  # noqa: E402
from safefilter.gym import SafeActionWrapper, SafeVectorActionWrapper  # noqa: E402
from solvers.exceptions import ProblemError  # noqa: E402

COLLIDING_SEEDS = (16, 22, 27, 52)
"""Seeds on which the unfiltered uniform-random policy collides on safefilter/Vehicle-v0
(see tests/test_gym.py)."""


def vehicle_filter() -> sf.ICBFFilter:
    vehicle = sf.Vehicle()
    return sf.ICBFFilter(
        vehicle.dynamics,
        vehicle.analytic_barrier(),
        dt=0.1,
        gamma=5.0,
        guards=[sf.InputSetGuard(vehicle.input_set), sf.BarrierGuard()],
    )


def vector_env(seeds: int, mode: AutoresetMode = AutoresetMode.NEXT_STEP):
    return gym.make_vec(
        "safefilter/Vehicle-v0",
        num_envs=seeds,
        vectorization_mode="sync",
        vector_kwargs={"autoreset_mode": mode},
    )


def single_run(seed: int, actions: list[np.ndarray], skip: set[int]) -> list[np.ndarray]:
    """The inputs reaching one env under its own SafeActionWrapper for the action stream
    ``actions`` (the steps in ``skip`` are the vector env's reset steps: no action)."""
    env = SafeActionWrapper(gym.make("safefilter/Vehicle-v0"), vehicle_filter())
    env.reset(seed=seed)
    applied = []
    for t, action in enumerate(actions):
        if t in skip:
            env.reset()
            applied.append(None)
            continue
        _, _, terminated, truncated, info = env.step(action)
        applied.append(np.asarray(info["safefilter_action"], dtype=float))
        if terminated or truncated:
            skip = skip | {t + 1}
    return applied


def test_every_sub_env_gets_what_its_own_wrapper_gives_across_an_autoreset() -> None:
    seeds = len(COLLIDING_SEEDS)
    envs = SafeVectorActionWrapper(vector_env(seeds), vehicle_filter())
    envs.reset(seed=list(COLLIDING_SEEDS))
    rng = np.random.default_rng(7)
    space = envs.single_action_space
    actions, applied, statuses = [], [], []
    for _ in range(130):  # past the 100-step truncation of every sub-env
        a = rng.uniform(space.low, space.high, (seeds,) + space.shape).astype(space.dtype)
        _, _, terminated, truncated, info = envs.step(a)
        actions.append(a)
        applied.append(np.asarray(info["safefilter_action"], dtype=float))
        statuses.append(info["safefilter_status"])
        assert not any(info.get("collision", np.zeros(seeds, bool)))
    statuses = np.array(statuses)
    for j, seed in enumerate(COLLIDING_SEEDS):
        reset_steps = set(np.flatnonzero(statuses[:, j] == "reset").tolist())
        assert reset_steps, "every sub-env was truncated and reset in 130 steps"
        own = single_run(seed, [a[j] for a in actions], set())
        for t, (got, want) in enumerate(zip(applied, own)):
            if want is None:
                assert t in reset_steps
                continue
            np.testing.assert_allclose(
                got[j], want, rtol=0, atol=1e-12, err_msg=f"seed {seed}, t={t}"
            )


def test_the_filtered_vector_env_never_collides_where_the_unfiltered_one_does() -> None:
    seeds = len(COLLIDING_SEEDS)
    rng = np.random.default_rng(0)
    plain = vector_env(seeds)
    safe = SafeVectorActionWrapper(vector_env(seeds), vehicle_filter())
    plain.reset(seed=list(COLLIDING_SEEDS))
    safe.reset(seed=list(COLLIDING_SEEDS))
    space = plain.single_action_space
    hit_plain = np.zeros(seeds, bool)
    hit_safe = np.zeros(seeds, bool)
    vehicle = sf.Vehicle()
    for _ in range(100):
        a = rng.uniform(space.low, space.high, (seeds,) + space.shape).astype(space.dtype)
        *_, info_plain = plain.step(a)
        *_, info_safe = safe.step(a)
        hit_plain |= np.asarray(info_plain["collision"], bool) & info_plain["_collision"]
        hit_safe |= np.asarray(info_safe["collision"], bool) & info_safe["_collision"]
        states = np.stack(safe.env.get_attr("state"))
        assert vehicle.obstacles.clearance(states[:, :2]).min() > 0
    assert hit_plain.any(), "the unfiltered random policy no longer collides on these seeds"
    assert not hit_safe.any()


@pytest.mark.parametrize("mode", [AutoresetMode.SAME_STEP, AutoresetMode.DISABLED])
def test_a_finished_episode_starts_its_held_input_afresh(mode: AutoresetMode) -> None:
    envs = SafeVectorActionWrapper(vector_env(2, mode), vehicle_filter())
    envs.reset(seed=0)
    zero = np.zeros((2,) + envs.single_action_space.shape, dtype=np.float32)
    for _ in range(100):
        _, _, terminated, truncated, info = envs.step(zero)
        assert "reset" not in set(info["safefilter_status"])  # no row skipped in these modes
    assert np.all(truncated) and np.all(np.isnan(envs.held_inputs))
    if mode == AutoresetMode.DISABLED:
        envs.reset(options={"reset_mask": np.array([True, False])})
        assert np.isnan(envs.held_inputs).all()
        with pytest.raises(ProblemError, match="reset_mask"):
            envs.reset(options={"reset_mask": np.array([True])})


def test_filter_batch_equals_one_filter_call_per_held_input_and_keeps_the_filter() -> None:
    filt = vehicle_filter()
    vehicle = sf.Vehicle()
    rng = np.random.default_rng(3)
    X = vehicle.sample_initial_states(12, rng)
    nominal = rng.uniform(-1.0, 1.0, (12, 2))
    held = rng.uniform(-0.4, 0.4, (12, 2))
    held[[2, 7]] = np.nan  # new episodes
    filt.reset(np.array([0.1, -0.1]))
    got = filter_batch(filt, X, nominal, held)
    assert np.array_equal(filt.applied_input, [0.1, -0.1])  # the filter's own input kept
    for i in range(12):
        one = vehicle_filter()
        one.reset(None if np.isnan(held[i]).all() else held[i])
        want, result = one.filter(X[i], nominal[i])
        np.testing.assert_array_equal(got.u_next[i], want)
        assert got.status[i] == str(result.status.value)
        assert got.guarded[i] == result.guarded


def test_filter_batch_and_the_vector_wrapper_refuse_bad_input_by_name() -> None:
    filt = vehicle_filter()
    X = np.zeros((2, 4))
    with pytest.raises(ProblemError, match="partly NaN"):
        filter_batch(filt, X, np.zeros((2, 2)), np.array([[np.nan, 0.0], [0.0, 0.0]]))
    with pytest.raises(ProblemError, match="U_held must have the shape"):
        filter_batch(filt, X, np.zeros((2, 2)), np.zeros((2, 3)))
    with pytest.raises(ProblemError, match="same number of rows"):
        filter_batch(filt, X, np.zeros((3, 2)), np.zeros((3, 2)))
    envs = SafeVectorActionWrapper(vector_env(2), filt)
    envs.reset(seed=0)
    with pytest.raises(ProblemError, match="actions must have 2 × 2 elements"):
        envs.step(np.zeros(3))
    discrete = gym.make_vec("CartPole-v1", num_envs=2, vectorization_mode="sync")
    with pytest.raises(ProblemError, match="single_action_space to be a gymnasium.spaces.Box"):
        SafeVectorActionWrapper(discrete, filt)
