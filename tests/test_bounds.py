"""Sound bounds of torch code over boxes (verification.bounds): every enclosure is checked
against dense samples of the function and its autograd Jacobian inside the boxes."""

from __future__ import annotations

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from helpers import mlp, randomize_normalization  # noqa: E402

from learning.networks import (  # noqa: E402
    BarrierNet,
    DynamicsNet,
    PolicyNet,
    priority_saturation,
    soft_knee_saturation,
)
from learning.phi import LearnedPhi  # noqa: E402
from verification.bounds import (  # noqa: E402
    Jet,
    UnsupportedOperation,
    bound_icbf,
    float64_copy,
    rules,  # noqa: E402
)
from verification.bounds import intervals as iv  # noqa: E402
from verification.bounds.jet import RULES  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _boxes(d: int, n_boxes: int, width: float, seed: int, scale: float = 1.0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    c = (torch.rand(n_boxes, d, generator=g, dtype=torch.float64) * 2 - 1) * scale
    w = width * (0.2 + torch.rand(n_boxes, d, generator=g, dtype=torch.float64))
    return torch.stack([c - w / 2, c + w / 2], 1)


def _samples(boxes: torch.Tensor, k: int, seed: int) -> torch.Tensor:
    """k points per box, corners included (N, k, d)."""
    g = torch.Generator().manual_seed(seed)
    n, _, d = boxes.shape
    r = torch.rand(n, k, d, generator=g, dtype=torch.float64)
    r[:, 0] = 0.0
    r[:, 1] = 1.0
    lo, hi = boxes[:, 0][:, None], boxes[:, 1][:, None]
    # lo + 1·(hi − lo) may round past hi: keep every sample inside its box
    return torch.minimum(torch.maximum(lo + r * (hi - lo), lo), hi)


def _value_and_jacobian(fn, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """fn (rows -> rows) and its Jacobian at each point by autograd, z (K, d)."""
    z = z.detach().clone().requires_grad_(True)
    y = fn(z)
    if y.dim() == 1:
        y = y[:, None]
    jac = torch.stack(
        [torch.autograd.grad(y[:, i].sum(), z, retain_graph=True)[0] for i in range(y.shape[1])],
        1,
    )
    return y.detach(), jac


def _bounded(fn, boxes: torch.Tensor) -> Jet:
    d = boxes.shape[-1]
    z = Jet.variables(boxes[:, 0], boxes[:, 1], 0, d)
    y = fn(z)
    if y.lo.dim() == 1:
        y = y.unsqueeze(-1)
    return y


def _violations(fn, boxes: torch.Tensor, k: int = 64, seed: int = 1) -> tuple[int, int]:
    """(value, Jacobian) samples outside their enclosures."""
    y = _bounded(fn, boxes)
    pts = _samples(boxes, k, seed)
    n, _, d = pts.shape
    val, jac = _value_and_jacobian(fn, pts.reshape(-1, d))
    val = val.reshape(n, k, -1)
    jac = jac.reshape(n, k, *jac.shape[1:])
    bad_v = (val < y.lo[:, None]) | (val > y.hi[:, None])
    bad_j = (jac < y.jlo[:, None]) | (jac > y.jhi[:, None])
    return int(bad_v.sum()), int(bad_j.sum())


def _functions():
    torch.manual_seed(0)
    relu_net = mlp([3, 32, 32, 1], torch.nn.ReLU, seed=1)
    tanh_net = mlp([3, 24, 24, 2], torch.nn.Tanh, seed=2)
    soft_net = mlp([3, 16, 1], torch.nn.Softplus, seed=3)
    barrier = randomize_normalization(
        BarrierNet(2, 1, hidden=(16, 16), activation="relu", angle_indices=(1,)).double(), 4
    )
    dynamics = randomize_normalization(
        DynamicsNet(2, 1, hidden=(16, 16), activation="tanh", angle_indices=(1,)).double(), 5
    )
    policy = randomize_normalization(
        PolicyNet(3, 2, hidden=(16,), saturation=0.45, saturation_priority=(1,)).double(), 6
    )
    return {
        "relu mlp": relu_net,
        "tanh mlp": tanh_net,
        "softplus mlp": soft_net,
        "barrier net (cos/sin features)": lambda z: barrier(z[:, :2], z[:, 2:]),
        "dynamics net": lambda z: dynamics(z[:, :2], z[:, 2:]),
        "policy net, priority saturation": policy,
        "soft-knee saturation": lambda z: soft_knee_saturation(3 * z[:, :2], 0.5),
        "priority saturation": lambda z: priority_saturation(3 * z, 0.5, (0,), 0.8),
        "analytic vehicle": lambda z: torch.stack(
            [z[:, 2] * torch.cos(z[:, 0]), z[:, 2] * torch.sin(z[:, 0]), torch.tan(z[:, 1])], -1
        ),
        "products, quotients, sqrt": lambda z: torch.stack(
            [z[:, 0] * z[:, 1] / (2 + z[:, 2]), torch.sqrt(z[:, 0] ** 2 + 1.0), torch.exp(z[:, 1])],
            -1,
        ),
        "soft-min of rows": lambda z: (
            -torch.logsumexp(-5 * torch.stack([z[:, 0], z[:, 1] - z[:, 2]], -1), -1) / 5
        ),
        "hard min, clamp, abs": lambda z: torch.stack(
            [torch.minimum(z[:, 0], z[:, 1]), z[:, 2].clamp(min=0.1), z[:, 0].abs()], -1
        ),
    }


FUNCTIONS = _functions()


@pytest.mark.parametrize("name", list(FUNCTIONS))
@pytest.mark.parametrize("width", [0.05, 0.5])
def test_value_and_jacobian_enclosures_hold_at_dense_samples(name: str, width: float) -> None:
    fn = FUNCTIONS[name]
    boxes = _boxes(3, 64, width, seed=7)
    assert _violations(fn, boxes) == (0, 0)


def test_enclosures_shrink_with_the_box() -> None:
    """First-order bounds: a box 10× smaller gives an h enclosure about 10× narrower."""
    fn = FUNCTIONS["relu mlp"]
    wide = _bounded(fn, _boxes(3, 32, 0.1, seed=3)).width().median()
    narrow = _bounded(fn, _boxes(3, 32, 0.01, seed=3)).width().median()
    assert narrow < wide / 5


def test_relu_derivative_on_a_box_holding_the_kink_is_zero_to_one() -> None:
    boxes = torch.tensor([[[-1.0], [2.0]], [[0.5], [1.0]], [[-2.0], [-1.0]]], dtype=torch.float64)
    y = _bounded(torch.nn.ReLU(), boxes)
    assert y.jlo[:, 0, 0].tolist() == [0.0, 1.0, 0.0]
    assert y.jhi[:, 0, 0].tolist() == [1.0, 1.0, 0.0]
    assert y.lo[:, 0].tolist() == [0.0, 0.5, 0.0] and y.hi[:, 0].tolist() == [2.0, 1.0, 0.0]


def test_a_rule_tightened_past_soundness_is_caught(monkeypatch) -> None:
    """The sample check has teeth: a ReLU rule that drops the [0, 1] derivative at the kink
    (slope 1 wherever the box reaches above 0) is found out."""

    def unsound_relu(x, inplace=False):
        lo, hi = x.lo.clamp(min=0), x.hi.clamp(min=0)
        if x.jlo is None:
            return Jet(lo, hi)
        on = (x.hi > 0)[..., None]
        zero = torch.zeros_like(x.jlo)
        return Jet(lo, hi, torch.where(on, x.jlo, zero), torch.where(on, x.jhi, zero))

    fn = FUNCTIONS["relu mlp"]
    boxes = _boxes(3, 64, 0.5, seed=7)
    assert _violations(fn, boxes) == (0, 0)
    monkeypatch.setitem(RULES, torch.nn.functional.relu, unsound_relu)
    assert _violations(fn, boxes)[1] > 0


def test_tanh_ratio_slope_minimum_lies_where_the_rule_assumes() -> None:
    s = torch.linspace(0.0, 20.0, 400_001, dtype=torch.float64)
    slope = rules._tanh_ratio_slope(s)
    k = int(torch.argmin(slope))
    assert 0.5 <= float(s[k]) <= 1.5
    assert float(slope.min()) >= rules._TANH_RATIO_SLOPE_MIN
    assert float(slope.max()) <= 0.0


def test_rounding_is_outward_and_zero_times_infinity_is_everything() -> None:
    a = torch.tensor([1.0, -3.0, 0.0], dtype=torch.float64)
    lo, hi = iv.widen(a, a)
    assert bool((lo < a).all() and (hi > a).all())
    lo, hi = iv.imul(
        torch.tensor([0.0]), torch.tensor([0.0]), torch.tensor([-math.inf]), torch.tensor([1.0])
    )
    assert lo.item() == -math.inf and hi.item() == math.inf


def test_degenerate_box_encloses_the_float64_evaluation() -> None:
    fn = FUNCTIONS["tanh mlp"]
    z = _samples(_boxes(3, 16, 0.1, seed=2), 3, seed=3)[:, 2]
    y = _bounded(fn, torch.stack([z, z], 1))
    with torch.no_grad():
        v = fn(z)
    assert bool(((y.lo <= v) & (v <= y.hi)).all())
    assert float((y.hi - y.lo).max()) < 1e-12


def test_an_operation_without_a_rule_is_named() -> None:
    boxes = _boxes(2, 4, 0.1, seed=0)
    with pytest.raises(UnsupportedOperation, match="atan2"):
        _bounded(lambda z: torch.atan2(z[:, 0], z[:, 1]), boxes)
    with pytest.raises(UnsupportedOperation, match="Python bool"):
        _bounded(lambda z: z if (z[:, 0] > 0) else -z, boxes)


def test_icbf_bounds_hold_for_a_learned_model_and_law() -> None:
    """h, p, q of a barrier network with dynamics and policy networks and the learned φ
    (with its Jacobian-vector product) stay inside bound_icbf's enclosures."""
    from safefilter.torch_models import icbf_pq_torch

    torch.manual_seed(0)
    n, m = 3, 2
    h = randomize_normalization(BarrierNet(n, m, hidden=(16, 16), angle_indices=(2,)).double(), 1)
    F = randomize_normalization(DynamicsNet(n, m, hidden=(16,), angle_indices=(2,)).double(), 2)
    pi = randomize_normalization(
        PolicyNet(
            n, m, hidden=(16,), angle_indices=(2,), saturation=0.45, saturation_priority=(1,)
        ).double(),
        3,
    )
    phi = LearnedPhi(pi, F, 10.0)
    boxes = _boxes(n + m, 48, 0.05, seed=5)
    b = bound_icbf(float64_copy(h), float64_copy(F), phi, boxes, n, gamma=2.0, model_error=0.0)
    pts = _samples(boxes, 40, seed=6).reshape(-1, n + m)
    hv, p, q = icbf_pq_torch(h, F, phi, pts[:, :n], pts[:, n:], 2.0)
    k = 40
    inside = lambda v, pair: bool(  # noqa: E731
        (
            (v.reshape(48, k, -1) >= pair[0].reshape(48, 1, -1))
            & (v.reshape(48, k, -1) <= pair[1].reshape(48, 1, -1))
        ).all()
    )
    assert inside(hv, b.h) and inside(p, b.p) and inside(q, b.q)
    pn = p.norm(dim=-1).reshape(48, k)
    assert bool((pn >= b.p_norm_min[:, None]).all())


def test_q_on_the_safe_part_of_a_box_leaves_out_gamma_of_negative_h() -> None:
    """CellBounds.q_safe_hi bounds q at the sampled points of each box with h ≥ 0, is
    −∞ on boxes outside S, and on a box across ∂S lies below q's upper end by γ·(0 − min
    h), the part γ(h) < 0 adds outside S (γ = 2, up to rounding)."""
    from safefilter.torch_models import icbf_pq_torch

    torch.manual_seed(0)
    n, m = 3, 2
    h = randomize_normalization(BarrierNet(n, m, hidden=(16, 16), angle_indices=(2,)).double(), 1)
    F = randomize_normalization(DynamicsNet(n, m, hidden=(16,), angle_indices=(2,)).double(), 2)
    phi = lambda x, u: -10.0 * u  # noqa: E731
    boxes = _boxes(n + m, 64, 0.02, seed=5)
    with torch.no_grad():  # half of the boxes centred on points of ∂S
        z = _boxes(n + m, 20_000, 0.0, seed=7)[:, 0]
        near = z[h(z[:, :n], z[:, n:]).abs().argsort()[:32]]
    boxes[:32] += (near - boxes[:32].mean(1))[:, None, :]
    b = bound_icbf(float64_copy(h), float64_copy(F), phi, boxes, n, gamma=2.0)
    k = 40
    pts = _samples(boxes, k, seed=6).reshape(-1, n + m)
    hv, _, q = icbf_pq_torch(h, F, phi, pts[:, :n], pts[:, n:], 2.0)
    in_S = hv.reshape(64, k) >= 0
    assert bool((q.reshape(64, k) <= b.q_safe_hi[:, None])[in_S].all())
    assert bool((b.q_safe_hi <= b.q[1]).all())
    assert bool((b.q_safe_hi[b.h[1] < 0] == -math.inf).all())
    across = (b.h[0] < 0) & (b.h[1] >= 0)
    assert int(across.sum()) >= 3
    drop = (b.q[1] - b.q_safe_hi)[across]
    torch.testing.assert_close(drop, -2.0 * b.h[0][across], rtol=1e-9, atol=1e-12)


def test_a_learned_law_holding_F_is_bounded_from_F_s_own_enclosure() -> None:
    """float64_copies keeps the F that φ holds one module; bound_icbf then bounds φ from
    F's enclosure (LearnedPhi.with_flow) and gets exactly the enclosures of bounding F a
    second time inside φ, and with_flow equals the law at points."""
    from verification.bounds import float64_copies

    torch.manual_seed(1)
    n, m = 3, 2
    h = randomize_normalization(BarrierNet(n, m, hidden=(16, 16), angle_indices=(2,)), 1)
    F = randomize_normalization(DynamicsNet(n, m, hidden=(16,), angle_indices=(2,)), 2)
    pi = randomize_normalization(PolicyNet(n, m, hidden=(16,), angle_indices=(2,)), 3)
    h64, F64, phi64 = float64_copies((h, F, LearnedPhi(pi, F, 10.0)))
    assert phi64.dynamics is F64 and F64 is not F and F64.mlp.net[0].weight.dtype == torch.float64
    boxes = _boxes(n + m, 24, 0.05, seed=2)
    calls: list[int] = []
    F64.register_forward_hook(lambda *_: calls.append(1))
    shared = bound_icbf(h64, F64, phi64, boxes, n, gamma=2.0)
    assert len(calls) == 1
    apart = bound_icbf(h64, F64, lambda x, u: phi64(x, u), boxes, n, gamma=2.0)
    assert len(calls) == 3
    for field in ("F", "phi", "q", "p", "dh_dx"):
        for a, b in zip(getattr(shared, field), getattr(apart, field)):
            assert torch.equal(a, b), field
    pts = _samples(boxes, 4, seed=3).reshape(-1, n + m)
    x, u = pts[:, :n], pts[:, n:]
    assert torch.equal(phi64.with_flow(x, u, F64(x, u)), phi64(x, u))


def test_model_error_raises_the_upper_end_of_q_by_eps_times_the_gradient_norm() -> None:
    h = mlp([3, 8, 1], torch.nn.Tanh, seed=0)
    hx = lambda x, u: h(torch.cat([x, u], -1))[:, 0]  # noqa: E731
    F = lambda x, u: -x  # noqa: E731
    phi = lambda x, u: -u  # noqa: E731
    boxes = _boxes(3, 8, 0.1, seed=1)
    b0 = bound_icbf(hx, F, phi, boxes, 2, 1.0, 0.0)
    b1 = bound_icbf(hx, F, phi, boxes, 2, 1.0, 0.3)
    gap = (b1.q[1] - b0.q[1]).numpy()
    assert np.allclose(gap, 0.3 * b0.dh_dx_norm_max.numpy(), rtol=1e-9, atol=1e-12)


def test_a_float32_cast_inside_the_model_is_bounded_as_a_rounding() -> None:
    """Code that rounds to float32 mid-way is enclosed too: the cast's rounding is a jump the
    mean-value form alone would miss."""
    net = FUNCTIONS["tanh mlp"]

    def rounded(z):
        return net(z.float().double())

    boxes = _boxes(3, 64, 0.05, seed=11)
    assert _violations(rounded, boxes, k=32) == (0, 0)
