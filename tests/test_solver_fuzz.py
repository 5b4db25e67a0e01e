"""Fuzzing the solver layer: random and hostile problems on every installed back-end.

Each answer is checked against the reference (``solvers.study.reference``) and an
independent KKT residual (``solvers.study.fuzz.check_solution``): no NaN, no
optimal status for an infeasible or non-optimal point, agreement with the
reference to 1e-8 (exact back-ends) or 1e-6 (the others), and no exception but
ProblemError. The same checks at scale: ``bench/fuzz_solvers.py``.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import solvers
from solvers import ICBFProblem, ProblemError, solve
from solvers.study.fuzz import FuzzCounts, check_solution, random_problem, run_fuzz
from solvers.study.measure import silenced_c_stdout
from solvers.study.reference import reference_solution

SLOW_BACKENDS = ("scs", "cvxpy")
"""Back-ends whose calls take tens of ms on hard instances: fewer trials here."""

FAST = [s for s in solvers.available_solvers() if s not in SLOW_BACKENDS]
SLOW = [s for s in solvers.available_solvers() if s in SLOW_BACKENDS]


def _report(counts: FuzzCounts) -> str:
    lines = [f"totals: {counts.as_dict()['totals']}"]
    lines += [f"{name}: {row}" for name, row in counts.counts.items()]
    lines += [f"  {kind} [{name}] {msg} :: {prob}" for kind, name, prob, msg in counts.examples]
    return "\n".join(lines)


@pytest.mark.slow
def test_seeded_random_problems_on_every_fast_backend() -> None:
    with silenced_c_stdout():
        counts, _ = run_fuzz(400, seed=20240611, solvers=FAST, bad_input_every=8)
    assert counts.total("trials") > 0
    assert counts.failures() == 0, _report(counts)
    # the fuzz set must exercise the claims it checks
    assert counts.total("optimal") > counts.total("trials") // 4, _report(counts)


@pytest.mark.slow
def test_seeded_random_problems_on_the_slow_backends() -> None:
    if not SLOW:
        pytest.skip("scs / cvxpy not installed")
    with silenced_c_stdout():
        counts, _ = run_fuzz(60, seed=7, solvers=SLOW, bad_input_every=0)
    assert counts.failures() == 0, _report(counts)


def test_check_solution_catches_a_dishonest_and_a_wrong_answer() -> None:
    prob = ICBFProblem([[1.0, 0.0]], [1.0], v_lb=[-5, -5], v_ub=[5, 5])
    ref = reference_solution(prob)
    good = solve(prob, "closed_form" if prob.closed_form_applies else None)
    counts = FuzzCounts()
    check_solution("daqp_direct", prob, solve(prob, "daqp_direct"), ref, counts)
    assert counts.failures() == 0

    from dataclasses import replace

    off = replace(good, v=np.array([1.0, 0.5]))  # feasible, not optimal: a dishonest claim
    check_solution("test", prob, off, ref, counts)
    bad = replace(good, v=np.array([0.0, 0.0]))  # violates the row
    check_solution("test", prob, bad, ref, counts)
    nan = replace(good, v=np.array([np.nan, 0.0]))
    check_solution("test", prob, nan, ref, counts)
    assert counts.counts["test"]["dishonest"] == 2 and counts.counts["test"]["nan"] == 1


def test_random_problem_is_seeded_and_valid() -> None:
    a = [random_problem(np.random.default_rng(3)) for _ in range(2)]
    assert np.array_equal(a[0].p, a[1].p) and np.array_equal(a[0].q, a[1].q)
    rng = np.random.default_rng(4)
    for _ in range(200):
        prob = random_problem(rng)
        assert np.all(np.isfinite(prob.p)) and np.all(np.isfinite(prob.q))


hostile = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.sampled_from([0.0, 1e-300, -1e-300, 1e300, -1e300, 1e-12, 1e12, math.nan, math.inf]),
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    p=arrays(float, (2, 2), elements=hostile),
    q=arrays(float, (2,), elements=hostile),
    lb=arrays(float, (2,), elements=hostile),
    ub=arrays(float, (2,), elements=hostile),
    rho=hostile,
    soft=st.lists(st.booleans(), min_size=2, max_size=2),
    mode=st.sampled_from(["exact", "penalty"]),
)
def test_hostile_data_gives_a_problem_error_or_an_honest_answer(
    p, q, lb, ub, rho, soft, mode
) -> None:
    try:
        prob = ICBFProblem(p, q, soft=soft, v_lb=lb, v_ub=ub, slack_weight=rho, slack_mode=mode)
    except ProblemError as exc:
        assert str(exc)  # names what was wrong
        return
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sol = solve(prob, "daqp_direct" if "daqp_direct" in FAST else None)
        ref = reference_solution(prob)
    counts = FuzzCounts()
    check_solution("daqp_direct", prob, sol, ref, counts)
    assert counts.failures() == 0, _report(counts)
    assert sol.v.shape == (2,) and sol.slack.shape == (2,) and np.all(sol.slack >= 0)


@settings(max_examples=200, deadline=None)
@given(
    name=st.sampled_from(["p", "q", "v_lb", "v_ub", "u", "phi", "dt", "u_lb", "u_ub"]),
    value=st.sampled_from([math.nan, math.inf, -math.inf, "x", None, [1.0, 2.0, 3.0]]),
)
def test_bad_arguments_raise_problem_error_naming_the_argument(name, value) -> None:
    kwargs = dict(
        p=[[1.0, 0.0]],
        q=[1.0],
        v_lb=[-1.0, -1.0],
        v_ub=[1.0, 1.0],
        u=[0.0, 0.0],
        phi=[0.0, 0.0],
        dt=0.1,
        u_lb=[-2.0, -2.0],
        u_ub=[2.0, 2.0],
    )
    kwargs[name] = value
    try:
        prob = ICBFProblem(**kwargs)
    except ProblemError as exc:
        assert name in str(exc) or name.split("_")[0] in str(exc), str(exc)
        return
    # accepted (an infinity on its own side, or None meaning "no bound"): solves honestly
    sol = solve(prob)
    assert np.all(np.isfinite(sol.v))
    if sol.optimal:
        assert solvers.certify(prob, sol.v) == ""


@pytest.mark.parametrize("name", solvers.available_solvers())
def test_each_backend_survives_extreme_scales(name) -> None:
    rng = np.random.default_rng(99)
    counts = FuzzCounts()
    with silenced_c_stdout(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for scale in (1e-150, 1e-30, 1e-8, 1e8, 1e30, 1e150):
            for k in (1, 2):
                p = rng.normal(size=(k, 2)) * scale
                prob = ICBFProblem(p, rng.normal(size=k))
                try:
                    sol = solve(prob, name)
                except ProblemError:
                    assert name == "closed_form" and k > 1
                    continue
                check_solution(name, prob, sol, reference_solution(prob), counts)
    assert counts.failures() == 0, _report(counts)
