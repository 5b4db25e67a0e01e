"""ICBFFilter, barrier math, sets and the closed loop on the analytic vehicle."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import safefilter as sf
import solvers
from solvers import ICBFProblem, ProblemError, Status, solve

finite = st.floats(-5, 5, allow_nan=False, allow_infinity=False)


def _vehicle_filter(**kw):
    veh = sf.Vehicle()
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
        mode="qp", u_lb=[-0.3, -0.2], u_ub=[0.3, 0.2], v_lb=[-5, -5], v_ub=[5, 5]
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
        (dict(dt=0.1, mode="closed_form", v_lb=[-1, -1]), "takes no bounds"),
        (dict(dt=0.1, solver="not-a-solver"), "unknown solver"),
        (dict(dt=0.1, slack_weight=0.0), "slack_weight"),
        (dict(dt=0.1, gamma="fast"), "gamma"),
    ],
)
def test_bad_filter_settings_raise_clear_errors(kwargs, match) -> None:
    veh = sf.Vehicle()
    law = sf.SimpleTrackingLaw(sf.VehicleGoToGoal())
    with pytest.raises(sf.SafeFilterError, match=match):
        sf.ICBFFilter(veh.dynamics, veh.analytic_barrier(), law, **kwargs)


def test_wrong_model_shapes_and_state_shapes_raise() -> None:
    veh = sf.Vehicle()
    law = sf.SimpleTrackingLaw(sf.VehicleGoToGoal())
    filt = sf.ICBFFilter(lambda x, u: np.zeros(2), veh.analytic_barrier(), law, dt=0.1)
    with pytest.raises(ProblemError, match="dynamics must return shape"):
        filt.step(np.zeros(3), np.zeros(2))
    _, filt = _vehicle_filter()
    filt.step(np.array([0.5, 0.5, 0.0]), np.zeros(2))
    with pytest.raises(ProblemError, match="x must have shape"):
        filt.step(np.zeros(4), np.zeros(2))
    with pytest.raises(ProblemError, match="u_lb"):
        _, bad = _vehicle_filter(u_lb=[0, 0, 0])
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


def test_input_set_guard_keeps_u_in_the_ball_and_says_so() -> None:
    veh = sf.Vehicle()

    class Jumpy:
        """A law with a huge φ: one Euler step would leave U."""

        policy = sf.VehicleGoToGoal()

        def __call__(self, x, u, f=None):
            return np.array([-20.0, 0.0])

    filt = sf.ICBFFilter(
        veh.dynamics, veh.analytic_barrier(), Jumpy(), dt=0.1, gamma=5.0, input_set=veh.input_set
    )
    u = np.array([0.3, 0.1])
    u_next, res = filt.step(np.array([0.9, 0.9, 0.0]), u)
    assert res.guarded and np.isclose(np.linalg.norm(u_next), 0.5)
    direction = (u_next - u) / np.linalg.norm(u_next - u)
    assert np.allclose(direction, [-1.0, 0.0], atol=1e-9)  # same direction, shortened
    free = sf.ICBFFilter(
        veh.dynamics, veh.analytic_barrier(), veh.tracking_law(), dt=0.1, input_set=veh.input_set
    )
    _, res = free.step(np.array([0.9, 0.9, 0.0]), np.zeros(2))
    assert not res.guarded


def test_barrier_guard_keeps_the_new_input_in_the_safe_set_and_says_so() -> None:
    """A hard reversal next to an obstacle behind the car, with γ₀Δt = 3 (the linearised
    condition then allows h to fall by 3h in one step), takes (x, u_next) out of
    {h ≥ 0} in one Euler step; the guard shortens the step to the boundary, along the
    same direction, and leaves safe steps alone."""
    veh = sf.Vehicle()
    barrier = veh.analytic_barrier(alpha=5.0)
    c, r = veh.obstacles.centers[1], float(veh.obstacles.radii[1])
    x = np.array([c[0], c[1] + r + 0.02, np.pi / 2])  # obstacle 2 cm behind, facing away

    class Reverse:
        policy = sf.VehicleGoToGoal()

        def __call__(self, x, u, f=None):
            return np.array([-4.0, 0.0])  # Δt·φ = −0.4 m/s in one step

    def make(guard: bool) -> sf.ICBFFilter:
        return sf.ICBFFilter(
            veh.dynamics,
            barrier,
            Reverse(),
            dt=0.1,
            gamma=30.0,
            mode="closed_form",
            barrier_guard=guard,
        )

    u = np.zeros(2)
    assert float(np.min(barrier.rows(x, u).h)) > 0
    unguarded, res0 = make(False).step(x, u)
    assert float(np.min(barrier.rows(x, unguarded).h)) < 0 and not res0.guarded
    u_next, res = make(True).step(x, u)
    h_next = float(np.min(barrier.rows(x, u_next).h))
    assert res.guarded and -1e-9 <= h_next < 1e-3  # on the boundary, from inside
    assert np.allclose(np.cross(u_next - u, unguarded - u), 0.0, atol=1e-12)
    assert 0 < np.linalg.norm(u_next - u) < np.linalg.norm(unguarded - u)
    calm = sf.ICBFFilter(
        veh.dynamics, barrier, veh.tracking_law(), dt=0.1, gamma=5.0, barrier_guard=True
    )
    _, res = calm.step(np.array([0.9, 0.9, 0.0]), np.zeros(2))
    assert not res.guarded


class _WallBarrier:
    """h(x, u) = clip(k(1 − x₀), −δ, δ) for ẋ = u: flat (δ) on x₀ < 1 − δ/k and a wall
    of width 2δ/k at x₀ = 1, much narrower than one step at speed 1 (the shape of a
    hinge-trained h_θ). Values and exact gradients; ∂h/∂u = 0, so the
    continuous-time condition never acts before the wall."""

    def __init__(self, k: float = 1e3, delta: float = 0.02) -> None:
        self.k, self.delta = k, delta

    def values(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.array([np.clip(self.k * (1.0 - x[0]), -self.delta, self.delta)])

    def rows(self, x: np.ndarray, u: np.ndarray) -> sf.BarrierRows:
        h = self.values(x, u)
        inside = abs(self.k * (1.0 - x[0])) < self.delta
        return sf.BarrierRows(
            h, np.array([[-self.k if inside else 0.0, 0.0]]), np.zeros((1, u.size))
        )


def _wall_filter(
    barrier: Any = None, lookahead: bool = True, margin: float = 0.0, target: float = 1.0
) -> sf.ICBFFilter:
    """The filter for ẋ = u in the plane with a law driving u to (target, 0) m/s, the
    input-set and barrier guards, and optionally the look-ahead guard with ``margin``;
    the barrier defaults to ``_WallBarrier()``."""

    def law(x: np.ndarray, u: np.ndarray, f: Any = None) -> np.ndarray:
        return 10.0 * (np.array([target, 0.0]) - u)

    return sf.ICBFFilter(
        lambda x, u: np.asarray(u, dtype=float),
        _WallBarrier() if barrier is None else barrier,
        law,
        dt=0.1,
        gamma=1.0,
        mode="closed_form",
        input_set=sf.Ball(np.zeros(2), 2.0),
        barrier_guard=True,
        lookahead_guard=lookahead,
        lookahead_margin=margin,
    )


def _run_into_wall(
    lookahead: bool, steps: int = 60, barrier: Any = None, margin: float = 0.0
) -> tuple[np.ndarray, int]:
    """Drive from x₀ = 0 toward the wall at x₀ = 1 (``_wall_filter``); returns the states
    and the number of guarded steps."""
    filt = _wall_filter(barrier, lookahead, margin)
    x, u, states, guarded = np.zeros(2), np.zeros(2), [], 0
    for _ in range(steps):
        u, res = filt.step(x, u)
        guarded += res.guarded
        x = x + 0.1 * u  # the plant is the model: ẋ = u, exact over a step
        states.append(x.copy())
    return np.array(states), guarded


def test_lookahead_guard_stops_before_a_wall_the_continuous_condition_cannot_see() -> None:
    """Without the look-ahead the state runs through the wall (x₀ > 1: h < 0); with it
    every visited state keeps h ≥ 0 (x₀ ≤ 1), the car stops within one step of the
    wall instead of short of it by more (it may go up to the wall's safe side), and
    the backing-off steps say ``guarded``."""
    plain, _ = _run_into_wall(False)
    assert plain[:, 0].max() > 1.5
    safe, guarded = _run_into_wall(True)
    barrier = _WallBarrier()
    assert all(barrier.values(x, np.zeros(2))[0] >= 0.0 for x in safe)
    assert safe[:, 0].max() <= 1.0 + 1e-12
    assert safe[-1, 0] > 1.0 - 0.1 - 0.02  # stopped at most one step short of the wall
    assert guarded > 0


def test_lookahead_guard_takes_the_backup_when_nothing_passes_and_needs_one() -> None:
    """With a drift ẋ = u + (1, 0) next to the wall, no input keeps x⁺ on the safe side,
    not even u_b: the step returns u_b itself, flagged ``guarded``. Without input_set
    or backup_input the option is refused at construction."""
    drift = np.array([1.0, 0.0])
    filt = sf.ICBFFilter(
        lambda x, u: np.asarray(u, dtype=float) + drift,
        _WallBarrier(),
        lambda x, u, f=None: np.array([10.0, 0.0]),
        dt=0.1,
        mode="closed_form",
        lookahead_guard=True,
        backup_input=np.array([0.0, 0.0]),
    )
    u_next, res = filt.step(np.array([1.0 - 1e-5, 0.0]), np.array([1.0, 0.0]))
    assert res.guarded and np.array_equal(u_next, np.zeros(2))
    with pytest.raises(ProblemError, match="backup input"):
        sf.ICBFFilter(
            lambda x, u: u, _WallBarrier(), lambda x, u, f=None: u, dt=0.1, lookahead_guard=True
        )
    wrong = sf.ICBFFilter(
        lambda x, u: np.asarray(u, dtype=float),
        _WallBarrier(),
        lambda x, u, f=None: np.zeros(2),
        dt=0.1,
        mode="closed_form",
        lookahead_guard=True,
        backup_input=np.zeros(3),
    )
    with pytest.raises(ProblemError, match=r"backup_input must have shape \(2,\)"):
        wrong.step(np.zeros(2), np.zeros(2))


class _TiltedWall(_WallBarrier):
    """The wall of ``_WallBarrier`` shifted by the input: h(x, u) = clip(k(1 − x₀) + c·u₀,
    −δ, δ). With c > kΔt driving at u₀ > 0 raises h(x⁺, u) although x⁺ moves toward the
    wall, so a candidate step can pass at x⁺ where the backup u_b = 0 would not
    (h(x⁺, 0) < 0 beyond x₀ = 1; the candidate test alone lets the state reach 1.2)."""

    def __init__(self, k: float = 10.0, delta: float = 0.02, tilt: float = 2.0) -> None:
        super().__init__(k, delta)
        self.tilt = tilt

    def values(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        raw = self.k * (1.0 - x[0]) + self.tilt * u[0]
        return np.array([np.clip(raw, -self.delta, self.delta)])

    def rows(self, x: np.ndarray, u: np.ndarray) -> sf.BarrierRows:
        h = self.values(x, u)
        inside = abs(h[0]) < self.delta
        return sf.BarrierRows(
            h,
            np.array([[-self.k if inside else 0.0, 0.0]]),
            np.array([[self.tilt if inside else 0.0, 0.0]]),
        )


def test_lookahead_guard_keeps_the_backup_input_safe_at_the_predicted_state() -> None:
    """Where driving on raises h(x, u), a step can pass for its own input while u_b
    would fail at x⁺: the guard refuses it, so every visited state keeps
    h(x, u_b) ≥ 0 (x₀ ≤ 1) and the car is never parked where u_b fails; it still
    stops within about one step of the wall."""
    barrier = _TiltedWall()
    states, _ = _run_into_wall(True, barrier=barrier)
    assert all(barrier.values(x, np.zeros(2))[0] >= 0.0 for x in states)
    assert states[:, 0].max() <= 1.0 + 1e-12
    assert states[-1, 0] > 1.0 - 0.1 - 0.02


def test_lookahead_margin_keeps_the_predicted_state_that_far_inside() -> None:
    """With μ = 0.01 (half the wall's plateau δ = 0.02) every visited state keeps
    h ≥ μ; with μ = 0 the car goes further, to h < μ; a negative μ is refused."""
    barrier = _WallBarrier(k=10.0)
    h = [
        barrier.values(x, np.zeros(2))[0]
        for x in _run_into_wall(True, barrier=barrier, margin=0.01)[0]
    ]
    assert min(h) >= 0.01 - 1e-12
    h0 = [barrier.values(x, np.zeros(2))[0] for x in _run_into_wall(True, barrier=barrier)[0]]
    assert min(h0) < 0.01
    with pytest.raises(ProblemError, match="lookahead_margin"):
        sf.ICBFFilter(
            lambda x, u: u,
            barrier,
            lambda x, u, f=None: u,
            dt=0.1,
            lookahead_guard=True,
            backup_input=np.zeros(2),
            lookahead_margin=-1.0,
        )


def test_lookahead_margin_is_relative_inside_the_band_so_the_car_can_leave_it() -> None:
    """Already inside the margin band (h(x, u_b) = 0.004 < μ = 0.01): a small step away
    from the wall (h rises to 0.009, still below μ) passes unguarded, where a fixed
    threshold μ would hold the car at u_b for ever; a small step toward the wall is
    held back so that h(x⁺, u_b) does not fall below its value now."""
    barrier = _WallBarrier(k=10.0)

    def filt(target: float) -> sf.ICBFFilter:
        return _wall_filter(barrier, margin=0.01, target=target)

    x = np.array([0.9996, 0.0])
    assert barrier.values(x, np.zeros(2))[0] == pytest.approx(0.004)
    away, res = filt(-0.005).step(x, np.zeros(2))
    assert not res.guarded and away[0] == pytest.approx(-0.005)
    toward, res = filt(0.005).step(x, np.zeros(2))
    assert res.guarded
    assert barrier.values(x + 0.1 * toward, np.zeros(2))[0] >= 0.004 - 1e-12


def test_last_passing_warm_start_keeps_the_bisection_answer() -> None:
    """A hint that is the boundary is kept after ≤ 2 tests; any other hint falls back to
    the bisection; with a monotone test every hint gives the bisection's fraction, and with
    a non-monotone one the answer is still a boundary (s passes or is 0, s + δ fails)."""
    from safefilter.filter import _last_passing

    good, bad, b = np.zeros(2), np.array([1.0, -2.0]), 6
    delta = 2.0**-b
    for threshold in (0.0, 0.013, 0.5, 0.77, 0.999):
        calls = []

        def ok(c: np.ndarray, t: float = threshold) -> bool:
            calls.append(1)
            return float(c[0]) <= t

        _, plain = _last_passing(ok, good, bad, b)
        for hint in (None, 0.0, plain, plain + delta, 0.5, 1.0 - delta, 1.0, -0.1):
            calls.clear()
            point, s = _last_passing(ok, good, bad, b, hint)
            assert s == plain
            np.testing.assert_allclose(point, good + s * (bad - good))
            if hint == plain:
                assert len(calls) <= 2

    # non-monotone: passes on [0, 0.2] and [0.5, 0.6]
    def patchy(c: np.ndarray) -> bool:
        return float(c[0]) <= 0.2 or 0.5 <= float(c[0]) <= 0.6

    for hint in (None, 0.0, 0.1875, 0.59375, 0.3, 0.9):
        _, s = _last_passing(patchy, good, bad, b, hint)
        assert s == 0.0 or patchy(good + s * (bad - good))
        assert s + delta >= 1.0 or not patchy(good + (s + delta) * (bad - good))
