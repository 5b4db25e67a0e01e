"""The filter as a user's library: nominal inputs, guards as objects, plug-ins, checks."""

from __future__ import annotations

import numpy as np
import pytest

import safefilter as sf
from safefilter.systems import SYSTEM_NAMES, make_system
from solvers import ProblemError

CENTER, RADIUS = np.array([1.0, 0.0]), 0.4


def _disc_barrier(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """ẋ = u in the plane, one disc obstacle: b(x) = ‖x − c‖² − r², and the ICBF
    h(x, u) = ḃ + α b = 2(x − c)·u + α b (α = 2 1/s), h ≥ 0 safe."""
    d = x - CENTER
    return np.array([2.0 * d @ u + 2.0 * (d @ d - RADIUS**2)])


def _single_integrator(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    return np.asarray(u, dtype=float)


def _user_filter(**kw):
    box = sf.Box([-1.0, -1.0], [1.0, 1.0])
    options = dict(dt=0.05, gamma=2.0, guards=[sf.InputSetGuard(box)])
    options.update(kw)
    return sf.ICBFFilter(_single_integrator, sf.FunctionBarrier(_disc_barrier), **options)


def test_function_barrier_gradients_match_the_analytic_ones(rng) -> None:
    barrier = sf.FunctionBarrier(_disc_barrier)
    for _ in range(20):
        x, u = rng.uniform(-2, 2, 2), rng.uniform(-1, 1, 2)
        rows = barrier.rows(x, u)
        d = x - CENTER
        np.testing.assert_allclose(rows.dh_dx[0], 2.0 * u + 4.0 * d, atol=1e-7)
        np.testing.assert_allclose(rows.dh_du[0], 2.0 * d, atol=1e-7)
        assert sf.check_gradients(barrier, x, u)["max"] < 1e-12  # the same differences


def test_check_gradients_catches_a_wrong_gradient() -> None:
    class Wrong:
        def rows(self, x, u):
            h = _disc_barrier(x, u)
            return sf.BarrierRows(h, np.zeros((1, 2)), 2.0 * (x - CENTER)[None, :])

    err = sf.check_gradients(Wrong(), np.array([0.2, 0.3]), np.array([0.1, 0.0]))
    assert err["dh_dx"] > 1.0 and err["dh_du"] < 1e-7


def test_autograd_function_barrier_equals_central_differences(rng) -> None:
    torch = pytest.importorskip("torch")

    def h_torch(x, u):
        d = x - torch.as_tensor(CENTER)
        return torch.stack([2.0 * d @ u + 2.0 * (d @ d - RADIUS**2)])

    exact = sf.FunctionBarrier(h_torch, differentiation="autograd")
    numeric = sf.FunctionBarrier(_disc_barrier)
    for _ in range(10):
        x, u = rng.uniform(-2, 2, 2), rng.uniform(-1, 1, 2)
        a, b = exact.rows(x, u), numeric.rows(x, u)
        np.testing.assert_allclose(a.h, b.h, atol=1e-12)
        np.testing.assert_allclose(a.dh_dx, b.dh_dx, atol=1e-7)
        np.testing.assert_allclose(a.dh_du, b.dh_du, atol=1e-7)


def test_filter_tracks_the_nominal_input_and_keeps_the_box_and_the_barrier() -> None:
    """Driving at the disc with a nominal of (1, 0) m/s: the held input stays in the
    box, h(x, u) stays ≥ 0 along the loop (the plant is the model, integrated exactly
    at zero-order hold) and away from the obstacle the input reaches the nominal."""
    filt = _user_filter()
    x, nominal = np.array([-0.5, 0.02]), np.array([1.0, 0.0])
    h_min, inputs = np.inf, []
    for _ in range(60):
        u, res = filt.filter(x, nominal)
        assert res.solution.optimal and np.all(np.isfinite(u))
        assert np.all(u >= -1.0 - 1e-12) and np.all(u <= 1.0 + 1e-12)
        x = x + 0.05 * u
        h_min = min(h_min, float(_disc_barrier(x, u)[0]))
        inputs.append(u)
    assert h_min >= -1e-3
    assert np.linalg.norm(x - CENTER) > RADIUS
    # free space: the held input converges to the nominal at rate K = 10 1/s
    free = _user_filter()
    u_first, _ = free.filter(np.array([-5.0, 3.0]), np.array([0.0, 0.0]))
    for _ in range(30):
        u, _ = free.filter(np.array([-5.0, 3.0]), nominal)
    np.testing.assert_allclose(u, nominal, atol=1e-3)
    assert np.array_equal(u_first, np.zeros(2))


def test_filter_matches_step_with_the_equivalent_law() -> None:
    """filter(x, u_nom) is step(x, u) with φ = −K(u − u_nom) and u the held input."""
    a = _user_filter(tracking_gain=4.0)
    law = lambda x, u, f=None: -4.0 * (u - np.array([0.8, -0.3]))  # noqa: E731
    b = _user_filter(law=law)
    a.reset(u0=np.array([0.1, 0.2]))
    u = np.array([0.1, 0.2])
    x = np.array([0.3, 0.1])
    for _ in range(20):
        ua, _ = a.filter(x, np.array([0.8, -0.3]))
        u, _ = b.step(x, u)
        np.testing.assert_array_equal(ua, u)
        x = x + 0.05 * u


def test_reset_starts_a_new_episode_from_the_nominal_moved_into_the_input_set() -> None:
    filt = _user_filter()
    filt.filter(np.array([-0.5, 0.0]), np.array([0.3, 0.0]))
    assert filt.applied_input is not None
    filt.reset()
    assert filt.applied_input is None
    u, _ = filt.filter(np.array([-3.0, 3.0]), np.array([5.0, 0.0]))  # nominal outside U
    assert np.all(u <= 1.0 + 1e-12)
    with pytest.raises(ProblemError, match="u0 must have shape"):
        filt.reset(u0=np.zeros(3))


@pytest.mark.parametrize("input_set", [sf.Box([-0.5, -0.5], [0.5, 0.5]), sf.Ball([0.0, 0.0], 0.5)])
def test_input_set_guard_shortens_a_step_along_its_direction(input_set) -> None:
    guard = sf.InputSetGuard(input_set)
    u, u_next = np.array([0.1, 0.1]), np.array([2.1, 0.6])
    step = sf.guards.GuardStep(np.zeros(2), u, np.ones(1), None, None, 0.1, False)
    out, changed = guard.apply(step, u_next)
    assert changed and bool(input_set.contains(out))
    assert abs(float(input_set.margin(out))) < 1e-12  # ends on the boundary
    direction = (out - u) / np.linalg.norm(out - u)
    np.testing.assert_allclose(direction, (u_next - u) / np.linalg.norm(u_next - u), atol=1e-12)
    inside, changed = guard.apply(step, np.array([0.2, -0.1]))
    assert not changed and np.array_equal(inside, [0.2, -0.1])
    outside = sf.guards.GuardStep(
        np.zeros(2), np.array([3.0, 0.0]), np.ones(1), None, None, 0.1, False
    )
    projected, changed = guard.apply(outside, np.array([4.0, 0.0]))
    assert changed and np.allclose(projected, [0.5, 0.0])


def test_box_is_an_input_set_everywhere_one_is_taken() -> None:
    """``Box`` has a centre (the look-ahead backup) and works as the filter's input set."""
    box = sf.Box([-1.0, 0.0], [1.0, 2.0])
    np.testing.assert_array_equal(box.center, [0.0, 1.0])
    filt = sf.ICBFFilter(
        _single_integrator,
        sf.FunctionBarrier(_disc_barrier),
        dt=0.05,
        guards=[sf.InputSetGuard(box), sf.BarrierGuard(), sf.LookaheadGuard()],
    )
    np.testing.assert_array_equal(filt.backup_input, [0.0, 1.0])
    u, res = filt.filter(np.array([-0.5, 0.0]), np.array([1.0, 0.5]))
    assert box.contains(u) and np.all(np.isfinite(u))


def test_guards_run_in_their_order_whatever_the_list_order() -> None:
    a = _user_filter(guards=[sf.LookaheadGuard(backup_input=[0.0, 0.0]), sf.BarrierGuard()])
    assert [g.name for g in a.guards] == ["barrier", "lookahead"]
    with pytest.raises(ProblemError, match="two BarrierGuard"):
        _user_filter(guards=[sf.BarrierGuard(), sf.BarrierGuard()])
    with pytest.raises(ProblemError, match="guards must hold"):
        _user_filter(guards=["barrier"])


@pytest.mark.parametrize(
    "build, call, match",
    [
        (dict(barrier=lambda x, u: np.ones(1)), None, r"Barrier protocol.*sf.FunctionBarrier"),
        (dict(barrier=object()), None, r"Barrier protocol \(a method rows"),
        (dict(dynamics="F"), None, r"Dynamics protocol"),
        (dict(law=3.0), None, r"IntegralLaw protocol"),
        (
            dict(dynamics=lambda x, u: np.zeros(3)),
            "filter",
            r"dynamics\(x, u\) must return shape \(2,\)",
        ),
        (
            dict(barrier=type("B", (), {"rows": lambda self, x, u: (1.0, 2.0, 3.0)})()),
            "filter",
            r"barrier.rows\(x, u\) must return a safefilter.BarrierRows, got tuple",
        ),
        (
            dict(barrier=sf.FunctionBarrier(lambda x, u: np.ones((2, 2)))),
            "filter",
            r"FunctionBarrier h\(x, u\) must return a scalar or \(k,\), got \(2, 2\)",
        ),
        (
            dict(law=lambda x, u, f=None: np.zeros(3)),
            "step",
            r"law\(x, u, f\) must return shape \(2,\)",
        ),
    ],
)
def test_plug_ins_are_checked_against_their_protocol(build, call, match) -> None:
    parts = dict(
        dynamics=_single_integrator,
        barrier=sf.FunctionBarrier(_disc_barrier),
        law=lambda x, u, f=None: np.zeros(2),
    )
    parts.update(build)
    with pytest.raises(ProblemError, match=match):
        filt = sf.ICBFFilter(parts["dynamics"], parts["barrier"], parts["law"], dt=0.05)
        if call == "filter":
            filt.filter(np.zeros(2), np.zeros(2))
        else:
            filt.step(np.zeros(2), np.zeros(2))


def test_step_without_a_law_says_to_use_filter() -> None:
    with pytest.raises(ProblemError, match=r"filter\(x, u_nominal\)"):
        _user_filter().step(np.zeros(2), np.zeros(2))


def test_a_decreasing_gamma_is_refused() -> None:
    with pytest.raises(ProblemError, match="class-K"):
        _user_filter(gamma=lambda h: -h)
    with pytest.raises(ProblemError, match="class-K"):
        _user_filter(gamma=lambda h: h + 1.0)  # γ(0) ≠ 0
    _user_filter(gamma=lambda h: h + h**3)  # accepted


@pytest.mark.parametrize("where", ["x", "u_nominal"])
def test_non_finite_arguments_are_named_and_never_give_nan(where) -> None:
    filt = _user_filter()
    x, nominal = np.array([-0.5, 0.1]), np.array([0.5, 0.0])
    u0, _ = filt.filter(x, nominal)
    bad_x = np.array([np.nan, 0.1]) if where == "x" else x
    bad_nominal = np.array([np.inf, 0.0]) if where == "u_nominal" else nominal
    u, res = filt.filter(bad_x, bad_nominal)
    assert np.all(np.isfinite(u)) and np.all(np.isfinite(res.v))
    assert res.solution.message.startswith(f"{where} is not finite")
    if where == "x":
        assert res.fallback and np.array_equal(u, u0)  # the input is held
    strict = _user_filter(strict=True)
    strict.filter(x, nominal)
    with pytest.raises(ProblemError, match=f"{where} is not finite"):
        strict.filter(bad_x, bad_nominal)


def test_non_finite_input_in_step_restarts_from_the_backup() -> None:
    filt = _user_filter(law=lambda x, u, f=None: -u)
    u, res = filt.step(np.array([-0.5, 0.1]), np.array([np.nan, 0.0]))
    assert np.array_equal(u, [0.0, 0.0]) and res.fallback
    assert res.solution.message.startswith("u is not finite")


def test_builtin_systems_follow_the_system_protocol() -> None:
    for system in (sf.Vehicle(), sf.DoubleIntegrator(), sf.make_system("quadrotor")):
        assert isinstance(system, sf.System)


def test_box_guard_keeps_the_tangential_part_of_a_step_from_a_face() -> None:
    """u on a face, the step pointing out through it and along it: the input slides
    along the face (the projection), it does not stop."""
    guard = sf.InputSetGuard(sf.Box([-0.5, -0.5], [0.5, 0.5]))
    u = np.array([0.5, 0.2])
    step = sf.guards.GuardStep(np.zeros(2), u, np.ones(1), None, None, 0.1, False)
    out, changed = guard.apply(step, np.array([0.51, -0.3]))
    assert changed and np.allclose(out, [0.5, -0.3])


def test_torch_barrier_values_take_one_point_like_the_guards_pass_it() -> None:
    torch = pytest.importorskip("torch")
    from safefilter.torch_models import TorchBarrier

    class Disc(torch.nn.Module):
        def forward(self, x, u):
            d = x - torch.as_tensor(CENTER, dtype=x.dtype)
            return 2.0 * (d * u).sum(-1) + 2.0 * ((d * d).sum(-1) - RADIUS**2)

    barrier = TorchBarrier(Disc(), dtype=torch.float64)
    x, u = np.array([0.2, 0.3]), np.array([0.1, -0.2])
    np.testing.assert_allclose(barrier.values(x, u), _disc_barrier(x, u), atol=1e-12)
    assert sf.check_gradients(barrier, x, u)["max"] < 1e-6
    filt = sf.ICBFFilter(
        _single_integrator,
        barrier,
        dt=0.05,
        guards=[sf.BarrierGuard(), sf.LookaheadGuard([0.0, 0.0])],
    )
    out, res = filt.filter(x, u)
    assert np.all(np.isfinite(out)) and res.solution.optimal


# ---------------------------------------------------------------- never blocks
def test_every_solve_gets_the_filter_time_limit(monkeypatch) -> None:
    import safefilter.filter as filter_module

    seen: list[dict] = []
    real = filter_module.solve_qp

    def recording(problem, solver=None, **options):
        seen.append(options)
        return real(problem, solver, **options)

    monkeypatch.setattr(filter_module, "solve_qp", recording)
    veh = sf.Vehicle()
    default = sf.ICBFFilter(veh.dynamics, veh.analytic_barrier(), veh.tracking_law(), dt=0.1)
    assert 0.0 < default.time_limit <= 1.0  # the documented default: at most a second
    default.step(np.array([0.5, 0.5, 0.1]), np.array([0.1, 0.0]))
    tight = sf.ICBFFilter(
        veh.dynamics, veh.analytic_barrier(), veh.tracking_law(), dt=0.1, time_limit=0.25
    )
    tight.step(np.array([0.5, 0.5, 0.1]), np.array([0.1, 0.0]))
    if not hasattr(solvers_package(), "DEFAULT_TIME_LIMIT"):
        pytest.skip("this solvers package takes no time_limit")
    assert [s.get("time_limit") for s in seen] == [default.time_limit, 0.25]


def solvers_package():
    import solvers

    return solvers


@pytest.mark.parametrize("bad", [0.0, -1.0, float("inf"), float("nan"), "soon"])
def test_time_limit_must_be_a_finite_positive_number_of_seconds(bad) -> None:
    with pytest.raises(ProblemError, match="time_limit"):
        _user_filter(time_limit=bad)


def test_a_solve_that_reaches_the_time_limit_falls_back_flagged() -> None:
    import threading

    from solvers import ICBFSolution, Status, registry

    if not hasattr(Status, "TIME_LIMIT"):
        pytest.skip("this solvers package has no time-limit status")
    release = threading.Event()

    class Stuck:
        """A back-end that does not return until released (a hung solver)."""

        name = "stuck_for_test"

        def solve(self, problem, **options):
            release.wait(5.0)
            return ICBFSolution(
                np.zeros(problem.m), np.zeros(problem.k), Status.SOLVED, (), "", 0.0
            )

    registry.register(Stuck())
    try:
        box = sf.Box([-1.0, -1.0], [1.0, 1.0])
        filt = sf.ICBFFilter(
            _single_integrator, sf.FunctionBarrier(_disc_barrier), dt=0.05, gamma=2.0,
            solver="stuck_for_test", time_limit=0.05, guards=[sf.InputSetGuard(box)],
        )  # fmt: skip
        # heading into the disc: the fallback v is the closed form of the violated row
        u, res = filt.filter(np.array([0.5, 0.0]), np.array([1.0, 0.0]))
    finally:
        release.set()
        registry._BACKENDS.pop("stuck_for_test", None)
    assert str(res.status) == "time-limit" and res.fallback
    assert "time-limit" in res.flags and res.solution.message
    assert np.all(np.isfinite(u)) and np.all(np.isfinite(res.v))
    p, q = res.p[0], res.q[0]
    assert q > 0 and np.allclose(res.v, q * p / (p @ p))  # solvers.fallback's closed form


def test_reset_clears_the_solver_back_ends_state(monkeypatch) -> None:
    solvers = solvers_package()
    calls: list[int] = []
    monkeypatch.setattr(solvers, "reset_solver_state", lambda: calls.append(1), raising=False)
    filt = _user_filter()
    filt.reset()
    filt.reset(u0=np.zeros(2))
    assert len(calls) == 2


# ------------------------------------------------------------------ never NaN
def _counting(fn):
    calls: list[int] = []

    def wrapped(*args):
        calls.append(1)
        return fn(*args)

    return wrapped, calls


def test_shapes_are_checked_before_any_model_runs() -> None:
    dynamics, calls = _counting(_single_integrator)
    filt = sf.ICBFFilter(
        dynamics, sf.FunctionBarrier(_disc_barrier), dt=0.05, state_dim=2, input_dim=2
    )
    wrong = [
        (np.zeros(2), np.zeros(3)),
        (np.zeros(3), np.zeros(2)),
        (np.zeros((2, 1)), np.zeros(2)),
    ]
    for x, nominal in wrong:
        with pytest.raises(ProblemError, match="must have shape"):
            filt.filter(x, nominal)
    assert calls == []
    veh = sf.Vehicle()  # a built-in system's dynamics give n and m
    step = sf.ICBFFilter(veh.dynamics, veh.analytic_barrier(), veh.tracking_law(), dt=0.1)
    with pytest.raises(ProblemError, match=r"u must have shape \(2,\), got \(3,\)"):
        step.step(np.array([0.5, 0.5, 0.0]), np.array([0.1, 0.0, 0.0]))
    with pytest.raises(ProblemError, match=r"u must have shape \(2,\), got \(1,\)"):
        step.step(np.array([0.5, 0.5, 0.0]), np.array([0.1]))


def test_a_refused_first_call_leaves_the_filter_usable() -> None:
    """The held input is kept only once a step passed its checks."""
    veh = sf.Vehicle()
    filt = sf.ICBFFilter(veh.dynamics, veh.analytic_barrier(), dt=0.1, gamma=5.0)
    with pytest.raises(ProblemError, match="u_nominal must have shape"):
        filt.filter(np.array([0.5, 0.5, 0.0]), np.zeros(3))
    assert filt.applied_input is None
    u, res = filt.filter(np.array([0.5, 0.5, 0.0]), np.array([0.1, 0.0]))
    assert u.shape == (2,) and np.all(np.isfinite(u)) and not res.flags


def test_a_user_model_that_fails_on_the_first_wrong_shape_is_named() -> None:
    def dynamics(x, u):
        return np.array([[1.0, 0.0], [0.0, 1.0]]) @ u  # (2,) u only

    filt = sf.ICBFFilter(dynamics, sf.FunctionBarrier(_disc_barrier), dt=0.05)
    with pytest.raises(ProblemError, match=r"raised ValueError at the first call.*\(3,\)"):
        filt.filter(np.zeros(2), np.zeros(3))


BAD_VALUES = [np.nan, np.inf, -np.inf, 1e300, -1e300]


@pytest.mark.parametrize("value", BAD_VALUES)
@pytest.mark.parametrize("where", ["x", "u", "both"])
def test_step_on_a_bad_value_falls_back_finite_and_flagged(where, value) -> None:
    veh = sf.Vehicle()
    make = lambda **kw: sf.ICBFFilter(  # noqa: E731
        veh.dynamics, veh.analytic_barrier(), veh.tracking_law(), dt=0.1, gamma=5.0,
        guards=[sf.InputSetGuard(veh.input_set), sf.BarrierGuard()], **kw,
    )  # fmt: skip
    x, u = np.array([0.5, 0.5, 0.1]), np.array([0.1, 0.0])
    for index in range(3):
        bad_x, bad_u = x.copy(), u.copy()
        if where in ("x", "both"):
            bad_x[index] = value
        if where in ("u", "both"):
            bad_u[index % 2] = value
        u_next, res = make().step(bad_x, bad_u)
        assert np.all(np.isfinite(u_next)) and np.all(np.isfinite(res.v))
        assert res.flags == ("non-finite-input",) and res.fallback
        named = "u" if where != "x" else "x"
        assert res.solution.message.startswith(f"{named} ")
        if where == "x":
            assert np.array_equal(u_next, u)  # a fine input is held
        else:
            assert np.array_equal(u_next, [0.0, 0.0])  # the input set's centre
        with pytest.raises(ProblemError, match=f"^{named} (is not finite|has a norm)"):
            make(strict=True).step(bad_x, bad_u)


@pytest.mark.parametrize("value", BAD_VALUES)
def test_filter_on_a_bad_nominal_holds_and_flags_it(value) -> None:
    filt = _user_filter()
    x = np.array([-0.5, 0.1])
    held, _ = filt.filter(x, np.array([0.5, 0.0]))
    u, res = filt.filter(x, np.array([value, 0.0]))
    assert np.all(np.isfinite(u)) and "non-finite-input" in res.flags
    assert "u_nominal" in res.solution.message
    with pytest.raises(ProblemError, match="u_nominal"):
        _user_filter(strict=True).filter(x, np.array([value, 0.0]))


def test_a_huge_state_never_reaches_the_input_set_guard_as_nan() -> None:
    """A finite u with a state of 1e300: the input-set guard's step length (inf/inf in
    plain arithmetic) must not turn into NaN."""
    veh = sf.Vehicle()
    filt = sf.ICBFFilter(
        veh.dynamics, veh.analytic_barrier(), veh.tracking_law(), dt=0.1, gamma=5.0,
        guards=[sf.InputSetGuard(veh.input_set)],
    )  # fmt: skip
    u = np.array([0.1, 0.0])
    for x, flags in [
        ([1e300, 1e300, 0.1], ("non-finite-input",)),
        ([0.5, 0.5, 1e300], ("non-finite-input",)),
        ([1e60, -1e60, 0.1], ()),  # within the domain: an ordinary step
    ]:
        u_next, res = filt.step(np.array(x), u)
        assert np.all(np.isfinite(u_next)) and np.linalg.norm(u_next) <= 0.5 + 1e-12
        assert res.flags == flags and (not flags or res.solution.message)


def test_builtin_models_never_raise_math_errors_on_infinite_angles() -> None:
    """math.cos(inf) raises ValueError: the models' scalar paths must not call it on an
    infinite angle (they return NaN, which the filter flags)."""
    for system in [make_system(n) for n in SYSTEM_NAMES] + [sf.AdaptiveCruiseControl()]:
        n, m = system.state_dim, system.input_dim
        barrier = system.analytic_barrier()
        nominal = getattr(system, "nominal", None)
        policy = None
        if system.name == "acc":
            policy = system.nominal
        elif callable(nominal):
            policy = nominal()
        for index in range(n + m):
            for value in (np.inf, -np.inf, np.nan):
                x, u = np.full(n, 0.3), np.full(m, 0.1)
                if index < n:
                    x[index] = value
                else:
                    u[index - n] = value
                with np.errstate(all="ignore"):
                    system.dynamics(x, u)
                    barrier.rows(x, u)
                    if policy is not None:
                        policy(x)
                        sf.TrackingLaw(policy, system.dynamics)(x, u)
