"""Tests of the sampling-based ICBF verifier, with planted failures."""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from helpers import damping_phi, grid, quiet_settings

from solvers.exceptions import ProblemError
from verification import (
    CHECK_NAMES,
    CheckSettings,
    GridSampler,
    LipschitzSettings,
    ProductBox,
    ReportSettings,
    SamplingSettings,
    SobolSampler,
    UniformSampler,
    VerifySettings,
    read_report,
    verify_icbf,
)
from verification.checks import evaluate_points, run_checks
from verification.examples import VehicleSoftMinBarrier, vehicle_example

# Small batches run faster on one torch thread on a shared machine (fixture in conftest.py).
pytestmark = pytest.mark.usefixtures("one_torch_thread")


# ----------------------------------------------------------------------------- models


def no_u_barrier(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """h = 1 − x₀², no dependence on u (p ≡ 0)."""
    return 1.0 - x[:, 0] ** 2


def drift(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """F = (1, 0): the state drifts right at 1 unit/s whatever u is."""
    return torch.stack([torch.ones_like(x[:, 0]), torch.zeros_like(x[:, 0])], -1)


def zero_phi(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    return torch.zeros_like(u)


def ball_barrier(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """h = 1 − ‖x‖² − ‖u‖², a valid ICBF of ẋ = u, u̇ = −u + v."""
    return 1.0 - (x * x).sum(-1) - (u * u).sum(-1)


def single_integrator(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    return u.clone()


# ----------------------------------------------------------------------------- samplers


def test_grid_sampler_covers_cell_centres_and_chunks_consistently():
    box = ProductBox(([0.0, -1.0], [1.0, 1.0]), ([-2.0], [2.0]))
    g = GridSampler(box, (4, 2, 3))
    assert len(g) == 24
    pts = np.concatenate([z for _, z in g.chunks(5)])
    expected = np.array(
        list(itertools.product([0.125, 0.375, 0.625, 0.875], [-0.5, 0.5], [-4 / 3, 0.0, 4 / 3]))
    )
    np.testing.assert_allclose(pts, expected, atol=1e-12)
    assert g.cell_radius == pytest.approx(0.5 * math.sqrt(0.25**2 + 1.0 + (4 / 3) ** 2))
    np.testing.assert_allclose(g.centers([23]), expected[[23]])


def test_sobol_and_uniform_are_chunk_invariant_and_in_the_box():
    box = ProductBox(([0.0, 0.0], [1.0, 2.0]), ([-1.0], [1.0]))
    for cls in (SobolSampler, UniformSampler):
        s = cls(box, 256, seed=3)
        a = np.concatenate([z for _, z in s.chunks(256)])
        b = np.concatenate([z for _, z in s.chunks(100)])
        assert a.shape == (256, 3)
        np.testing.assert_allclose(a, b)
        assert np.all(a >= box.lo) and np.all(a <= box.hi)


def test_bad_input_raises_problem_error():
    with pytest.raises(ProblemError, match="x_box"):
        ProductBox(([0.0, 1.0], [1.0, 0.0]), ([0.0], [1.0]))
    box = ProductBox(([0.0], [1.0]), ([0.0], [1.0]))
    with pytest.raises(ProblemError, match="resolution"):
        GridSampler(box, (3,))
    with pytest.raises(ProblemError, match="not both"):
        verify_icbf(
            no_u_barrier,
            drift,
            zero_phi,
            ([0, 0], [1, 1]),
            ([0], [1]),
            settings=VerifySettings(
                sampling=SamplingSettings(resolution=3, samples=8), **quiet_settings()
            ),
        )
    with pytest.raises(ProblemError, match="v_max"):
        CheckSettings(v_max=-1.0)

    def wrong_shape(x, u):
        return torch.zeros(x.shape[0], 2, dtype=x.dtype)

    with pytest.raises(ProblemError, match="shape"):
        verify_icbf(wrong_shape, drift, zero_phi, ([0, 0], [1, 1]), ([0], [1]), settings=grid(3))


# ----------------------------------------------------------------------- planted failures


def test_barrier_without_u_dependence_is_reported_where_q_is_positive():
    # h = 1 − x₀², F = (1, 0), γ = 1: p ≡ 0 and q = −(−2x₀·1 + (1 − x₀²)) = 2x₀ − 1 + x₀².
    res = (9, 3, 4)
    box_x = ([-1.5, -1.0], [1.5, 1.0])
    box_u = ([-1.0], [1.0])
    report = verify_icbf(no_u_barrier, drift, zero_phi, box_x, box_u, settings=grid(res, gamma=1.0))
    # Independent count on the same cell-centre grid.
    x0 = -1.5 + (np.arange(9) + 0.5) * 3.0 / 9
    h = 1 - x0**2
    q = 2 * x0 - 1 + x0**2
    bad_x0 = (h >= 0) & (q > 0)
    expected = int(bad_x0.sum()) * 3 * 4
    assert expected > 0
    assert report.violations["icbf_condition"] == expected
    assert report.violations["admissible_input"] == expected
    assert report.applicable["icbf_condition"] == int((h >= 0).sum()) * 12
    # Where: the worst point is the largest q among h ≥ 0 points.
    worst = report.worst["icbf_condition"]
    i = int(np.argmax(np.where(h >= 0, q, -np.inf)))
    assert worst["x"][0] == pytest.approx(x0[i])
    assert worst["margin"] == pytest.approx(-q[i])
    cex = report.counterexamples["icbf_condition"]
    assert len(cex["index"]) == expected
    assert np.all(np.isin(np.round(cex["x"][:, 0], 9), np.round(x0[bad_x0], 9)))


def test_sign_error_on_a_known_region_is_caught_with_the_right_count():
    def safe(x, u):
        return (x * x).sum(-1) + (u * u).sum(-1) < 1.0

    def flipped(x, u):
        h = ball_barrier(x, u)
        return torch.where(x[:, 0] > 0.5, -h, h)

    res = 8
    box_x, box_u = ([-1.2, -1.2], [1.2, 1.2]), ([-1.2], [1.2])
    good = verify_icbf(
        ball_barrier,
        single_integrator,
        damping_phi,
        box_x,
        box_u,
        settings=grid(res),
        safe=safe,
    )
    bad = verify_icbf(
        flipped, single_integrator, damping_phi, box_x, box_u, settings=grid(res), safe=safe
    )
    c = -1.2 + (np.arange(res) + 0.5) * 2.4 / res
    Z = np.array(list(itertools.product(c, c, c)))
    h = 1 - (Z**2).sum(1)
    flip = Z[:, 0] > 0.5
    assert good.violations["label_agreement"] == 0
    # In the flipped region every point with h ≠ 0 disagrees with its label.
    assert bad.violations["label_agreement"] == int((flip & (h != 0)).sum()) > 0
    assert bad.rates["label_agreement"] == pytest.approx(bad.violations["label_agreement"] / len(Z))


def test_valid_ball_icbf_passes_every_check():
    # ẋ = u, u̇ = −u + v: ḣ + γh with h = 1 − ‖x‖² − ‖u‖²; q = 2x·u − 2‖u‖² − γh,
    # p = −2u. Where ‖p‖ is small, u ≈ 0 and q ≈ −γh ≤ 0 on S.
    def safe(x, u):
        return (x * x).sum(-1) + (u * u).sum(-1) < 1.0

    report = verify_icbf(
        ball_barrier,
        single_integrator,
        damping_phi,
        ([-1.1, -1.1], [1.1, 1.1]),
        ([-1.1], [1.1]),
        settings=grid(10, gamma=1.0, v_max=10.0),
        safe=safe,
    )
    assert report.points_in_S > 0
    for name in CHECK_NAMES:
        assert report.violations[name] == 0, name


def test_analytic_vehicle_icbf_satisfies_the_definition_and_states_the_bounded_gap():
    ex = vehicle_example()
    kw = dict(gamma=5.0, condition_set="h")
    res = (7, 7, 8, 6, 6)
    report = verify_icbf(
        ex.h, ex.F, ex.phi, ex.x_box, ex.u_box, settings=grid(res, v_max=1.0, **kw)
    )
    # The definition (p = 0 ⇒ q ≤ 0) and the paper's admissible-input statement hold.
    assert report.violations["icbf_condition"] == 0
    assert report.violations["admissible_input"] == 0
    assert report.violations["finite_values"] == 0
    # The bounded form fails at v_max = 1 where the obstacle rows, whose ∂h/∂δ = 0,
    # dominate the soft-min while the heading turns towards an obstacle (docs/design.md §4):
    # a larger correction than 1 is needed there, and a large enough v_max passes.
    assert report.violations["bounded_icbf_condition"] > 0
    assert report.max_correction > 1.0
    big = verify_icbf(
        ex.h,
        ex.F,
        ex.phi,
        ex.x_box,
        ex.u_box,
        settings=grid(res, v_max=1.001 * report.max_correction, **kw),
    )
    assert big.violations["bounded_icbf_condition"] == 0
    assert big.violations["qp_feasibility"] == 0


def test_vehicle_torch_barrier_matches_the_numpy_rows():
    ex = vehicle_example()
    barrier = ex.vehicle.analytic_barrier(alpha=5.0)
    rng = np.random.default_rng(0)
    x = rng.uniform(ex.x_box[0], ex.x_box[1], size=(50, 3))
    u = rng.uniform(ex.u_box[0], ex.u_box[1], size=(50, 2))
    rows = VehicleSoftMinBarrier(ex.vehicle, 5.0, 20.0).rows(torch.as_tensor(x), torch.as_tensor(u))
    np.testing.assert_allclose(rows.numpy(), barrier.values(x, u), rtol=1e-12, atol=1e-12)
    f = ex.F(torch.as_tensor(x), torch.as_tensor(u)).numpy()
    np.testing.assert_allclose(f, ex.vehicle.dynamics(x, u), rtol=1e-12)


# --------------------------------------------------------------- vectorized against a loop


def test_vectorized_checks_equal_a_plain_python_loop():
    ex = vehicle_example()
    settings = CheckSettings(
        gamma=5.0,
        v_max=1.0,
        p_tol=1e-6,
        u_lb=[-0.5, -0.5],
        u_ub=[0.5, 0.5],
        dt=0.1,
        condition_set="union",
    )
    box = ProductBox(ex.x_box, ex.u_box)
    z = np.concatenate([z for _, z in GridSampler(box, 4).chunks(1 << 12)])
    zt = torch.as_tensor(z)
    batch = evaluate_points(ex.h, ex.F, ex.phi, *box.split(zt), 5.0, ex.safe, need_phi=True)
    out = run_checks(batch, settings)
    bounds = settings.bounds(2)
    for k in range(len(z)):
        x1 = zt[k : k + 1, :3].clone().requires_grad_(True)
        u1 = zt[k : k + 1, 3:].clone().requires_grad_(True)
        h = ex.h(x1, u1)
        gx, gu = torch.autograd.grad(h.sum(), (x1, u1))
        f = ex.F(x1.detach(), u1.detach())[0].numpy()
        phi = ex.phi(x1.detach(), u1.detach())[0].numpy()
        h, gx, gu = float(h.detach()), gx[0].numpy(), gu[0].numpy()
        p = gu
        q = -(gx @ f + gu @ phi + 5.0 * h)
        safe = bool(ex.safe(x1.detach(), u1.detach())[0])
        in_S = h >= 0 or safe
        pn = math.sqrt(float(p @ p))
        label_bad = (h <= 0) if safe else (h > 0)
        icbf_bad = in_S and pn <= 1e-6 and q > 0
        bounded_bad = in_S and (q > 1.0 * pn)
        u = z[k, 3:]
        lo = np.maximum(bounds["v_lb"], (bounds["u_lb"] - u) / 0.1 - phi)
        hi = np.minimum(bounds["v_ub"], (bounds["u_ub"] - u) / 0.1 - phi)
        best = sum(max(p[j] * lo[j], p[j] * hi[j]) for j in range(2))
        qp_bad = in_S and (bool(np.any(lo > hi)) or best < q)
        assert bool(out["label_agreement"].violated[k]) == label_bad, k
        assert bool(out["icbf_condition"].violated[k]) == icbf_bad, k
        assert bool(out["bounded_icbf_condition"].violated[k]) == bounded_bad, k
        assert bool(out["qp_feasibility"].violated[k]) == qp_bad, k
        assert float(out["bounded_icbf_condition"].margin[k]) == pytest.approx(pn - q, abs=1e-9)
    # The grid exercises both outcomes of the checks compared above.
    for name in ("label_agreement", "qp_feasibility"):
        assert 0 < int(out[name].violated.sum()) < len(z), name


def test_qp_feasibility_agrees_with_the_solvers_package():
    ex = vehicle_example()
    report = verify_icbf(
        ex.h,
        ex.F,
        ex.phi,
        ex.x_box,
        ex.u_box,
        settings=VerifySettings(
            checks=CheckSettings(gamma=5.0, v_max=1.0, u_lb=[-0.5, -0.5], u_ub=[0.5, 0.5], dt=0.1),
            sampling=SamplingSettings(resolution=5),
            lipschitz=LipschitzSettings(pairs=500),
            report=ReportSettings(qp_crosscheck=40, figures=False),
            progress=False,
        ),
    )
    qp = report.qp_crosscheck
    assert qp["checked"] >= 30
    assert qp["agreed"] == qp["checked"], qp["disagreements"]


# -------------------------------------------------------------------------------- reports


def test_report_json_round_trips_and_html_has_the_figures(tmp_path):
    ex = vehicle_example()
    report = verify_icbf(
        ex.h,
        ex.F,
        ex.phi,
        ex.x_box,
        ex.u_box,
        settings=VerifySettings(
            checks=CheckSettings(gamma=5.0, v_max=1.0),
            sampling=SamplingSettings(resolution=6),
            lipschitz=LipschitzSettings(pairs=1000),
            report=ReportSettings(qp_crosscheck=4),
            progress=False,
        ),
        safe=ex.safe,
        command=["safefilter", "verify", "test"],
    )
    paths = report.write(tmp_path / "out")
    loaded = read_report(tmp_path / "out")
    assert loaded == json.loads(json.dumps(report.to_json()))
    assert loaded["points_checked"] == 6**5
    assert loaded["violations"] == report.violations
    assert loaded["command"] == ["safefilter", "verify", "test"]
    assert loaded["version"]
    assert set(loaded["violations"]) == set(CHECK_NAMES)
    html = paths["html"].read_text()
    for fig in ("plane_x", "plane_u", "histograms", "certified"):
        assert f'alt="{fig}" src="data:image/png;base64,' in html
    assert "http://" not in html and "https://" not in html  # self-contained
    npz = np.load(paths["npz"])
    assert npz["bounded_icbf_condition.x"].shape[1] == 3
    assert not list((tmp_path / "out").glob(".*.tmp"))  # atomic writes leave no temp file


def test_threads_setting_is_restored_and_chunking_does_not_change_the_report():
    ex = vehicle_example()
    base = grid((7, 7, 8, 6, 6), gamma=5.0, v_max=1.0)
    one_settings = replace(base, sampling=replace(base.sampling, chunk_size=65536))
    many_settings = replace(base, sampling=replace(base.sampling, chunk_size=301), threads=2)
    one = verify_icbf(ex.h, ex.F, ex.phi, ex.x_box, ex.u_box, settings=one_settings, safe=ex.safe)
    before = torch.get_num_threads()
    many = verify_icbf(ex.h, ex.F, ex.phi, ex.x_box, ex.u_box, settings=many_settings, safe=ex.safe)
    assert torch.get_num_threads() == before
    assert one.violations == many.violations and one.worst == many.worst
    assert one.violations["bounded_icbf_condition"] > 0
    np.testing.assert_array_equal(
        one.counterexamples["bounded_icbf_condition"]["index"],
        many.counterexamples["bounded_icbf_condition"]["index"],
    )
