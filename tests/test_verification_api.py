"""Tests of verify_icbf's settings, its report files, a user's own torch barrier and the
torch building blocks of safefilter.torch_models."""

from __future__ import annotations

import dataclasses
import itertools
import os
import stat

import numpy as np
import pytest
import torch

import verification
from safefilter.torch_models import TorchTrackingLaw, soft_min_torch
from solvers.exceptions import ProblemError
from verification import (
    DEFAULT_GRID_POINTS,
    CheckSettings,
    GridSampler,
    LipschitzSettings,
    ProductBox,
    ReportSettings,
    SamplingSettings,
    SobolSampler,
    UniformSampler,
    VerifySettings,
    verify_icbf,
)
from verification.examples import VehicleDynamicsTorch, VehicleGoToGoalTorch
from verification.samplers import make_sampler


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Small batches run faster on one thread on a shared machine; restored afterwards."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def _quiet(checks: CheckSettings, resolution, eval_batch: int = 2048) -> VerifySettings:
    return VerifySettings(
        checks=checks,
        sampling=SamplingSettings(resolution=resolution, chunk_size=1000, eval_batch=eval_batch),
        lipschitz=LipschitzSettings(pairs=500),
        report=ReportSettings(qp_crosscheck=0, figures=False),
        progress=False,
    )


# ----------------------------------------------------------------------------- settings


def test_settings_are_exported_frozen_and_nested():
    for name in (
        "VerifySettings",
        "CheckSettings",
        "SamplingSettings",
        "LipschitzSettings",
        "ReportSettings",
    ):
        assert name in verification.__all__
    s = VerifySettings()
    assert isinstance(s.checks, CheckSettings) and isinstance(s.sampling, SamplingSettings)
    assert isinstance(s.lipschitz, LipschitzSettings) and isinstance(s.report, ReportSettings)
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.seed = 3  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.checks.v_max = 2.0  # type: ignore[misc]
    # Every field of every group has its own docstring in the source.
    import inspect

    src = inspect.getsource(verification.settings)
    for cls in (VerifySettings, CheckSettings, SamplingSettings, LipschitzSettings, ReportSettings):
        for f in dataclasses.fields(cls):
            head = src.index(f"class {cls.__name__}")
            line = src.index(f"\n    {f.name}: ", head)
            assert src[line:].split("\n", 3)[2].strip().startswith('"""'), (cls, f.name)


BAD_SETTINGS = [
    # (class, keyword arguments, "Class.field" in the message, the value as given, expected)
    (CheckSettings, {"v_max": 0.0}, "CheckSettings.v_max", "0.0", "> 0"),
    (CheckSettings, {"gamma": -1.0}, "CheckSettings.gamma", "-1.0", "> 0"),
    (CheckSettings, {"p_tol": float("nan")}, "CheckSettings.p_tol", "nan", ">= 0"),
    (CheckSettings, {"u_lb": [0.0, np.nan], "dt": 0.1}, "CheckSettings.u_lb", "nan", "NaN"),
    (CheckSettings, {"u_ub": [1.0]}, "CheckSettings.dt", "None", "seconds"),
    (CheckSettings, {"condition_set": "all"}, "CheckSettings.condition_set", "'all'", "'h'"),
    (SamplingSettings, {"resolution": 0}, "SamplingSettings.resolution", "0", ">= 1"),
    (SamplingSettings, {"resolution": (4, 0)}, "SamplingSettings.resolution", "(4, 0)", "ints"),
    (SamplingSettings, {"samples": 2.5}, "SamplingSettings.samples", "2.5", "int >= 1"),
    (SamplingSettings, {"method": "halton"}, "SamplingSettings.method", "'halton'", "'sobol'"),
    (SamplingSettings, {"chunk_size": 0}, "SamplingSettings.chunk_size", "0", "int >= 1"),
    (SamplingSettings, {"eval_batch": 0}, "SamplingSettings.eval_batch", "0", "int >= 1"),
    (LipschitzSettings, {"pairs": 0}, "LipschitzSettings.pairs", "0", "int >= 1"),
    (LipschitzSettings, {"safety": 0.5}, "LipschitzSettings.safety", "0.5", ">= 1"),
    (LipschitzSettings, {"F_lipschitz": -1.0}, "LipschitzSettings.F_lipschitz", "-1.0", ">= 0"),
    (ReportSettings, {"counterexamples": -1}, "ReportSettings.counterexamples", "-1", ">= 0"),
    (ReportSettings, {"figures": "yes"}, "ReportSettings.figures", "'yes'", "bool"),
    (ReportSettings, {"axis_labels": "x (m)"}, "ReportSettings.axis_labels", "x (m)", "strings"),
    (VerifySettings, {"seed": -1}, "VerifySettings.seed", "-1", ">= 0"),
    (VerifySettings, {"threads": 0}, "VerifySettings.threads", "0", ">= 1"),
    (VerifySettings, {"dtype": torch.int64}, "VerifySettings.dtype", "torch.int64", "floating"),
    (VerifySettings, {"checks": {"v_max": 1.0}}, "VerifySettings.checks", "v_max", "CheckSettings"),
]


@pytest.mark.parametrize(("cls", "kwargs", "field", "given", "expected"), BAD_SETTINGS)
def test_bad_settings_name_the_field_the_value_and_what_is_expected(
    cls, kwargs, field, given, expected
):
    with pytest.raises(ProblemError) as err:
        cls(**kwargs)
    msg = str(err.value)
    assert field in msg and given in msg and expected in msg, msg


def test_settings_normalise_sequences_and_keep_the_values():
    s = CheckSettings(v_lb=np.array([-1.0, -2.0]), u_ub=0.5, dt=0.1)
    assert s.v_lb == (-1.0, -2.0) and s.u_ub == (0.5,)
    b = s.bounds(2)
    np.testing.assert_array_equal(b["v_lb"], [-1.0, -2.0])
    np.testing.assert_array_equal(b["u_ub"], [0.5, 0.5])
    np.testing.assert_array_equal(b["v_ub"], [1.0, 1.0])  # default +v_max
    assert SamplingSettings(resolution=[3, 4, 5]).resolution == (3, 4, 5)
    with pytest.raises(ProblemError, match="CheckSettings.v_lb"):
        s.bounds(3)
    with pytest.raises(ProblemError, match="not both"):
        SamplingSettings(resolution=4, samples=16)
    with pytest.raises(ProblemError, match="VerifySettings"):
        verify_icbf(None, None, None, ([0.0], [1.0]), ([0.0], [1.0]), settings={})  # type: ignore[arg-type]


def test_make_sampler_follows_the_sampling_settings():
    box = ProductBox(([0.0, 0.0], [1.0, 1.0]), ([-1.0], [1.0]))
    g = make_sampler(box, SamplingSettings(), seed=0)
    r = int(np.floor(DEFAULT_GRID_POINTS ** (1 / 3)))
    assert isinstance(g, GridSampler) and g.resolution == (r, r, r)
    assert isinstance(make_sampler(box, SamplingSettings(samples=64), 1), SobolSampler)
    u = make_sampler(box, SamplingSettings(samples=10, method="uniform"), 1)
    assert isinstance(u, UniformSampler) and len(u) == 10
    assert make_sampler(box, SamplingSettings(resolution=(2, 3, 4)), 0).resolution == (2, 3, 4)


# ------------------------------------------------------------------------------ reports


def test_report_files_are_written_with_mode_0644(tmp_path):
    def h(x, u):
        return 1.0 - (x * x).sum(-1) - (u * u).sum(-1)

    report = verify_icbf(
        h,
        lambda x, u: u.clone(),
        lambda x, u: -u,
        ([-1.0], [1.0]),
        ([-1.0], [1.0]),
        settings=_quiet(CheckSettings(), 8),
        command=["test"],
    )
    old = os.umask(0o077)  # a restrictive umask must not leak into the files' mode
    try:
        paths = report.write(tmp_path / "out")
    finally:
        os.umask(old)
    for key in ("json", "html", "npz"):
        assert stat.S_IMODE(os.stat(paths[key]).st_mode) == 0o644, key


def test_axis_labels_reach_the_report_and_must_name_every_coordinate(tmp_path):
    import safefilter as sf
    from safefilter.systems import axis_labels

    def h(x, u):
        return 1.0 - (x * x).sum(-1) - (u * u).sum(-1)

    labels = ("position x (m)", "speed u (m/s)")
    settings = dataclasses.replace(
        _quiet(CheckSettings(), 8), report=ReportSettings(qp_crosscheck=0, axis_labels=labels)
    )
    args = (h, lambda x, u: u.clone(), lambda x, u: -u, ([-1.0], [1.0]), ([-1.0], [1.0]))
    report = verify_icbf(*args, settings=settings, command=["test"])
    assert report.to_json()["settings"]["axis_labels"] == list(labels)
    assert report.figures()  # the figures are drawn with them
    short = dataclasses.replace(settings, report=ReportSettings(axis_labels=labels[:1]))
    with pytest.raises(ProblemError, match="axis_labels must name the 1 \\+ 1 coordinates"):
        verify_icbf(*args, settings=short, command=["test"])
    # every built-in system names each of its coordinates, with a unit in parentheses
    systems = [sf.Vehicle(), sf.AdaptiveCruiseControl(), sf.systems.Quadrotor()]
    systems += [sf.systems.QuadrotorPendulum(), sf.systems.DoubleIntegrator(dim=3)]
    for system in systems:
        names = axis_labels(system)
        assert len(names) == system.state_dim + system.input_dim, system.name
        assert len(set(names)) == len(names) and all("(" in t and t.endswith(")") for t in names)
    assert axis_labels(object.__new__(type("Bare", (), {"state_dim": 2, "input_dim": 1}))) == (
        "x0",
        "x1",
        "u0",
    )


# -------------------------------------------------------- a user's own plain torch barrier


class DiscBarrier(torch.nn.Module):
    """h(x, u) = r² − ‖x − c‖² − a‖u‖²: a disc of radius r about c, shrunk by the input."""

    def __init__(self, radius: float, centre: tuple[float, float], a: float) -> None:
        super().__init__()
        self.radius = torch.nn.Parameter(torch.tensor(radius, dtype=torch.float64))
        self.register_buffer("centre", torch.tensor(centre, dtype=torch.float64))
        self.a = float(a)

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        d = x - self.get_buffer("centre")
        return self.radius**2 - (d * d).sum(-1) - self.a * (u * u).sum(-1)


@pytest.mark.parametrize("eval_batch", [2048, 7])
def test_user_torch_module_violation_fraction_matches_a_numpy_loop(eval_batch):
    # 3,969 points in chunks of 1,000, evaluated whole or in parts of 7 (and a shorter last one).
    # ẋ = u, u̇ = −k u + v. With d = x − c: ∂h/∂x = −2d, ∂h/∂u = −2a u, so
    # p = −2a u and q = −(∂h/∂x·F + ∂h/∂u·φ + γh) = 2 d·u − 2ak‖u‖² − γh.
    r, c, a, k, gamma, v_max = 1.3, (0.1, -0.2), 0.5, 1.0, 1.0, 0.5
    lo, hi = np.array([-1.5, -1.5, -1.0, -1.0]), np.array([1.5, 1.5, 1.0, 1.0])
    res = (9, 9, 7, 7)
    report = verify_icbf(
        DiscBarrier(r, c, a),
        lambda x, u: u.clone(),
        lambda x, u: -k * u,
        (lo[:2], hi[:2]),
        (lo[2:], hi[2:]),
        settings=_quiet(CheckSettings(gamma=gamma, v_max=v_max), res, eval_batch),
    )
    # Independent count: cell centres, h, p, q in closed form, one point at a time.
    axes = [lo[j] + (np.arange(res[j]) + 0.5) * (hi[j] - lo[j]) / res[j] for j in range(4)]
    in_S = bounded_bad = icbf_bad = 0
    max_vstar, margins, hs = 0.0, [], []
    for z in itertools.product(*axes):
        x, u = np.array(z[:2]), np.array(z[2:])
        d = x - np.array(c)
        h = r**2 - d @ d - a * (u @ u)
        q = 2.0 * d @ u - 2.0 * a * k * (u @ u) - gamma * h
        p_norm = 2.0 * a * np.sqrt(u @ u)
        hs.append(abs(h))
        if h < 0:
            continue
        in_S += 1
        margins.append(abs(v_max * p_norm - q))
        bounded_bad += int(q > v_max * p_norm)
        icbf_bad += int(p_norm <= 1e-6 and q > 0)
        if q > 0:
            max_vstar = max(max_vstar, q / p_norm)
    # No point sits on a boundary where rounding could flip the answer.
    assert min(margins) > 1e-9 and min(hs) > 1e-9
    n = int(np.prod(res))
    assert report.points_checked == n
    assert report.points_in_S == in_S == report.applicable["bounded_icbf_condition"]
    assert 0 < bounded_bad < in_S
    assert report.violations["bounded_icbf_condition"] == bounded_bad
    assert report.rates["bounded_icbf_condition"] == pytest.approx(bounded_bad / in_S, rel=1e-12)
    assert report.violations["icbf_condition"] == icbf_bad
    assert report.max_correction == pytest.approx(max_vstar, rel=1e-9)
    # Not a layered network: no weight-norm bound, so no cell is proved.
    assert not report.lipschitz["h/weight-norm"].finite
    assert report.certificates["bounded_icbf_margin"].certified == 0


# ------------------------------------------------------------ safefilter.torch_models


def test_soft_min_torch_is_the_logsumexp_soft_min_below_every_row():
    rows = torch.as_tensor(np.random.default_rng(0).normal(size=(50, 4)))
    beta = 15.0
    value = soft_min_torch(rows, beta)
    assert torch.equal(value, -torch.logsumexp(-beta * rows, dim=-1) / beta)
    assert torch.equal(soft_min_torch(rows.T, beta, dim=0), value)
    low = rows.min(-1).values
    # Below every row (up to rounding of β·h/β) and within log(M)/β of the smallest.
    assert bool((value <= low + 1e-12).all()) and bool((value >= low - np.log(4) / beta).all())


def test_torch_tracking_law_equals_the_jacobian_formula():
    torch.manual_seed(0)
    policy = VehicleGoToGoalTorch()
    dynamics = VehicleDynamicsTorch(0.1)
    law = TorchTrackingLaw(policy, dynamics, gain=7.0)
    x = torch.rand(6, 3, dtype=torch.float64) * 2 - 1
    u = torch.rand(6, 2, dtype=torch.float64) - 0.5
    phi = law(x, u)
    for i in range(6):
        jac = torch.autograd.functional.jacobian(lambda z: policy(z[None])[0], x[i])
        f = dynamics(x[i : i + 1], u[i : i + 1])[0]
        expected = jac @ f - 7.0 * (u[i] - policy(x[i : i + 1])[0])
        torch.testing.assert_close(phi[i], expected, rtol=1e-12, atol=1e-12)
