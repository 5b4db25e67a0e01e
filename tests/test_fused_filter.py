"""The compiled filter step (learning.fused_filter) against the numpy ICBFFilter it fuses."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from helpers import randomize_normalization  # noqa: E402

import safefilter as sf  # noqa: E402
from learning.fast_inference import (  # noqa: E402
    NumpyBarrier,
    NumpyDynamics,
    NumpyPolicy,
    NumpyStructuredBarrier,
)
from learning.fused_filter import FusedFilter, fuse, fused_available  # noqa: E402
from learning.networks import BarrierNet, DynamicsNet, PolicyNet  # noqa: E402
from learning.shaping import StructuredBarrier  # noqa: E402
from safefilter.class_k import CubicClassK  # noqa: E402
from safefilter.filter import ICBFFilter  # noqa: E402
from safefilter.guards import BarrierGuard, InputSetGuard, LookaheadGuard  # noqa: E402
from safefilter.integral_law import SimpleTrackingLaw, TrackingLaw  # noqa: E402
from safefilter.navigation.supervisor import DeadlockSupervisor, GoalSwitchingPolicy  # noqa: E402
from safefilter.sets import Ball  # noqa: E402
from safefilter.simulation import simulate  # noqa: E402
from solvers.exceptions import ProblemError  # noqa: E402

pytestmark = pytest.mark.skipif(not fused_available(), reason="learning._fused_step not built")

N, M, ANGLES = 3, 2, (2,)
FIELDS = ("v", "h", "p", "q", "phi")


def _randomize(module: torch.nn.Module, seed: int, shift: float = 0.0) -> torch.nn.Module:
    """Random normalization buffers; ``shift`` moves the last bias (h_θ: the safe fraction)."""
    randomize_normalization(module, seed)
    if shift:
        with torch.no_grad():
            list(module.parameters())[-1].add_(shift)
    return module


def _parts(
    activation: str = "relu",
    saturation: Any = 0.45,
    priority: tuple = (),
    h_shift: float = -0.07,
    hidden: tuple | None = None,
) -> tuple:
    torch.manual_seed(0)  # the layers' initial weights: the same networks in every test
    widths: dict[str, Any] = {} if hidden is None else {"hidden": hidden}
    dyn = _randomize(DynamicsNet(N, M, activation="tanh", angle_indices=ANGLES, **widths), 0)
    pol_kw: dict[str, Any] = dict(angle_indices=ANGLES, saturation=saturation)
    if priority:
        pol_kw.update(saturation_priority=priority)
    pol = _randomize(PolicyNet(N, M, **pol_kw, **widths), 1)
    bar = _randomize(
        BarrierNet(N, M, activation=activation, angle_indices=ANGLES, **widths), 2, h_shift
    )
    with torch.no_grad():  # h_θ steep in u, so one Δt step of u can cross h = 0
        bar.mlp.net[0].weight[:, -M:] *= 20.0
    return NumpyDynamics(dyn), NumpyPolicy(pol), NumpyBarrier(bar)


def _filter(
    F: Any,
    pi: Any,
    h: Any,
    law: str = "tracking",
    *,
    input_set: Any = "ball",
    barrier_guard: bool = True,
    lookahead_guard: bool = True,
    lookahead_margin: float = 0.005,
    **options: Any,
) -> ICBFFilter:
    """The reference filter; the guard flags pick its guards (all three by default)."""
    tracking = TrackingLaw(pi, F, 10.0) if law == "tracking" else SimpleTrackingLaw(pi, 10.0)
    guards: list[Any] = []
    if input_set is not None:
        guards.append(InputSetGuard(Ball(np.zeros(M), 0.5) if input_set == "ball" else input_set))
    if barrier_guard:
        guards.append(BarrierGuard())
    if lookahead_guard:
        guards.append(LookaheadGuard(margin=lookahead_margin))
    opts: dict[str, Any] = dict(dt=0.1, gamma=1.0, mode="closed_form", guards=guards)
    opts.update(options)
    return ICBFFilter(F, h, tracking, **opts)


def _points(count: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    return [
        (
            np.array([rng.uniform(-1.5, 1.5), rng.uniform(-1.5, 1.5), rng.uniform(-4, 4)]),
            rng.uniform(-0.6, 0.6, M),
        )
        for _ in range(count)
    ]


def _assert_same_step(ref: ICBFFilter, fused: FusedFilter, x: np.ndarray, u: np.ndarray) -> Any:
    a, ra = ref.step(x, u)
    b, rb = fused.step(x, u)
    assert rb.guarded == ra.guarded
    assert rb.status == ra.status and rb.solution.active == ra.solution.active
    np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-11)
    for name in FIELDS:
        np.testing.assert_allclose(getattr(rb, name), getattr(ra, name), rtol=1e-9, atol=1e-11)
    assert np.all(np.isfinite(b))
    return ra


CONFIGS = {
    "all guards": {},
    "barrier guard only": dict(lookahead_guard=False, lookahead_margin=0.0),
    "look-ahead without barrier guard": dict(barrier_guard=False),
    "no guards": dict(
        barrier_guard=False, lookahead_guard=False, lookahead_margin=0.0, input_set=None
    ),
    "paper update": dict(input_update="paper"),
    "cubic gamma": dict(gamma=CubicClassK(2.0)),
    "margin 0": dict(lookahead_margin=0.0),
    "margin 0.05": dict(lookahead_margin=0.05),
}


def test_fused_margin_matches_where_the_barrier_is_positive() -> None:
    """h_θ(x, u_b) ≈ 0.03–0.05 (no shift), margin 0.035: the look-ahead's τ is then the
    backup's own value or μ, so a wrong margin or τ would show."""
    F, pi, h = _parts(h_shift=0.0)
    ref = _filter(F, pi, h, lookahead_margin=0.035)
    fused = fuse(ref)
    guarded = sum(_assert_same_step(ref, fused, x, u).guarded for x, u in _points(150, 4))
    assert guarded >= 10


@pytest.mark.parametrize("config", sorted(CONFIGS))
def test_fused_step_matches_numpy_filter(config: str) -> None:
    F, pi, h = _parts()
    ref = _filter(F, pi, h, **CONFIGS[config])
    fused = fuse(ref)
    bisected, backed_off = 0, 0
    for x, u in _points(150, 0):
        before = fused.passes()
        _assert_same_step(ref, fused, x, u)
        after = fused.passes()
        bisected += after["h values"] - before["h values"] >= BarrierGuard.bisections
        backed_off += after["F values"] - before["F values"] >= 3
    # the guards' bisections were exercised, not only the plain step
    if config in ("all guards", "barrier guard only"):
        assert bisected >= 10
    if config in ("all guards", "look-ahead without barrier guard"):
        assert backed_off >= 10


@pytest.mark.parametrize(
    "activation, saturation, priority, law",
    [
        ("tanh", 0.45, (), "tracking"),
        ("softplus", 0.45, (), "simple"),
        ("relu", None, (), "tracking"),
        ("relu", 0.45, (0,), "tracking"),
    ],
)
def test_fused_networks_and_saturations_match(
    activation: str, saturation: Any, priority: tuple, law: str
) -> None:
    F, pi, h = _parts(activation, saturation, priority)
    ref = _filter(F, pi, h, law=law)
    fused = fuse(ref)
    for x, u in _points(60, 1):
        _assert_same_step(ref, fused, x, u)
        f = fused.dynamics(x, u)
        np.testing.assert_allclose(f, F(x, u), rtol=1e-12, atol=1e-13)
        pi_c, J_c = fused._model.policy(x, None)
        np.testing.assert_allclose(np.frombuffer(pi_c), pi(x), atol=1e-12)
        np.testing.assert_allclose(np.frombuffer(J_c).reshape(M, N), pi.jacobian(x), atol=1e-10)
        assert fused._model.barrier(x, u) == pytest.approx(float(h.values(x, u)[0]), abs=1e-12)


def test_fused_tanh_matches_libm_over_its_range() -> None:
    """F_θ's tanh is the C kernel's own (exp by polynomial): compare a one-layer-wide
    network whose pre-activations sweep ±25 (beyond the cap at 20) with numpy's tanh."""
    F, pi, h = _parts()
    torch.manual_seed(1)
    with torch.no_grad():
        big = DynamicsNet(N, M, activation="tanh", angle_indices=ANGLES)
        for p in big.parameters():
            p.mul_(40.0)  # pre-activations of tens: tanh saturates, the cap is crossed
    F_big = NumpyDynamics(big)
    fused_big = fuse(_filter(F_big, pi, h))
    for x, u in _points(40, 2):
        np.testing.assert_allclose(fused_big.dynamics(x, u), F_big(x, u), rtol=1e-12, atol=1e-9)


def test_fused_closed_loop_follows_numpy_trajectory() -> None:
    veh = sf.Vehicle()
    F, pi, h = _parts()
    ref = _filter(F, pi, h)
    fused = fuse(ref)
    x0 = np.array([0.05, 0.1, 0.3])
    a = simulate(veh, ref.step, x0, horizon=5.0, dt=0.1)
    b = simulate(veh, fused.step, x0, horizon=5.0, dt=0.1)
    assert a.states.shape == b.states.shape
    np.testing.assert_allclose(b.states, a.states, atol=1e-9)
    np.testing.assert_allclose(b.inputs, a.inputs, atol=1e-9)


def test_fused_follows_goal_switching_shift_and_supervisor() -> None:
    veh = sf.Vehicle()
    F, pi, h = _parts()
    switching = GoalSwitchingPolicy.for_system(pi, veh)
    ref = _filter(F, switching, h)
    fused = fuse(ref)
    for subgoal in (None, np.array([0.3, 0.8]), np.array([1.2, -0.4])):
        switching.set_goal(subgoal)
        for x, u in _points(30, 3):
            _assert_same_step(ref, fused, x, u)
    switching.set_goal(None)
    sup_ref = DeadlockSupervisor(veh, ref, switching, dt=0.1)
    sup_fused = DeadlockSupervisor(veh, fused, switching, dt=0.1)
    x0 = np.array([0.05, 0.1, 0.3])
    a = simulate(veh, sup_ref, x0, horizon=4.0, dt=0.1)
    b = simulate(veh, sup_fused, x0, horizon=4.0, dt=0.1)
    np.testing.assert_allclose(b.states, a.states, atol=1e-8)


@pytest.mark.parametrize("config", ["all guards", "barrier guard only"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_fused_non_finite_state_falls_back_like_numpy(config: str, bad: float) -> None:
    """A NaN or inf in x: the same fallback (the input held), status, guard flag and
    next input as the numpy filter."""
    F, pi, h = _parts()
    ref = _filter(F, pi, h, **CONFIGS[config])
    fused = fuse(ref)
    u = np.array([0.1, -0.1])
    for k in range(N):
        x = np.array([0.3, 0.2, 0.1])
        x[k] = bad
        a, ra = ref.step(x, u)
        b, rb = fused.step(x, u)
        assert rb.status == ra.status and rb.fallback == ra.fallback
        assert rb.guarded == ra.guarded
        np.testing.assert_array_equal(b, a)
        np.testing.assert_array_equal(rb.h, ra.h)  # NaN where numpy's is NaN
        assert np.all(np.isfinite(b)) and np.all(np.isfinite(rb.v))


def test_fused_rejects_what_it_does_not_compile() -> None:
    F, pi, h = _parts()
    with pytest.raises(ProblemError, match="closed_form"):
        fuse(_filter(F, pi, h, mode="qp"))
    with pytest.raises(ProblemError, match="NumpyDynamics"):
        fuse(_filter(lambda x, u: F(x, u), pi, h))
    with pytest.raises(ProblemError, match="NumpyPolicy"):
        fuse(ICBFFilter(F, h, TrackingLaw(lambda x: pi(x), F), dt=0.1, mode="closed_form"))
    with pytest.raises(ProblemError, match="gamma"):
        fuse(_filter(F, pi, h, gamma=lambda v: 2.0 * v))
    with pytest.raises(ProblemError, match="ICBFFilter"):
        fuse(object())  # type: ignore[arg-type]
    structured = NumpyStructuredBarrier(StructuredBarrier(F_module(), sf.Vehicle()), F)
    with pytest.raises(ProblemError, match="NumpyBarrier"):
        fuse(_filter(F, pi, structured))
    with pytest.raises(ProblemError, match="layer"):  # wider than the C code's 512
        fuse(_filter(NumpyDynamics(DynamicsNet(N, M, hidden=(600,), angle_indices=ANGLES)), pi, h))
    fused = fuse(_filter(F, pi, h))
    with pytest.raises(ProblemError, match=r"shape \(3,\)"):
        fused.step(np.zeros(4), np.zeros(M))
    with pytest.raises(ProblemError, match=r"u \(2,\)"):
        fused.step(np.zeros(N), np.zeros(3))


def F_module() -> Any:
    torch.manual_seed(2)
    return DynamicsNet(N, M, angle_indices=ANGLES)


def test_compiled_model_is_initialized_once_and_refuses_use_before() -> None:
    F, pi, h = _parts()
    fused = fuse(_filter(F, pi, h))
    model = fused._model
    with pytest.raises(TypeError, match="once"):
        model.__init__(*[None] * 8)
    blank = type(model).__new__(type(model))
    with pytest.raises(RuntimeError, match="not initialized"):
        blank.step(np.zeros(N), np.zeros(M), None)
    with pytest.raises(RuntimeError, match="not initialized"):
        blank.barrier(np.zeros(N), np.zeros(M))
    with pytest.raises(ValueError, match="float64"):
        model.step(np.zeros(N, dtype=np.float32), np.zeros(M), None)


def test_fused_counts_network_passes() -> None:
    F, pi, h = _parts()
    fused = fuse(_filter(F, pi, h, barrier_guard=False, lookahead_guard=False))
    before = fused.passes()
    fused.step(np.array([0.1, 0.2, 0.3]), np.zeros(M))
    after = fused.passes()
    # an unguarded step: one F value, one h gradient, one π Jacobian, no h values
    assert {k: after[k] - before[k] for k in after} == {
        "F values": 1,
        "h values": 0,
        "h gradients": 1,
        "pi jacobians": 1,
    }


def test_warm_started_guards_match_plain_bisection_with_fewer_passes() -> None:
    """The guards' warm start (ICBFFilter(warm_start=True), the default) keeps a fraction
    only when it is still the boundary. A held state, as in a stall: steps at x plus
    0.1 mm of noise, the same u, where the barrier guard bisects; warm and plain
    bisection give the same inputs, compiled or not, the warm one with fewer h passes."""
    F, pi, h = _parts()
    probe = fuse(_filter(F, pi, h, warm_start=False))
    for x, u in _points(150, 0):
        before = probe.passes()["h values"]
        probe.step(x, u)
        if probe.passes()["h values"] - before >= BarrierGuard.bisections:
            break
    else:
        raise AssertionError("no point where the barrier guard bisects")
    rng = np.random.default_rng(8)
    held = [x + 1e-4 * rng.standard_normal(N) for _ in range(30)]
    inputs, passes = {}, {}
    for warm in (False, True):
        ref = _filter(F, pi, h, warm_start=warm)
        fused = fuse(ref)
        inputs[warm] = [ref.step(xk, u)[0] for xk in held]
        fused_inputs = [fused.step(xk, u)[0] for xk in held]
        np.testing.assert_allclose(fused_inputs, inputs[warm], atol=1e-11)
        passes[warm] = fused.passes()["h values"]
    np.testing.assert_array_equal(inputs[True], inputs[False])
    assert passes[True] < 0.6 * passes[False]


def test_fused_reset_forgets_the_warm_start() -> None:
    """After reset() the first bisecting step costs what a fresh filter's does (no hint),
    and repeating it warm costs less: the hint was kept, then dropped."""
    F, pi, h = _parts()
    fused = fuse(_filter(F, pi, h))
    for x, u in _points(150, 0):
        before = fused.passes()["h values"]
        fused.step(x, u)
        if fused.passes()["h values"] - before >= BarrierGuard.bisections:
            break

    def cost() -> int:
        before = fused.passes()["h values"]
        fused.step(x, u)
        return fused.passes()["h values"] - before

    fused.reset()
    cold = cost()
    warm = cost()
    fused.reset()
    assert cost() == cold and warm < cold


def test_float32_networks_match_float64_to_float32_rounding() -> None:
    F, pi, h = _parts()
    ref = _filter(F, pi, h)
    f64, f32 = fuse(ref), fuse(ref, "float32")
    assert f32.precision == "float32"
    for x, u in _points(60, 7):
        f_ref = F(x, u)
        np.testing.assert_allclose(f32.dynamics(x, u), f_ref, rtol=1e-5, atol=1e-5)
        assert f32._model.barrier(x, u) == pytest.approx(f64._model.barrier(x, u), abs=1e-5)
        pi32, J32 = f32._model.policy(x, None)
        np.testing.assert_allclose(np.frombuffer(pi32), pi(x), atol=1e-5)
        np.testing.assert_allclose(
            np.frombuffer(J32).reshape(M, N), pi.jacobian(x), rtol=1e-4, atol=1e-4
        )
    with pytest.raises(ProblemError, match="precision"):
        fuse(ref, "float16")


def test_float32_step_stays_near_the_numpy_step() -> None:
    """The whole float32 step (networks, closed form, guards) on the random networks:
    next inputs within 1e-4 of numpy's where no guard decision flips, and flips rare."""
    F, pi, h = _parts()
    ref = _filter(F, pi, h)
    f32 = fuse(ref, "float32")
    flips = 0
    for x, u in _points(150, 9):
        a, ra = ref.step(x, u)
        b, rb = f32.step(x, u)
        assert np.all(np.isfinite(b))
        if rb.guarded != ra.guarded or np.max(np.abs(b - a)) > 1e-4:
            flips += 1
        else:
            np.testing.assert_allclose(b, a, atol=1e-4)
    assert flips <= 3


@pytest.mark.parametrize("hidden", [(40,), (44, 20), (72, 8)])
def test_fused_odd_widths_use_every_panel(hidden: tuple) -> None:
    """Widths that are not multiples of 32 (or 64 in float32): the 8/16-wide and single
    panels of the packed kernels, against the numpy step."""
    F, pi, h = _parts(hidden=hidden)
    ref = _filter(F, pi, h)
    fused, f32 = fuse(ref), fuse(ref, "float32")
    for x, u in _points(40, 10):
        _assert_same_step(ref, fused, x, u)
        np.testing.assert_allclose(f32.dynamics(x, u), F(x, u), rtol=1e-5, atol=1e-5)
        assert f32._model.barrier(x, u) == pytest.approx(float(h.values(x, u)[0]), abs=1e-5)
