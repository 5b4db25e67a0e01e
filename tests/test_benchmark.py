"""The benchmark harness on a tiny run: well-formed table, identical starts, resume."""

from __future__ import annotations

import csv
import functools
import json

import numpy as np
import pytest

from safefilter.benchmark import run_method, summarize, write_report
from safefilter.commands import benchmark as bench_cmd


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
    import safefilter.baselines as baselines

    monkeypatch.setattr(baselines, "available_baselines", lambda: [])
    keep, skipped = bench_cmd._available(["oracle", "cadrl", "learned-cf"], "/nonexistent")
    assert keep == ["oracle"]
    assert any("cadrl" in s and "pip install" in s for s in skipped)
    assert any("learned-cf" in s and "safefilter train" in s for s in skipped)
