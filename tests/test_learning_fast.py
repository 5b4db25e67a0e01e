"""The numpy batch-1 adapters against the torch modules (values and autograd Jacobians)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from helpers import randomize_normalization  # noqa: E402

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
    return randomize_normalization(module, seed).double()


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


def test_soft_knee_saturation_identity_inside_bounded_and_c1_at_the_knee() -> None:
    """ψ(s) = s up to a = knee·r, ‖output‖ < r, slope 1 on both sides of the knee, and
    knee 0 is r·tanh(s/r) (analytic); the direction is always kept."""
    from learning.networks import soft_knee_saturation

    r, knee = 0.45, 0.8
    a = knee * r
    rng = np.random.default_rng(3)
    z = torch.tensor(rng.standard_normal((200, 2)) * 0.6, dtype=torch.float64)
    out = soft_knee_saturation(z, r, knee)
    s_in, s_out = z.norm(dim=1), out.norm(dim=1)
    inside = s_in <= a
    assert inside.any() and (~inside).any()
    assert torch.allclose(out[inside], z[inside])
    assert bool((s_out < r).all()) and bool((s_out[~inside] > a).all())
    assert torch.allclose(out / s_out[:, None], z / s_in[:, None])
    e = torch.tensor([[1.0, 0.0]], dtype=torch.float64)

    def psi(v: float) -> float:
        return float(soft_knee_saturation(v * e, r, knee).norm())

    h = 1e-6
    assert abs((psi(a + h) - psi(a)) / h - 1.0) < 1e-4  # C¹: slope 1 just above the knee
    s0 = torch.linspace(0.01, 2.0, 50, dtype=torch.float64)[:, None] * e
    assert torch.allclose(
        soft_knee_saturation(s0, r, 0.0).norm(dim=1), r * torch.tanh(s0.norm(dim=1) / r)
    )


def test_numpy_policy_matches_torch_with_the_soft_knee() -> None:
    """Values and ∂π/∂x of the numpy policy agree with autograd inside and beyond the
    knee; a checkpoint architecture without the knee (older runs) means knee 0."""
    from learning.networks import build_network

    torch.manual_seed(0)  # the layers' initial weights come from the global generator
    pol = _randomize(PolicyNet(3, 2, angle_indices=(2,), saturation=0.45, saturation_knee=0.8), 4)
    with torch.no_grad():  # raw outputs of both sizes: inside the knee and beyond
        pol.out_mean.zero_()
        pol.out_std.fill_(2.0)
    tp, npol = TorchPolicy(pol, torch.float64), NumpyPolicy(pol)
    rng = np.random.default_rng(1)
    norms = []
    for _ in range(40):
        x = rng.standard_normal(3)
        with torch.no_grad():
            norms.append(float(pol.raw(torch.tensor(x[None])).norm()))
        assert np.allclose(npol(x), tp(x), atol=1e-10)
        assert np.allclose(npol.jacobian(x), tp.jacobian(x), atol=1e-8)
    assert min(norms) < 0.36 < max(norms)  # both branches were exercised
    arch = pol.architecture()
    assert arch["saturation_knee"] == 0.8
    del arch["saturation_knee"]
    assert build_network(arch).saturation_knee == 0.0  # type: ignore[union-attr]


def test_early_stopping_uses_the_networks_own_patience() -> None:
    """A validation loss that never improves after epoch 0 stops after ``patience``
    more epochs; ``barrier_patience`` overrides it for h_θ only, and the best (epoch-0)
    weights are restored."""
    from learning.fitting import fit
    from learning.presets import TrainSettings

    def run(name: str, **kw: int) -> tuple[int, bool]:
        torch.manual_seed(0)
        model = torch.nn.Linear(2, 1)
        vals = iter(range(100))  # 0, 1, 2, ...: best at epoch 0
        first: dict[str, torch.Tensor] = {}

        def val_loss() -> tuple[float, dict[str, float]]:
            if not first:  # the weights the best epoch (0) was scored on
                first.update({k: v.clone() for k, v in model.state_dict().items()})
            return float(next(vals)), {}

        def batch_loss(idx: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
            return model(torch.ones(len(idx), 2)).pow(2).mean(), {}

        settings = TrainSettings(barrier_epochs=50, policy_epochs=50, **kw)
        log = fit(model, name, 8, settings, batch_loss, val_loss, False, torch.device("cpu"))
        restored = all(torch.equal(first[k], v) for k, v in model.state_dict().items())
        return len(log.rows), restored

    assert run("barrier", patience=3) == (4, True)
    assert run("barrier", patience=3, barrier_patience=7) == (8, True)
    assert run("policy", patience=3, barrier_patience=7) == (4, True)


def test_a_selection_key_keeps_the_epoch_it_ranks_best_not_the_lowest_loss() -> None:
    """Validation loss falls every epoch while the validation accuracy peaks at epoch 2:
    by default the last (lowest-loss) epoch is kept, with ``select`` ranking by the
    accuracy the epoch-2 weights are restored and patience counts from epoch 2."""
    from learning.fitting import fit
    from learning.presets import TrainSettings

    def run(select: Any) -> tuple[int, int, bool]:
        torch.manual_seed(0)
        model = torch.nn.Linear(2, 1)
        epoch = iter(range(100))
        seen: dict[int, dict[str, torch.Tensor]] = {}

        def val_loss() -> tuple[float, dict[str, float]]:
            k = next(epoch)
            seen[k] = {n: v.clone() for n, v in model.state_dict().items()}
            return 10.0 - k, {"accuracy": 0.99 if k == 2 else 0.9}

        def batch_loss(idx: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
            return model(torch.ones(len(idx), 2)).pow(2).mean(), {}

        settings = TrainSettings(barrier_epochs=8, patience=3)
        log = fit(
            model, "barrier", 8, settings, batch_loss, val_loss, False, torch.device("cpu"), select
        )
        kept = seen[log.best_epoch]
        restored = all(torch.equal(kept[n], v) for n, v in model.state_dict().items())
        return log.best_epoch, len(log.rows), restored

    assert run(None) == (7, 8, True)
    assert run(lambda row: 1.0 - row["val_accuracy"]) == (2, 6, True)
    with pytest.raises(Exception, match="barrier_select"):
        TrainSettings(barrier_select="f1")


def test_guard_options_pick_the_lookahead_for_the_neural_barrier_only() -> None:
    from learning.learned_filter import guard_options
    from solvers.exceptions import ProblemError

    veh = sf.Vehicle()
    neural = {g.name: g for g in guard_options(veh, "network")["guards"]}
    structured = {g.name: g for g in guard_options(veh, "structured")["guards"]}
    assert set(neural) == {"input_set", "barrier", "lookahead"}
    assert set(structured) == {"input_set", "barrier"}
    assert neural["input_set"].input_set.radius == veh.input_radius
    assert neural["lookahead"].margin > 0.0 and neural["lookahead"].backup_input is None
    with pytest.raises(ProblemError, match="barrier must be one of"):
        guard_options(veh, "neural")


def test_priority_saturation_keeps_the_priority_inputs_and_stays_in_the_ball() -> None:
    """``priority_saturation``: every output lies inside the ball of radius r; a small
    priority input passes almost unchanged (tanh), a large one stays below fraction·r;
    the others fill what is left, ‖o‖ < √(r² − ‖p‖²); the vehicle's radially
    saturated expert input (2, 0.8) keeps under a quarter of its steering, the priority
    form 0.8·r·tanh(0.8/(0.8·r)) of it."""
    from learning.networks import priority_saturation, soft_knee_saturation

    r, f = 0.45, 0.8
    z = torch.tensor(np.random.default_rng(0).standard_normal((500, 3)) * 2.0)
    out = priority_saturation(z, r, (1,), f)
    assert float(out.norm(dim=1).max()) < r
    assert float(out[:, 1].abs().max()) < f * r
    rest = torch.sqrt(r * r - out[:, 1] ** 2)
    assert bool((out[:, [0, 2]].norm(dim=1) < rest).all())
    small = priority_saturation(torch.tensor([[3.0, 0.01]]), r, (1,), f)
    assert abs(float(small[0, 1]) - 0.01) < 1e-5
    expert = torch.tensor([[2.0, 0.8]], dtype=torch.float64)
    radial = soft_knee_saturation(expert, r)
    kept = priority_saturation(expert, r, (1,), f)
    assert float(radial[0, 1]) < 0.25 * 0.8
    assert float(kept[0, 1]) == pytest.approx(f * r * np.tanh(0.8 / (f * r)), rel=1e-12)


@pytest.mark.parametrize("priority", [(1,), (0,), (0, 2)])
def test_numpy_policy_matches_torch_with_priority_saturation(priority: tuple[int, ...]) -> None:
    """Values and ∂π/∂x of the numpy policy agree with autograd for the priority form
    (outputs well beyond the radius exercise the coupling ∂o/∂z_p); the architecture
    round-trips, an older one without the keys means radial, and bad indices or a knee
    are refused."""
    from learning.networks import build_network
    from solvers.exceptions import ProblemError

    m = 3 if len(priority) > 1 else 2
    torch.manual_seed(0)
    pol = _randomize(
        PolicyNet(3, m, angle_indices=(2,), saturation=0.45, saturation_priority=priority), 5
    )
    with torch.no_grad():
        pol.out_std.fill_(3.0)
    tp, npol = TorchPolicy(pol, torch.float64), NumpyPolicy(pol)
    rng = np.random.default_rng(2)
    for _ in range(20):
        x = rng.standard_normal(3)
        assert np.allclose(npol(x), tp(x), atol=1e-10)
        assert np.allclose(npol.jacobian(x), tp.jacobian(x), atol=1e-8)
    arch = pol.architecture()
    assert tuple(arch["saturation_priority"]) == priority
    rebuilt = build_network(arch)
    assert rebuilt.saturation_priority == priority  # type: ignore[union-attr]
    del arch["saturation_priority"]
    assert build_network(arch).saturation_priority == ()  # type: ignore[union-attr]
    with pytest.raises(ProblemError, match="saturation_priority"):
        PolicyNet(3, 2, saturation=0.45, saturation_priority=(0, 1))
    with pytest.raises(ProblemError, match="saturation_knee = 0"):
        PolicyNet(3, 2, saturation=0.45, saturation_knee=0.5, saturation_priority=(1,))


def test_train_policy_uses_the_systems_priority_unless_switched_off() -> None:
    """``train_policy`` builds π_θ with the priority inputs it is given (the vehicle's
    steering) when ``policy_saturation_priority``; radial with the knee otherwise."""
    from learning.presets import TrainSettings
    from learning.training import train_policy

    rng = np.random.default_rng(0)
    data = {
        "states": rng.standard_normal((40, 3)),
        "inputs": rng.standard_normal((40, 2)),
        "trajectory": np.repeat(np.arange(4), 10),
    }
    on = TrainSettings(policy_epochs=1)
    pol, _ = train_policy(data, on, (2,), 0, "cpu", False, 0.5, (1,))
    assert pol.saturation_priority == (1,)
    assert pol.saturation_priority_fraction == on.policy_priority_fraction
    off = TrainSettings(
        policy_epochs=1, policy_saturation_priority=False, policy_saturation_knee=0.5
    )
    pol, _ = train_policy(data, off, (2,), 0, "cpu", False, 0.5, (1,))
    assert pol.saturation_priority == () and pol.saturation_knee == 0.5
    assert sf.Vehicle().saturation_priority == (1,)
