"""NMPC (CasADi): the expert reaches the goal, the baseline is safe, failures are flagged,
plans are consistent with the model, and the warm start works."""

from __future__ import annotations

import numpy as np
import pytest

from safefilter import DoubleIntegrator, ProblemError, Vehicle, simulate, trajectory_metrics
from safefilter.integrators import rk4_step
from safefilter.systems.quadrotor import Quadrotor
from safefilter.systems.quadrotor_pendulum import QuadrotorPendulum
from solvers.exceptions import SolverNotFoundError

ca = pytest.importorskip("casadi")
from safefilter.navigation.nmpc import NMPC, STATUSES, casadi_dynamics_of  # noqa: E402


@pytest.fixture(scope="module")
def vehicle():
    return Vehicle()


@pytest.fixture(scope="module")
def vehicle_starts(vehicle):
    return vehicle.sample_initial_states(3, np.random.default_rng(2024))


def test_expert_brings_the_vehicle_to_the_goal(vehicle, vehicle_starts):
    ctrl = NMPC(vehicle, dt=0.1, horizon=20, constraints="expert")
    for x0 in vehicle_starts[:2]:
        ctrl.reset()
        traj = simulate(vehicle, ctrl, x0, horizon=10.0, dt=0.1)
        assert traj.reached_step is not None, f"expert did not reach the goal from {x0}"
        assert np.linalg.norm(traj.states[-1, :2]) <= 0.05
        assert set(traj.statuses) == {"solved"}


def test_input_expert_keeps_u_in_the_ball_and_ignores_the_obstacles(vehicle, vehicle_starts):
    """constraints="input": the expert with the input set but no obstacle rows; the plain
    expert leaves the ball on the same starts (it drives at up to ~3 m/s)."""
    bounded = NMPC(vehicle, constraints="input")
    free = NMPC(vehicle, constraints="expert")
    for x0 in vehicle_starts[:2]:
        bounded.reset()
        free.reset()
        inside = simulate(vehicle, bounded, x0, horizon=10.0, dt=0.1)
        outside = simulate(vehicle, free, x0, horizon=2.0, dt=0.1)
        assert np.linalg.norm(inside.inputs, axis=1).max() <= 0.5 + 1e-6
        assert np.linalg.norm(outside.inputs, axis=1).max() > 0.6
        assert set(inside.statuses) == {"solved"}
    # no obstacle constraints: the plan toward the goal may cross an obstacle disc
    c = vehicle.obstacles.centers[0]
    x0 = np.array([c[0], c[1] + 0.2, -np.pi / 2])  # right above it, facing it
    bounded.reset()
    traj = simulate(vehicle, bounded, x0, horizon=3.0, dt=0.1)
    assert trajectory_metrics(vehicle, traj).collisions > 0


def test_baseline_never_collides_and_keeps_the_input_in_the_ball(vehicle, vehicle_starts):
    ctrl = NMPC(vehicle, constraints="baseline")
    reached = 0
    for x0 in vehicle_starts:
        ctrl.reset()
        traj = simulate(vehicle, ctrl, x0, horizon=10.0, dt=0.1)
        metrics = trajectory_metrics(vehicle, traj)
        assert metrics.collisions == 0 and metrics.min_clearance > 0
        assert np.linalg.norm(traj.inputs, axis=1).max() <= 0.5 + 1e-6
        assert metrics.input_violations == 0
        assert set(traj.statuses) <= set(STATUSES)
        reached += traj.reached_step is not None
    assert reached >= 2


@pytest.mark.slow
def test_baseline_plans_respect_the_model_and_every_constraint():
    """For every system: x_0 = x̂, x_{k+1} = RK4(x_k, u_k) of the *numeric* model, obstacles
    and input ball respected along the whole plan; policy(x) is the plan's first input."""
    for sysm in (Vehicle(), Quadrotor(), QuadrotorPendulum()):
        ctrl = NMPC(sysm, constraints="baseline")
        x0 = sysm.sample_initial_states(1, np.random.default_rng(5))[0]
        u, info = ctrl(x0, np.zeros(sysm.input_dim))
        assert info.status == "solved" and not info.fallback, info.solver_status
        assert info.solve_time > 0 and info.max_violation <= 1e-6
        xs, us = info.plan_states, info.plan_inputs
        assert xs.shape == (21, sysm.state_dim) and us.shape == (20, sysm.input_dim)
        np.testing.assert_allclose(xs[0], x0, atol=1e-9)
        np.testing.assert_array_equal(u, us[0])
        for k in range(20):
            np.testing.assert_allclose(
                xs[k + 1], rk4_step(sysm.dynamics, xs[k], us[k], 0.1), atol=1e-6
            )
        assert np.all(sysm.obstacles.clearance(sysm.position(xs[1:])) > 0)
        assert np.all(np.linalg.norm(us, axis=1) <= 0.5)
        ctrl.reset()
        np.testing.assert_allclose(ctrl.policy(x0), us[0], atol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("system_cls", [Quadrotor, QuadrotorPendulum])
def test_expert_brings_the_quadrotors_to_the_goal(system_cls):
    sysm = system_cls()
    ctrl = NMPC(sysm, constraints="expert")
    x0 = sysm.sample_initial_states(1, np.random.default_rng(6))[0]
    traj = simulate(sysm, ctrl, x0, horizon=10.0, dt=0.1)
    assert traj.reached_step is not None
    assert set(traj.statuses) == {"solved"}
    assert np.all(np.isfinite(traj.states))


def test_a_failed_solve_returns_the_flagged_safe_stop(vehicle, vehicle_starts):
    x0 = vehicle_starts[0]
    ctrl = NMPC(vehicle, constraints="baseline", solver_options={"max_iter": 1})
    u, info = ctrl(x0, np.array([0.3, 0.1]))
    assert info.status == "failed-safe-stop" and info.fallback and not info.success
    np.testing.assert_array_equal(u, np.zeros(2))
    assert info.solver_status == "Maximum_Iterations_Exceeded"
    traj = simulate(vehicle, ctrl, x0, horizon=0.5, dt=0.1)
    assert set(traj.statuses) == {"failed-safe-stop"}
    np.testing.assert_array_equal(traj.states[-1], x0)  # the vehicle stood still
    hover = NMPC(
        Quadrotor(),
        constraints="baseline",
        solver_options={"max_iter": 1},
        safe_stop=np.array([0.1, 0.0, 0.0, 0.0]),
    )
    u, info = hover(np.r_[0.5, 0.5, 0.9, np.zeros(9)])
    assert info.fallback
    np.testing.assert_array_equal(u, [0.1, 0.0, 0.0, 0.0])


def test_warm_start_cuts_iterations_and_reset_forgets_it(vehicle, vehicle_starts):
    ctrl = NMPC(vehicle, constraints="baseline")
    x0 = vehicle_starts[1]
    _, cold = ctrl(x0)
    _, warm = ctrl(cold.plan_states[1])  # exactly where the plan said we would be
    assert warm.status == "solved" and warm.iterations < cold.iterations
    ctrl.reset()
    _, again = ctrl(x0)
    assert again.iterations == cold.iterations


def test_symbolic_dynamics_transcriptions_match_the_numeric_models():
    rng = np.random.default_rng(7)
    for sysm in (Vehicle(), DoubleIntegrator(), Quadrotor(), QuadrotorPendulum()):
        f = casadi_dynamics_of(sysm)
        xs, us = ca.SX.sym("x", sysm.state_dim), ca.SX.sym("u", sysm.input_dim)
        fun = ca.Function("f", [xs, us], [f(xs, us)])
        x, u = rng.uniform(-0.5, 0.5, sysm.state_dim), rng.uniform(-0.4, 0.4, sysm.input_dim)
        np.testing.assert_allclose(np.asarray(fun(x, u)).ravel(), sysm.dynamics(x, u), rtol=1e-12)


def test_argument_errors_are_clear(vehicle):
    with pytest.raises(ProblemError, match="constraints"):
        NMPC(vehicle, constraints="obstacles-only")
    with pytest.raises(ProblemError, match="horizon"):
        NMPC(vehicle, horizon=0)
    with pytest.raises(ProblemError, match="dt"):
        NMPC(vehicle, dt=-0.1)
    with pytest.raises(ProblemError, match="Q"):
        NMPC(vehicle, Q=np.ones((2, 2)))
    with pytest.raises(SolverNotFoundError, match="no-such-solver"):
        NMPC(vehicle, solver="no-such-solver")
    with pytest.raises(ProblemError, match="casadi_dynamics"):
        NMPC(type("Blob", (), {"name": "blob", "state_dim": 2, "input_dim": 1})())
    ctrl = NMPC(vehicle, horizon=5)
    with pytest.raises(ProblemError, match="x must have shape"):
        ctrl(np.zeros(4))


@pytest.mark.skipif(not ca.has_nlpsol("fatrop"), reason="casadi built without fatrop")
def test_fatrop_agrees_with_ipopt_on_the_vehicle(vehicle, vehicle_starts):
    x0 = vehicle_starts[0]
    u_ipopt, info_ipopt = NMPC(vehicle, constraints="baseline")(x0)
    u_fatrop, info_fatrop = NMPC(vehicle, constraints="baseline", solver="fatrop")(x0)
    assert info_ipopt.status == info_fatrop.status == "solved", info_fatrop.solver_status
    assert info_fatrop.cost == pytest.approx(info_ipopt.cost, rel=1e-4)
    np.testing.assert_allclose(u_fatrop, u_ipopt, atol=1e-3)
