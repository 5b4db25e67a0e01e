"""Quadrotor and quadrotor-pendulum models, their analytic ICBFs, nominal controllers, the
system registry, and a closed-loop smoke test of the ICBF filter on the quadrotor."""

from __future__ import annotations

import pickle
import subprocess
import sys

import numpy as np
import pytest

from safefilter import ICBFFilter, ProblemError, TrackingLaw, simulate, trajectory_metrics
from safefilter.integrators import rk4_step
from safefilter.systems.obstacles import PAPER_VEHICLE_OBSTACLES, Obstacles
from safefilter.systems.quadrotor import Quadrotor, rotation_terms
from safefilter.systems.quadrotor_pendulum import QuadrotorPendulum
from safefilter.systems.registry import SYSTEM_NAMES, make_system

pytest.importorskip("casadi")

G = 9.81
E3 = np.array([0.0, 0.0, 1.0])


def rot(x: np.ndarray) -> np.ndarray:
    return np.array(rotation_terms(x[6], x[7], x[8], np), dtype=float)


def random_states(system, count: int, rng: np.random.Generator) -> np.ndarray:
    """Random states inside a moderate box (no gimbal lock, cable well below horizontal)."""
    x = rng.uniform(-0.6, 0.6, size=(count, system.state_dim))
    x[:, :3] = rng.uniform(0.0, 1.0, size=(count, 3))
    return x


@pytest.fixture(scope="module", params=["quadrotor", "quadrotor_pendulum"])
def system(request):
    return Quadrotor() if request.param == "quadrotor" else QuadrotorPendulum()


# ---------------------------------------------------------------- dynamics
def test_hover_is_an_equilibrium_anywhere(system):
    rng = np.random.default_rng(1)
    x = np.zeros((5, system.state_dim))
    x[:, :3] = rng.uniform(-1, 1, size=(5, 3))
    x[:, 8] = rng.uniform(-np.pi, np.pi, size=5)  # yaw does not matter at hover
    f = system.dynamics(x, np.zeros(4))
    np.testing.assert_allclose(f, 0.0, atol=1e-12)


def test_batched_dynamics_equal_a_loop_and_broadcast(system):
    rng = np.random.default_rng(2)
    x = random_states(system, 6, rng)
    u = rng.uniform(-0.5, 0.5, size=(6, 4))
    batched = system.dynamics(x, u)
    loop = np.array([system.dynamics(x[i], u[i]) for i in range(6)])
    np.testing.assert_array_equal(batched, loop)
    grid = system.dynamics(x.reshape(2, 3, -1), u[0])  # one u for all states
    np.testing.assert_allclose(
        grid.reshape(6, -1), np.array([system.dynamics(xi, u[0]) for xi in x]), rtol=1e-15
    )
    assert system.dynamics(x.astype(np.float32), u.astype(np.float32)).dtype == np.float32


def test_casadi_dynamics_equal_numpy(system):
    import casadi as ca

    xs, us = ca.SX.sym("x", system.state_dim), ca.SX.sym("u", 4)
    fun = ca.Function("f", [xs, us], [system.casadi_dynamics(xs, us)])
    rng = np.random.default_rng(3)
    for x, u in zip(random_states(system, 5, rng), rng.uniform(-0.5, 0.5, (5, 4))):
        np.testing.assert_allclose(
            np.asarray(fun(x, u)).ravel(), system.dynamics(x, u), rtol=1e-12, atol=1e-12
        )


def test_bad_shapes_raise_problem_error(system):
    with pytest.raises(ProblemError, match="x must have shape"):
        system.dynamics(np.zeros(system.state_dim - 1), np.zeros(4))
    with pytest.raises(ProblemError, match="u must have shape"):
        system.dynamics(np.zeros(system.state_dim), np.zeros(3))


def test_quadrotor_acceleration_is_thrust_along_body_z_minus_gravity():
    """At rest (v_b = 0, ω = 0) the inertial acceleration R v̇_b is F/m R e₃ − g e₃."""
    quad = Quadrotor()
    rng = np.random.default_rng(4)
    for _ in range(5):
        x = np.zeros(12)
        x[6:9] = rng.uniform(-0.7, 0.7, 3)
        u = rng.uniform(-0.5, 0.5, 4)
        f = quad.dynamics(x, u)
        thrust = quad.mass * G * (1 + u[0])
        R = rot(x)
        np.testing.assert_allclose(R @ f[3:6], thrust / quad.mass * R[:, 2] - G * E3, atol=1e-12)
    # u_F = −1: no thrust, free fall at g straight down, whatever the attitude
    x = np.zeros(12)
    x[6:9] = [0.3, -0.2, 1.0]
    np.testing.assert_allclose(
        rot(x) @ quad.dynamics(x, np.array([-1.0, 0, 0, 0]))[3:6], -G * E3, atol=1e-12
    )


def test_euler_rates_match_the_rotation_convention():
    """R(η + ε η̇) ≈ R(η) exp(ε [ω]×): the Euler-rate matrix W belongs to R = R_z R_y R_x."""
    quad = Quadrotor()
    rng = np.random.default_rng(5)
    eps = 1e-6
    for _ in range(5):
        x = np.zeros(12)
        x[6:9] = rng.uniform(-0.8, 0.8, 3)
        x[9:12] = rng.uniform(-1, 1, 3)
        eta_dot = quad.dynamics(x, np.zeros(4))[6:9]
        xp, xm = x.copy(), x.copy()
        xp[6:9] += eps * eta_dot
        xm[6:9] -= eps * eta_dot
        r_dot = (rot(xp) - rot(xm)) / (2 * eps)
        p, q, r = x[9:12]
        skew = np.array([[0, -r, q], [r, 0, -p], [-q, p, 0]])
        np.testing.assert_allclose(r_dot, rot(x) @ skew, atol=1e-8)


def test_torque_free_rotation_conserves_rotational_energy():
    quad = Quadrotor()
    J = np.array(quad.inertia)
    rng = np.random.default_rng(6)
    x = random_states(quad, 5, rng)
    om_dot = quad.dynamics(x, np.zeros((5, 4)))[:, 9:12]
    np.testing.assert_allclose(((J * x[:, 9:12]) * om_dot).sum(-1), 0.0, atol=1e-12)
    # a unit torque input gives τ = torque_scale about that axis
    u = np.array([0.0, 1.0, 0.0, 0.0])
    assert quad.dynamics(np.zeros(12), u)[9] == pytest.approx(quad.torque_scale[0] / J[0])


# ------------------------------------------------------------- pendulum model
def _fd_along(fun, x, f, eps=1e-6):
    return (fun(x + eps * f) - fun(x - eps * f)) / (2 * eps)


def test_pendulum_energy_rate_is_thrust_and_torque_power():
    """dE/dt = f·ṗ + ω·τ: the cable does no net work, gravity is conservative."""
    sysm = QuadrotorPendulum()
    rng = np.random.default_rng(7)
    for x, u in zip(random_states(sysm, 8, rng), rng.uniform(-0.5, 0.5, (8, 4))):
        f = sysm.dynamics(x, u)
        thrust = sysm.hover_thrust * (1 + u[0])
        power = thrust * rot(x)[:, 2] @ sysm.velocity(x) + x[9:12] @ (
            np.array(sysm.torque_scale) * u[1:]
        )
        assert _fd_along(sysm.energy, x, f) == pytest.approx(power, rel=1e-6, abs=1e-7)


def test_pendulum_free_fall_conserves_energy_over_a_rollout():
    sysm = QuadrotorPendulum()
    x = np.zeros(16)
    x[3:6] = [0.3, -0.2, 0.5]
    x[6:9] = [0.2, -0.1, 0.4]
    x[9:12] = [0.5, -0.3, 0.2]
    x[12:16] = [0.3, -0.2, 0.8, -0.5]
    u = np.array([-1.0, 0.0, 0.0, 0.0])  # no thrust, no torque
    e0 = sysm.energy(x)
    for _ in range(200):
        x = rk4_step(sysm.dynamics, x, u, 0.005)
    assert abs(sysm.energy(x) - e0) <= 1e-7 * max(1.0, abs(e0))


def test_pendulum_cable_pulls_along_itself_and_momentum_balances():
    """m_L(p̈_L + g e₃) ∥ s (a cable only pulls along its length, toward the airframe), and
    d/dt(m_Q ṗ + m_L ṗ_L) = f − M g e₃ (the tension is internal)."""
    sysm = QuadrotorPendulum()
    rng = np.random.default_rng(8)
    for x, u in zip(random_states(sysm, 6, rng), rng.uniform(-0.5, 0.5, (6, 4))):
        f = sysm.dynamics(x, u)
        acc_load = _fd_along(sysm.load_velocity, x, f)
        acc_quad = _fd_along(sysm.velocity, x, f)
        s = (sysm.load_position(x) - x[:3]) / sysm.cable_length
        assert np.linalg.norm(s) == pytest.approx(1.0)
        cable = sysm.load_mass * (acc_load + G * E3)
        np.testing.assert_allclose(np.cross(cable, s), 0.0, atol=1e-6)
        assert sysm.tension(x, u) == pytest.approx(-cable @ s, rel=1e-6)
        thrust = sysm.hover_thrust * (1 + u[0]) * rot(x)[:, 2]
        momentum_rate = sysm.mass * acc_quad + sysm.load_mass * acc_load
        np.testing.assert_allclose(momentum_rate, thrust - sysm.total_mass * G * E3, atol=1e-6)
    assert sysm.tension(np.zeros(16), np.zeros(4)) == pytest.approx(sysm.load_mass * G)


def test_pendulum_with_a_vanishing_load_is_the_quadrotor():
    quad = Quadrotor()
    light = QuadrotorPendulum(load_mass=1e-9)
    rng = np.random.default_rng(9)
    x = random_states(light, 5, rng)
    u = rng.uniform(-0.5, 0.5, (5, 4))
    np.testing.assert_allclose(light.dynamics(x, u)[:, :12], quad.dynamics(x[:, :12], u), atol=1e-7)


# ------------------------------------------------------------------ barrier
def _near_obstacle_states(system, count, rng):
    """States whose position lies 0.02–0.3 m outside an obstacle surface."""
    obs = system.obstacles
    x = random_states(system, count, rng)
    for j in range(count):
        i = j % obs.count
        d = rng.standard_normal(3)
        d /= np.linalg.norm(d)
        x[j, :3] = obs.centers[i] + (obs.radii[i] + rng.uniform(0.02, 0.3)) * d
    return x


def test_barrier_gradients_match_central_differences(system):
    bar = system.analytic_barrier(alpha=(2.0, 3.0))
    rng = np.random.default_rng(10)
    xs = _near_obstacle_states(system, 4, rng)
    eps = 1e-6
    for x, u in zip(xs, rng.uniform(-0.4, 0.4, (4, 4))):
        rows = bar.rows(x, u)
        k = system.obstacles.count + 1
        assert rows.h.shape == (k,)
        assert rows.dh_dx.shape == (k, system.state_dim) and rows.dh_du.shape == (k, 4)
        for j in range(system.state_dim):
            d = np.zeros_like(x)
            d[j] = eps
            fd = (bar.rows(x + d, u).h - bar.rows(x - d, u).h) / (2 * eps)
            np.testing.assert_allclose(rows.dh_dx[:, j], fd, rtol=1e-5, atol=1e-5)
        for j in range(4):
            d = np.zeros(4)
            d[j] = eps
            fd = (bar.rows(x, u + d).h - bar.rows(x, u - d).h) / (2 * eps)
            np.testing.assert_allclose(rows.dh_du[:, j], fd, rtol=1e-5, atol=1e-5)
        # obstacle rows act through the thrust only (docs/design.md §4)
        np.testing.assert_array_equal(rows.dh_du[:-1, 1:], 0.0)
        assert np.all(rows.dh_du[:-1, 0] != 0.0)
        # the input row
        assert rows.h[-1] == pytest.approx(0.25 - u @ u)
        np.testing.assert_allclose(rows.dh_du[-1], -2 * u)
        np.testing.assert_array_equal(rows.dh_dx[-1], 0.0)
    assert bar.order == 2


def test_quadrotor_barrier_is_the_second_order_chain():
    """h_i = 2‖ṗ‖² + 2e·p̈ + (α₀+α₁)·2e·ṗ + α₀α₁(‖e‖² − r²), p̈ = F/m R e₃ − g e₃, written out."""
    quad = Quadrotor()
    a0, a1, margin = 2.0, 3.0, 1e-4
    bar = quad.analytic_barrier(alpha=(a0, a1), margin=margin)
    rng = np.random.default_rng(11)
    for x, u in zip(_near_obstacle_states(quad, 5, rng), rng.uniform(-0.4, 0.4, (5, 4))):
        R = rot(x)
        pd = R @ x[3:6]
        pdd = G * (1 + u[0]) * R[:, 2] - G * E3
        e = x[:3] - quad.obstacles.centers
        b0 = (e * e).sum(1) - (quad.obstacles.radii + margin) ** 2
        expected = 2 * pd @ pd + 2 * e @ pdd + (a0 + a1) * 2 * e @ pd + a0 * a1 * b0
        np.testing.assert_allclose(bar.rows(x, u).h[:-1], expected, rtol=1e-12, atol=1e-12)


def test_barrier_values_are_batched_rows_and_survive_pickling(system):
    bar = system.analytic_barrier()
    rng = np.random.default_rng(12)
    x = _near_obstacle_states(system, 6, rng)
    u = rng.uniform(-0.5, 0.5, (6, 4))
    vals = bar.values(x.reshape(2, 3, -1), u.reshape(2, 3, -1))
    assert vals.shape == (2, 3, system.obstacles.count + 1)
    loop = np.array([bar.rows(x[i], u[i]).h for i in range(6)])
    np.testing.assert_allclose(vals.reshape(6, -1), loop, rtol=1e-12)
    clone = pickle.loads(pickle.dumps(bar))
    np.testing.assert_array_equal(clone.rows(x[0], u[0]).h, loop[0])
    # at rest, level, hovering: h_i = α² b₀ > 0 outside the obstacle
    x0 = system.sample_initial_states(1, rng)[0]
    assert np.all(bar.rows(x0, np.zeros(4)).h > 0)


def test_barrier_argument_checks():
    quad = Quadrotor()
    with pytest.raises(ProblemError, match="alpha"):
        quad.analytic_barrier(alpha=-1.0)
    with pytest.raises(ProblemError, match="margin"):
        quad.analytic_barrier(margin=-0.1)
    with pytest.raises(ProblemError, match="x must have shape"):
        quad.analytic_barrier().rows(np.zeros(11), np.zeros(4))
    with pytest.raises(ProblemError, match="obstacles"):
        Quadrotor(obstacles=PAPER_VEHICLE_OBSTACLES)  # circles, not spheres
    with pytest.raises(ProblemError, match="load_mass"):
        QuadrotorPendulum(load_mass=0.0)


# ---------------------------------------------------------- starts, nominal
def test_initial_states_at_rest_level_in_unit_cube_and_clear(system):
    x = system.sample_initial_states(50, np.random.default_rng(13))
    assert x.shape == (50, system.state_dim)
    assert np.all((x[:, :3] >= 0) & (x[:, :3] <= 1))
    np.testing.assert_array_equal(x[:, 3:], 0.0)
    assert np.all(system.obstacles.clearance(x[:, :3]) > 0.05)
    again = system.sample_initial_states(50, np.random.default_rng(13))
    np.testing.assert_array_equal(x, again)


def test_nominal_stays_inside_the_input_ball_and_reaches_the_goal(system):
    nominal = system.nominal()
    rng = np.random.default_rng(14)
    far = random_states(system, 200, rng) * 5.0
    assert max(np.linalg.norm(nominal(x)) for x in far) < 0.5
    np.testing.assert_allclose(nominal(np.zeros(system.state_dim)), 0.0, atol=1e-12)
    x = random_states(system, 1, rng)[0]
    jac = nominal.jacobian(x)
    assert jac.shape == (4, system.state_dim)
    d = rng.standard_normal(system.state_dim) * 1e-4
    np.testing.assert_allclose(nominal(x + d) - nominal(x), jac @ d, atol=1e-7)
    for x0 in system.sample_initial_states(2, np.random.default_rng(15)):
        traj = simulate(system, lambda x, u: (nominal(x), None), x0, horizon=10.0, dt=0.1)
        assert traj.reached_step is not None, f"nominal did not reach the goal from {x0[:3]}"


# ----------------------------------------------------------------- registry
def test_registry_builds_every_named_system_with_its_default_layout():
    assert set(SYSTEM_NAMES) == {"vehicle", "quadrotor", "quadrotor_pendulum", "double_integrator"}
    vehicle = make_system("vehicle")
    np.testing.assert_array_equal(vehicle.obstacles.centers, PAPER_VEHICLE_OBSTACLES.centers)
    for name, n in (("quadrotor", 12), ("quadrotor_pendulum", 16)):
        sysm = make_system(name)
        assert sysm.name == name and sysm.state_dim == n
        assert sysm.obstacles.count == 3 and sysm.obstacles.dim == 3
        same = make_system(name, seed=0)
        np.testing.assert_array_equal(sysm.obstacles.centers, same.obstacles.centers)
        other = make_system(name, seed=1)
        assert not np.allclose(sysm.obstacles.centers, other.obstacles.centers)
    five = make_system("vehicle", obstacles=5, seed=3)
    assert five.obstacles.count == 5 and five.obstacles.dim == 2
    free = make_system("quadrotor", obstacles=0)
    assert free.obstacles.count == 0
    assert make_system("double_integrator").name == "double_integrator"


def test_registry_rejects_unknown_names_and_bad_counts():
    with pytest.raises(ProblemError, match="quadrotor_pendulum"):
        make_system("helicopter")
    with pytest.raises(ProblemError, match="obstacles"):
        make_system("quadrotor", obstacles=-1)
    with pytest.raises(ProblemError, match="obstacles"):
        make_system("quadrotor", obstacles=2.5)  # type: ignore[arg-type]


def test_importing_the_systems_loads_neither_casadi_nor_torch():
    code = (
        "import sys, safefilter, safefilter.systems.registry, safefilter.navigation.nmpc; "
        "print('casadi' in sys.modules, 'torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


# --------------------------------------------------------- closed loop smoke
def test_icbf_filter_on_the_quadrotor_closed_loop_smoke():
    """The ICBF filter with the analytic high-order barrier and the PD nominal, 3 s from a
    seeded start placed behind an obstacle: finite, inside U, clear of the obstacles."""
    quad = Quadrotor(obstacles=Obstacles([[0.5, 0.5, 0.45]], [0.12]))
    nominal = quad.nominal()
    law = TrackingLaw(nominal, quad.dynamics)
    flt = ICBFFilter(quad.dynamics, quad.analytic_barrier(), law, dt=0.1, gamma=5.0)
    x0 = np.zeros(12)
    x0[:3] = [0.9, 0.9, 0.75]  # the straight line to the goal passes through the obstacle
    traj = simulate(quad, flt, x0, horizon=3.0, dt=0.1)
    metrics = trajectory_metrics(quad, traj)
    assert np.all(np.isfinite(traj.states)) and np.all(np.isfinite(traj.inputs))
    assert len(traj.inputs) == 30
    assert metrics.input_violations == 0, np.linalg.norm(traj.inputs, axis=1).max()
    assert metrics.collisions == 0 and metrics.min_clearance > 0
    assert metrics.fallbacks == 0, metrics.status_counts
    # the filter was active: the nominal alone flies closer to the obstacle
    free = simulate(quad, lambda x, u: (nominal(x), None), x0, horizon=3.0, dt=0.1)
    assert metrics.min_clearance > trajectory_metrics(quad, free).min_clearance
