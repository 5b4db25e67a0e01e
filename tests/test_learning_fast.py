"""The numpy batch-1 adapters against the torch modules (values and autograd Jacobians)."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import safefilter as sf  # noqa: E402
from learning.fast_inference import (  # noqa: E402
    NumpyBarrier,
    NumpyDynamics,
    NumpyPolicy,
    NumpyStructuredBarrier,
)
from learning.networks import BarrierNet, DynamicsNet, PolicyNet  # noqa: E402
from learning.shaping import StructuredBarrier  # noqa: E402
from safefilter.torch_models import TorchBarrier, TorchDynamics, TorchPolicy  # noqa: E402


def _randomize(module: torch.nn.Module, seed: int) -> torch.nn.Module:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, buf in module.named_buffers():
            if name.endswith("mean"):
                buf.copy_(0.3 * torch.randn(buf.shape, generator=g))
            elif name.endswith("std"):
                buf.copy_(0.5 + torch.rand(buf.shape, generator=g))
    return module.double()


@pytest.mark.parametrize("activation", ["tanh", "relu", "softplus"])
def test_numpy_adapters_match_torch_values_and_jacobians(activation: str) -> None:
    n, m, angles = 3, 2, (2,)
    dyn = _randomize(DynamicsNet(n, m, activation=activation, angle_indices=angles), 0)
    pol = _randomize(PolicyNet(n, m, angle_indices=angles, saturation=0.45), 1)
    bar = _randomize(BarrierNet(n, m, activation=activation, angle_indices=angles), 2)
    td, tp, tb = (
        TorchDynamics(dyn, torch.float64),
        TorchPolicy(pol, torch.float64),
        TorchBarrier(bar, torch.float64),
    )
    nd, npol, nb = NumpyDynamics(dyn), NumpyPolicy(pol), NumpyBarrier(bar)
    rng = np.random.default_rng(0)
    for _ in range(5):
        x, u = rng.standard_normal(n), rng.standard_normal(m) * 0.3
        assert np.allclose(nd(x, u), td(x, u), atol=1e-10)
        assert np.allclose(npol(x), tp(x), atol=1e-10)
        assert np.allclose(npol.jacobian(x), tp.jacobian(x), atol=1e-8)
        a, b = nb.rows(x, u), tb.rows(x, u)
        assert np.allclose(a.h, b.h, atol=1e-10)
        assert np.array_equal(nb.values(x, u), a.h)  # the guard's value-only path
        assert np.allclose(a.dh_dx, b.dh_dx, atol=1e-8)
        assert np.allclose(a.dh_du, b.dh_du, atol=1e-8)
        _, J = nd.value_and_jacobian(x, u)
        xt = torch.tensor(x, requires_grad=True)
        ut = torch.tensor(u, requires_grad=True)
        Jt = torch.autograd.functional.jacobian(lambda a, c: dyn(a[None], c[None])[0], (xt, ut))
        assert np.allclose(J, np.hstack([Jt[0].numpy(), Jt[1].numpy()]), atol=1e-8)


def test_numpy_structured_barrier_matches_torch_soft_min_and_rows() -> None:
    veh = sf.Vehicle()
    dyn = _randomize(DynamicsNet(3, 2, angle_indices=(2,)), 3)
    st = StructuredBarrier(dyn, veh).double()
    ref = TorchBarrier(st, torch.float64)
    fast = NumpyStructuredBarrier(st, NumpyDynamics(dyn), soft_min=True)
    multi = NumpyStructuredBarrier(st, NumpyDynamics(dyn), soft_min=False)
    rng = np.random.default_rng(1)
    for _ in range(5):
        x = np.array([rng.uniform(0, 1), rng.uniform(0, 1), rng.uniform(-3, 3)])
        u = rng.uniform(-0.4, 0.4, 2)
        a, b = fast.rows(x, u), ref.rows(x, u)
        assert np.allclose(a.h, b.h, atol=1e-6)
        assert np.allclose(a.dh_dx, b.dh_dx, atol=1e-6)
        assert np.allclose(a.dh_du, b.dh_du, atol=1e-6)
        rows = multi.rows(x, u)
        assert rows.h.shape == (veh.obstacles.count + 1,)
        assert np.isclose(sf.soft_min(rows, 15.0).h[0], a.h[0])
        np.testing.assert_allclose(multi.values(x, u), rows.h, atol=1e-12)
        np.testing.assert_allclose(fast.values(x, u), a.h, atol=1e-12)
