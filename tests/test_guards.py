"""The guards on the filter's discrete step: input set, barrier, look-ahead (warm-started)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

import safefilter as sf
from solvers import ProblemError


def test_input_set_guard_keeps_u_in_the_ball_and_says_so() -> None:
    veh = sf.Vehicle()

    class Jumpy:
        """A law with a huge φ: one Euler step would leave U."""

        policy = sf.VehicleGoToGoal()

        def __call__(self, x, u, f=None):
            return np.array([-20.0, 0.0])

    filt = sf.ICBFFilter(
        veh.dynamics,
        veh.analytic_barrier(),
        Jumpy(),
        dt=0.1,
        gamma=5.0,
        guards=[sf.InputSetGuard(veh.input_set)],
    )
    u = np.array([0.3, 0.1])
    u_next, res = filt.step(np.array([0.9, 0.9, 0.0]), u)
    assert res.guarded and np.isclose(np.linalg.norm(u_next), 0.5)
    direction = (u_next - u) / np.linalg.norm(u_next - u)
    assert np.allclose(direction, [-1.0, 0.0], atol=1e-9)  # same direction, shortened
    free = sf.ICBFFilter(
        veh.dynamics,
        veh.analytic_barrier(),
        veh.tracking_law(),
        dt=0.1,
        guards=[sf.InputSetGuard(veh.input_set)],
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
            guards=[sf.BarrierGuard()] if guard else [],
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
        veh.dynamics, barrier, veh.tracking_law(), dt=0.1, gamma=5.0, guards=[sf.BarrierGuard()]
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
        guards=[
            sf.InputSetGuard(sf.Ball(np.zeros(2), 2.0)),
            sf.BarrierGuard(),
            *([sf.LookaheadGuard(margin=margin)] if lookahead else []),
        ],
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
        guards=[sf.LookaheadGuard(backup_input=np.array([0.0, 0.0]))],
    )
    u_next, res = filt.step(np.array([1.0 - 1e-5, 0.0]), np.array([1.0, 0.0]))
    assert res.guarded and np.array_equal(u_next, np.zeros(2))
    with pytest.raises(ProblemError, match="backup input"):
        sf.ICBFFilter(
            lambda x, u: u,
            _WallBarrier(),
            lambda x, u, f=None: u,
            dt=0.1,
            guards=[sf.LookaheadGuard()],
        )
    wrong = sf.ICBFFilter(
        lambda x, u: np.asarray(u, dtype=float),
        _WallBarrier(),
        lambda x, u, f=None: np.zeros(2),
        dt=0.1,
        mode="closed_form",
        guards=[sf.LookaheadGuard(backup_input=np.zeros(3))],
    )
    with pytest.raises(ProblemError, match=r"backup_input.*must have shape \(2,\)"):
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
    with pytest.raises(ProblemError, match="LookaheadGuard margin"):
        sf.LookaheadGuard(backup_input=np.zeros(2), margin=-1.0)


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
    from safefilter.guards import last_passing as _last_passing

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


@pytest.mark.parametrize("scale", [1e150, 1e200, 1e300])
def test_input_set_guard_ends_on_the_ball_whatever_the_step_length(scale) -> None:
    """u_next far outside U: the answer is on ∂U along the step, never inf/inf = NaN."""
    ball = sf.Ball(np.zeros(2), 0.5)
    guard = sf.InputSetGuard(ball)
    u = np.array([0.1, -0.2])
    direction = np.array([0.6, 0.8])
    step = sf.guards.GuardStep(np.zeros(3), u, np.ones(1), None, None, 0.1, False)
    out, changed = guard.apply(step, u + scale * direction)
    assert changed and np.all(np.isfinite(out))
    assert abs(np.linalg.norm(out) - 0.5) < 1e-12
    assert np.allclose((out - u) / np.linalg.norm(out - u), direction, atol=1e-12)
    outside = sf.guards.GuardStep(
        np.zeros(3), np.array([scale, 0.0]), np.ones(1), None, None, 0.1, False
    )
    projected, changed = guard.apply(outside, np.array([scale, scale]))
    assert changed and np.allclose(projected, [0.5 / np.sqrt(2), 0.5 / np.sqrt(2)])


def test_look_ahead_guard_treats_a_model_that_raises_as_failing() -> None:
    """A barrier whose values raise (math.cos(inf) inside) at the predicted state: the
    step moves to the backup, it does not raise."""

    def values(x, u):
        if abs(x[0]) > 1.0:
            raise ValueError("math domain error")
        return np.array([1.0])

    guard = sf.LookaheadGuard(backup_input=np.zeros(1))
    step = sf.guards.GuardStep(
        np.zeros(1), np.zeros(1), np.ones(1), values, lambda x, u: 100.0 * u, 0.1, False
    )
    out, changed = guard.apply(step, np.array([1.0]), np.zeros(1))
    assert changed and np.all(np.isfinite(out)) and abs(out[0]) < 1.0
