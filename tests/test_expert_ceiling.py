"""learning.expert_ceiling: the saturation is π_θ's, and the goal-reaching count is right
on controllers whose outcome is known."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from learning.expert_ceiling import goal_reaching, saturate  # noqa: E402
from learning.networks import PolicyNet  # noqa: E402
from safefilter.systems.vehicle import Vehicle, VehicleGoToGoal  # noqa: E402


@pytest.mark.parametrize("knee", [0.0, 0.8])
def test_saturate_is_the_policy_networks_saturation(knee: float) -> None:
    torch.manual_seed(0)
    net = PolicyNet(3, 2, saturation=0.45, saturation_knee=knee)
    with torch.no_grad():
        net.out_std.fill_(3.0)  # raw outputs well beyond the radius
        x = torch.randn(50, 3)
        raw, out = net.raw(x).double().numpy(), net(x).double().numpy()
    got = np.stack([saturate(row, 0.45, knee) for row in raw])
    np.testing.assert_allclose(got, out, rtol=1e-5, atol=1e-7)
    assert np.linalg.norm(raw, axis=1).max() > 0.45 > np.linalg.norm(got, axis=1).max()
    np.testing.assert_array_equal(saturate(np.zeros(2), 0.45), np.zeros(2))


def test_saturate_with_priority_is_the_policy_networks_priority_saturation() -> None:
    """The expert ceiling's ``saturate`` with π_θ's priority inputs (the vehicle's
    steering) equals the network's own output, and differs from the radial form."""
    torch.manual_seed(0)
    net = PolicyNet(3, 2, saturation=0.45, saturation_priority=(1,))
    with torch.no_grad():
        net.out_std.fill_(3.0)
        x = torch.randn(50, 3)
        raw, out = net.raw(x).double().numpy(), net(x).double().numpy()
    got = np.stack([saturate(row, 0.45, 0.0, (1,), 0.8) for row in raw])
    np.testing.assert_allclose(got, out, rtol=1e-5, atol=1e-7)
    radial = np.stack([saturate(row, 0.45) for row in raw])
    assert np.abs(radial - got).max() > 0.02


def test_goal_reaching_counts_known_outcomes() -> None:
    vehicle = Vehicle()
    starts = vehicle.sample_initial_states(4, np.random.default_rng(1))
    idle = goal_reaching(vehicle, lambda x, u: np.zeros(2), starts, 1.0, 0.1, 0.05, progress=False)
    assert idle["success"] == 0 and idle["starts"] == 4
    assert idle["median_final_distance"] == pytest.approx(
        float(np.median(np.linalg.norm(starts[:, :2], axis=1)))
    )
    nominal = VehicleGoToGoal(goal=np.zeros(2))
    moving = goal_reaching(
        vehicle, lambda x, u: nominal(x), starts, 20.0, 0.1, 0.05, progress=False
    )
    assert moving["median_final_distance"] < idle["median_final_distance"]
