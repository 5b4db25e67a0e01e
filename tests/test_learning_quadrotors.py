"""The whole learning pipeline on the ``small`` preset for both quadrotors (it runs in
CI). Quality is reported, not asserted: these checks are that every
stage produces its outputs and that the analytic oracle stays safe and finite."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("casadi")


@pytest.mark.slow
@pytest.mark.parametrize("system", ["quadrotor", "quadrotor_pendulum"])
def test_small_pipeline_runs_end_to_end(system: str, tmp_path) -> None:
    import torch

    from learning.checkpoints import load_run
    from learning.pipeline import run_pipeline

    torch.set_num_threads(1)
    out = tmp_path / system
    run_pipeline(system=system, preset="small", out=out, seed=0)
    metrics = json.loads((out / "metrics.json").read_text())
    for name in ("D_F", "D_c", "D_h", "D_h_test"):
        assert (out / "data" / f"{name}.npz").exists()
    assert all((out / f).exists() for f in metrics["figures"])
    run = load_run(out)
    n, m = run.system.state_dim, run.system.input_dim
    x, u = torch.zeros(3, n), torch.zeros(3, m)
    assert run.barrier(x, u).shape == (3,) and run.dynamics(x, u).shape == (3, n)
    # The analytic oracle brakes along the thrust axis only (docs/design.md §4), so a collision
    # is possible and is reported, not asserted away; its trajectories stay finite.
    oracle = metrics["closed_loop"]["oracle (true F, analytic h, nominal)"]
    assert oracle["non_finite_trajectories"] == 0 and oracle["starts"] == 20
    for row in metrics["closed_loop"].values():
        assert np.isfinite(row["controller_time_per_trajectory_s"])


@pytest.mark.parametrize("system", ["quadrotor", "quadrotor_pendulum"])
def test_stabilised_exploration_keeps_random_input_data_in_the_box(system: str) -> None:
    """D_F for the quadrotors adds the noise to the go-to-goal law aimed at random
    waypoints; the same noise open loop drifts out of the state box (the reason for
    the feedback), and with feedback the recorded inputs are more than the noise."""
    import dataclasses

    from learning.draws import random_input_trajectories
    from learning.presets import get_preset
    from safefilter.systems.registry import make_system

    sysm = make_system(system)
    settings = get_preset("paper").data
    rng = np.random.default_rng
    closed = random_input_trajectories(sysm, 8, settings, rng(3))
    open_loop = random_input_trajectories(
        sysm, 8, dataclasses.replace(settings, random_feedback=False), rng(3)
    )
    box = sysm.state_box()
    pos_hi = np.asarray(box.hi)[:3]

    def worst(states: np.ndarray) -> float:
        return float(np.nanmax(np.abs(states[:, :, :3]) - pos_hi))

    assert closed["valid"].all()
    assert worst(closed["states"]) < 0.5  # within 0.5 m of the box everywhere
    assert worst(open_loop["states"]) > 1.0
    noise = sysm.random_input_scale * settings.random_input_bound
    assert np.abs(closed["inputs"]).max() > noise  # the feedback part is present
    # the waypoints move the airframe: the trajectories do not all sit at the goal
    spread = np.linalg.norm(closed["states"][:, -1, :3] - closed["states"][:, 0, :3], axis=-1)
    assert np.median(spread) > 0.1
