"""ICBFFilter, barrier math, sets and the closed loop on the analytic vehicle."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import safefilter as sf
import solvers
from solvers import ICBFProblem, ProblemError, Status, solve

finite = st.floats(-5, 5, allow_nan=False, allow_infinity=False)


def _vehicle_filter(qp=None, **kw):
    veh = sf.Vehicle()
    kw["qp"] = None if qp is None else sf.QPOptions(**qp)
    law = sf.TrackingLaw(sf.VehicleGoToGoal(), veh.dynamics, gain=10.0)
    return veh, sf.ICBFFilter(veh.dynamics, veh.analytic_barrier(), law, dt=0.1, gamma=5.0, **kw)


def _fd_grad(f, z, eps=1e-6):
    return np.stack([(f(z + eps * e) - f(z - eps * e)) / (2 * eps) for e in np.eye(z.size)], -1)


def test_vehicle_barrier_gradients_match_finite_differences(rng) -> None:
    veh = sf.Vehicle()
    bar = veh.analytic_barrier()
    for _ in range(10):
        x = np.array([rng.uniform(0, 1), rng.uniform(0, 1), rng.uniform(-3, 3)])
        u = rng.uniform(-0.4, 0.4, 2)
        rows = bar.rows(x, u)
        assert np.allclose(rows.h, bar.values(x, u))
        assert np.allclose(rows.dh_dx, _fd_grad(lambda z: bar.values(z, u), x), atol=1e-6)
        assert np.allclose(rows.dh_du, _fd_grad(lambda z: bar.values(x, z), u), atol=1e-6)


def test_go_to_goal_jacobian_matches_finite_differences(rng) -> None:
    pol = sf.VehicleGoToGoal()
    for _ in range(10):
        x = np.array([rng.uniform(0.1, 1), rng.uniform(0.1, 1), rng.uniform(-3, 3)])
        assert np.allclose(pol.jacobian(x), _fd_grad(pol, x), atol=1e-6)
        assert np.linalg.norm(pol(x)) < 0.5


def test_double_integrator_and_acc_gradients_match_finite_differences(rng) -> None:
    di = sf.DoubleIntegrator()
    acc = sf.AdaptiveCruiseControl()
    cases = [
        (di.analytic_barrier(), np.array([0.2, 0.3, 0.1, -0.2]), np.array([0.1, 0.3])),
        (acc.analytic_barrier(), np.array([20.0, 100.0]), np.array([500.0])),
    ]
    for bar, x, u in cases:
        rows = bar.rows(x, u)
        assert np.allclose(
            rows.dh_dx, _fd_grad(lambda z: bar.rows(z, u).h, x), rtol=1e-5, atol=1e-7
        )
        assert np.allclose(
            rows.dh_du, _fd_grad(lambda z: bar.rows(x, z).h, u), rtol=1e-5, atol=1e-9
        )


def test_p_q_formula_against_manual_computation(rng) -> None:
    rows = sf.BarrierRows(np.array([0.3]), rng.standard_normal((1, 3)), rng.standard_normal((1, 2)))
    f, phi = rng.standard_normal(3), rng.standard_normal(2)
    p, q = sf.p_q(rows, f, phi, sf.LinearClassK(2.0))
    assert np.allclose(p, rows.dh_du)
    manual = -(rows.dh_dx[0] @ f + rows.dh_du[0] @ phi + 2.0 * 0.3)
    assert np.isclose(q[0], manual)


def test_soft_min_lies_below_every_row_and_has_consistent_gradient(rng) -> None:
    h = rng.uniform(-1, 1, 4)
    gx, gu = rng.standard_normal((4, 3)), rng.standard_normal((4, 2))
    r = sf.soft_min(sf.BarrierRows(h, gx, gu), beta=15.0)
    assert r.h[0] <= h.min() + 1e-12 and r.h[0] >= h.min() - np.log(4) / 15.0 - 1e-12

    # gradient of the soft-min w.r.t. h_i is softmax(-beta h): check by finite differences
    def sm(hv):
        return -np.log(np.exp(-15.0 * hv).sum()) / 15.0

    w = _fd_grad(lambda z: np.array(sm(z)), h)
    assert np.allclose(r.dh_dx[0], w @ gx, atol=1e-6)


@settings(max_examples=60, deadline=None)
@given(
    p=arrays(float, (3, 2), elements=finite),
    q=arrays(float, (3,), elements=finite),
    bound=st.floats(0.1, 5),
)
def test_feasible_solution_satisfies_rows_and_bounds_and_is_min_norm(p, q, bound) -> None:
    prob = ICBFProblem(p, q, v_lb=-bound * np.ones(2), v_ub=bound * np.ones(2))
    sol = solve(prob, "osqp_direct")
    assert np.all(np.isfinite(sol.v)) and np.all(sol.slack >= 0)
    if solvers.hard_feasible(prob):
        if sol.optimal:
            assert prob.violation(sol.v) <= 1e-6 * (1 + np.abs(q).max())
            ref = solve(prob, "quadprog") if "quadprog" in solvers.available_solvers() else sol
            if ref.optimal:
                # minimum norm: no feasible point found by the reference is smaller
                assert sol.v @ sol.v <= ref.v @ ref.v + 1e-6
        else:
            assert sol.status in (Status.SOLVER_FAILED, Status.FALLBACK)
    else:
        assert sol.status is Status.INFEASIBLE and sol.fallback


@settings(max_examples=60, deadline=None)
@given(
    p=arrays(float, (2, 2), elements=finite),
    q=arrays(float, (2,), elements=finite),
    rho=st.sampled_from([1.0, 1e2, 1e4]),
)
def test_slack_is_nonnegative_and_used_only_when_hard_problem_infeasible(p, q, rho) -> None:
    name = "quadprog" if "quadprog" in solvers.available_solvers() else "osqp_direct"
    prob = ICBFProblem(p, q, soft=[False, True], v_lb=[-3, -3], v_ub=[3, 3], slack_weight=rho)
    sol = solve(prob, name)
    assert np.all(sol.slack >= 0) and sol.slack[0] == 0
    assert np.all(np.isfinite(sol.v))
    if sol.slack.max() > 1e-9 and sol.optimal:
        assert not solvers.hard_feasible(prob.hardened)


@settings(max_examples=80, deadline=None)
@given(
    x=arrays(float, (3,), elements=st.floats(-2, 2)),
    u=arrays(float, (2,), elements=st.floats(-1, 1)),
    mode=st.sampled_from(["qp", "closed_form"]),
)
def test_filter_output_is_never_nan(x, u, mode) -> None:
    _, filt = _vehicle_filter(mode=mode)
    u_next, res = filt.step(x, u)
    assert np.all(np.isfinite(u_next)) and np.all(np.isfinite(res.v))


class _NaNBarrier:
    def rows(self, x, u):
        return sf.BarrierRows(np.array([np.nan]), np.zeros((1, 3)), np.ones((1, 2)))


def test_non_finite_model_gives_flagged_fallback_not_nan() -> None:
    veh = sf.Vehicle()
    law = sf.SimpleTrackingLaw(sf.VehicleGoToGoal())
    for mode in ("qp", "closed_form"):
        filt = sf.ICBFFilter(veh.dynamics, _NaNBarrier(), law, dt=0.1, mode=mode)
        u_next, res = filt.step(np.array([0.5, 0.5, 0.0]), np.zeros(2))
        assert np.all(np.isfinite(u_next)) and res.fallback
        assert res.status is Status.SOLVER_FAILED and "non-finite" in res.solution.message


def test_closed_form_mode_matches_qp_on_single_row(rng) -> None:
    veh = sf.Vehicle(obstacles=sf.Obstacles([[0.5, 0.5]], [0.1]))

    class OneRow:
        def rows(self, x, u):
            r = veh.analytic_barrier().rows(x, u)
            return sf.BarrierRows(r.h[:1], r.dh_dx[:1], r.dh_du[:1])

    law = sf.TrackingLaw(sf.VehicleGoToGoal(), veh.dynamics)
    a = sf.ICBFFilter(veh.dynamics, OneRow(), law, dt=0.1, gamma=5.0, mode="closed_form")
    b = sf.ICBFFilter(veh.dynamics, OneRow(), law, dt=0.1, gamma=5.0, mode="qp")
    for _ in range(20):
        x = np.array([rng.uniform(0, 1), rng.uniform(0, 1), rng.uniform(-3, 3)])
        u = rng.uniform(-0.3, 0.3, 2)
        ua, _ = a.step(x, u)
        ub, _ = b.step(x, u)
        assert np.allclose(ua, ub, atol=1e-6)


def test_paper_input_update_resets_to_policy() -> None:
    veh, filt = _vehicle_filter(mode="closed_form", input_update="paper")
    x = np.array([0.9, 0.9, 0.0])
    u_next, res = filt.step(x, np.array([0.3, -0.3]))
    pi = sf.VehicleGoToGoal()(x)
    assert np.allclose(u_next, pi + 0.1 * res.v)


def test_input_bounds_hold_on_the_next_input(rng) -> None:
    veh, filt = _vehicle_filter(
        mode="qp", qp=dict(u_lb=[-0.3, -0.2], u_ub=[0.3, 0.2], v_lb=[-5, -5], v_ub=[5, 5])
    )
    x, u = np.array([0.8, 0.7, 1.0]), np.zeros(2)
    for _ in range(30):
        u, res = filt.step(x, u)
        if res.solution.optimal:
            assert np.all(u >= np.array([-0.3, -0.2]) - 1e-6)
            assert np.all(u <= np.array([0.3, 0.2]) + 1e-6)
        x = sf.rk4_step(veh.dynamics, x, u, 0.1)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(dt=-0.1), "dt must be"),
        (dict(dt=0.1, mode="magic"), "mode must be"),
        (dict(dt=0.1, input_update="reset"), "input_update"),
        (dict(dt=0.1, mode="closed_form", qp=dict(v_lb=[-1, -1])), "takes no bounds"),
        (dict(dt=0.1, solver="not-a-solver"), "unknown solver"),
        (dict(dt=0.1, qp=dict(slack_weight=0.0)), "slack_weight"),
        (dict(dt=0.1, gamma="fast"), "gamma"),
    ],
)
def test_bad_filter_settings_raise_clear_errors(kwargs, match) -> None:
    veh = sf.Vehicle()
    law = sf.SimpleTrackingLaw(sf.VehicleGoToGoal())
    with pytest.raises(sf.SafeFilterError, match=match):
        if "qp" in kwargs:
            kwargs = {**kwargs, "qp": sf.QPOptions(**kwargs["qp"])}
        sf.ICBFFilter(veh.dynamics, veh.analytic_barrier(), law, **kwargs)


def test_wrong_model_shapes_and_state_shapes_raise() -> None:
    veh = sf.Vehicle()
    law = sf.SimpleTrackingLaw(sf.VehicleGoToGoal())
    filt = sf.ICBFFilter(lambda x, u: np.zeros(2), veh.analytic_barrier(), law, dt=0.1)
    with pytest.raises(ProblemError, match=r"dynamics\(x, u\) must return shape \(3,\)"):
        filt.step(np.zeros(3), np.zeros(2))
    _, filt = _vehicle_filter()
    filt.step(np.array([0.5, 0.5, 0.0]), np.zeros(2))
    with pytest.raises(ProblemError, match="x must have shape"):
        filt.step(np.zeros(4), np.zeros(2))
    with pytest.raises(ProblemError, match="u_lb"):
        _, bad = _vehicle_filter(qp=dict(u_lb=[0, 0, 0]))
        bad.step(np.array([0.5, 0.5, 0.0]), np.zeros(2))


def test_sets_membership_margin_sampling(rng) -> None:
    box = sf.Box([0, -1], [1, 1])
    pts = box.sample(500, rng)
    assert np.all(box.contains(pts)) and np.all(box.margin(pts) >= 0)
    assert np.isclose(box.margin(np.array([0.5, 0.0])), 0.5)
    assert box.margin(np.array([2.0, 0.0])) < 0
    ball = sf.Ball([0, 0], 0.5)
    pts = ball.sample(500, rng)
    assert np.all(np.linalg.norm(pts, axis=1) <= 0.5 + 1e-12)
    assert np.isclose(ball.margin(np.array([0.3, 0.4])), 0.0)
    bb = ball.bounding_box()
    assert np.allclose(bb.lo, [-0.5, -0.5]) and np.allclose(bb.hi, [0.5, 0.5])
    with pytest.raises(ProblemError, match="empty Box"):
        sf.Box([1, 0], [0, 1])
    with pytest.raises(ProblemError, match="radius"):
        sf.Ball([0, 0], -1.0)


def test_closed_loop_analytic_vehicle_20_starts_safe() -> None:
    veh, filt = _vehicle_filter(mode="qp")
    x0s = veh.sample_initial_states(20, np.random.default_rng(0))
    total_success = 0
    for x0 in x0s:
        traj = sf.simulate(veh, filt.step, x0, horizon=10.0, dt=0.1)
        m = sf.trajectory_metrics(veh, traj)
        assert m.collisions == 0, (x0, m)
        assert m.input_violations == 0, (x0, m)
        assert m.min_clearance > 0
        assert np.all(np.isfinite(traj.states))
        total_success += m.success
    assert total_success >= 8  # the deadlocks of docs/design.md §4 cap it; most still arrive


def test_closed_loop_regression_against_stored_reference() -> None:
    """A short seeded run compared with tests/data/vehicle_closed_loop.npz (no pickle)."""
    from pathlib import Path

    veh, filt = _vehicle_filter(mode="closed_form")
    traj = sf.simulate(veh, filt.step, np.array([0.6, 0.7, -2.5]), horizon=3.0, dt=0.1)
    ref_path = Path(__file__).parent / "data" / "vehicle_closed_loop.npz"
    ref = np.load(ref_path, allow_pickle=False)
    diff = np.abs(traj.states - ref["states"]).max()
    assert traj.states.shape == ref["states"].shape and diff < 1e-9, f"largest difference {diff}"
    assert np.abs(traj.inputs - ref["inputs"]).max() < 1e-9


def test_metrics_cost_matches_manual_sum() -> None:
    veh = sf.Vehicle()
    xs = np.array([[1.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.0, 0.0]])
    us = np.array([[1.0, 0.0], [0.5, 0.5]])
    traj = sf.Trajectory(xs, us, np.array([0, 0.1, 0.2]), np.zeros(2), 0.0, [], reached_step=2)
    m = sf.trajectory_metrics(veh, traj)
    assert np.isclose(m.cost, 1.0 + 0.25 + 0.1 * (1.0 + 0.5))
    assert m.success and m.time_to_goal == pytest.approx(0.2)
