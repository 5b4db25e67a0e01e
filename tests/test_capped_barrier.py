"""The capped barrier h = min(ĥ, c) (``learning.networks.capped_barrier``): the same safe
set, the numpy barrier and the bounds agree with torch, and cells where ĥ ≥ c are
certified from h's value alone."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from helpers import randomize_normalization  # noqa: E402

from learning.checkpoints import load_network, save_network  # noqa: E402
from learning.fast_inference import NumpyBarrier  # noqa: E402
from learning.networks import BarrierNet, build_network, capped_barrier  # noqa: E402
from solvers.exceptions import ProblemError  # noqa: E402
from verification import certify_icbf, point_margin  # noqa: E402
from verification.bounds import bound_icbf, float64_copy  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")

N, M = 3, 2


def _barrier(seed: int = 0) -> BarrierNet:
    """A random barrier, shifted so that h ≥ 0 on about half of [−2, 2]^(n+m)."""
    torch.manual_seed(seed)
    h = randomize_normalization(BarrierNet(N, M, hidden=(16, 16), angle_indices=(2,)), seed)
    with torch.no_grad():
        x, u = _points(4000, seed + 100)
        h.mlp.net[-1].bias.sub_(h(x, u).median() / h.out_scale)
    return h


def _points(count: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    z = 4 * torch.rand(count, N + M, generator=g) - 2
    return z[:, :N], z[:, N:]


def _capped_at_median(count: int, seed: int) -> tuple[Any, Any, float, Any, Any, Any]:
    """``(h, hc, c, x, u, raw)``: a float64 random barrier h, hc = min(h, c) with c the
    median of h over its positive values at ``count`` points (x, u), and raw = h(x, u)."""
    h = float64_copy(_barrier(4))
    x, u = _points(count, seed)
    with torch.no_grad():
        raw = h(x.double(), u.double())
    c = float(raw[raw > 0].quantile(0.5))
    return h, capped_barrier(h, c), c, x, u, raw


def test_the_cap_is_the_minimum_and_keeps_the_sign_and_the_original() -> None:
    h = _barrier()
    x, u = _points(4000, 1)
    with torch.no_grad():
        raw = h(x, u)
        c = float(raw.quantile(0.7))
        assert c > 0
        capped = capped_barrier(h, c)
        hc = capped(x, u)
        assert torch.equal(h(x, u), raw)  # the original is untouched
    assert h.cap is None and capped.cap == c
    assert torch.equal(hc, torch.minimum(raw, torch.tensor(c)))
    assert torch.equal(hc >= 0, raw >= 0)  # S = {h ≥ 0} is the same set
    assert 0.2 < float((raw > c).float().mean()) < 0.4  # both regimes are exercised


@pytest.mark.parametrize("bad", [0.0, -0.1, float("nan"), float("inf"), "x"])
def test_a_bad_cap_is_named(bad) -> None:
    with pytest.raises(ProblemError, match="cap"):
        capped_barrier(_barrier(), bad)
    with pytest.raises(ProblemError, match="cap"):
        BarrierNet(N, M, cap=bad)


def test_the_cap_is_saved_with_the_architecture(tmp_path) -> None:
    h = capped_barrier(_barrier(), 0.05)
    save_network(h, tmp_path / "barrier")
    meta = json.loads((tmp_path / "barrier.json").read_text())
    assert meta["architecture"]["cap"] == 0.05
    back = load_network(tmp_path / "barrier", kind="barrier")
    x, u = _points(500, 2)
    with torch.no_grad():
        assert back.cap == 0.05 and torch.equal(back(x, u), h(x, u))
    # an architecture without the field has no cap
    arch = dict(meta["architecture"])
    del arch["cap"]
    assert build_network(arch).cap is None


def test_numpy_barrier_matches_torch_values_and_gradients_on_both_sides_of_the_cap() -> None:
    h = _barrier().double()
    x, u = _points(300, 3)
    x, u = x.double(), u.double()
    with torch.no_grad():
        c = float(h(x, u).quantile(0.6))
    hc = capped_barrier(h, c)
    fast = NumpyBarrier(hc)
    xr, ur = x.clone().requires_grad_(True), u.clone().requires_grad_(True)
    val = hc(xr, ur)
    gx, gu = torch.autograd.grad(val.sum(), (xr, ur))
    capped = 0
    for i in range(len(x)):
        rows = fast.rows(x[i].numpy(), u[i].numpy())
        np.testing.assert_allclose(rows.h, [float(val[i].detach())], rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(rows.dh_dx[0], gx[i].numpy(), rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(rows.dh_du[0], gu[i].numpy(), rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(fast.values(x[i].numpy(), u[i].numpy()), rows.h, rtol=1e-12)
        capped += bool(np.all(rows.dh_du == 0)) and rows.h[0] == c
    assert 0.25 * len(x) < capped < 0.55 * len(x)


class _Counting(torch.nn.Module):
    """F(x, u) = −x that counts the boxes it is bounded on."""

    def __init__(self) -> None:
        super().__init__()
        self.rows = 0

    def forward(self, x, u):
        if hasattr(x, "lo"):  # a bounded value, not a point evaluation
            self.rows += len(x.lo)
        return -x


def test_bounds_of_cells_at_the_cap_are_exact_and_skip_the_dynamics() -> None:
    """On cells where ĥ ≥ c throughout, p = ∂h/∂x = 0 and q = −γc exactly, with F and φ not
    bounded there; on the other cells the enclosures are those bounded alone."""
    h, hc, c, x, u, raw = _capped_at_median(20000, 5)
    # small cells around the highest points and around points where ĥ ≈ c/2
    top, mid = torch.argsort(raw)[-16:], torch.argsort((raw - c / 2).abs())[:16]
    centres = torch.cat([x, u], 1).double()[torch.cat([top, mid])]
    boxes = torch.stack([centres - 0.005, centres + 0.005], 1)
    F = _Counting()
    phi = lambda x, u: -u  # noqa: E731
    gamma = 2.0
    b = bound_icbf(hc, F, phi, boxes, N, gamma=gamma)
    flat = (b.h[0] == c) & (b.h[1] == c)
    assert 8 <= int(flat.sum()) <= 16  # the top points' cells sit at the cap
    assert F.rows == len(boxes) - int(flat.sum())
    for pair in (b.p, b.dh_dx):
        assert bool((pair[0][flat] == 0).all() and (pair[1][flat] == 0).all())
    assert torch.allclose(b.q[0][flat], torch.tensor(-gamma * c, dtype=torch.float64))
    assert torch.allclose(b.q[1][flat], torch.tensor(-gamma * c, dtype=torch.float64))
    assert bool((b.q[0][flat] <= -gamma * c).all() and (b.q[1][flat] >= -gamma * c).all())
    rest = ~flat
    alone = bound_icbf(hc, _Counting(), phi, boxes[rest], N, gamma=gamma)
    for got, want in ((b.q, alone.q), (b.F, alone.F), (b.phi, alone.phi)):
        assert torch.equal(got[0][rest], want[0]) and torch.equal(got[1][rest], want[1])


def test_a_capped_barrier_certificate_is_sound_and_proves_more() -> None:
    """The certificate of min(ĥ, c) on a random barrier: no point sampled in its certified
    cells violates the condition, and within one cell budget it certifies more of S than
    the uncapped barrier's certificate (whose certified cells stay certified)."""
    h = float64_copy(_barrier(6))
    F = lambda x, u: torch.cat([u, -x[:, 2:3]], 1)  # noqa: E731
    phi = lambda x, u: -u  # noqa: E731
    box = ((-np.ones(N), np.ones(N)), (-np.ones(M), np.ones(M)))
    g = torch.Generator().manual_seed(7)
    z = 2 * torch.rand(20000, N + M, generator=g, dtype=torch.float64) - 1
    with torch.no_grad():
        raw = h(z[:, :N], z[:, N:])
    assert float((raw >= 0).double().mean()) > 0.2
    c = float(raw[raw >= 0].quantile(0.1))
    kw = dict(gamma=1.0, v_max=1.0, budget_s=60.0)
    from verification import CertifySettings

    st = CertifySettings(progress=False, max_cells=3000, initial_cells=256)
    plain = certify_icbf(h, F, phi, *box, settings=st, **kw)
    capped = certify_icbf(capped_barrier(h, c), F, phi, *box, settings=st, **kw)
    assert "h = min(h_raw, " in " ".join(capped.assumptions)
    assert not any("capped" in a for a in plain.assumptions)
    # measured: 0.039 against 0.011 (this random barrier's condition fails on much of S)
    assert capped.certified_fraction > 2 * plain.certified_fraction > 0
    cells = torch.as_tensor(capped.cells[capped.status == "certified"])
    k = 200
    pick = torch.randint(len(cells), (k * 50,), generator=g)
    t = torch.rand(k * 50, N + M, generator=g, dtype=torch.float64)
    pts = cells[pick, 0] + t * (cells[pick, 1] - cells[pick, 0])
    hv, margin = point_margin(capped_barrier(h, c), F, phi, pts, N, 1.0, 1.0, 0.0)
    assert bool((margin[hv >= 0] >= -1e-12).all())


def test_a_capped_barrier_cells_gap_is_also_its_distance_to_the_cap() -> None:
    """The best-first order ranks a capped barrier's cells by the nearer of their two proofs:
    the condition's gap, or γ(c − min h) to the cap (``classify_cells``)."""
    from verification.branch_and_bound import CellRule, _cap_of, classify_cells

    h, hc, c, x, u, raw = _capped_at_median(4000, 8)
    assert _cap_of(hc) == c and _cap_of(h) is None
    centres = torch.cat([x, u], 1).double()[torch.argsort((raw - c).abs())[:24]]
    boxes = torch.stack([centres - 0.02, centres + 0.02], 1)
    F = lambda x, u: torch.cat([u, -x[:, 2:3]], 1)  # noqa: E731
    phi = lambda x, u: -u  # noqa: E731
    rule = dict(n=N, gamma=2.0, v_max=1.0, model_error=0.0, falsify_points=0)
    models = (hc, F, phi)
    _, _, plain, _ = classify_cells(models, boxes, CellRule(**rule), 0)
    _, _, capped, _ = classify_cells(models, boxes, CellRule(**rule, cap=c), 0)
    h_lo = bound_icbf(hc, F, phi, boxes, N, gamma=2.0).h[0]
    assert torch.equal(capped, torch.minimum(plain, 2.0 * (c - h_lo)))
    assert bool((capped < plain).any())


def test_dynamics_are_bounded_only_where_asked_and_q_is_unbounded_elsewhere() -> None:
    h = float64_copy(_barrier(4))
    x, u = _points(64, 9)
    centres = torch.cat([x, u], 1).double()
    boxes = torch.stack([centres - 0.01, centres + 0.01], 1)
    phi = lambda x, u: -u  # noqa: E731
    full = bound_icbf(h, _Counting(), phi, boxes, N, gamma=1.0)
    pick = torch.arange(64) % 3 == 0
    F = _Counting()
    part = bound_icbf(h, F, phi, boxes, N, gamma=1.0, dynamics_on=lambda hb: pick)
    assert F.rows == int(pick.sum())
    assert torch.equal(part.q[0][pick], full.q[0][pick])
    assert torch.equal(part.q[1][pick], full.q[1][pick])
    assert bool((part.q[0][~pick] == -np.inf).all() and (part.q[1][~pick] == np.inf).all())
    assert torch.equal(part.h[0], full.h[0]) and torch.equal(part.p[1], full.p[1])


def test_a_capped_barrier_bounds_the_dynamics_only_where_h_is_resolved() -> None:
    """``classify_cells`` on a capped barrier bounds F and φ only on cells where h's
    enclosure is narrower than the cap; the wider ones stay undecided, never certified by
    the condition."""
    from verification.branch_and_bound import CERTIFIED, CellRule, classify_cells

    h, hc, c, x, u, raw = _capped_at_median(4000, 10)
    centres = torch.cat([x, u], 1).double()[torch.argsort((raw - c / 2).abs())[:32]]
    half = torch.where(torch.arange(32) < 16, 0.001, 0.5).to(torch.float64)[:, None]
    boxes = torch.stack([centres - half, centres + half], 1)
    F = _Counting()
    phi = lambda x, u: -u  # noqa: E731
    rule = CellRule(n=N, gamma=1.0, v_max=1.0, model_error=0.0, falsify_points=0, cap=c)
    status, _, gap, _ = classify_cells((hc, F, phi), boxes, rule, 0)
    b = bound_icbf(hc, _Counting(), phi, boxes, N, gamma=1.0)
    resolved = (b.h[1] - b.h[0]) < c
    assert 0 < int(resolved.sum()) < 32 and F.rows == int(resolved.sum())
    assert not bool((status[~resolved] == CERTIFIED).any())
    assert bool((gap[~resolved] == 1.0 * (c - b.h[0][~resolved])).all())
