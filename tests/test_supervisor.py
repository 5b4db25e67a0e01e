"""The deadlock supervisor: detection, escape geometry, and its effect in closed loop."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

import safefilter as sf
from safefilter.navigation.supervisor import (
    ROLLOUT_ANGLES,
    ROLLOUT_SCALES,
    DeadlockSupervisor,
    EscapeRule,
    GoalSwitchingPolicy,
    StallDetector,
)
from solvers import ProblemError


def _supervised(**kw):
    veh = sf.Vehicle()
    policy = GoalSwitchingPolicy(sf.VehicleGoToGoal())
    filt = sf.ICBFFilter(
        veh.dynamics,
        veh.analytic_barrier(),
        sf.TrackingLaw(policy, veh.dynamics),
        dt=0.1,
        gamma=5.0,
    )
    return veh, filt, policy, DeadlockSupervisor(veh, filt, policy, dt=0.1, **kw)


def test_goal_switching_policy_swaps_and_restores_goal() -> None:
    policy = GoalSwitchingPolicy(sf.VehicleGoToGoal())
    x = np.array([0.5, 0.5, 0.0])
    base = policy(x)
    policy.set_goal(np.array([1.0, 1.0]))
    assert np.allclose(policy.goal, [1.0, 1.0]) and not np.allclose(policy(x), base)
    assert np.allclose(
        policy.jacobian(x), sf.VehicleGoToGoal(goal=np.array([1.0, 1.0])).jacobian(x)
    )
    policy.set_goal(None)
    assert np.allclose(policy(x), base)
    with pytest.raises(ProblemError, match="goal"):
        GoalSwitchingPolicy(lambda x: x)


def test_for_system_replaces_a_goal_field_and_shifts_any_other_policy() -> None:
    veh = sf.Vehicle()
    replaced = GoalSwitchingPolicy.for_system(sf.VehicleGoToGoal(), veh)
    nominal = sf.VehicleGoToGoal()
    shifted = GoalSwitchingPolicy.for_system(lambda x: nominal(x), veh)
    sub = np.array([0.3, -0.2])
    x = np.array([0.7, 0.4, 1.0])
    replaced.set_goal(sub)
    shifted.set_goal(sub)
    assert np.allclose(replaced.current.goal, sub)  # the dataclass field was replaced
    assert np.allclose(shifted(x), nominal(x - np.r_[sub, 0.0]))  # the input was shifted
    assert np.allclose(shifted(x), replaced(x))


def test_shifted_policy_equals_goal_replacement_for_translation_invariant_law() -> None:
    nominal = sf.VehicleGoToGoal()
    shifted = GoalSwitchingPolicy(lambda x: nominal(x), goal=np.zeros(2), position_index=[0, 1])
    replaced = GoalSwitchingPolicy(nominal)
    sub = np.array([0.3, -0.2])
    shifted.set_goal(sub)
    replaced.set_goal(sub)
    x = np.array([0.7, 0.4, 1.0])
    assert np.allclose(shifted(x), replaced(x)) and np.allclose(shifted.goal, sub)
    assert np.allclose(shifted.jacobian(x), replaced.jacobian(x), atol=1e-6)
    shifted.set_goal(None)
    assert np.allclose(shifted(x), nominal(x))


def test_escape_subgoal_is_rotated_goal_direction_at_the_set_distance() -> None:
    veh, _, policy, sup = _supervised(escape=EscapeRule(side="away", angle=math.radians(135.0)))
    p = np.array([0.4, 0.55, math.pi])  # east of the obstacle at (0.25, 0.55)
    sub = sup._escape_goal(p)
    d = -p[:2] / np.linalg.norm(p[:2])
    step = sub[:2] - p[:2]
    assert np.isclose(np.linalg.norm(step), sup.escape.subgoal_distance)
    cos = step @ d / np.linalg.norm(step)
    assert np.isclose(cos, math.cos(math.radians(135.0)))


def test_stall_in_front_of_obstacle_triggers_escape_and_stays_safe() -> None:
    veh, _, _, sup = _supervised()
    # Facing the obstacle at (0.25, 0.55) head-on with the goal behind it: a deadlock start.
    x0 = np.array([0.25, 0.85, -math.pi / 2])
    traj = sf.simulate(veh, sup, x0, horizon=10.0, dt=0.1)
    m = sf.trajectory_metrics(veh, traj)
    assert sup.escapes >= 1
    assert m.collisions == 0 and m.input_violations == 0


class _FlatWallBarrier:
    """h = clip(k · clearance(p), −δ, δ): flat away from the obstacles, a wall of
    2δ/k = 4 mm at them (a hinge-trained h_θ's shape), so v* = 0 everywhere."""

    def __init__(self, vehicle: sf.Vehicle, k: float = 10.0, delta: float = 0.02) -> None:
        self.vehicle, self.k, self.delta = vehicle, k, delta

    def values(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        c = float(self.vehicle.obstacles.clearance(x[:2]))
        return np.array([np.clip(self.k * (c - 0.01), -self.delta, self.delta)])

    def rows(self, x: np.ndarray, u: np.ndarray) -> sf.BarrierRows:
        return sf.BarrierRows(self.values(x, u), np.zeros((1, 3)), np.zeros((1, 2)))


def test_a_stall_held_by_the_lookahead_guard_alone_triggers_an_escape() -> None:
    """The look-ahead guard stops the car in front of the obstacle with v = 0 (the QP
    never acts on a flat barrier); the supervisor must count that as blocked."""
    veh = sf.Vehicle()
    policy = GoalSwitchingPolicy(sf.VehicleGoToGoal())
    filt = sf.ICBFFilter(
        veh.dynamics,
        _FlatWallBarrier(veh),
        sf.TrackingLaw(policy, veh.dynamics),
        dt=0.1,
        mode="closed_form",
        guards=[sf.InputSetGuard(veh.input_set), sf.LookaheadGuard()],
    )
    sup = DeadlockSupervisor(veh, filt, policy, dt=0.1)
    x0 = np.array([0.25, 0.85, -math.pi / 2])  # the obstacle head-on, the goal behind it
    traj = sf.simulate(veh, sup, x0, horizon=6.0, dt=0.1)
    assert sup.escapes >= 1
    assert sf.trajectory_metrics(veh, traj).collisions == 0


def test_supervisor_improves_success_over_plain_filter_on_seeded_starts() -> None:
    """Plain filter < fixed ccw rule < rollout rule on the same seeded starts."""
    veh = sf.Vehicle()
    plain = sf.ICBFFilter(
        veh.dynamics, veh.analytic_barrier(), veh.tracking_law(), dt=0.1, gamma=5.0
    )
    x0s = veh.sample_initial_states(20, np.random.default_rng(3))
    ok = {"plain": 0, "ccw": 0, "rollout": 0}
    for x0 in x0s:
        ok["plain"] += sf.trajectory_metrics(veh, sf.simulate(veh, plain.step, x0)).success
    for side in ("ccw", "rollout"):
        *_, sup = _supervised(escape=EscapeRule(side=side))
        for x0 in x0s:
            sup.reset()
            m = sf.trajectory_metrics(veh, sf.simulate(veh, sup, x0))
            assert m.collisions == 0 and m.input_violations == 0
            ok[side] += m.success
    assert ok["plain"] < ok["ccw"] < ok["rollout"], ok


def test_rollout_escape_picks_the_best_candidate_and_leaves_the_loop_untouched() -> None:
    """The chosen (subgoal, steps) scores no worse than any candidate (each rescored from
    scratch), and choosing it restores the goal and leaves the filter's next step as
    it was: the rollouts run on copies of (x, u)."""
    veh, filt, policy, sup = _supervised(escape=EscapeRule(side="rollout"))
    x = np.array([0.25, 0.72, -math.pi / 2])  # in front of the obstacle at (0.25, 0.55)
    u = np.array([0.02, 0.0])
    p = veh.position(x)
    before = filt.step(x, u)[0]
    x_copy, u_copy = x.copy(), u.copy()
    chosen, steps = sup._rollout_goal(x, u, p)
    assert np.array_equal(x, x_copy) and np.array_equal(u, u_copy)
    assert np.allclose(policy.goal, policy.base_goal)
    assert np.allclose(filt.step(x, u)[0], before)
    scores = [sup._rollout_score(x.copy(), u.copy(), g, k) for g, k in sup._rollout_candidates(p)]
    assert sup._rollout_score(x.copy(), u.copy(), chosen, steps) <= min(scores) + 1e-12
    reach = np.linalg.norm(chosen[:2] - p[:2]) / sup.escape.subgoal_distance
    scales = sup.escape.rollout_scales
    assert any(np.isclose(reach, s) and steps == round(s * sup.escape.duration) for s in scales)


def _counting(filt):
    """Wrap ``filt.step`` to count its calls; returns the list that grows per call."""
    calls: list[int] = []
    step = filt.step
    filt.step = lambda *a: calls.append(1) or step(*a)
    return calls


def test_a_rollout_that_cannot_beat_the_bound_stops_early() -> None:
    """Against a reaching score k/1000 − 1 a rollout still short of the goal stops
    after k filter steps (inf); against a distance (≥ 0) it runs on and scores as
    without a bound."""
    veh, filt, _, sup = _supervised()
    x = np.array([0.25, 0.72, -math.pi / 2])
    goal, steps = sup._rollout_candidates(veh.position(x))[0]
    calls = _counting(filt)
    full = sup._rollout_score(x.copy(), np.zeros(2), goal, steps)
    n_full = len(calls)
    calls.clear()
    cut = sup._rollout_score(x.copy(), np.zeros(2), goal, steps, bound=-1.0 + 3 / 1000)
    assert full >= 0.0 and n_full > 3  # this candidate does not reach the goal
    assert cut == math.inf and len(calls) == 3
    calls.clear()
    assert sup._rollout_score(x.copy(), np.zeros(2), goal, steps, bound=0.9 * full) == full
    assert len(calls) == n_full


def _unbounded_choice(sup, x, u):
    """(subgoal, steps) by scoring every candidate in full and taking the first best."""
    cands = sup._rollout_candidates(sup.system.position(x))
    scores = [sup._rollout_score(x.copy(), u.copy(), g, k) for g, k in cands]
    sup.policy.set_goal(None)
    return cands[int(np.argmin(scores))]


@pytest.mark.parametrize(
    "x",
    [[0.25, 0.72, -math.pi / 2], [0.4, 0.55, math.pi], [0.62, 0.4, -2.5], [0.7, 0.7, 0.8]],
)
def test_the_bounded_search_chooses_the_unbounded_argmin(x) -> None:
    """Early-stopped rollouts never change the choice, ties included (first wins)."""
    _, _, _, sup = _supervised()
    x, u = np.array(x), np.zeros(2)
    goal, steps = sup._rollout_goal(x, u, sup.system.position(x))
    want_goal, want_steps = _unbounded_choice(sup, x, u)
    assert np.array_equal(goal, want_goal) and steps == want_steps


def test_rollout_candidates_cover_every_angle_at_every_reach() -> None:
    """Each (reach s, angle a) gives a subgoal s·distance away along the goal direction
    rotated by a, escaping for round(s·duration) steps."""
    _, _, _, sup = _supervised(escape=EscapeRule(rollout_scales=(1.0, 2.0, 0.5), duration=20))
    p = np.array([0.6, 0.8])
    to_goal = -p / np.linalg.norm(p)
    cands = sup._rollout_candidates(p)
    angles = sup.escape.rollout_angles
    assert len(cands) == 3 * len(angles)
    for i, (goal, steps) in enumerate(cands):
        s = sup.escape.rollout_scales[i // len(angles)]
        a = angles[i % len(angles)]
        step = goal - p
        assert np.isclose(np.linalg.norm(step), s * sup.escape.subgoal_distance)
        cross = to_goal[0] * step[1] - to_goal[1] * step[0]
        assert np.isclose(step @ to_goal / np.linalg.norm(step), math.cos(a))
        assert np.isclose(cross / np.linalg.norm(step), math.sin(a), atol=1e-9)
        assert steps == round(s * 20)


def test_an_escape_lasts_the_chosen_candidates_steps() -> None:
    """A far candidate escapes for its own (longer) step count, not ``duration``."""
    veh, _, policy, sup = _supervised(
        stall=StallDetector(patience=1), escape=EscapeRule(rollout_scales=(2.0,), duration=10)
    )
    x = np.array([0.25, 0.72, -math.pi / 2])
    sup(x, np.zeros(2))  # first call: no previous position, no stall yet
    sup(x, np.zeros(2))  # still, the filter correcting → escape
    assert sup.escapes == 1
    assert sup._escape_left == 20
    assert np.isclose(np.linalg.norm(policy.goal - x[:2]), 2.0 * sup.escape.subgoal_distance)


def test_a_spread_out_search_picks_the_start_states_choice_in_bounded_calls() -> None:
    """With rollouts_per_call = 2 the 14 candidates take ⌈14 / 2⌉ = 7 calls, none
    running more than 1 + 2 rollouts' filter steps, and the escape is the one chosen
    from the (x, u) at detection — though the state creeps (within the stall
    threshold) meanwhile."""
    veh, filt, policy, sup = _supervised(
        stall=StallDetector(patience=1), escape=EscapeRule(rollouts_per_call=2)
    )
    x = np.array([0.25, 0.72, -math.pi / 2])  # in front of the obstacle at (0.25, 0.55)
    u = np.zeros(2)
    expected, steps = _unbounded_choice(sup, x, u)
    longest = (
        max(k for _, k in sup._rollout_candidates(veh.position(x))) + sup.escape.rollout_follow
    )
    calls = _counting(filt)
    sup(x, u)  # first call: no previous position yet
    searching = []
    for i in range(8):
        calls.clear()
        _, info = sup(x + np.array([5e-4 * i, 0.0, 0.0]), u)  # creeping 0.5 mm a call
        assert len(calls) <= 1 + 2 * longest
        searching.append(info.searching)
        if sup.escapes:
            break
    assert searching == [True] * 6 + [False] and sup.escapes == 1
    assert np.allclose(policy.goal, expected[:2]) and sup._escape_left == steps


def test_a_spread_out_search_is_dropped_when_the_state_moves_on_or_on_reset() -> None:
    veh, _, policy, sup = _supervised(
        stall=StallDetector(patience=1), escape=EscapeRule(rollouts_per_call=1)
    )
    x = np.array([0.25, 0.72, -math.pi / 2])
    for moved in (x + np.array([0.1, 0.0, 0.0]), None):  # 0.1 m in one step; reset()
        sup.reset()
        sup(x, np.zeros(2))
        _, info = sup(x, np.zeros(2))
        assert info.searching
        if moved is None:
            sup.reset()
            assert sup._search is None
        else:
            _, info = sup(moved, np.zeros(2))
            assert not info.searching
        assert sup.escapes == 0 and np.allclose(policy.goal, policy.base_goal)


def test_a_search_spread_over_one_call_gives_the_default_trajectory() -> None:
    """rollouts_per_call ≥ the candidate count runs the whole search in the detecting
    call: the closed loop is bit for bit the default's."""
    veh = sf.Vehicle()
    x0 = np.array([0.25, 0.85, -math.pi / 2])  # the obstacle head-on: escapes happen
    states = []
    for k in (None, 14):
        *_, sup = _supervised(escape=EscapeRule(rollouts_per_call=k))
        states.append(sf.simulate(veh, sup, x0, horizon=6.0, dt=0.1).states)
        assert sup.escapes >= 1
    assert np.array_equal(states[0], states[1])


def test_option_defaults() -> None:
    """The option objects' defaults, field by field."""
    assert dataclasses.asdict(StallDetector()) == {
        "speed": 0.05,
        "patience": 5,
        "v_tol": 1e-6,
        "count_idle": True,
        "near_goal": None,
    }
    assert dataclasses.asdict(EscapeRule()) == {
        "side": "rollout",
        "subgoal_distance": 0.4,
        "duration": 20,
        "subgoal_tolerance": 0.05,
        "angle": math.radians(135.0),
        "clearance": 0.03,
        "rollout_angles": ROLLOUT_ANGLES,
        "rollout_scales": ROLLOUT_SCALES,
        "rollout_follow": 30,
        "rollouts_per_call": None,
    }
    sup = _supervised()[3]
    assert sup.stall == StallDetector() and sup.escape == EscapeRule()
    assert sup.goal_tolerance == 0.05 and sup.dt == 0.1


def test_options_are_frozen_normalised_and_json_able() -> None:
    rule = EscapeRule(rollout_scales=[1, 2.5], rollout_angles=[1, -1], duration=np.int64(8))
    assert rule.rollout_scales == (1.0, 2.5) and rule.rollout_angles == (1.0, -1.0)
    assert type(rule.duration) is int and hash(rule) == hash(EscapeRule(**vars(rule)))
    with pytest.raises(dataclasses.FrozenInstanceError):
        rule.side = "ccw"  # type: ignore[misc]
    for opts in (StallDetector(), EscapeRule(), rule, StallDetector(near_goal=0.3)):
        text = json.dumps(dataclasses.asdict(opts), allow_nan=False)
        back = {k: tuple(v) if isinstance(v, list) else v for k, v in json.loads(text).items()}
        assert type(opts)(**back) == opts


def test_idle_stalls_everywhere_by_none_or_inf_alike() -> None:
    veh = sf.Vehicle()
    x0 = np.array([0.25, 0.85, -math.pi / 2])
    states = []
    for near in (None, math.inf):
        *_, sup = _supervised(stall=StallDetector(near_goal=near))
        states.append(sf.simulate(veh, sup, x0, horizon=4.0, dt=0.1).states)
    assert np.array_equal(states[0], states[1])


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda: StallDetector(patience=0), r"StallDetector\.patience .*integer >= 1.*got 0"),
        (lambda: StallDetector(patience=2.0), r"StallDetector\.patience .*got 2\.0"),
        (lambda: StallDetector(speed=0.0), r"StallDetector\.speed .*m/s.*got 0\.0"),
        (lambda: StallDetector(v_tol=math.nan), r"StallDetector\.v_tol .*got nan"),
        (lambda: StallDetector(count_idle=1), r"StallDetector\.count_idle .*got 1"),
        (lambda: StallDetector(near_goal=-0.3), r"StallDetector\.near_goal .*got -0\.3"),
        (lambda: EscapeRule(side="left"), r"EscapeRule\.side must be one of .*got 'left'"),
        (lambda: EscapeRule(angle=4.0), r"EscapeRule\.angle .*rad.*got 4\.0"),
        (lambda: EscapeRule(duration=0), r"EscapeRule\.duration .*steps.*got 0"),
        (lambda: EscapeRule(subgoal_distance=-1.0), r"EscapeRule\.subgoal_distance .*m"),
        (lambda: EscapeRule(subgoal_tolerance=math.inf), r"EscapeRule\.subgoal_tolerance"),
        (lambda: EscapeRule(clearance="0.03"), r"EscapeRule\.clearance .*got '0\.03'"),
        (lambda: EscapeRule(rollout_angles=()), r"EscapeRule\.rollout_angles .*at least one"),
        (lambda: EscapeRule(rollout_angles=(math.inf,)), r"EscapeRule\.rollout_angles"),
        (lambda: EscapeRule(rollout_follow=-1), r"EscapeRule\.rollout_follow .*>= 0.*got -1"),
        (lambda: EscapeRule(rollout_follow=980), r"1000 steps.*= 1020"),
        (lambda: EscapeRule(rollout_scales=("far",)), r"EscapeRule\.rollout_scales .*'far'"),
        (lambda: EscapeRule(rollout_scales="12"), r"EscapeRule\.rollout_scales"),
        (lambda: EscapeRule(rollout_scales=()), r"EscapeRule\.rollout_scales .*at least one"),
        (lambda: EscapeRule(rollout_scales=(1.0, 0.0)), r"EscapeRule\.rollout_scales"),
        (lambda: EscapeRule(rollout_scales=(math.nan,)), r"EscapeRule\.rollout_scales"),
    ]
    + [
        (lambda bad=bad: EscapeRule(rollouts_per_call=bad), r"EscapeRule\.rollouts_per_call")
        for bad in (0, True, 1.5, "2")
    ],
)
def test_bad_options_raise_naming_field_value_and_expectation(make, message) -> None:
    with pytest.raises(ProblemError, match=message):
        make()


def test_rollout_only_fields_are_free_for_fixed_rules() -> None:
    """Empty candidate lists and long rollouts are refused only for ``side="rollout"``."""
    rule = EscapeRule(side="ccw", rollout_angles=(), rollout_scales=(), rollout_follow=2000)
    assert rule.longest_rollout == 2000


def test_bad_supervisor_arguments_raise() -> None:
    veh, filt, policy, _ = _supervised()
    with pytest.raises(ProblemError, match=r"DeadlockSupervisor\.stall must be a StallDetector"):
        DeadlockSupervisor(veh, filt, policy, dt=0.1, stall={"patience": 3})
    with pytest.raises(ProblemError, match=r"DeadlockSupervisor\.escape must be an EscapeRule"):
        DeadlockSupervisor(veh, filt, policy, dt=0.1, escape=StallDetector())
    with pytest.raises(ProblemError, match=r"DeadlockSupervisor\.dt .*\(s\), got 0"):
        DeadlockSupervisor(veh, filt, policy, dt=0)
    with pytest.raises(ProblemError, match=r"DeadlockSupervisor\.goal_tolerance"):
        DeadlockSupervisor(veh, filt, policy, dt=0.1, goal_tolerance=-0.05)
    with pytest.raises(TypeError, match="side"):  # the old keyword list is gone
        DeadlockSupervisor(veh, filt, policy, dt=0.1, side="rollout")  # type: ignore[call-arg]
