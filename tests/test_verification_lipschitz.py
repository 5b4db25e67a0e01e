"""Tests of the verifier's Lipschitz bounds and the grid certificates built on them."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import damping_phi, mlp

from solvers.exceptions import ProblemError
from verification import (
    CheckSettings,
    GridSampler,
    LipschitzSettings,
    ProductBox,
    ReportSettings,
    SamplingSettings,
    VerifySettings,
    certify_cells,
    empirical_lipschitz,
    margin_lipschitz_bound,
    network_gradient_lipschitz,
    network_lipschitz,
    verify_icbf,
)
from verification.lipschitz import LipschitzBound, bounded_margin

# Small batches run faster on one torch thread on a shared machine (fixture in conftest.py).
pytestmark = pytest.mark.usefixtures("one_torch_thread")


class XUNet(torch.nn.Module):
    """A network of (x, u): concatenation, standardisation, then an MLP (affine pre-map)."""

    def __init__(
        self, n: int, m: int, out: int, act: type, seed: int, width: int = 16, scalar: bool = True
    ) -> None:
        super().__init__()
        self.scalar = scalar
        self.net = mlp([n + m, width, width, out], act, seed)
        self.register_buffer("scale", torch.linspace(0.5, 2.0, n + m, dtype=torch.float64))

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        y = self.net(torch.cat([x, u], -1) * self.get_buffer("scale"))
        return y[:, 0] if self.scalar else y


# ------------------------------------------------------------------------------ Lipschitz


@pytest.mark.parametrize("act", [torch.nn.ReLU, torch.nn.Tanh, torch.nn.Softplus])
def test_weight_norm_bound_is_never_below_finite_difference_slopes(act):
    net = XUNet(2, 1, 1, act, seed=1)
    bound = network_lipschitz(net, 2, 1)
    lo, hi = np.array([-2.0, -2.0, -1.0]), np.array([2.0, 2.0, 1.0])

    def f(z):
        with torch.no_grad():
            return net(z[:, :2], z[:, 2:])

    emp = empirical_lipschitz(f, lo, hi, pairs=20000, seed=4)
    assert 0 < emp.value <= bound.value
    if act is torch.nn.ReLU:
        assert not network_gradient_lipschitz(net, 2, 1).finite


def test_margin_bound_is_never_below_finite_difference_slopes():
    h = XUNet(2, 1, 1, torch.nn.Tanh, seed=2)
    F = XUNet(2, 1, 2, torch.nn.Tanh, seed=3, scalar=False)
    phi = XUNet(2, 1, 1, torch.nn.Softplus, seed=5, scalar=False)
    lo, hi = np.array([-1.0, -1.0, -0.5]), np.array([1.0, 1.0, 0.5])
    bound = margin_lipschitz_bound(h, F, phi, lo, hi, n=2, gamma=2.0, v_max=1.5)
    assert bound.finite and bound.method == "weight-norm"

    def g(z):
        return bounded_margin(h, F, phi, z[:, :2], z[:, 2:], 2.0, 1.5)

    emp = empirical_lipschitz(g, lo, hi, pairs=20000, seed=7)
    assert 0 < emp.value <= bound.value
    grad_bound = network_gradient_lipschitz(h, 2, 1)
    assert grad_bound.finite


def test_layered_network_rejects_a_skip_connection():
    class Skip(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.a = torch.nn.Linear(2, 2).double()
            self.act = torch.nn.Tanh()
            self.b = torch.nn.Linear(2, 1).double()

        def forward(self, x, u):
            z = torch.cat([x, u], -1)
            return self.b(self.act(self.a(z)) + z)[:, 0]

    with pytest.raises(ProblemError, match="replaying"):
        network_lipschitz(Skip(), 1, 1)


def test_certified_cells_are_those_with_margin_above_l_times_r():
    margin = np.array([0.5, 0.05, 2.0, -1.0, 3.0])
    in_S = np.array([True, True, True, True, False])
    lip = LipschitzBound(2.0, "m", "weight-norm", "test")
    cert = certify_cells(margin, in_S, lip, cell_radius=0.1, quantity="m")
    assert cert.cells_in_S == 4 and cert.certified == 2 and cert.fraction == 0.5
    assert cert.uncertified_index.tolist() == [3, 1]  # worst first
    assert cert.certified_mask.tolist() == [True, False, True, False, False]


def test_grid_certificate_is_sound_on_a_smooth_network():
    # With the weight-norm bound, a certified cell must have a positive margin at random
    # points inside it (a sampled check of the certificate's claim).
    h = XUNet(1, 1, 1, torch.nn.Tanh, seed=11, width=8)
    with torch.no_grad():
        h.net[-1].bias += 3.0

    def F(x, u):
        return u.clone()

    report = verify_icbf(
        h,
        F,
        damping_phi,
        ([-1.0], [1.0]),
        ([-1.0], [1.0]),
        settings=VerifySettings(
            checks=CheckSettings(gamma=1.0, v_max=1.0),
            sampling=SamplingSettings(resolution=60),
            lipschitz=LipschitzSettings(pairs=2000, F_lipschitz=1.0, phi_lipschitz=1.0),
            report=ReportSettings(qp_crosscheck=8, figures=False),
            progress=False,
        ),
    )
    cert = report.certificates["bounded_icbf_margin"]
    assert cert.lipschitz.finite and cert.certified > 0
    g = GridSampler(ProductBox(([-1.0], [1.0]), ([-1.0], [1.0])), 60)
    idx = np.flatnonzero(cert.certified_mask)
    rng = np.random.default_rng(0)
    centres = g.centers(idx)
    pts = centres + rng.uniform(-0.5, 0.5, size=centres.shape) * g.spacing
    zt = torch.as_tensor(pts)
    margin = bounded_margin(h, F, damping_phi, zt[:, :1], zt[:, 1:], 1.0, 1.0)
    assert bool((margin > 0).all())
