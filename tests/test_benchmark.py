"""The benchmark harness on a tiny run: well-formed table, identical starts, resume."""

from __future__ import annotations

import csv
import functools
import json

import numpy as np
import pytest

from safefilter.experiments import methods as bench_cmd
from safefilter.experiments.harness import run_method, summarize, write_report


def _builder(method, calls):
    calls.append(method)
    return bench_cmd.build(
        method, system_name="vehicle", obstacles=None, seed=0, run_dir=None, dt=0.1
    )


def test_tiny_benchmark_is_well_formed_identical_starts_and_resumes(tmp_path) -> None:
    pytest.importorskip("casadi")
    from safefilter.systems.registry import make_system

    system = make_system("vehicle")
    starts = system.sample_initial_states(2, np.random.default_rng([0, 0xBE7C]))
    calls: list[str] = []
    builder = functools.partial(_builder, calls=calls)
    records = {}
    for method in ("oracle", "oracle+sup", "nmpc"):
        records[method] = run_method(
            builder, method, starts, tmp_path, horizon=2.0, workers=1, progress=False
        )
    assert len(calls) == 6
    for recs in records.values():
        for i, rec in enumerate(recs):
            assert np.allclose(rec["positions"][0], starts[i][:2], atol=1e-5)
            assert rec["collisions"] == 0 and rec["input_violations"] == 0
    run_method(builder, "oracle", starts, tmp_path, horizon=2.0, workers=1, progress=False)
    assert len(calls) == 6  # resumed: nothing rerun
    rep = write_report(system, records, tmp_path, "nmpc", bench_cmd.PAPER_NAMES, ["note"], "cmd")
    rows = list(csv.DictReader((tmp_path / "summary.csv").open()))
    assert [r["method"] for r in rows] == ["oracle", "oracle+sup", "nmpc"]
    assert "| nmpc |" in rep["markdown"] and (tmp_path / "trajectories.png").stat().st_size > 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    nmpc = next(r for r in summary if r["method"] == "nmpc")
    assert nmpc["time_ratio"] == pytest.approx(1.0)


def test_summary_cost_ratio_uses_only_starts_both_complete() -> None:
    def rec(success, cost, t=1.0):
        return dict(
            controller_time=t,
            success=success,
            cost=cost,
            steps=10,
            collisions=0,
            input_violations=0,
            min_clearance=0.1,
            plant_time=0.0,
            fallbacks=0,
            finite=True,
        )

    records = {
        "a": [rec(True, 2.0), rec(True, 100.0), rec(False, 1.0)],
        "ref": [rec(True, 1.0), rec(False, 1.0), rec(True, 1.0, t=2.0)],
    }
    rows = {r["method"]: r for r in summarize(records, "ref")}
    assert rows["a"]["both_complete"] == 1
    assert rows["a"]["cost_ratio_both"] == pytest.approx(2.0)
    assert rows["a"]["time_ratio"] == pytest.approx(1.0 / (4.0 / 3.0))


def test_missing_baseline_or_run_is_skipped_with_a_message(monkeypatch) -> None:
    import safefilter.navigation.baselines as baselines

    monkeypatch.setattr(baselines, "available_baselines", lambda: [])
    keep, skipped = bench_cmd.available_methods(["oracle", "cadrl", "learned-cf"], "/nonexistent")
    assert keep == ["oracle"]
    assert any("cadrl" in s and "pip install" in s for s in skipped)
    assert any("learned-cf" in s and "safefilter train" in s for s in skipped)


def test_stale_records_are_rerun_not_reused(tmp_path) -> None:
    """A record is reused only for the same start and the same configuration (e.g. the
    same trained run): otherwise the learned rows would silently report old networks."""
    from safefilter.systems.registry import make_system

    system = make_system("vehicle")
    starts = system.sample_initial_states(2, np.random.default_rng(5))
    calls: list[str] = []
    builder = functools.partial(_builder, calls=calls)
    kw = dict(horizon=0.5, workers=1, progress=False)
    run_method(builder, "oracle", starts, tmp_path, config={"run": "a"}, **kw)
    run_method(builder, "oracle", starts, tmp_path, config={"run": "a"}, **kw)
    assert len(calls) == 2  # same config, same starts: reused
    with pytest.warns(UserWarning, match="another configuration"):
        run_method(builder, "oracle", starts, tmp_path, config={"run": "b"}, **kw)
    assert len(calls) == 4
    other = starts.copy()
    other[1, 0] += 0.1
    recs = run_method(builder, "oracle", other, tmp_path, config={"run": "b"}, **kw)
    assert len(calls) == 5  # only the changed start
    assert np.allclose(recs[1]["x0"], other[1])


def test_run_fingerprint_follows_the_trained_networks(tmp_path) -> None:
    (tmp_path / "models").mkdir()
    assert bench_cmd.run_fingerprint(tmp_path / "nowhere") is None
    (tmp_path / "run.json").write_text("{}")
    (tmp_path / "models" / "barrier.pt").write_bytes(b"one")
    first = bench_cmd.run_fingerprint(tmp_path)
    (tmp_path / "models" / "barrier.pt").write_bytes(b"two")
    assert first is not None and bench_cmd.run_fingerprint(tmp_path) != first


def test_make_system_takes_a_count_or_a_layout() -> None:
    from safefilter.systems.obstacles import Obstacles
    from safefilter.systems.registry import make_system
    from solvers.exceptions import ProblemError

    layout = Obstacles([[0.3, 0.4], [0.7, 0.6]], [0.1, 0.05])
    vehicle = make_system("vehicle", obstacles=layout, seed=5)
    assert vehicle.obstacles is layout and vehicle.name == "vehicle"
    seeded = make_system("quadrotor", obstacles=2, seed=1)
    again = make_system("quadrotor", obstacles=seeded.obstacles)
    np.testing.assert_array_equal(again.obstacles.centers, seeded.obstacles.centers)
    with pytest.raises(ProblemError, match="3-D"):
        make_system("quadrotor", obstacles=layout)
