"""``certify_icbf``: certified cells hold no violation (dense samples), falsified cells hold a
real one, and an analytic barrier's certificate agrees with its closed-form analysis."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from helpers import mlp  # noqa: E402

from safefilter.torch_models import icbf_pq_torch  # noqa: E402
from solvers.exceptions import ProblemError  # noqa: E402
from verification import Certificate, CertifySettings, certify_icbf  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")

K_GAIN, GAMMA = 2.0, 1.0
BOX = ([-1.5], [1.5])


def disc_h(x, u):
    """h = 1 − x² − u² (h ≥ 0 safe) for ẋ = u, u̇ = −K u + v."""
    return 1 - x[:, 0] ** 2 - u[:, 0] ** 2


def integrator(x, u):
    return u * 1.0


def damping(x, u):
    return -K_GAIN * u


def disc_margin(x: np.ndarray, u: np.ndarray, v_max: float) -> np.ndarray:
    """Closed form: p = −2u, q = 2xu − 2K u² − γ(1 − x² − u²); margin v_max|p| − q."""
    q = 2 * x * u - 2 * K_GAIN * u**2 - GAMMA * (1 - x**2 - u**2)
    return v_max * np.abs(2 * u) - q


def _settings(**kw) -> CertifySettings:
    return CertifySettings(**({"initial_cells": 256, "max_splits": 14, "progress": False} | kw))


def _disc(**kwargs) -> Certificate:
    """The disc barrier's certificate over BOX × BOX (γ = GAMMA unless given)."""
    options = {"gamma": GAMMA, "budget_s": 60, "settings": _settings()} | kwargs
    return certify_icbf(disc_h, integrator, damping, BOX, BOX, **options)


def _dense(cert: Certificate, status: str, count: int, seed: int) -> np.ndarray:
    cells = cert.cells[cert.status == status]
    rng = np.random.default_rng(seed)
    k = rng.integers(0, len(cells), count)
    r = rng.random((count, cells.shape[-1]))
    return cells[k, 0] + r * (cells[k, 1] - cells[k, 0])


def test_analytic_disc_barrier_is_certified_where_its_closed_form_holds() -> None:
    """With v_max = 1 the condition holds on all of S: 2xu − 2Ku² − γh ≤ 2|u|(|x| − K|u|)
    ≤ 2|u| on S. The certificate finds no counterexample and leaves only the cells at
    the two tangency points (x, u) = (±1, 0), where the margin is 0, undecided."""
    cert = _disc(
        gamma=GAMMA,
        v_max=1.0,
        budget_s=60,
        settings=_settings(),
    )
    assert cert.falsified_fraction == 0.0 and len(cert.counterexamples) == 0
    assert cert.certified_fraction > 0.995
    und = cert.cells[cert.status == "undecided"]
    centres = (und[:, 0] + und[:, 1]) / 2
    assert np.all(np.min(np.abs(np.abs(centres[:, 0]) - 1), axis=0) < 0.1)
    assert np.all(np.abs(centres[:, 1]) < 0.1)
    # outside cells: h < 0 on the whole cell, checked at their corners' nearest point to 0
    out = cert.cells[cert.status == "outside"]
    nearest = np.clip(0.0, out[:, 0], out[:, 1])
    assert np.all(1 - (nearest**2).sum(-1) < 0)


def test_planted_violation_certified_cells_hold_none_of_a_million_dense_samples() -> None:
    """v_max = 0.2 plants violations (the closed form is negative near u ≈ ±0.3, x ≈ 1):
    10⁶ points drawn inside the certified cells all satisfy the closed form where h ≥ 0,
    and every counterexample violates it."""
    v_max = 0.2
    cert = _disc(
        gamma=GAMMA,
        v_max=v_max,
        budget_s=60,
        settings=_settings(),
    )
    assert len(cert.counterexamples) > 0 and cert.falsified_fraction > 0
    z = _dense(cert, "certified", 1_000_000, seed=0)
    h = 1 - z[:, 0] ** 2 - z[:, 1] ** 2
    margin = disc_margin(z[:, 0], z[:, 1], v_max)
    assert int(((h >= 0) & (margin < 0)).sum()) == 0
    c = cert.counterexamples
    assert np.all(1 - c[:, 0] ** 2 - c[:, 1] ** 2 >= 0)
    assert np.all(disc_margin(c[:, 0], c[:, 1], v_max) < 0)
    total = cert.certified_fraction + cert.falsified_fraction + cert.undecided_fraction
    assert total == pytest.approx(1.0, abs=1e-12)
    assert cert.volume.sum() == pytest.approx(1.0, abs=1e-12)


def test_relu_network_barrier_certified_cells_are_sound() -> None:
    """A random ReLU network h(x, u) with an analytic F and law: no point of 10⁶ dense samples
    in the certified cells violates the bounded condition where h ≥ 0 (computed by autograd,
    the filter's own path)."""
    net = mlp([3, 24, 24, 1], torch.nn.ReLU, seed=3)

    def h(x, u):
        return 0.5 - net(torch.cat([x, u], -1))[:, 0].abs()

    def F(x, u):
        return torch.stack([x[:, 1], u[:, 0] - 0.5 * x[:, 1]], -1)

    v_max = 0.5
    cert = certify_icbf(
        h,
        F,
        damping,
        ([-1, -1], [1, 1]),
        ([-1], [1]),
        gamma=2.0,
        v_max=v_max,
        budget_s=60,
        settings=_settings(initial_cells=512, max_splits=12, max_cells=40_000),
    )
    assert cert.certified_fraction > 0.2
    z = torch.as_tensor(_dense(cert, "certified", 1_000_000, seed=1))
    worst = 0
    for part in torch.split(z, 200_000):
        hv, p, q = icbf_pq_torch(h, F, damping, part[:, :2], part[:, 2:], 2.0)
        worst += int(((hv >= 0) & (v_max * p.norm(dim=-1) - q < 0)).sum())
    assert worst == 0


def test_model_error_shrinks_the_certified_set_and_is_stated() -> None:
    kw = dict(gamma=GAMMA, v_max=1.0, budget_s=60, settings=_settings(max_splits=10))
    exact = _disc(**kw)
    robust = _disc(model_error=0.5, model_error_source="a test", **kw)
    assert robust.certified_fraction < exact.certified_fraction
    # a robust counterexample violates the condition for some dynamics within 0.5 of F
    c = robust.counterexamples
    if len(c):
        slack = 0.5 * np.abs(2 * c[:, 0])  # ε‖∂h/∂x‖
        assert np.all(disc_margin(c[:, 0], c[:, 1], 1.0) - slack < 0)
    assert "within 0.5 of F" in robust.statement and "a test" in " ".join(robust.assumptions)


def test_write_gives_json_with_every_cell_and_an_html_report(tmp_path) -> None:
    cert = _disc(
        v_max=0.2,
        budget_s=30,
        settings=_settings(max_splits=6, names=("x (m)", "u (m/s)")),
    )
    paths = cert.write(tmp_path)
    data = json.loads(paths["json"].read_text())
    assert len(data["cells"]) == len(cert.cells)
    assert (
        data["verdict"] == cert.verdict() and data["statuses"][data["cells"][0][0]] in cert.status
    )
    assert data["fractions"]["certified"] == pytest.approx(cert.certified_fraction)
    assert data["search"] == {
        "order": "gap",
        "cells_per_round": 256,
        "initial_cells": 256,
        "back_substitution": 16,
        "falsify_points": 1,
        "split": "widest",
    }
    text = paths["html"].read_text()
    assert cert.verdict() in text.replace("&#x27;", "'") and "x (m)" in text
    assert np.load(paths["counterexamples"])["points"].shape == cert.counterexamples.shape


def test_budget_leaves_the_rest_undecided() -> None:
    cert = _disc(
        v_max=1.0,
        budget_s=60,
        settings=_settings(initial_cells=64, batch=16, max_cells=32),
    )
    assert cert.out_of_budget and cert.cells_bounded == 32
    assert cert.volume.sum() == pytest.approx(1.0, abs=1e-12)
    assert cert.undecided_fraction > 0


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"x_box": ([1.0], [0.0])}, "x_box"),
        ({"u_box": ([0.0, 1.0], [1.0])}, "u_box"),
        ({"v_max": -1.0}, "v_max"),
        ({"model_error": float("nan")}, "model_error"),
        ({"budget_s": 0.0}, "budget_s"),
    ],
)
def test_bad_arguments_are_named(kwargs, match) -> None:
    args = {"x_box": BOX, "u_box": BOX} | kwargs
    x_box, u_box = args.pop("x_box"), args.pop("u_box")
    with pytest.raises(ProblemError, match=match):
        certify_icbf(disc_h, integrator, damping, x_box, u_box, settings=_settings(), **args)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"order": "depth"}, "order"),
        ({"back_substitution": -1}, "back_substitution"),
        ({"split": "longest"}, "split"),
    ],
)
def test_bad_settings_are_named(kwargs, match) -> None:
    with pytest.raises(ProblemError, match=match):
        CertifySettings(**kwargs)


def test_status_at_finds_the_cell_of_each_point() -> None:
    cert = _disc(
        v_max=1.0,
        budget_s=30,
        settings=_settings(max_splits=6),
    )
    x = np.array([[0.0], [1.45], [3.0]])
    u = np.array([[0.0], [1.45], [0.0]])
    got = cert.status_at(x, u)
    assert got[0] == "certified" and got[1] == "outside" and got[2] == "outside-domain"


def test_cells_and_statuses_are_the_same_on_local_workers() -> None:
    """Each cell's fate depends on the cell alone (its falsification points are a hash of its
    corners), so two worker processes give the serial certificate when no budget binds."""
    from solvers.executors import ExecutorOptions

    kw = dict(gamma=GAMMA, v_max=0.2, budget_s=120, settings=_settings(max_splits=8, batch=64))
    serial = _disc(**kw)
    local = _disc(
        executor=ExecutorOptions(kind="local", workers=2),
        **kw,
    )
    assert not serial.out_of_budget and not local.out_of_budget

    def key(c: Certificate) -> list:
        return sorted(zip(map(tuple, c.cells.reshape(len(c.cells), -1).tolist()), c.status))

    assert key(serial) == key(local)
    a = serial.counterexamples[np.lexsort(serial.counterexamples.T)]
    b = local.counterexamples[np.lexsort(local.counterexamples.T)]
    np.testing.assert_array_equal(a, b)


def test_smear_split_cuts_across_the_direction_h_changes_along() -> None:
    """h = 1 − 4x² − 0.01u² on cells wider in u: ``"smear"`` halves x (|∂h/∂x|·w_x =
    8|x|·w_x dominates), ``"widest"`` halves u; a cell where h is flat falls back to the
    widest side."""
    from verification.bounds import bound_icbf
    from verification.branch_and_bound import CellRule, split_dimension

    def h(x, u):
        return 1 - 4 * x[:, 0] ** 2 - 0.01 * u[:, 0] ** 2

    def flat(x, u):
        return torch.clamp(h(x, u), max=0.5)

    centres = torch.tensor([[0.3, 0.0], [-0.5, 0.2], [0.0, 0.0]], dtype=torch.float64)
    half = torch.tensor([0.05, 0.4], dtype=torch.float64)
    boxes = torch.stack([centres - half, centres + half], 1)
    b = bound_icbf(h, integrator, damping, boxes, 1)
    rule = dict(n=1, gamma=1.0, v_max=1.0, model_error=0.0, falsify_points=0)
    smear = split_dimension(boxes, b, CellRule(**rule, split="smear", span=(1.0, 1.0)))
    widest = split_dimension(boxes, b, CellRule(**rule, split="widest", span=(1.0, 1.0)))
    assert smear[:2].tolist() == [0, 0] and widest.tolist() == [1, 1, 1]
    # relative to a domain 100x wider in u, u is the narrow side
    assert split_dimension(boxes, b, CellRule(**rule, span=(1.0, 100.0))).tolist() == [0, 0, 0]
    top = torch.tensor([[[-0.01, -0.3], [0.01, 0.3]]], dtype=torch.float64)
    bf = bound_icbf(flat, integrator, damping, top, 1)
    assert float(bf.p[1][0, 0]) == 0 and float(bf.dh_dx[1][0, 0]) == 0
    smear_rule = CellRule(**rule, split="smear", span=(1.0, 1.0))
    assert split_dimension(top, bf, smear_rule).tolist() == [1]


def test_gap_and_volume_orders_end_at_the_same_cells() -> None:
    """The order only decides which cells a budget reaches: with the budget deciding
    everything, closest-to-a-proof first and largest first give one certificate."""
    kw = dict(gamma=GAMMA, v_max=0.2, budget_s=120)
    gap = _disc(settings=_settings(max_splits=8, batch=32, order="gap"), **kw)
    vol = _disc(settings=_settings(max_splits=8, batch=32, order="volume"), **kw)
    assert not gap.out_of_budget and not vol.out_of_budget

    def key(c: Certificate) -> list:
        return sorted(zip(map(tuple, c.cells.reshape(len(c.cells), -1).tolist()), c.status))

    assert key(gap) == key(vol)


def test_gap_order_goes_deep_where_the_volume_order_stays_level() -> None:
    """On the disc with v_max = 0.2 and the same small cell budget, the gap order (the cells
    closest to a proof first) reaches cells 2⁵ times smaller than any the volume order
    (the largest first) reaches, which leaves its undecided cells within one halving of
    each other, while the gap order leaves some 2⁵ times larger than its smallest."""
    kw = dict(gamma=GAMMA, v_max=0.2, budget_s=120)
    gap = _disc(settings=_settings(initial_cells=16, batch=8, max_cells=120, order="gap"), **kw)
    vol = _disc(settings=_settings(initial_cells=16, batch=8, max_cells=120, order="volume"), **kw)
    assert gap.out_of_budget and vol.out_of_budget
    assert gap.volume.min() * 2**5 <= vol.volume.min()
    open_vol = vol.volume[vol.status == "undecided"]
    open_gap = gap.volume[gap.status == "undecided"]
    assert open_vol.max() <= 2 * open_vol.min() * (1 + 1e-12)
    assert open_gap.max() >= 2**5 * open_gap.min()


def test_certified_region_agrees_with_status_at_and_survives_the_json(
    tmp_path, monkeypatch
) -> None:
    import verification.certificate as certificate_module
    from safefilter import CertifiedRegion

    cert = _disc()
    region = cert.certified_region()
    assert len(region) == int((cert.status == "certified").sum()) > 0
    rng = np.random.default_rng(5)
    z = rng.uniform(-1.5, 1.5, (400, 2))
    want = cert.status_at(z[:, :1], z[:, 1:]) == "certified"
    got = np.array([region.contains(a[:1], a[1:]) for a in z])
    np.testing.assert_array_equal(got, want)
    inline = CertifiedRegion.read(cert.write(tmp_path / "inline")["json"])
    monkeypatch.setattr(certificate_module, "JSON_CELL_LIMIT", 1)  # cells in cells.npz
    paths = cert.write(tmp_path / "npz")
    assert "cells" in paths
    for read in (inline, CertifiedRegion.read(paths["json"])):
        np.testing.assert_array_equal(read.lo, region.lo)
        np.testing.assert_array_equal(read.hi, region.hi)
    with pytest.raises(ProblemError, match="not a certificate.json"):
        CertifiedRegion.read(tmp_path / "inline" / "report.html")


def test_the_filter_reports_whether_its_point_is_certified() -> None:
    import safefilter as sf

    cert = _disc()
    filt = sf.ICBFFilter(
        lambda x, u: np.asarray(u, float) * 1.0,
        sf.FunctionBarrier(lambda x, u: 1 - x[0] ** 2 - u[0] ** 2),
        lambda x, u, f=None: -K_GAIN * np.asarray(u, float),
        dt=0.05, gamma=GAMMA, mode="closed_form", certified_region=cert.certified_region(),
    )  # fmt: skip
    rng = np.random.default_rng(2)
    seen = set()
    for x, u in rng.uniform(-1.5, 1.5, (200, 2, 1)):
        _, result = filt.step(x, u)
        in_cell = cert.status_at(x[None], u[None])[0] == "certified"
        in_S = 1 - x[0] ** 2 - u[0] ** 2 >= 0
        assert result.certified == (in_cell and in_S)
        seen.add((bool(in_cell), bool(in_S)))
    # a certified cell across ∂S: its points outside S are not reported certified
    assert (True, False) in seen and (True, True) in seen
    plain = sf.ICBFFilter(
        lambda x, u: np.asarray(u, float) * 1.0,
        sf.FunctionBarrier(lambda x, u: 1 - x[0] ** 2 - u[0] ** 2),
        lambda x, u, f=None: -K_GAIN * np.asarray(u, float), dt=0.05, mode="closed_form",
    )  # fmt: skip
    assert plain.step(np.array([0.1]), np.array([0.1]))[1].certified is None
    with pytest.raises(ProblemError, match="certified_region must be"):
        sf.ICBFFilter(
            lambda x, u: u, sf.FunctionBarrier(lambda x, u: 1 - x[0] ** 2), dt=0.1,
            certified_region=cert,
        )  # fmt: skip
