"""safefilter.experiments.outcomes on hand-made trajectories whose class is known, and the benchmark
report's outcome table and failure figure."""

from __future__ import annotations

import numpy as np
import pytest

from safefilter.experiments.harness import outcomes_markdown, summarize, write_failure_figure
from safefilter.experiments.outcomes import OUTCOMES, classify_outcome, count_outcomes
from safefilter.systems.vehicle import Vehicle

DT = 0.1


def _line(a, b, steps: int) -> np.ndarray:
    return np.linspace(np.asarray(a, float), np.asarray(b, float), steps + 1)


@pytest.fixture(scope="module")
def vehicle() -> Vehicle:
    return Vehicle()  # obstacles at (0.25, 0.55) and (0.55, 0.25), r = 0.1


def test_each_class_on_a_known_trajectory(vehicle) -> None:
    c, r = vehicle.obstacles.centers[0], float(vehicle.obstacles.radii[0])
    # straight through the first obstacle, and on to the goal
    through = _line(c + [0.0, 0.3], [0.0, 0.0], 60)
    assert classify_outcome(vehicle, through, True, DT) == "collision"
    clear = _line([0.9, 0.9], [0.02, 0.02], 40)
    assert classify_outcome(vehicle, clear, True, DT) == "success"
    # stops 0.05 m in front of the obstacle and stays for 3 s
    front = c + [0.0, r + 0.05]
    approach = _line(front + [0.0, 0.3], front, 20)
    parked = np.vstack([approach, np.repeat(front[None], 30, axis=0)])
    assert classify_outcome(vehicle, parked, False, DT) == "deadlock"
    # stops 0.12 m beside the goal, far from every obstacle
    beside = np.vstack([_line([0.9, 0.9], [0.12, 0.0], 30), np.repeat([[0.12, 0.0]], 30, 0)])
    assert classify_outcome(vehicle, beside, False, DT) == "stall"
    # circles the goal at 0.2 m until T
    t = np.linspace(0, 10, 101)
    circling = 0.2 * np.stack([np.cos(t), np.sin(t)], axis=1) + [0.8, 0.8]
    assert classify_outcome(vehicle, circling, False, DT) == "time-out"
    away = _line([0.5, 0.9], [5.0, 5.0], 50)
    assert classify_outcome(vehicle, away, False, DT) == "diverged"
    nan = clear.copy()
    nan[-1] = np.nan
    assert classify_outcome(vehicle, nan, False, DT) == "diverged"
    crashed = through.copy()
    crashed[-5:] = np.nan  # through the obstacle, then non-finite: still a collision
    assert classify_outcome(vehicle, crashed, False, DT) == "collision"


def test_collision_takes_precedence_and_counts_cover_every_class(vehicle) -> None:
    assert count_outcomes(["success", "success", "deadlock", "weird"]) == {
        **{k: 0 for k in OUTCOMES},
        "success": 2,
        "deadlock": 1,
        "weird": 1,
    }
    with pytest.raises(ValueError, match="positions"):
        classify_outcome(vehicle, np.zeros(3), False, DT)


def test_report_tables_and_failure_figure(vehicle, tmp_path) -> None:
    def rec(outcome, pos):
        return dict(
            controller_time=1.0,
            success=outcome == "success",
            cost=1.0,
            steps=10,
            collisions=int(outcome == "collision"),
            input_violations=0,
            min_clearance=0.1,
            plant_time=0.0,
            fallbacks=0,
            finite=True,
            outcome=outcome,
            positions=pos.tolist(),
        )

    path = _line([0.9, 0.9], [0.0, 0.0], 10)
    records = {"a": [rec("success", path), rec("deadlock", path), rec("deadlock", path)]}
    rows = summarize(records)
    assert rows[0]["outcomes"]["deadlock"] == 2 and rows[0]["outcomes"]["success"] == 1
    table = outcomes_markdown(rows)
    assert "| a | 1 | 0 | 2 | 0 | 0 | 0 |" in table
    figure = write_failure_figure(vehicle, records, tmp_path)
    assert figure is not None and figure.stat().st_size > 0
    assert write_failure_figure(vehicle, {"b": [rec("success", path)]}, tmp_path) is None


def test_min_clearance_ignores_non_finite_states(vehicle) -> None:
    from safefilter.simulation import Trajectory, trajectory_metrics

    c, r = vehicle.obstacles.centers[0], float(vehicle.obstacles.radii[0])
    pos = _line(c + [0.0, r + 0.3], c + [0.0, r + 0.1], 10)
    states = np.hstack([pos, np.zeros((11, 1))])
    states[-2:] = np.nan
    traj = Trajectory(
        states=states,
        inputs=np.zeros((10, 2)),
        times=DT * np.arange(11),
        controller_times=np.zeros(10),
        plant_time=0.0,
    )
    met = trajectory_metrics(vehicle, traj)
    expected = float(np.linalg.norm(pos[8] - c) - r)  # the last finite state is the closest
    assert met.min_clearance == pytest.approx(expected)
    rows = summarize({"a": [dict(met.as_dict(), steps=10, finite=False)]})
    assert rows[0]["min_clearance"] == pytest.approx(expected)
