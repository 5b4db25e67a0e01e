"""Rotation copies of the expert data: the vehicle's symmetry and the copies themselves."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("torch")  # importing the learning package imports torch

import safefilter as sf  # noqa: E402
from learning.augment import has_rotation_symmetry, rotated_copies  # noqa: E402


def test_rotation_about_the_goal_is_a_symmetry_of_the_vehicle_and_its_nominal() -> None:
    """F(R x, u) is F(x, u) with its planar part rotated (ψ̇ unchanged), distances to the
    goal are kept, and the go-to-goal law (obstacles ignored) gives the same input."""
    veh = sf.Vehicle(goal=np.array([0.2, -0.1]))
    nominal = sf.VehicleGoToGoal(goal=veh.goal)
    rng = np.random.default_rng(0)
    for _ in range(20):
        x = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-math.pi, math.pi)])
        u = rng.uniform(-0.4, 0.4, size=2)
        a = rng.uniform(-math.pi, math.pi)
        xr = veh.rotate_about_goal(x, a)
        c, s = math.cos(a), math.sin(a)
        f, fr = veh.dynamics(x, u), veh.dynamics(xr, u)
        np.testing.assert_allclose(fr[:2], [c * f[0] - s * f[1], s * f[0] + c * f[1]], atol=1e-12)
        np.testing.assert_allclose(fr[2], f[2], atol=1e-12)
        assert np.isclose(np.linalg.norm(xr[:2] - veh.goal), np.linalg.norm(x[:2] - veh.goal))
        assert -math.pi <= xr[2] < math.pi
        np.testing.assert_allclose(nominal(xr), nominal(x), atol=1e-12)
    # batched, one angle per row, and the identity at angle 0
    xs = rng.uniform(-1, 1, size=(5, 3))
    np.testing.assert_allclose(veh.rotate_about_goal(xs, np.zeros(5)), xs, atol=1e-12)
    assert has_rotation_symmetry(veh) and not has_rotation_symmetry(sf.DoubleIntegrator())


def test_rotated_copies_keep_inputs_and_ids_with_one_angle_per_trajectory() -> None:
    veh = sf.Vehicle()
    rng = np.random.default_rng(1)
    states = rng.uniform(0, 1, size=(12, 3))
    inputs = rng.uniform(-0.3, 0.3, size=(12, 2))
    traj = np.repeat([4, 7, 9], 4)
    data = {"states": states, "inputs": inputs, "trajectory": traj}
    out = rotated_copies(data, veh, 2, np.random.default_rng(2))
    assert out["states"].shape == (36, 3) and out["inputs"].shape == (36, 2)
    np.testing.assert_array_equal(out["trajectory"], np.tile(traj, 3))
    np.testing.assert_array_equal(out["inputs"], np.tile(inputs, (3, 1)))
    np.testing.assert_array_equal(out["states"][:12], states)
    for k in (1, 2):
        copy = out["states"][12 * k : 12 * (k + 1)]
        np.testing.assert_allclose(
            np.linalg.norm(copy[:, :2], axis=1), np.linalg.norm(states[:, :2], axis=1)
        )
        turn = np.angle(
            (copy[:, 0] + 1j * copy[:, 1]) / (states[:, 0] + 1j * states[:, 1])
        )  # the rotation angle of every sample
        for t in np.unique(traj):
            same = turn[traj == t]
            assert np.allclose(same, same[0])
        assert len({round(float(turn[traj == t][0]), 9) for t in np.unique(traj)}) == 3
    unchanged = rotated_copies(data, veh, 0, np.random.default_rng(2))
    np.testing.assert_array_equal(unchanged["states"], states)
