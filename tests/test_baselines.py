"""ORCA-MAPF and CADRL baselines (docs/design.md §6): geometry, tracking laws, easy closed loops."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

import safefilter as sf
from safefilter.navigation.baselines import (
    CADRL,
    ORCAMAPF,
    QuadrotorVelocityTracker,
    VehicleVelocityTracker,
    available_baselines,
    circle_polygon,
    make_baseline,
    signed_area,
)
from safefilter.systems.obstacles import Obstacles
from safefilter.systems.quadrotor_pendulum import QuadrotorPendulum
from solvers.exceptions import MissingDependencyError, ProblemError, SolverNotFoundError

ORCA_2D = ("pyrvo", "extremitypathfinder")
ORCA_3D = ("rvo23d", "pathfinding3d")
CADRL_MODULES = ("gym", "gym_collision_avoidance")


def _need(*modules: str) -> None:
    for m in modules:
        pytest.importorskip(m, reason=f"{m} not installed (pip install 'safefilter[baselines]')")


# ------------------------------------------------------------------ geometry
@pytest.mark.parametrize("vertices", [3, 8, 24])
def test_circle_polygon_is_counter_clockwise_and_contains_the_circle(vertices: int) -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        c, r = rng.uniform(-1, 1, 2), rng.uniform(0.01, 0.5)
        poly = circle_polygon(c, r, vertices)
        assert poly.shape == (vertices, 2)
        assert signed_area(poly) > 0
        # Every edge's supporting line keeps the whole circle on its left (inside).
        a, b = poly, np.roll(poly, -1, axis=0)
        d = b - a
        cross = d[:, 0] * (c[1] - a[:, 1]) - d[:, 1] * (c[0] - a[:, 0])
        dist = cross / np.linalg.norm(d, axis=1)  # signed distance of the center, left > 0
        assert np.all(dist >= r - 1e-12)
    assert signed_area(circle_polygon([0, 0], 1.0, 4)[::-1]) < 0


def test_rvo2_blocks_the_polygon_it_is_given() -> None:
    _need("pyrvo")
    import pyrvo

    sim = pyrvo.RVOSimulator(0.1, 1.0, 10, 1.0, 1.0, 0.02, 0.4)
    sim.add_agent((0.0, 0.0))
    sim.add_obstacle([tuple(v) for v in circle_polygon([0.5, 0.0], 0.1)])
    sim.process_obstacles()
    assert not sim.query_visibility((0.0, 0.0), (1.0, 0.0), 0.0)
    assert sim.query_visibility((0.0, 0.3), (1.0, 0.3), 0.0)


# ------------------------------------------------------------ tracking laws
def test_vehicle_tracking_law_stays_in_u_and_turns_the_right_way() -> None:
    law = VehicleVelocityTracker(input_radius=0.5)
    rng = np.random.default_rng(1)
    for _ in range(2000):
        x = np.array([*rng.uniform(-1, 2, 2), rng.uniform(-4, 4)])
        w = rng.normal(scale=rng.choice([1e-9, 0.1, 1.0, 100.0]), size=2)
        u = law(x, w)
        assert u.shape == (2,) and np.all(np.isfinite(u))
        assert np.linalg.norm(u) <= 0.5
    # Forward command along the heading: no steering, so the whole ball for the speed.
    u = law(np.array([0.0, 0.0, 0.0]), np.array([1.0, 0.0]))
    assert u[0] == pytest.approx(0.5, rel=1e-5) and abs(u[1]) < 1e-12
    assert law(np.array([0.0, 0.0, 0.0]), np.array([0.2, 0.0]))[0] == pytest.approx(0.2)
    # Command behind: reverse.
    assert law(np.array([0.0, 0.0, 0.0]), np.array([-0.3, 0.0]))[0] < 0
    # Command to the left, forward or reversing: ψ̇ = v tan δ / L turns towards it.
    for w in ([0.3, 0.2], [-0.3, 0.2]):
        v, delta = law(np.array([0.0, 0.0, 0.0]), np.array(w))
        e_target = math.atan2(w[1], w[0]) if v > 0 else math.atan2(-w[1], -w[0])
        assert np.sign(v * math.tan(delta)) == np.sign(e_target)


def test_quadrotor_tracking_law_stays_in_u_and_accelerates_towards_the_command() -> None:
    qp = QuadrotorPendulum()
    law = QuadrotorVelocityTracker(qp)
    rng = np.random.default_rng(2)
    box = qp.state_box()
    for _ in range(500):
        x = rng.uniform(box.lo, box.hi)
        u = law(x, rng.normal(scale=2.0, size=3))
        assert u.shape == (4,) and np.all(np.isfinite(u))
        assert np.linalg.norm(u) <= qp.input_radius
    hover = np.zeros(16)
    assert law(hover, np.array([0.0, 0.0, 0.3]))[0] > 0  # climb: more thrust
    assert law(hover, np.array([0.0, 0.0, -0.3]))[0] < 0
    assert np.allclose(law(hover, np.zeros(3)), 0.0)


# ---------------------------------------------------------- closed loops
def _check_run(system: object, controller: object, x0: np.ndarray) -> sf.Metrics:
    traj = sf.simulate(system, controller, x0, horizon=10.0)
    m = sf.trajectory_metrics(system, traj)
    assert m.success, f"{controller.name} did not reach the goal: {m}"  # type: ignore[attr-defined]
    assert m.collisions == 0 and m.min_clearance > 0, m
    assert m.input_violations == 0, m
    return m


EASY_VEHICLE = sf.Vehicle(obstacles=Obstacles([[0.55, 0.15]], [0.08]))
EASY_START = np.array([0.8, 0.8, -2.0])


def test_orca_mapf_vehicle_easy_layout() -> None:
    _need(*ORCA_2D)
    ctrl = ORCAMAPF(EASY_VEHICLE)
    m = _check_run(EASY_VEHICLE, ctrl, EASY_START)
    assert set(m.status_counts) == {"ok"}
    assert ctrl.path is not None and np.allclose(ctrl.path[-1], 0.0)


def test_orca_mapf_path_goes_around_a_blocking_obstacle() -> None:
    _need(*ORCA_2D)
    veh = sf.Vehicle(obstacles=Obstacles([[0.4, 0.4]], [0.1]))
    ctrl = ORCAMAPF(veh)
    assert ctrl.plan([0.8, 0.8])
    path = ctrl.path
    assert path is not None and len(path) >= 3  # the straight line is blocked
    seg = np.linspace(path[:-1], path[1:], 50).reshape(-1, 2)
    assert veh.obstacles.clearance(seg).min() > 0.0


def test_cadrl_vehicle_easy_layout() -> None:
    _need(*CADRL_MODULES)
    ctrl = CADRL(EASY_VEHICLE)
    assert ctrl.name == "CADRL"
    _check_run(EASY_VEHICLE, ctrl, EASY_START)


@pytest.mark.parametrize("name", ["orca_mapf", "cadrl"])
def test_baselines_quadrotor_pendulum_easy_layout(name: str) -> None:
    _need(*(ORCA_3D if name == "orca_mapf" else CADRL_MODULES))
    qp = QuadrotorPendulum(obstacles=Obstacles([[0.5, 0.05, 0.3]], [0.1]))
    ctrl = make_baseline(name, qp)
    if name == "cadrl":
        assert "planar + altitude loop" in ctrl.name
    x0 = np.zeros(16)
    x0[:3] = [0.6, 0.6, 0.6]
    _check_run(qp, ctrl, x0)


def test_orca_mapf_replans_for_a_new_episode() -> None:
    _need(*ORCA_2D)
    ctrl = ORCAMAPF(EASY_VEHICLE)
    ctrl(EASY_START, np.zeros(2))
    first = ctrl.path
    ctrl(np.array([0.1, 0.9, 0.0]), np.zeros(2))  # a jump: another start
    assert ctrl.path is not None and first is not None
    assert np.allclose(ctrl.path[0], [0.1, 0.9]) and not np.allclose(first[0], [0.1, 0.9])


# ------------------------------------------------------- missing packages
def test_missing_orca_package_raises_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pyrvo", None)  # makes `import pyrvo` fail
    with pytest.raises(MissingDependencyError, match=r"pip install 'safefilter\[baselines\]'"):
        ORCAMAPF(sf.Vehicle())


def test_missing_cadrl_package_raises_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    from safefilter.navigation.baselines import cadrl

    cadrl.load_sa_cadrl.cache_clear()
    for name in list(sys.modules):  # also the submodules an earlier test imported
        if name == "gym_collision_avoidance" or name.startswith("gym_collision_avoidance."):
            monkeypatch.setitem(sys.modules, name, None)
    monkeypatch.setitem(sys.modules, "gym_collision_avoidance", None)
    try:
        with pytest.raises(MissingDependencyError, match="CADRL.*safefilter\\[baselines\\]"):
            CADRL(sf.Vehicle())
    finally:
        cadrl.load_sa_cadrl.cache_clear()


def test_available_baselines_and_unknown_name() -> None:
    names = available_baselines()
    assert set(names) <= {"orca_mapf", "cadrl"}
    with pytest.raises(ProblemError, match="unknown baseline"):
        make_baseline("rrt", sf.Vehicle())


def test_import_is_cheap() -> None:
    code = (
        "import sys, safefilter, safefilter.navigation.baselines\n"
        "heavy = ['torch', 'casadi', 'pyrvo', 'rvo23d', 'extremitypathfinder', 'pathfinding3d',"
        " 'gym', 'gym_collision_avoidance']\n"
        "print([m for m in heavy if m in sys.modules])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_make_baseline_with_a_missing_package_raises_the_missing_dependency_error(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setitem(sys.modules, "pyrvo", None)  # makes `import pyrvo` fail
    with pytest.raises(MissingDependencyError, match=r"pip install 'safefilter\[baselines\]'") as e:
        make_baseline("orca_mapf", sf.Vehicle())
    assert isinstance(e.value, ImportError) and not isinstance(e.value, SolverNotFoundError)
