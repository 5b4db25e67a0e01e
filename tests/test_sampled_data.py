"""The sampled-data margin (safefilter.sampled_data): h ≥ 0 between samples, not only at them."""

from __future__ import annotations

import numpy as np
import pytest

import safefilter as sf
from safefilter.sampled_data import SampledDataMargin
from solvers import ProblemError

DT, GAMMA, ALPHA, STEPS = 0.02, 5.0, 1.0, 2000  # Ames et al.'s cruise control, 40 s


def _acc_run(margin):
    """The cruise nominal through TrackingLaw from v = 18 m/s, z = 100 m, RK4 plant.

    Returns the final state, the headway margins b = z − T_h v (m) after each step,
    the speeds, the input rates |u_{k+1} − u_k|/Δt (N/s), the inputs (N) and the filter.
    """
    acc = sf.AdaptiveCruiseControl()
    filt = sf.ICBFFilter(
        acc.dynamics,
        acc.analytic_barrier(alpha=ALPHA),
        sf.TrackingLaw(acc.nominal, acc.dynamics),
        dt=DT,
        gamma=GAMMA,
        sampled_data_margin=margin,
    )
    x = np.array([18.0, 100.0])
    u = acc.nominal(x)
    margins, speeds, rates, inputs = [], [], [], []
    for _ in range(STEPS):
        u_next, _ = filt.step(x, u)
        rates.append(abs(float(u_next[0] - u[0])) / DT)
        u = u_next
        x = sf.rk4_step(acc.dynamics, x, u, DT)
        margins.append(x[1] - acc.headway * x[0])
        speeds.append(x[0])
        inputs.append(float(u[0]))
    return x, np.array(margins), np.array(speeds), np.array(rates), np.array(inputs), filt


@pytest.mark.slow
def test_cruise_control_without_a_margin_dips_below_its_headway() -> None:
    """What the margin is for: the continuous-time condition at Δt = 0.02 s lets b dip
    about 1 mm below 0."""
    x, margins, *_ = _acc_run(None)
    assert -2e-3 < margins.min() < -5e-4
    acc = sf.AdaptiveCruiseControl()
    assert abs(x[0] - acc.v_lead) < 1e-6 and abs(x[1] - acc.headway * acc.v_lead) < 1e-3


@pytest.mark.slow
def test_cruise_control_margin_from_the_model_keeps_the_headway() -> None:
    """The bound of ACCBarrier.sampled_data_margin: b ≥ 0 throughout, and the loop
    settles at the predicted equilibrium b = (ε + δ/γ₀)/α, v = v_lead."""
    acc = sf.AdaptiveCruiseControl()
    speeds, rate = (13.5, 24.5), 6000.0
    margin = acc.analytic_barrier(alpha=ALPHA).sampled_data_margin(GAMMA, rate, speeds)
    x, margins, v, rates, inputs, filt = _acc_run(margin)
    # the bound's premises held along the run: speeds and input rates in its region
    assert speeds[0] <= v.min() and v.max() <= speeds[1] and rates.max() <= rate
    assert margins.min() >= 0.0
    delta, offset = margin.margins(DT, 2, 2, 1)
    predicted = (offset[0] + delta[0] / GAMMA) / ALPHA
    assert abs(x[0] - acc.v_lead) < 1e-6
    assert abs(x[1] - (acc.headway * acc.v_lead + predicted)) < 1e-3
    assert 0.0 < predicted < 0.75  # the price of the bound: under 3 % of the headway
    assert np.abs(inputs).max() <= 0.27 * acc.mass * acc.gravity + 1e-9
    assert filt.sampled_data_margin is margin


@pytest.mark.slow
def test_cruise_control_user_margin_keeps_the_headway_at_the_same_equilibrium() -> None:
    acc = sf.AdaptiveCruiseControl()
    x, margins, *_ = _acc_run(SampledDataMargin(delta=0.01))
    assert margins.min() >= 0.0
    # δ/(γ₀ α) = 2 mm further back than the unmargined T_h v_lead
    assert abs(x[0] - acc.v_lead) < 1e-6
    assert abs(x[1] - (acc.headway * acc.v_lead + 0.01 / (GAMMA * ALPHA))) < 1e-3


def _vehicle_min_h(margin, start, gamma=10.0, dt=0.05, seconds=8.0, substeps=10):
    """The least obstacle row of h(x(t), u) over the run, sampled inside each period."""
    vehicle = sf.Vehicle()
    barrier = vehicle.analytic_barrier(alpha=5.0, margin=0.0)
    filt = sf.ICBFFilter(
        vehicle.dynamics, barrier, vehicle.tracking_law(), dt=dt, gamma=gamma,
        guards=[sf.InputSetGuard(vehicle.input_set)], sampled_data_margin=margin,
    )  # fmt: skip
    x, u = np.array(start, dtype=float), np.zeros(2)
    lowest = np.inf
    for _ in range(int(round(seconds / dt))):
        u, _ = filt.step(x, u)
        for _ in range(substeps):
            x = sf.rk4_step(vehicle.dynamics, x, u, dt / substeps)
            lowest = min(lowest, float(barrier.values(x, u)[:-1].min()))
    return lowest, x


@pytest.mark.slow
@pytest.mark.parametrize("start_index, gamma, dt", [(2, 10.0, 0.05), (7, 8.0, 0.1)])
def test_vehicle_margin_keeps_h_nonnegative_between_samples(start_index, gamma, dt) -> None:
    """Without the margin the state creeps into h < 0 between samples (and cuts past
    the obstacle); with ε = 0.02 it keeps h ≥ 0, and stops in front of the obstacle
    where the min-norm filter can only brake (the deadlock of docs/design.md §4)."""
    vehicle = sf.Vehicle()
    start = vehicle.sample_initial_states(20, np.random.default_rng(0))[start_index]
    without, _ = _vehicle_min_h(None, start, gamma, dt)
    assert without < 0.0
    margin = SampledDataMargin(delta=0.0, offset=0.02)
    with_margin, x = _vehicle_min_h(margin, start, gamma, dt)
    assert with_margin >= 0.0
    assert float(vehicle.obstacles.clearance(x[:2])) > 0.0


def test_the_margin_tightens_q_by_delta_plus_gamma_of_the_offset() -> None:
    """With a linear γ₀ the row is pᵀv ≥ q + δ + γ₀ ε: checked against the plain filter."""
    vehicle = sf.Vehicle()
    x, u = np.array([0.4, 0.3, 0.7]), np.array([0.2, 0.1])
    delta, offset = np.array([0.1, 0.2, 0.3]), 0.05

    def make(margin):
        return sf.ICBFFilter(
            vehicle.dynamics, vehicle.analytic_barrier(), vehicle.tracking_law(), dt=0.1,
            gamma=4.0, sampled_data_margin=margin,
        )  # fmt: skip

    _, plain = make(None).step(x, u)
    _, tight = make(SampledDataMargin(delta=delta, offset=offset)).step(x, u)
    np.testing.assert_allclose(tight.q - plain.q, delta + 4.0 * offset, rtol=0, atol=1e-12)
    np.testing.assert_allclose(tight.p, plain.p)
    assert np.all(tight.p @ tight.v >= tight.q - 1e-9)  # the tightened row holds


def test_margin_from_bounds_is_dt_times_lipschitz_dot_rates() -> None:
    lipschitz = np.array([[1.0, 2.0, 3.0], [0.0, 0.0, 4.0]])
    rates = np.array([0.5, 0.25, 2.0])
    gradient = np.array([[0.5], [1.5]])
    margin = SampledDataMargin(lipschitz=lipschitz, rates=rates, input_gradient=gradient)
    delta, offset = margin.margins(0.1, 2, 2, 1)
    np.testing.assert_allclose(delta, 0.1 * np.array([0.5 + 0.5 + 6.0, 8.0]))
    np.testing.assert_allclose(offset, 0.1 * 2.0 * np.array([0.5, 1.5]))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({}, "either delta"),
        ({"delta": 0.1, "lipschitz": [1.0], "rates": [1.0]}, "either delta"),
        ({"delta": -0.1}, "finite values >= 0"),
        ({"delta": np.nan}, "finite values >= 0"),
        ({"lipschitz": [1.0, 2.0]}, "both lipschitz"),
        ({"lipschitz": [1.0, 2.0], "rates": [1.0]}, "shape"),
        ({"lipschitz": [1.0], "rates": [1.0], "input_gradient": [1.0]}, "m < n"),
    ],
)
def test_margin_options_are_validated(kwargs, match) -> None:
    with pytest.raises(ProblemError, match=match):
        SampledDataMargin(**kwargs)


def test_a_margin_that_does_not_fit_the_barrier_is_refused_at_the_first_step() -> None:
    vehicle = sf.Vehicle()
    filt = sf.ICBFFilter(
        vehicle.dynamics, vehicle.analytic_barrier(), vehicle.tracking_law(), dt=0.1,
        sampled_data_margin=SampledDataMargin(delta=[0.1, 0.2]),
    )  # fmt: skip
    with pytest.raises(ProblemError, match="k = 3 rows"):
        filt.step(np.array([0.4, 0.3, 0.7]), np.array([0.2, 0.1]))
    with pytest.raises(ProblemError, match="sampled_data_margin"):
        sf.ICBFFilter(vehicle.dynamics, vehicle.analytic_barrier(), dt=0.1, sampled_data_margin=0.1)
