"""The structured learned barrier: with the true dynamics it is the soft-min of the
analytic vehicle rows, computed independently by safefilter.VehicleBarrier."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import safefilter as sf  # noqa: E402
from learning.shaping import StructuredBarrier, structured_target  # noqa: E402
from safefilter.torch_models import TorchBarrier  # noqa: E402


class TrueVehicleDynamics(torch.nn.Module):
    def forward(self, x, u):
        v = u[:, 0]
        return torch.stack(
            [v * torch.cos(x[:, 2]), v * torch.sin(x[:, 2]), v * torch.tan(u[:, 1]) / 0.1], 1
        )


def test_structured_barrier_equals_soft_min_of_analytic_rows() -> None:
    veh = sf.Vehicle()
    analytic = veh.analytic_barrier(alpha=5.0, margin=0.0)
    h = StructuredBarrier(
        TrueVehicleDynamics().double(), veh, alpha=5.0, inflate=0.0, input_margin=0.0
    )
    h = h.double()
    wrapped = TorchBarrier(h, dtype=torch.float64)
    rng = np.random.default_rng(0)
    for _ in range(10):
        x = np.array([rng.uniform(0, 1), rng.uniform(0, 1), rng.uniform(-3, 3)])
        u = rng.uniform(-0.5, 0.5, 2)
        ref = sf.soft_min(analytic.rows(x, u), beta=15.0)
        got = wrapped.rows(x, u)
        assert np.allclose(got.h, ref.h, atol=1e-9)
        assert np.allclose(got.dh_dx, ref.dh_dx, atol=1e-8)
        assert np.allclose(got.dh_du, ref.dh_du, atol=1e-8)


def test_structured_target_inflation_shrinks_the_safe_set() -> None:
    veh = sf.Vehicle()
    x = torch.tensor([[0.25, 0.67, 0.0]])  # 0.12 from the obstacle centre (r = 0.1)
    u = torch.zeros(1, 2)
    f = TrueVehicleDynamics()(x, u)
    assert float(structured_target(veh, inflate=0.0)(x, u, f)) > 0
    assert float(structured_target(veh, inflate=0.05)(x, u, f)) < 0


def test_structured_learned_filter_is_safe_in_closed_loop() -> None:
    veh = sf.Vehicle()
    dyn = TrueVehicleDynamics()
    from safefilter.torch_models import TorchDynamics

    filt = sf.ICBFFilter(
        TorchDynamics(dyn),
        TorchBarrier(StructuredBarrier(dyn, veh)),
        veh.tracking_law(),
        dt=0.1,
        gamma=5.0,
        mode="closed_form",
    )
    for x0 in veh.sample_initial_states(4, np.random.default_rng(2)):
        m = sf.trajectory_metrics(veh, sf.simulate(veh, filt.step, x0, horizon=4.0))
        assert m.collisions == 0 and m.input_violations == 0
