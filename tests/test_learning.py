"""Tests of the learning pipeline: tiny problems, fixed seeds."""

from __future__ import annotations

import importlib.util
import json
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from helpers import tiny_preset  # noqa: E402

import learning  # noqa: E402
from learning.checkpoints import load_network, load_run, save_network  # noqa: E402
from learning.data import generate_data, load_dataset, rng_for  # noqa: E402
from learning.draws import expert_trajectories, label_safe, labelled_samples  # noqa: E402
from learning.learned_filter import filter_from_modules  # noqa: E402
from learning.networks import BarrierNet, DynamicsNet, PolicyNet  # noqa: E402
from learning.phi import LearnedPhi  # noqa: E402
from learning.presets import get_preset  # noqa: E402
from learning.training import sign_accuracy, train_barrier  # noqa: E402
from safefilter import TrackingLaw, Vehicle, simulate, trajectory_metrics  # noqa: E402
from safefilter.integrators import rk4_step  # noqa: E402
from safefilter.torch_models import TorchDynamics, TorchPolicy, icbf_pq_torch  # noqa: E402
from solvers.exceptions import ProblemError  # noqa: E402

torch.set_num_threads(1)

TINY = tiny_preset(
    train={"dynamics_epochs": 3, "policy_epochs": 3, "barrier_epochs": 3},
    evaluation={"n_starts": 2, "n_rollouts": 3, "horizon": 1.0, "modes": ("closed_form",)},
)


class VehicleTorch(torch.nn.Module):
    """The true vehicle dynamics as a torch module (batched)."""

    def forward(self, x, u):
        v, psi = u[:, 0], x[:, 2]
        return torch.stack(
            [v * torch.cos(psi), v * torch.sin(psi), v * torch.tan(u[:, 1]) / 0.1], dim=-1
        )


class GoalPolicy(torch.nn.Module):
    """A smooth go-to-goal law in torch: speed towards the origin, steer onto it."""

    def forward(self, x):
        ex, ey = -x[:, 0], -x[:, 1]
        err = torch.atan2(ey, ex) - x[:, 2]
        dist = torch.sqrt(ex**2 + ey**2 + 1e-9)
        return torch.stack(
            [0.3 * torch.tanh(3 * dist) * torch.cos(err), 0.3 * torch.sin(err)], dim=-1
        )


class AnalyticBarrier(torch.nn.Module):
    """Soft-min of the vehicle's analytic rows (obstacle rows and 0.25 − ‖u‖²)."""

    def __init__(self, vehicle, alpha=5.0, beta=15.0):
        super().__init__()
        self.c = torch.as_tensor(vehicle.obstacles.centers, dtype=torch.float32)
        self.r = torch.as_tensor(vehicle.obstacles.radii, dtype=torch.float32)
        self.alpha, self.beta = alpha, beta

    def forward(self, x, u):
        d = x[:, None, :2] - self.c.to(x.dtype)
        head = torch.stack([torch.cos(x[:, 2]), torch.sin(x[:, 2])], -1)[:, None, :]
        h_obs = 2 * u[:, None, 0] * (d * head).sum(-1) + self.alpha * (
            (d * d).sum(-1) - self.r.to(x.dtype) ** 2
        )
        h_u = 0.25 - (u * u).sum(-1, keepdim=True)
        rows = torch.cat([h_obs, h_u], dim=-1)
        return -torch.logsumexp(-self.beta * rows, dim=-1) / self.beta


def test_public_names_import():
    for name in learning.__all__:
        assert getattr(learning, name) is not None, name


def test_presets_reject_unknown_names():
    with pytest.raises(ProblemError, match="unknown preset"):
        get_preset("huge")
    with pytest.raises(ProblemError, match="unknown data settings"):
        get_preset("small").replace(data={"n_trajectories": 3})
    with pytest.raises(ProblemError):
        get_preset("small").replace(train={"barrier_activation": "sigmoid"})
    paper = get_preset("paper")
    assert (
        paper.data.n_random,
        paper.data.n_expert,
        paper.data.n_labelled,
        paper.data.n_labelled_test,
    ) == (1000, 1000, 100_000, 10_000)  # D_h: 10× docs/design.md §3's, see presets.py
    assert paper.data.random_horizon == 10.0 and paper.data.dt == 0.1
    assert type(paper).from_dict(json.loads(json.dumps(paper.as_dict()))) == paper
    # paper-input is the paper preset with the input-set expert, nothing else
    import dataclasses

    inp = get_preset("paper-input")
    assert inp.data.expert_input_set and not paper.data.expert_input_set
    assert dataclasses.replace(inp.data, expert_input_set=False) == paper.data
    assert inp.train == paper.train and inp.evaluation == paper.evaluation


def test_p_q_autograd_match_finite_differences():
    torch.manual_seed(0)
    h = BarrierNet(3, 2, activation="softplus", angle_indices=(2,)).double()
    F = DynamicsNet(3, 2, angle_indices=(2,)).double()
    pi = PolicyNet(3, 2, angle_indices=(2,)).double()
    phi = LearnedPhi(pi, F, gain=10.0)
    rng = np.random.default_rng(1)
    x = torch.as_tensor(rng.uniform(-1, 1, (5, 3)))
    u = torch.as_tensor(rng.uniform(-0.5, 0.5, (5, 2)))
    gamma = 2.0
    hv, p, q = icbf_pq_torch(h, F, phi, x, u, gamma)
    eps = 1e-6

    def grad_fd(fn, z, other, wrt_x):
        cols = []
        for j in range(z.shape[1]):
            d = torch.zeros_like(z)
            d[:, j] = eps
            plus = fn(z + d, other) if wrt_x else fn(other, z + d)
            minus = fn(z - d, other) if wrt_x else fn(other, z - d)
            cols.append((plus - minus) / (2 * eps))
        return torch.stack(cols, dim=-1)

    with torch.no_grad():
        dh_dx = grad_fd(h, x, u, True)
        dh_du = grad_fd(h, u, x, False)
        q_fd = -((dh_dx * F(x, u)).sum(-1) + (dh_du * phi(x, u)).sum(-1) + gamma * h(x, u))
    np.testing.assert_allclose(p.numpy(), dh_du.numpy(), rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(q.numpy(), q_fd.numpy(), rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(hv.numpy(), h(x, u).detach().numpy())


def test_phi_jvp_matches_tracking_law_and_jacobian():
    torch.manual_seed(2)
    F = DynamicsNet(3, 2, angle_indices=(2,)).double()
    pi = PolicyNet(3, 2, angle_indices=(2,)).double()
    phi = LearnedPhi(pi, F, gain=10.0)
    rng = np.random.default_rng(3)
    x, u = rng.uniform(-1, 1, (4, 3)), rng.uniform(-0.5, 0.5, (4, 2))
    batched = phi(torch.as_tensor(x), torch.as_tensor(u)).detach().numpy()
    law = TrackingLaw(TorchPolicy(pi, torch.float64), TorchDynamics(F, torch.float64), 10.0)
    for i in range(4):
        jac = torch.autograd.functional.jacobian(
            lambda z: pi(z[None])[0], torch.as_tensor(x[i])
        ).numpy()
        f = TorchDynamics(F, torch.float64)(x[i], u[i])
        pi_x = TorchPolicy(pi, torch.float64)(x[i])
        naive = jac @ f - 10.0 * (u[i] - pi_x)
        np.testing.assert_allclose(batched[i], naive, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(law(x[i], u[i]), naive, rtol=1e-9, atol=1e-12)


def test_jvp_matches_torch_func_and_is_differentiable():
    from safefilter.torch_models import jvp

    torch.manual_seed(4)
    net = torch.nn.Sequential(
        torch.nn.Linear(3, 8), torch.nn.Tanh(), torch.nn.Linear(8, 2)
    ).double()
    x = torch.randn(5, 3, dtype=torch.float64, requires_grad=True)
    v = torch.randn(5, 3, dtype=torch.float64)
    y, t = jvp(net, x, v)
    y_ref, t_ref = torch.func.jvp(net, (x,), (v,))
    torch.testing.assert_close(y, y_ref, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(t, t_ref, rtol=1e-12, atol=1e-14)
    (g,) = torch.autograd.grad((t**2).sum(), x)  # the product is part of the graph
    (g_ref,) = torch.autograd.grad((t_ref**2).sum(), x)
    torch.testing.assert_close(g, g_ref, rtol=1e-10, atol=1e-12)
    y0, t0 = jvp(lambda z: torch.ones(z.shape[0], 2, dtype=z.dtype), x.detach(), v)
    assert not t0.requires_grad and torch.equal(t0, torch.zeros(5, 2, dtype=torch.float64))


@pytest.mark.parametrize(
    "activation, saturation",
    [
        ("relu", {}),
        ("tanh", {"saturation": 1.5}),
        ("softplus", {"saturation": 1.5, "saturation_knee": 0.5}),
        ("relu", {"saturation": 1.5, "saturation_priority": (1,)}),
    ],
)
def test_policy_tangent_pass_matches_the_exact_jacobian(activation, saturation):
    """PolicyNet.jvp (the tangent carried forward) against the full Jacobian from
    torch.func.jacrev times v, with an angle feature and standardization, and its
    gradient against the double-backward product's (it is part of the graph)."""
    from safefilter.torch_models import jvp

    torch.manual_seed(7)
    pol = PolicyNet(3, 2, hidden=(16, 16), activation=activation, angle_indices=(2,), **saturation)
    pol = pol.double()
    with torch.no_grad():
        pol.features.mean.copy_(torch.tensor([0.3, -0.2, 0.1, 0.4]))
        pol.features.std.copy_(torch.tensor([2.0, 0.5, 1.5, 0.8]))
        pol.out_mean.copy_(torch.tensor([0.2, -0.1]))
        pol.out_std.copy_(torch.tensor([1.7, 0.6]))
        for layer in pol.mlp.net:  # large weights: many ReLUs change sign over the batch
            if isinstance(layer, torch.nn.Linear):
                layer.weight.mul_(3.0)
    x = torch.randn(64, 3, dtype=torch.float64) * 2.0
    v = torch.randn(64, 3, dtype=torch.float64)
    y, t = pol.jvp(x, v)
    jac = torch.vmap(torch.func.jacrev(lambda r: pol(r[None])[0]))(x)  # (N, m, n)
    torch.testing.assert_close(y, pol(x), rtol=0, atol=0)
    torch.testing.assert_close(t, torch.einsum("nij,nj->ni", jac, v), rtol=1e-10, atol=1e-12)
    xr = x.clone().requires_grad_(True)
    (g,) = torch.autograd.grad((pol.jvp(xr, v)[1] ** 2).sum(), xr)
    (g_ref,) = torch.autograd.grad((jvp(pol, xr, v)[1] ** 2).sum(), xr)
    torch.testing.assert_close(g, g_ref, rtol=1e-9, atol=1e-11)


def test_standardization_floors_the_spread_of_quiet_features():
    """A feature that barely moves in the data is standardized by FEATURE_STD_FLOOR times
    its range, not by its own spread: cos and sin (range 2) always, a plain coordinate (the
    state box's width) and an input (the input box's) given FeatureSpans; a spread above
    the floor keeps the data's own deviation; without spans a constant coordinate gets
    1e-6. Bad spans are named."""
    from learning.networks import FEATURE_STD_FLOOR, FeatureSpans

    g = torch.Generator().manual_seed(3)
    n_pts = 400
    x = torch.stack(
        [
            torch.randn(n_pts, generator=g, dtype=torch.float64) * 0.3,  # plain, spread 0.3
            torch.full((n_pts,), 0.5, dtype=torch.float64),  # plain, constant
            1e-4 * torch.randn(n_pts, generator=g, dtype=torch.float64),  # angle near 0
            torch.rand(n_pts, generator=g, dtype=torch.float64) * 6.0 - 3.0,  # angle, wide
        ],
        1,
    )
    u = torch.stack([1e-5 * torch.randn(n_pts, generator=g, dtype=torch.float64)] * 2, 1)
    # raw features: x0, x1, cos x2, cos x3, sin x2, sin x3 (then u0, u1 for h_θ)
    raw = torch.stack(
        [x[:, 0], x[:, 1], x[:, 2].cos(), x[:, 3].cos(), x[:, 2].sin(), x[:, 3].sin()], 1
    )
    own = raw.std(0)
    angle_floor = 2 * FEATURE_STD_FLOOR
    assert own[2] < 1e-7 and own[4] < 1e-3 < angle_floor < own[3] and own[5] > 0.5
    pol = PolicyNet(4, 2, hidden=(8,), angle_indices=(2, 3)).double()
    pol.fit_normalization(x, u)
    expected = torch.stack([own[0], torch.tensor(1e-6, dtype=torch.float64)])
    expected = torch.cat([expected, torch.tensor([angle_floor], dtype=torch.float64), own[3:4]])
    expected = torch.cat([expected, torch.tensor([angle_floor], dtype=torch.float64), own[5:6]])
    torch.testing.assert_close(pol.features.std, expected, rtol=1e-12, atol=0)
    torch.testing.assert_close(pol.features.mean, raw.mean(0), rtol=1e-12, atol=1e-15)
    spans = FeatureSpans(state=(1.0, 4.0, 6.3, 6.3), input=(2.0, 0.5))
    h = BarrierNet(4, 2, hidden=(8,), angle_indices=(2, 3)).double()
    h.fit_normalization(x, u, spans=spans)
    floor = FEATURE_STD_FLOOR * torch.tensor([1.0, 4.0, 2, 2, 2, 2, 2.0, 0.5], dtype=torch.float64)
    own_h = torch.cat([raw, u], 1).std(0)
    torch.testing.assert_close(h.features.std, torch.maximum(own_h, floor), rtol=1e-12, atol=0)
    assert h.features.std[0] == own_h[0] and h.features.std[1] == floor[1]
    # a 1e-3 rad change of the quiet angle moves the standardized features by at most
    # 1e-3 / the angle floor, not by 1e-3 / its own spread
    x2 = x[:5].clone()
    x2[:, 2] += 1e-3
    dz = (pol.features(x2) - pol.features(x[:5])).abs().amax()
    assert float(dz) <= 1e-3 / angle_floor * (1 + 1e-9)
    with pytest.raises(ProblemError, match="spans.state must hold 4"):
        h.fit_normalization(x, u, spans=FeatureSpans(state=(1.0,), input=(2.0, 0.5)))
    with pytest.raises(ProblemError, match="spans.input must hold 2"):
        h.fit_normalization(x, u, spans=FeatureSpans(state=(1.0,) * 4, input=(2.0,)))


def test_data_generation_deterministic_resumable_and_correct(tmp_path):
    vehicle = Vehicle()
    a = generate_data(tmp_path / "a", vehicle, TINY, seed=3, workers=1, progress=False)
    b = generate_data(tmp_path / "b", vehicle, TINY, seed=3, workers=2, progress=False)
    for name in a:
        da, db = load_dataset(a[name]), load_dataset(b[name])
        assert da.keys() == db.keys()
        for key in da:
            np.testing.assert_array_equal(da[key], db[key], err_msg=f"{name}.{key}")
        meta = json.loads(a[name].with_suffix(".json").read_text())
        assert meta["seed"] == 3 and meta["system"]["name"] == "vehicle" and meta["version"]
    other = generate_data(tmp_path / "c", vehicle, TINY, seed=4, workers=1, progress=False)
    assert not np.array_equal(
        load_dataset(other["D_h"])["states"], load_dataset(a["D_h"])["states"]
    )
    # D_F obeys RK4 of the true model; labels follow the rule
    df = load_dataset(a["D_F"])
    assert df["states"].shape == (6, 21, 3) and df["inputs"].shape == (6, 20, 2)
    assert np.abs(df["inputs"]).max() <= 1.0
    step = rk4_step(vehicle.dynamics, df["states"][:, 4], df["inputs"][:, 4], 0.1)
    np.testing.assert_allclose(step, df["states"][:, 5], atol=1e-12)
    dh = load_dataset(a["D_h"])
    np.testing.assert_array_equal(
        dh["safe"], label_safe(vehicle, dh["states"], dh["inputs"], TINY.data)
    )
    assert 0.05 < dh["safe"].mean() < 0.95
    # a rerun skips what is on disk; a deleted shard is regenerated identically
    mtime = a["D_F"].stat().st_mtime_ns
    shard = tmp_path / "a" / "data" / "shards" / "D_h" / "shard_00000.npz"
    before = load_dataset(shard)
    generate_data(tmp_path / "a", vehicle, TINY, seed=3, workers=1, progress=False)
    assert a["D_F"].stat().st_mtime_ns == mtime
    shard.unlink()
    (tmp_path / "a" / "data" / "D_h.npz").unlink()
    generate_data(tmp_path / "a", vehicle, TINY, seed=3, workers=1, progress=False)
    np.testing.assert_array_equal(load_dataset(shard)["states"], before["states"])


def test_a_run_folder_refuses_a_preset_whose_settings_changed(tmp_path):
    """A run folder records its preset's settings; the same preset name with other
    settings (the preset changed since) must not mix old data with new labels."""
    from learning.pipeline import _init_run

    small = get_preset("small")
    _init_run(tmp_path, "vehicle", small, 0)
    _init_run(tmp_path, "vehicle", small, 0)  # the same settings: accepted
    changed = small.replace(data={"state_margin": 0.05})
    with pytest.raises(ProblemError, match=r"data\.state_margin 0\.03 → 0\.05"):
        _init_run(tmp_path, "vehicle", changed, 0)


def test_labels_keep_the_state_margin_and_the_input_margin():
    """Safe iff clearance > state_margin and ‖u‖ ≤ r_U − input_margin (independent check)."""
    vehicle = Vehicle()
    settings = get_preset("paper").data
    assert settings.state_margin == 0.03
    s = labelled_samples(vehicle, 4000, settings, rng_for(0, "D_h", 0))
    clearance = vehicle.obstacles.clearance(s["states"][:, :2])
    norms = np.linalg.norm(s["inputs"], axis=1)
    expected = (clearance > 0.03) & (norms <= 0.5 - settings.input_margin)
    assert np.array_equal(s["safe"], expected)
    assert np.any((clearance > 0) & (clearance <= 0.03))  # the band is sampled, and unsafe


def test_labelled_samples_are_dense_near_boundaries():
    vehicle = Vehicle()
    s = labelled_samples(vehicle, 4000, TINY.data, rng_for(0, "D_h", 0))
    near_obs = s["kind"] == 1
    clearance = vehicle.obstacles.clearance(s["states"][:, :2])
    assert np.median(np.abs(clearance[near_obs])) < 0.05
    norms = np.linalg.norm(s["inputs"][s["kind"] == 2], axis=1)
    assert np.median(np.abs(norms - 0.5)) < 0.05


def test_checkpoint_round_trip_and_clear_errors(tmp_path):
    torch.manual_seed(0)
    net = BarrierNet(3, 2, activation="softplus", angle_indices=(2,))
    net.fit_normalization(torch.randn(50, 3), torch.randn(50, 2), scale=0.7)
    save_network(net, tmp_path / "barrier")
    back = load_network(tmp_path / "barrier.pt", kind="barrier", state_dim=3, input_dim=2)
    x, u = torch.randn(7, 3), torch.randn(7, 2)
    assert torch.equal(net(x, u), back(x, u))
    with pytest.raises(ProblemError, match="state_dim"):
        load_network(tmp_path / "barrier", state_dim=12)
    with pytest.raises(ProblemError, match="kind"):
        load_network(tmp_path / "barrier", kind="dynamics")
    # a state dict of other dimensions under a valid architecture
    torch.save(BarrierNet(6, 2).state_dict(), tmp_path / "barrier.pt")
    with pytest.raises(ProblemError, match="does not match"):
        load_network(tmp_path / "barrier")
    (tmp_path / "barrier.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ProblemError, match="corrupt"):
        load_network(tmp_path / "barrier")
    (tmp_path / "barrier.json").write_text("{ truncated")
    with pytest.raises(ProblemError, match="corrupt"):
        load_network(tmp_path / "barrier")
    with pytest.raises(ProblemError, match="not found"):
        load_network(tmp_path / "missing")
    (tmp_path / "bad.npz").write_bytes(b"garbage")
    with pytest.raises(ProblemError, match="corrupt"):
        load_dataset(tmp_path / "bad.npz")


@pytest.mark.parametrize("mode", ["closed_form", "qp"])
def test_filter_from_user_modules_closed_loop(mode):
    vehicle = Vehicle()
    filt = filter_from_modules(
        VehicleTorch(),
        GoalPolicy(),
        AnalyticBarrier(vehicle),
        dt=0.1,
        gamma=5.0,
        mode=mode,
        state_dim=3,
        input_dim=2,
    )
    traj = simulate(vehicle, filt, np.array([0.45, 0.45, -2.3]), horizon=3.0, dt=0.1)
    met = trajectory_metrics(vehicle, traj)
    assert np.isfinite(traj.states).all() and np.isfinite(traj.inputs).all()
    assert met.collisions == 0
    assert np.linalg.norm(traj.inputs, axis=1).max() <= 0.5 + 1e-3
    # it moved towards the goal
    assert np.linalg.norm(traj.states[-1, :2]) < np.linalg.norm(traj.states[0, :2])


def test_filter_from_modules_rejects_wrong_shapes():
    with pytest.raises(ProblemError, match="dynamics must return"):
        filter_from_modules(
            lambda x, u: x[:, :2],
            GoalPolicy(),
            AnalyticBarrier(Vehicle()),
            dt=0.1,
            state_dim=3,
            input_dim=2,
        )


@pytest.mark.slow
def test_tiny_barrier_training_reaches_95_percent_sign_accuracy():
    vehicle = Vehicle()
    settings = TINY.data
    train = labelled_samples(
        vehicle,
        8000,
        settings.__class__(
            **{**settings.__dict__, "near_obstacle_fraction": 0.2, "near_input_fraction": 0.2}
        ),
        rng_for(0, "D_h", 0),
    )
    test = labelled_samples(
        vehicle,
        2000,
        settings.__class__(
            **{**settings.__dict__, "near_obstacle_fraction": 0.0, "near_input_fraction": 0.0}
        ),
        rng_for(0, "D_h_test", 0),
    )
    # the lowest-validation-loss epoch (TrainSettings' default); the presets' accuracy
    # selection is tested in test_learning_fast
    ts = TINY.train.__class__(
        **{
            **TINY.train.__dict__,
            "barrier_epochs": 80,
            "barrier_batch": 256,
            "patience": 60,
            "barrier_patience": None,
            "barrier_select": "loss",
        }
    )
    barrier, log = train_barrier(
        train, VehicleTorch(), GoalPolicy(), ts, gamma=1.0, angles=(2,), seed=0, progress=False
    )
    acc = sign_accuracy(barrier, test["states"], test["inputs"], test["safe"])
    assert acc >= 0.95, f"held-out sign accuracy {acc:.4f}"
    assert log.rows and all(math.isfinite(r["val_loss"]) for r in log.rows)


@pytest.mark.skipif(importlib.util.find_spec("casadi") is None, reason="casadi missing")
def test_nmpc_expert_data_reaches_the_goal():
    try:
        import safefilter.navigation.nmpc  # noqa: F401
    except ImportError:
        pytest.skip("safefilter.navigation.nmpc not available")
    settings = TINY.data.__class__(**{**TINY.data.__dict__, "expert": "nmpc"})
    data = expert_trajectories(Vehicle(), 2, settings, rng_for(0, "D_c", 0))
    assert data["reached"].all()
    assert data["states"].shape[1] == 3 and data["inputs"].shape == (len(data["states"]), 2)
    assert np.isfinite(data["inputs"]).all()
    first = data["trajectory"] == 0
    end = data["states"][first][-1]
    assert np.linalg.norm(end[:2]) < 0.1


@pytest.mark.slow
def test_pipeline_commands_and_load_run(tmp_path, monkeypatch):
    import learning.commands as commands
    import learning.pipeline as pipeline

    monkeypatch.setattr(commands, "PRESETS", {**commands.PRESETS, "tiny": TINY})
    monkeypatch.setattr("learning.presets.PRESETS", {**commands.PRESETS, "tiny": TINY})
    out = tmp_path / "run"
    common = ["vehicle", "--preset", "tiny", "--out", str(out), "--no-progress"]
    assert commands.main(["datagen", *common, "--workers", "1"]) == 0
    assert commands.main(["train", *common]) == 0
    assert commands.main(["simulate", *common]) == 0
    assert commands.main(["simulate", "quadrotor", "--out", str(out)]) == 2
    assert commands.main(["bogus"]) == 2
    for name in ("D_F", "D_c", "D_h", "D_h_test"):
        assert (out / "data" / f"{name}.npz").exists()
    run = load_run(out)
    x, u = torch.zeros(4, 3), torch.zeros(4, 2)
    assert run.dynamics(x, u).shape == (4, 3) and run.policy(x).shape == (4, 2)
    assert run.barrier(x, u).shape == (4,) and run.phi(x, u).shape == (4, 2)
    assert run.dt == 0.1 and run.gain == 10.0 and run.system.name == "vehicle"
    # every network's standardization is floored by the system's box widths
    from learning.networks import FEATURE_STD_FLOOR
    from learning.training import feature_spans

    spans = feature_spans(run.system)
    x_floor = FEATURE_STD_FLOOR * torch.tensor([spans.state[0], spans.state[1], 2.0, 2.0])
    u_floor = FEATURE_STD_FLOOR * torch.tensor(spans.input)
    assert bool((run.policy.features.std >= x_floor * (1 - 1e-6)).all())
    for net in (run.dynamics, run.barrier):
        assert bool((net.features.std >= torch.cat([x_floor, u_floor]) * (1 - 1e-6)).all())
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["closed_loop"]) >= {
        "learned (closed_form)",
        "learned (closed_form) + supervisor",
        "oracle (true F, analytic h, nominal) + supervisor",
    }
    # the supervised learned filter: π_θ steered by shifting its position input, the
    # escape rollouts on F_θ (the filter's own model), never on the true plant
    from learning import supervised_filter_from_run

    sup = supervised_filter_from_run(run)
    assert sup.filt.law.policy is sup.policy and sup.filt.dynamics is sup.filt.law.dynamics
    x1 = np.array([0.6, 0.4, 2.0])
    sub = np.array([0.3, 0.2])
    pi_plain = sup.policy(x1)
    sup.policy.set_goal(sub)
    np.testing.assert_allclose(sup.policy(x1), sup.policy.base(x1 - np.r_[sub, 0.0]))
    sup.policy.set_goal(None)
    np.testing.assert_allclose(sup.policy(x1), pi_plain)
    u1, info = sup(x1, np.zeros(2))
    assert np.all(np.isfinite(u1)) and info.filter_result is not None
    # the compiled step of the same run (generated C): the numpy filter's inputs, here
    # and supervised
    from learning import filter_from_run

    has_casadi = importlib.util.find_spec("casadi") is not None
    if has_casadi and importlib.import_module("learning.export").c_compiler() is not None:
        plain, compiled = filter_from_run(run), filter_from_run(run, compiled="float64")
        for xk in (x1, np.array([0.2, 0.9, -1.0]), np.array([1.1, 0.1, 3.0])):
            np.testing.assert_allclose(compiled(xk, u1)[0], plain(xk, u1)[0], atol=1e-11)
        sup_compiled = supervised_filter_from_run(run, compiled="float64")
        sup.reset()
        np.testing.assert_allclose(sup_compiled(x1, np.zeros(2))[0], sup(x1, np.zeros(2))[0])
    assert all((out / f).exists() for f in metrics["figures"])
    assert "success" in pipeline.format_table(metrics)
    # the benchmark's like-for-like oracle: true model and barrier, this run's π_θ
    from safefilter.experiments import methods as bench_cmd

    kw = dict(system_name="vehicle", obstacles=None, seed=0, run_dir=str(out), dt=0.1)
    _, step = bench_cmd.build("oracle-pi", **kw)
    filt = step.__self__
    x0 = np.array([0.8, 0.7, 1.0])
    with torch.no_grad():
        pi_x = run.policy(torch.as_tensor(x0[None], dtype=torch.float32))[0].numpy()
    np.testing.assert_allclose(filt.law.policy(x0), pi_x, atol=1e-5)
    np.testing.assert_allclose(filt.dynamics(x0, np.zeros(2)), Vehicle().dynamics(x0, np.zeros(2)))


def test_changing_one_data_set_leaves_the_others_on_disk(tmp_path):
    """A data set depends only on its own settings: more labelled samples regenerate D_h
    and keep D_F and D_c; a D_F setting regenerates D_F alone."""
    vehicle = Vehicle()
    paths = generate_data(tmp_path, vehicle, TINY, seed=3, workers=1, progress=False)
    stamp = {name: path.stat().st_mtime_ns for name, path in paths.items()}
    more = TINY.replace(data={"n_labelled": TINY.data.n_labelled + 100})
    generate_data(tmp_path, vehicle, more, seed=3, workers=1, progress=False)
    changed = {n for n, p in paths.items() if p.stat().st_mtime_ns != stamp[n]}
    assert changed == {"D_h"}
    assert len(load_dataset(paths["D_h"])["safe"]) == TINY.data.n_labelled + 100
    stamp = {name: path.stat().st_mtime_ns for name, path in paths.items()}
    longer = more.replace(data={"random_horizon": 3.0})
    generate_data(tmp_path, vehicle, longer, seed=3, workers=1, progress=False)
    changed = {n for n, p in paths.items() if p.stat().st_mtime_ns != stamp[n]}
    assert changed == {"D_F"}
    assert load_dataset(paths["D_F"])["inputs"].shape[1] == 30
    # what D_F's inputs are is resolved per system and recorded: turning the
    # exploration feedback on (here through the settings) regenerates D_F alone
    stamp = {name: path.stat().st_mtime_ns for name, path in paths.items()}
    steered = longer.replace(data={"random_feedback": True})
    generate_data(tmp_path, vehicle, steered, seed=3, workers=1, progress=False)
    changed = {n for n, p in paths.items() if p.stat().st_mtime_ns != stamp[n]}
    assert changed == {"D_F"}
    meta = json.loads(paths["D_F"].with_suffix(".json").read_text())
    assert meta["exploration"] == {"feedback": True, "noise_bound": 1.0}
    from learning.draws import exploration_spec
    from safefilter.systems.registry import make_system

    quad = make_system("quadrotor")
    assert exploration_spec(quad, TINY.data) == {"feedback": True, "noise_bound": 0.25}


def test_model_rollouts_open_loop_replay_and_closed_loop_with_a_perfect_model():
    """Without exploration feedback the prediction is the open-loop replay of the recorded
    inputs; with feedback (closed on the model's own state) a perfect model reproduces the
    true trajectories, so the error measures the model, not the instability."""
    import dataclasses

    from learning.figures import model_rollouts, rollout_dynamics

    vehicle = Vehicle()
    settings = TINY.data
    true, pred = model_rollouts(vehicle, VehicleTorch(), 4, settings, 11)
    replay = rollout_dynamics(VehicleTorch(), true["states"][:, 0], true["inputs"], settings.dt)
    np.testing.assert_allclose(pred, replay, atol=1e-6)
    np.testing.assert_allclose(pred, true["states"], atol=1e-4)  # float32 vs float64
    closed = dataclasses.replace(settings, random_feedback=True)
    true_fb, pred_fb = model_rollouts(vehicle, VehicleTorch(), 4, closed, 11)
    assert not np.allclose(true_fb["inputs"], true["inputs"])  # the feedback acts
    np.testing.assert_allclose(pred_fb, true_fb["states"], atol=1e-4)

    class Slower(VehicleTorch):
        def forward(self, x, u):
            return 0.8 * super().forward(x, u)

    _, wrong = model_rollouts(vehicle, Slower(), 4, closed, 11)
    assert np.abs(wrong - true_fb["states"]).max() > 1e-2
