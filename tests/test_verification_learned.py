"""Tests of verifying learned barriers: the counterexample loop and ``safefilter verify``."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from helpers import grid, mlp

from verification import (
    CheckSettings,
    LipschitzSettings,
    ReportSettings,
    SamplingSettings,
    VerificationWarning,
    VerifySettings,
    read_report,
    verify_icbf,
)

# Small batches run faster on one torch thread on a shared machine (fixture in conftest.py).
pytestmark = pytest.mark.usefixtures("one_torch_thread")


# ------------------------------------------------------------ counterexamples and the CLI


class _TinyBarrier(torch.nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.net = mlp([2, 32, 32, 1], torch.nn.Tanh, seed=0)

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([x, u], -1))[:, 0]


def test_counterexample_loop_reduces_grid_violations_and_keeps_the_original():
    from learning.counterexamples import counterexample_loop

    def F(x, u):
        return u.clone()

    def phi(x, u):
        return 1.0 - 2.0 * u

    def labels(x, u):
        return ((x[:, 0].abs() < 1) & (u[:, 0].abs() < 0.5)).numpy()

    rng = np.random.default_rng(0)
    X, U = rng.uniform(-1.5, 1.5, (3000, 1)), rng.uniform(-0.8, 0.8, (3000, 1))
    S = labels(torch.as_tensor(X), torch.as_tensor(U))
    h = _TinyBarrier()
    opt = torch.optim.Adam(h.parameters(), 1e-2)
    xt, ut, st = torch.as_tensor(X), torch.as_tensor(U), torch.as_tensor(S)
    for _ in range(300):  # labels only: the ICBF condition is never taught
        v = h(xt, ut)
        loss = (torch.relu(0.05 - v) * st).mean() + (torch.relu(v + 0.05) * ~st).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    before = [p.detach().clone() for p in h.parameters()]
    res = counterexample_loop(
        h,
        F,
        phi,
        ([-1.5], [1.5]),
        ([-0.8], [0.8]),
        labels,
        (X, U, S),
        gamma=1.0,
        v_max=1.0,
        rounds=3,
        steps=200,
        lr=2e-3,
        verifier=lambda hh: verify_icbf(
            hh,
            F,
            phi,
            ([-1.5], [1.5]),
            ([-0.8], [0.8]),
            settings=VerifySettings(
                checks=CheckSettings(gamma=1.0, v_max=1.0),
                sampling=SamplingSettings(resolution=60),
                lipschitz=LipschitzSettings(pairs=200),
                report=ReportSettings(qp_crosscheck=0, figures=False),
                progress=False,
            ),
            safe=labels,
        ),
    )
    first, best = res.history[0]["violations"], res.final.violations
    assert first["bounded_icbf_condition"] > 20
    assert best["bounded_icbf_condition"] < 0.8 * first["bounded_icbf_condition"]
    # keep_best: the returned barrier is the best round's, and verifies as reported.
    scores = [
        r["violations"]["icbf_condition"] + r["violations"]["bounded_icbf_condition"]
        for r in res.history
    ]
    assert scores[res.best_round] == min(scores)
    again = verify_icbf(
        res.barrier,
        F,
        phi,
        ([-1.5], [1.5]),
        ([-0.8], [0.8]),
        settings=grid(60, gamma=1.0, v_max=1.0),
        safe=labels,
    )
    assert again.violations == best
    assert (
        res.residual()["bounded_icbf_condition"] == res.final.violations["bounded_icbf_condition"]
    )
    assert res.converged == all(v == 0 for v in res.residual().values())
    assert [r["round"] for r in res.history] == list(range(len(res.history)))
    assert all(torch.equal(a, b) for a, b in zip(before, h.parameters()))


def _fake_run(tmp_path, name="vehicle"):
    """A run folder with random networks (plumbing only) and a small D_h."""
    from learning.checkpoints import save_network, write_run_config
    from learning.data import angle_indices, system_spec
    from learning.networks import BarrierNet, DynamicsNet, PolicyNet
    from safefilter.systems.registry import make_system
    from solvers.atomic_io import atomic_savez

    torch.manual_seed(0)
    system = make_system(name, seed=0)
    n, m, ang = system.state_dim, system.input_dim, angle_indices(system)
    run = tmp_path / "run"
    kw = dict(hidden=(16, 16), angle_indices=ang)
    save_network(DynamicsNet(n, m, **kw), run / "models" / "dynamics")
    save_network(PolicyNet(n, m, **kw), run / "models" / "policy")
    save_network(BarrierNet(n, m, **kw), run / "models" / "barrier")
    write_run_config(
        run, {"system": system_spec(system), "dt": 0.1, "gamma": 1.0, "gain": 10.0, "seed": 0}
    )
    rng = np.random.default_rng(0)
    x = system.state_box().sample(500, rng)
    u = system.input_set.bounding_box().padded(0.2).sample(500, rng)
    safe = system.obstacles.outside(system.position(x)) & system.input_set.contains(u)
    atomic_savez(run / "data" / "D_h.npz", states=x, inputs=u, safe=safe)
    return run


def test_verify_command_writes_reports_and_refines(tmp_path, capsys):
    from safefilter.commands.verify import main

    run = _fake_run(tmp_path)
    out = tmp_path / "out"
    rc = main(
        [
            str(run),
            "--resolution",
            "4",
            "--out",
            str(out),
            "--no-progress",
            "--lipschitz-pairs",
            "500",
            "--refine",
            "1",
            "--refine-steps",
            "5",
        ]
    )
    assert rc == 0
    rep = read_report(out)
    assert rep["points_checked"] == 4**5
    assert rep["settings"]["labels"] is True and rep["settings"]["dt"] == 0.1
    assert rep["command"][:3] == ["safefilter", "verify", str(run)]
    assert (out / "report.html").exists()
    ref = json.loads((out / "refined" / "refinement.json").read_text())
    assert len(ref["history"]) >= 1
    assert (out / "refined" / "barrier.pt").exists()
    assert "icbf_condition" in capsys.readouterr().out
    assert main([str(tmp_path / "missing")]) == 2


def test_verify_command_maps_its_flags_to_the_settings(tmp_path, capsys):
    from safefilter.commands.verify import main

    run = _fake_run(tmp_path)
    out = tmp_path / "out"
    flags = ["--no-progress", "--lipschitz-pairs", "300", "--seed", "4", "--chunk-size", "50"]
    flags += ["--v-max", "2.5", "--p-tol", "1e-5", "--threads", "1"]
    with pytest.warns(VerificationWarning, match="not a grid"):
        assert main([str(run), "--samples", "64", "--out", str(out), *flags]) == 0
    rep = read_report(out)
    assert rep["points_checked"] == 64 and rep["settings"]["sampler"]["kind"] == "sobol"
    assert rep["settings"]["sampler"]["seed"] == 4 and rep["settings"]["seed"] == 4
    assert rep["settings"]["lipschitz_pairs"] == 300 and rep["settings"]["chunk_size"] == 50
    assert rep["settings"]["v_max"] == 2.5 and rep["settings"]["p_tol"] == 1e-5
    assert rep["certificates"] == {}  # samples, not a grid
    capsys.readouterr()
    assert main([str(run), "--samples", "0", "--out", str(out), "--no-progress"]) == 2
    assert "SamplingSettings.samples" in capsys.readouterr().err


def test_verify_certify_writes_a_certificate_and_refines_with_accept(tmp_path, capsys):
    from safefilter.commands.verify import main
    from solvers.atomic_io import atomic_savez

    run = _fake_run(tmp_path)
    d = np.load(run / "data" / "D_h.npz")
    atomic_savez(
        run / "data" / "D_h_test.npz", states=d["states"], inputs=d["inputs"], safe=d["safe"]
    )
    out = tmp_path / "out"
    base = [str(run), "--certify", "--budget-s", "20", "--max-cells", "1000", "--out", str(out)]
    assert main([*base, "--no-progress"]) == 0
    cert = json.loads((out / "certificate" / "certificate.json").read_text())
    assert sum(
        cert["fractions"][k] for k in ("certified", "falsified", "undecided")
    ) == pytest.approx(1.0)
    assert (
        cert["budget"]["cells_bounded"] <= 1000 and (out / "certificate" / "report.html").exists()
    )
    before = (run / "models" / "barrier.pt").read_bytes()
    flags = ["--refine", "1", "--refine-steps", "5", "--accept", "--no-progress"]
    assert main([*base, *flags]) == 0
    ref = json.loads((out / "certificate-refined" / "refinement.json").read_text())
    assert [h["round"] for h in ref["history"]] == [0, 1]
    if ref["best_round"] > 0:
        assert (run / "models" / "barrier_before_refinement.pt").read_bytes() == before
    else:
        assert (run / "models" / "barrier.pt").read_bytes() == before
    capsys.readouterr()
    assert main([str(run), "--accept", "--no-progress"]) == 2
    # the branch-and-bound's options reach CertifySettings, which names a bad one
    for flag, value, name in (
        ("--cells-per-round", "0", "batch"),
        ("--back-substitution", "-1", "back_substitution"),
    ):
        capsys.readouterr()
        assert main([*base, flag, value, "--no-progress"]) == 2
        assert name in capsys.readouterr().err


def test_verify_certify_cap_certifies_and_installs_the_capped_barrier(tmp_path, capsys):
    """``--cap C --accept``: the certificate of min(h_θ, C) in certificate-capped/, the capped
    barrier installed with the old one kept; a bad cap and a cap without --certify fail."""
    from learning.checkpoints import load_network
    from safefilter.commands.verify import main

    run = _fake_run(tmp_path)
    out = tmp_path / "out"
    before = (run / "models" / "barrier.pt").read_bytes()
    old = load_network(run / "models" / "barrier")
    base = [str(run), "--certify", "--budget-s", "20", "--max-cells", "600", "--out", str(out)]
    assert main([*base, "--cap", "0.05", "--accept", "--no-progress"]) == 0
    cert = json.loads((out / "certificate-capped" / "certificate.json").read_text())
    assert cert["barrier"]["cap"] == 0.05
    assert not (out / "certificate").exists()
    assert (run / "models" / "barrier_before_refinement.pt").read_bytes() == before
    new = load_network(run / "models" / "barrier")
    x = torch.rand(400, new.state_dim) * 2 - 1
    u = torch.rand(400, new.input_dim) - 0.5
    with torch.no_grad():
        assert new.cap == 0.05 and torch.equal(new(x, u), torch.clamp(old(x, u), max=0.05))
    for flags in (["--cap", "-1"], ["--cap", "many"]):
        capsys.readouterr()
        assert main([*base, *flags, "--no-progress"]) == 2
        assert "cap" in capsys.readouterr().err
    assert main([str(run), "--cap", "0.05", "--no-progress"]) == 2
    assert "--cap" in capsys.readouterr().err
    # --accept with nothing to install fails before any cell is bounded
    assert main([*base, "--accept", "--no-progress"]) == 2
    assert "needs --refine or --cap" in capsys.readouterr().err


def test_verify_command_gives_the_same_report_on_local_workers(tmp_path, capsys):
    """The checking step's chunks on two worker processes (the run rebuilt in each) give the
    report a single process gives, timing and command aside."""
    from safefilter.commands.verify import main

    run = _fake_run(tmp_path)
    reports = []
    for flags in (["--executor", "serial"], ["--executor", "local", "--workers", "2"]):
        out = tmp_path / flags[1]
        common = ["--resolution", "4", "--chunk-size", "300", "--lipschitz-pairs", "200"]
        assert main([str(run), *common, "--out", str(out), "--no-progress", *flags]) == 0
        rep = read_report(out)
        reports.append({k: v for k, v in rep.items() if k not in ("timing", "command")})
    assert json.dumps(reports[0], sort_keys=True) == json.dumps(reports[1], sort_keys=True)
