"""Affine bounds carried forward and back-substituted (verification.bounds.affine, .backsub):
each affine function is checked against dense samples of the function inside its box, the
back-substituted bounds against the forward ones, and the checks against relaxations
tightened by hand past soundness."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from helpers import mlp  # noqa: E402
from test_bounds import FUNCTIONS, _bounded, _boxes, _samples, _violations  # noqa: E402

from verification.bounds import affine, backsub, rules  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")

DEEP = {
    "deep relu mlp": mlp([3, 48, 48, 48, 48, 1], torch.nn.ReLU, seed=11),
    "deep tanh mlp": mlp([3, 48, 48, 48, 48, 2], torch.nn.Tanh, seed=12),
    "deep softplus mlp": mlp([3, 32, 32, 32, 1], torch.nn.Softplus, seed=13),
    "deep sigmoid mlp": mlp([3, 32, 32, 32, 1], torch.nn.Sigmoid, seed=14),
}


def _affine_violations(fn, boxes: torch.Tensor, k: int = 64) -> int:
    """Samples z of each box where f(z) leaves [alo·(z − c) + blo, ahi·(z − c) + bhi]."""
    y = _bounded(fn, boxes)
    assert y.forms is not None
    pts = _samples(boxes, k, seed=5)
    n, _, d = pts.shape
    with torch.no_grad():
        val = fn(pts.reshape(-1, d))
    val = val.reshape(n, k, -1)
    dz = pts - (boxes[:, 0] + boxes[:, 1])[:, None] / 2  # (N, k, d)
    f = y.forms
    lower = torch.einsum("nkd,nod->nko", dz, f.alo) + f.blo[:, None]
    upper = torch.einsum("nkd,nod->nko", dz, f.ahi) + f.bhi[:, None]
    # the affine functions bound the exact function; 1e-12 of |f| covers evaluating both
    tol = 1e-12 * (1 + val.abs())
    return int(((val < lower - tol) | (val > upper + tol)).sum())


@pytest.mark.parametrize("name", list(FUNCTIONS) + list(DEEP))
@pytest.mark.parametrize("width", [0.05, 0.5, 2.0])
def test_affine_bounds_hold_at_dense_samples(name: str, width: float) -> None:
    fn = {**FUNCTIONS, **DEEP}[name]
    boxes = _boxes(3, 48, width, seed=8)
    assert _affine_violations(fn, boxes) == 0
    assert _violations(fn, boxes) == (0, 0)


@pytest.mark.parametrize("name", list(DEEP))
def test_back_substitution_tightens_deep_networks(name: str) -> None:
    """On wide boxes CROWN's bounds are narrower than the forward affine bounds alone (by
    the median: 16× relu, 44× tanh, 5.5× softplus, 1.9× on the nearly linear sigmoid
    network), and never wider."""
    fn = DEEP[name]
    boxes = _boxes(3, 48, 1.0, seed=9)
    with backsub.depth(0):
        forward = _bounded(fn, boxes)
    crown = _bounded(fn, boxes)
    assert bool((crown.width() <= forward.width() * (1 + 1e-12) + 1e-300).all())
    assert float(crown.width().median()) < float(forward.width().median()) / 1.5


def test_relu_units_below_zero_are_not_back_substituted(monkeypatch) -> None:
    """A deep ReLU network's value, Jacobian and affine bounds are the same (to rounding)
    whether every Linear output is back-substituted or, as by default
    (``relu.settle_where``), only those whose interval reaches 0, which are fewer; and an
    output read before its layer is used again is settled in full."""
    fn = DEEP["deep relu mlp"]
    boxes = _boxes(3, 48, 1.0, seed=9)
    rows: list[int] = []
    real = backsub.back_substitute

    def counting(weight, bias, x, depth=backsub.MAX_DEPTH, subset=None):
        rows.append(weight.shape[0] * len(x.lo) if subset is None else int(subset.sum()))
        return real(weight, bias, x, depth, subset)

    monkeypatch.setattr(backsub, "back_substitute", counting)
    part = _bounded(fn, boxes)
    n_part = sum(rows)
    rows.clear()
    monkeypatch.delattr(rules.relu, "settle_where")
    full = _bounded(fn, boxes)
    n_full = sum(rows)
    assert 0 < n_part < 0.95 * n_full
    for a, b in (
        (part.lo, full.lo),
        (part.hi, full.hi),
        (part.jlo, full.jlo),
        (part.jhi, full.jhi),
    ):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-15)
    assert part.pending is None and full.pending is None
    with backsub.depth(0):
        forward = _bounded(fn, boxes)
    assert float(forward.width().median()) > 1.5 * float(part.width().median())


def test_depth_is_checked() -> None:
    with pytest.raises(Exception, match="back_substitution"), backsub.depth(-1):
        pass


@pytest.mark.parametrize("fn_name", ["tanh", "sigmoid", "softplus"])
def test_chord_relaxation_holds_and_is_the_tightest_for_its_slope(fn_name: str) -> None:
    """s y + t⁻ ≤ σ(y) ≤ s y + t⁺ on every interval, and t⁺ − t⁻ equals the sampled range of
    σ − s y (the extremes are where the rule looks: the ends and where σ′ = s)."""
    monotone = {
        "tanh": rules.TANH,
        "sigmoid": rules.SIGMOID,
        "softplus": rules._softplus_monotone(2.0, 20.0),
    }[fn_name]
    g = torch.Generator().manual_seed(3)
    c = torch.randn(400, generator=g, dtype=torch.float64) * 3
    w = torch.rand(400, generator=g, dtype=torch.float64) ** 3 * 12
    lo, hi = c - w / 2, c + w / 2
    s, t_lo, t_hi = affine.chord_relaxation(monotone, lo, hi)
    y = lo[:, None] + torch.linspace(0, 1, 4001, dtype=torch.float64)[None] * w[:, None]
    g_y = monotone.fn(y) - s[:, None] * y
    assert bool((g_y >= t_lo[:, None]).all() and (g_y <= t_hi[:, None]).all())
    sampled = g_y.amax(1) - g_y.amin(1)
    assert float(((t_hi - t_lo) - sampled).max()) < 1e-6 * float(w.max())


def test_a_relaxation_tightened_past_soundness_is_caught(monkeypatch) -> None:
    """The sample checks have teeth: a ReLU link whose upper side drops the chord's
    intercept −λl (so relu(y) ≤ λy, false just above l) gives violated bounds."""
    fn = DEEP["deep relu mlp"]
    boxes = _boxes(3, 48, 1.0, seed=9)
    assert _violations(fn, boxes) == (0, 0)
    sound = affine.FORM_RULES[rules.relu]

    def unsound(out, x, inplace=False):
        forms = sound(out, x)
        link = out.link
        out.link = backsub.ActivationLink(
            link.slo, link.tlo, link.shi, torch.zeros_like(link.thi), link.parent
        )
        return forms

    monkeypatch.setitem(affine.FORM_RULES, rules.relu, unsound)
    assert _violations(fn, boxes)[0] > 0
