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

TEST_GRACE = 2.0
"""Seconds a call may return after its limit here: the suite runs on shared machines, where a
call may wait for a core; ``bench/fuzz_solvers.py`` holds calls to ``TIME_LIMIT_GRACE``."""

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
        counts, _ = run_fuzz(400, seed=20240611, solvers=FAST, bad_input_every=8, grace=TEST_GRACE)
    assert counts.total("trials") > 0
    assert counts.failures() == 0, _report(counts)
    # the fuzz set must exercise the claims it checks
    assert counts.total("optimal") > counts.total("trials") // 4, _report(counts)


@pytest.mark.slow
def test_seeded_random_problems_on_the_slow_backends() -> None:
    if not SLOW:
        pytest.skip("scs / cvxpy not installed")
    with silenced_c_stdout():
        counts, _ = run_fuzz(60, seed=7, solvers=SLOW, bad_input_every=0, grace=TEST_GRACE)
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


# Found by bench/fuzz_solvers.py: every q ~1e-30, rows one and three nearly opposite, so the
# feasible set is a thin wedge through the origin and the optimum is v ≈ 0. Clarabel (alone
# and under cvxpy) stopped 4.9e-6 from it on both rows, with large, nearly cancelling
# multipliers that the honesty rule accepts; PIQP stopped 4.2e-7 from it.
WEDGE = ICBFProblem(
    p=[
        [-0.5560616948728894, 0.01665072204488064],
        [0.0002007067260505796, -8.467982562608328e-05],
        [0.5405926445814685, -0.030078508874872206],
    ],
    q=[1.897545339203082e-30, -4.727773483788257e-31, -3.275569770801674e-31],
)


@pytest.mark.parametrize("name", ["clarabel", "cvxpy", "piqp"])
def test_interior_point_answer_on_the_degenerate_wedge_agrees_with_the_reference(name) -> None:
    if name not in solvers.available_solvers():
        pytest.skip(f"{name} not installed")
    ref = reference_solution(WEDGE)
    assert ref.trusted and np.abs(ref.v).max() < 1e-20
    with silenced_c_stdout(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sol = solve(WEDGE, name)
    counts = FuzzCounts()
    check_solution(name, WEDGE, sol, ref, counts)
    assert counts.failures() == 0, _report(counts)
    assert sol.optimal, sol.message  # polished to the exact optimum, not merely refused
    assert float(np.abs(sol.v - ref.v).max()) <= 1e-6


def test_polish_finds_the_exact_optimum_from_an_interior_point_answer() -> None:
    from solvers.polish import polish

    # the point Clarabel returned on WEDGE: on rows one and three, 4.9e-6 from the optimum
    exact, why = polish(WEDGE, np.array([-1.76781931e-07, -4.92595451e-06]))
    assert why == "" and exact is not None
    assert float(np.abs(exact).max()) < 1e-20
    # a soft row past a bound: v₂ ≤ 0.25 holds v₂ below the row's 0.5, so (ρ large) v₂ sits
    # on the bound and the slack s = 0.5 − v₂ = 0.25 is paid; a point 3e-7 off is pulled in
    prob = ICBFProblem([[1.0, 0.0], [0.0, 1.0]], [1.0, 0.5], soft=[False, True], v_ub=[5, 0.25])
    exact, why = polish(prob, np.array([1.0 + 3e-7, 0.25 - 2e-7, 0.25 - 1e-7]))
    assert why == "" and exact is not None
    np.testing.assert_allclose(exact, [1.0, 0.25, 0.25], atol=1e-12)


def test_an_unconfirmed_polish_downgrades_the_claim_with_its_reason(monkeypatch) -> None:
    import solvers.polish as polish_module

    prob = ICBFProblem([[1.0, 0.0]], [1.0], v_lb=[-5, -5], v_ub=[5, 5])
    w = np.array([1.0, 0.0])
    ok = polish_module.polished_answer(prob, w, "clarabel", 0.0)
    assert ok.optimal
    monkeypatch.setattr(polish_module, "polish", lambda problem, w: (None, "no settled set"))
    bad = polish_module.polished_answer(prob, w, "clarabel", 0.0)
    assert not bad.optimal and bad.fallback and bad.status is solvers.Status.SOLVER_FAILED
    assert "polish could not confirm" in bad.message and "no settled set" in bad.message


def test_fuzz_chunk_is_seeded_by_its_index_and_counts_merge() -> None:
    from solvers.study.fuzz import fuzz_chunk

    names = [n for n in ("daqp_direct", "closed_form") if n in solvers.available_solvers()]
    spec = dict(
        seed=3, chunk=1, start=40, size=20, solvers=names, bad_input_every=10, time_limit=1.0
    )
    a, b = fuzz_chunk(spec), fuzz_chunk(spec)
    assert a["counts"] == b["counts"] and a["size"] == 20
    other = fuzz_chunk({**spec, "chunk": 2})
    assert other["counts"] != a["counts"]  # another chunk draws other problems
    total = FuzzCounts.from_dict(a)
    total.merge(FuzzCounts.from_dict(other))
    for name in names:
        assert total.counts[name]["trials"] == (
            a["counts"][name]["trials"] + other["counts"][name]["trials"]
        )
    assert set(total.max_call_s) == set(names)
    with pytest.raises(ProblemError, match="time_limit"):
        fuzz_chunk({k: v for k, v in spec.items() if k != "time_limit"})
    with pytest.raises(ProblemError, match="counts"):
        FuzzCounts.from_dict({"totals": {}})


def test_a_call_past_its_time_limit_is_counted() -> None:
    import time as _time

    from solvers.study.fuzz import TIME_LIMIT_GRACE, trial

    class Overrunning:
        """Claims a native limit but ignores it: returns ``TIME_LIMIT_GRACE`` + 0.1 s late."""

        name = "test_overrunning"
        native_time_limit = True

        def solve(self, problem, **options):
            _time.sleep(float(options["time_limit"]) + TIME_LIMIT_GRACE + 0.1)
            return solvers.get_backend("daqp_direct").solve(problem)

    solvers.register(Overrunning())
    try:
        counts = FuzzCounts()
        trial(ICBFProblem([[1.0, 0.0]], [1.0]), [Overrunning.name], counts, time_limit=0.05)
        assert counts.counts[Overrunning.name]["over_time_limit"] == 1
        assert counts.failures() == 1 and counts.max_call_s[Overrunning.name] > 0.35
        counts = FuzzCounts()
        trial(ICBFProblem([[1.0, 0.0]], [1.0]), ["daqp_direct"], counts, time_limit=0.05)
        assert counts.failures() == 0, _report(counts)
    finally:
        solvers.registry._BACKENDS.pop(Overrunning.name)


def test_bench_fuzz_resumes_from_the_chunks_on_disk(tmp_path) -> None:
    import json
    import subprocess
    import sys
    from pathlib import Path

    names = [n for n in ("daqp_direct", "closed_form") if n in solvers.available_solvers()]
    script = Path(__file__).resolve().parents[1] / "bench" / "fuzz_solvers.py"
    out = tmp_path / "solvers.json"
    cmd = [sys.executable, str(script), "--problems", "30", "--chunk", "10", "--workers", "1"]
    cmd += ["--solvers", ",".join(names), "--no-progress", "--out", str(out)]
    subprocess.run(cmd, check=True, capture_output=True, timeout=300)
    first = json.loads(out.read_text())
    assert first["problems_done"] == 30 and first["chunks_done"] == 3 and first["failures"] == 0
    # an interrupted run: one chunk missing on disk is run again, the others are kept
    partial = dict(first)
    partial["chunks"] = {k: v for k, v in first["chunks"].items() if k != "1"}
    out.write_text(json.dumps(partial))
    again = subprocess.run(cmd, check=True, capture_output=True, text=True, timeout=300)
    assert "1 chunks run now" in again.stdout
    second = json.loads(out.read_text())
    assert second["counts"] == first["counts"] and second["totals"] == first["totals"]
    # another plan on the same file is refused, naming what differs
    other = subprocess.run([*cmd, "--seed", "5"], capture_output=True, text=True, timeout=300)
    assert other.returncode != 0 and "seed" in other.stderr


# Found by bench/fuzz_solvers.py: rows one and two are opposite (a band of width ~9e149 in pᵀv),
# row three is a null row (‖p‖² ≤ P_NORM_EPS, q < 0), the box is ~1e156 wide. HiGHS stopped
# the margin LP with "model status unknown", which read as infeasible: the reference and
# daqp_direct said infeasible while four back-ends returned a point that satisfies every row.
BAND = ICBFProblem(
    p=[
        [-10272461.019257564, 12592315.645568933, 20940737.554586288],
        [10272461.019257564, -12592315.645568933, -20940737.554586288],
        [3.048665741347035e-07, 4.738578124141237e-08, -7.045114988177948e-08],
    ],
    q=[-1.548972968624494e150, 6.162035124556474e149, -1.6219829258982843e150],
    v_lb=[-np.inf, -7.443839386968585e156, -2.9770621808468734e156],
    v_ub=[9.644013818760349e156, np.inf, 2.4686997911204646e156],
    slack_weight=12.396387681873795,
)


def test_a_feasible_band_with_a_huge_box_is_found_feasible() -> None:
    assert solvers.hard_feasible(BAND)
    ref = reference_solution(BAND)
    assert ref.feasible  # (not trusted: at ‖v‖ ~ 1e142 its KKT residual is not meaningful)
    counts = FuzzCounts()
    with silenced_c_stdout(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for name in solvers.available_solvers():
            if name == "closed_form":
                continue
            sol = solve(BAND, name)
            assert sol.status is not solvers.Status.INFEASIBLE, (name, sol.message)
            check_solution(name, BAND, sol, ref, counts)
    assert counts.failures() == 0, _report(counts)


# Found by bench/fuzz_solvers.py. Row two has ‖p‖² = 5e-26 ≤ P_NORM_EPS and a q below the
# null-row tolerance, so the library reads it as 0 ≥ 0 and the optimum is v ≈ 3.1e-12 (row
# three); the tight solvers of the reference honoured 2.3e-13 · v ≥ 1.6e-13 (v = 0.701), and
# daqp, daqp_direct and HiGHS were counted 0.701 away from it.
NULL_ROW = ICBFProblem(
    p=[[0.884012664553962], [2.268415154879654e-13], [0.35240452035955505]],
    q=[9.202075571064896e-13, 1.5905100896243891e-13, 1.1093662457040898e-12],
    v_lb=[-1.3572120358945023],
    v_ub=[1.9675379095840972],
    slack_weight=26940.490234337285,
    slack_mode="penalty",
)


def test_the_reference_reads_a_hard_null_row_as_the_library_does() -> None:
    ref = reference_solution(NULL_ROW)
    assert ref.trusted
    assert ref.v[0] == pytest.approx(1.1093662457040898e-12 / 0.35240452035955505, rel=1e-6)
    counts = FuzzCounts()
    for name in ("daqp_direct", "daqp", "highs", "quadprog"):
        check_solution(name, NULL_ROW, solve(NULL_ROW, name), ref, counts)
    assert counts.failures() == 0 and counts.total("within_tolerance") == 0, _report(counts)


# Found by bench/fuzz_solvers.py: rows of norm ~1e-4 and 1e-5 with every q ~1e-12. DAQP's
# absolute primal tolerance (1e-9) on the raw rows left v 1.7e-8 from the optimum; on rows
# scaled to unit norm it bounds the distance to each half-space instead.
SMALL_ROWS = ICBFProblem(
    p=[
        [0.00022123166731196945, -0.00017159761759782792, 0.00016122833256310137],
        [-4.094313730549606e-05, 7.24930044235139e-05, -5.6740572898549546e-05],
        [1.9079833643728685, 0.7253297914992545, -0.39482219505812427],
        [1.651679713599964, -0.4493132294829438, 0.23378997756166653],
    ],
    q=[
        8.15391617332943e-13,
        5.145271767934801e-13,
        -1.0705750384076488e-12,
        1.1655881334605873e-12,
    ],
    v_lb=[-1.2089841790922111, -0.076909144862301, -np.inf],
    v_ub=[2.7625679338191467, 0.48991538095281045, 2.645619250230029],
    slack_weight=9583.648374273414,
    slack_mode="penalty",
)


def test_daqp_direct_meets_the_exact_bar_on_rows_of_small_norm() -> None:
    ref = reference_solution(SMALL_ROWS)
    assert ref.trusted
    sol = solve(SMALL_ROWS, "daqp_direct")
    assert sol.optimal
    err = float(np.abs(sol.v - ref.v).max()) / max(1.0, float(np.abs(ref.v).max()))
    assert err <= 1e-10, err


def test_row_scales_lengthen_short_rows_only_and_do_not_overflow() -> None:
    from solvers.backends.daqp_direct_ import row_scales

    p = np.array([[3.0, 4.0], [3e200, 4e200], [1e-7, 0.0], [0.0, 0.0], [3e-5, 4e-5], [0.3, 0.4]])
    # rows of norm ≥ 1 and rows with ‖p‖² ≤ P_NORM_EPS (1e-12) keep scale 1
    np.testing.assert_allclose(row_scales(p), [1.0, 1.0, 1.0, 1.0, 2e4, 2.0], rtol=1e-14)


def test_daqp_direct_keeps_a_long_row_to_the_result_checks_tolerance() -> None:
    # Scaled to unit norm, the row 1e8·v₂ ≥ 0.05 would be held by DAQP to 1e-9 in its own
    # units, 0.1 in the problem's: the result check then refused a correct answer, and in
    # penalty mode the soft row came back relaxed with slack 0.05 instead of 0.
    hard = ICBFProblem([[1.0, 0.0], [0.0, 1e8]], [1.0, 0.05])
    sol = solve(hard, "daqp_direct")
    assert sol.status is solvers.Status.SOLVED
    np.testing.assert_allclose(sol.v, [1.0, 5e-10], rtol=1e-9)
    soft = hard.with_data(soft=[False, True], slack_mode="penalty")
    sol = solve(soft, "daqp_direct")
    assert sol.optimal and float(sol.slack.max()) <= 1e-12, (sol.status, sol.slack)


# Found by bench/fuzz_solvers.py: infeasible by 3.9e-9 over the box, more than the LP's
# INFEASIBILITY_MARGIN (1e-9) and less than FEASIBILITY_TOL (1e-6). SCS answered with a point
# that holds the row to 5.1e-9: honest by the rule every status is held to (docs/reliability.md).
NEARLY_FEASIBLE = ICBFProblem(
    p=[[-2.079199303422089, 0.3964344239814018, 1.1344108670113953, -0.3900764783169448]],
    q=[1.2335259250602131e-08],
    v_lb=[
        -4.150568238729133e-10,
        -1.404539539012676e-09,
        -1.4772280070134438e-09,
        -8.109171447256219e-10,
    ],
    v_ub=[
        1.1884908056418107e-08,
        6.4012613667661655e-09,
        4.13814285859471e-09,
        4.881402302497682e-09,
    ],
    slack_weight=2312.16,
    slack_mode="penalty",
)


def test_an_optimal_claim_on_a_problem_infeasible_within_tolerance_is_judged_by_its_point() -> None:
    from dataclasses import replace

    ref = reference_solution(NEARLY_FEASIBLE)
    assert not ref.feasible
    sol = solve(NEARLY_FEASIBLE, "daqp_direct")
    assert not sol.optimal  # the exact back-end calls it infeasible
    corner = np.where(NEARLY_FEASIBLE.p[0] > 0, NEARLY_FEASIBLE.upper, NEARLY_FEASIBLE.lower)
    gap = float(NEARLY_FEASIBLE.q[0] - NEARLY_FEASIBLE.p[0] @ corner)
    assert 1e-9 < gap < 1e-6  # the best point of the box misses the row by that much
    counts = FuzzCounts()
    close = replace(sol, v=corner, status=solvers.Status.SOLVED)
    check_solution("test", NEARLY_FEASIBLE, close, ref, counts)
    assert counts.counts["test"]["within_tolerance"] == 1 and counts.failures() == 0
    far_prob = NEARLY_FEASIBLE.with_data(q=[1e-3])  # infeasible by far more than the tolerance
    check_solution("test", far_prob, close, reference_solution(far_prob), counts)
    assert counts.counts["test"]["wrong_infeasible"] == 1


def test_null_rows_as_zero_reads_only_satisfiable_hard_null_rows() -> None:
    from solvers.fallback import null_rows_as_zero

    prob = ICBFProblem(
        p=[[1.0, 0.0], [1e-7, 0.0], [1e-7, 0.0], [1e-7, 0.0]],
        q=[0.5, 1e-13, 0.3, 0.2],
        soft=[False, False, False, True],
    )
    read = null_rows_as_zero(prob)
    # row 1 holds for every v (q within NULL_ROW_Q_TOL); row 2 is unsatisfiable and stays,
    # so the problem stays infeasible; the soft row 3 keeps its priced slack
    np.testing.assert_array_equal(read.p, [[1.0, 0.0], [0.0, 0.0], [1e-7, 0.0], [1e-7, 0.0]])
    np.testing.assert_array_equal(read.q, [0.5, 0.0, 0.3, 0.2])
    plain = ICBFProblem(p=[[1.0, 0.0], [0.0, 0.0]], q=[0.5, -1.0])
    assert null_rows_as_zero(plain) is plain


# Found by bench/fuzz_solvers.py: row three has ‖p‖² = 4.1e-13 ≤ P_NORM_EPS and q < 0, so it
# holds for every v as the library reads it; quadprog's v ≈ −7.4e5 (row one) was counted as
# violating it by 0.44.
NULL_ROW_HOLDS = ICBFProblem(
    p=[
        [-1.5310023063544692e-06],
        [1.5292525089760827e30],
        [6.420737814552601e-07],
        [-5.387086923431552e-13],
    ],
    q=[1.1295129524012115, 0.46322073728232244, -0.02485288407977152, -0.7140140022713883],
    soft=[False, True, False, True],
    v_lb=[-634617873858.8899],
    v_ub=[236216894800.72778],
    slack_weight=93.9742901287484,
)


def test_an_answer_is_judged_on_the_rows_as_the_library_reads_them() -> None:
    ref = reference_solution(NULL_ROW_HOLDS)
    counts = FuzzCounts()
    with silenced_c_stdout(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sol = solve(NULL_ROW_HOLDS, "quadprog")
        assert sol.optimal and sol.v[0] < -7e5, (sol.status, sol.v)
        check_solution("quadprog", NULL_ROW_HOLDS, sol, ref, counts)
        for name in ("daqp_direct", "highs", "clarabel"):  # whatever they claim is judged alike
            check_solution(name, NULL_ROW_HOLDS, solve(NULL_ROW_HOLDS, name), ref, counts)
    assert counts.counts["quadprog"]["optimal"] == 1 and counts.failures() == 0, _report(counts)


# Found by bench/fuzz_solvers.py: answers the honesty rule accepts (feasible to
# FEASIBILITY_TOL, KKT residual at most OPTIMALITY_TOL) that were 1.1e-6 to 9.7e-7 from the
# optimum: beside a row of norm 1e150, in a box 1e-8 wide, and OSQP's / HiGHS's own
# tolerances. ``finalize`` now refines a loose accepted point by the active-set polish.
LOOSE_ANSWERS = {
    "daqp_direct-long-row": (
        "daqp_direct",
        ICBFProblem(
            p=[
                [
                    -3.132903709718449e149,
                    1.9670028802268313e149,
                    1.370371254960766e150,
                    -1.1220562347266567e149,
                ],
                [-0.9795242950711834, -1.840948283754586, -0.9812305787353833, 3.0798060727427794],
                [
                    0.42660800256698717,
                    -0.39751461792157483,
                    0.3718794885897332,
                    0.16968108717394478,
                ],
            ],
            q=[-3.7096201018470626e-06, 2.691857538996873e-07, 2.833426081828101e-06],
            slack_weight=364086.92282940855,
        ),
    ),
    "daqp_direct-tiny-box": (
        "daqp_direct",
        ICBFProblem(
            p=[
                [
                    -1.319150010218649,
                    -0.009280316168762808,
                    0.08317821966325768,
                    0.7427383463950833,
                ]
            ],
            q=[3.336881829895343e-08],
            v_lb=[
                -4.756888790576629e-09,
                -2.3439786689311086e-08,
                -np.inf,
                -5.0198360166750347e-08,
            ],
            v_ub=[
                3.920362464229799e-08,
                8.771632598929959e-09,
                5.391681863645505e-09,
                3.569877776839936e-08,
            ],
            slack_weight=431286.9409617865,
        ),
    ),
    "osqp-soft-rows": (
        "osqp",
        ICBFProblem(
            p=[
                [-1.7473765685307146e-08, 1.0933211843229861e-07, 7.668676657330147e-08],
                [-158.62723223099226, -485.29432639651026, -451.77628771242564],
                [127566.00692733542, -272012.8026729694, -288922.6699009355],
                [0.6138015309688462, -1.8351769990399207, 0.3292756801880244],
            ],
            q=[2.1792939991100284, 0.8849051950245742, 0.4423326751065187, 1.0045175464806753],
            soft=[True, False, True, False],
            slack_weight=450.76710406788675,
            slack_mode="penalty",
        ),
    ),
    "highs-wide-box": (
        "highs",
        ICBFProblem(
            p=[
                [-0.5313711233558113, 1.5170685451460768, 1.28088580637019],
                [1.2469673616360166, 0.3660567277687512, 0.4853937081560411],
                [-1.4280039544560497e-12, 4.634308688036884e-13, 0.0],
            ],
            q=[0.38060658701206035, 0.013700632569641588, -0.10087675961560849],
            v_lb=[-21390112071.00159, -np.inf, -198619387083.48547],
            v_ub=[165200237478.57465, 9303831891.351915, np.inf],
            slack_weight=5565.607465501427,
            slack_mode="penalty",
        ),
    ),
}


@pytest.mark.parametrize("case", sorted(LOOSE_ANSWERS))
def test_a_loose_accepted_answer_is_refined_to_the_agreement_bar(case) -> None:
    from solvers.study.fuzz import agreement_tol

    name, problem = LOOSE_ANSWERS[case]
    if name not in solvers.available_solvers():
        pytest.skip(f"{name} is not installed")
    ref = reference_solution(problem)
    assert ref.trusted
    with silenced_c_stdout(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sol = solve(problem, name)
    assert sol.optimal, sol.message
    err = float(np.abs(sol.v - ref.v).max()) / max(1.0, float(np.abs(ref.v).max()))
    assert err <= agreement_tol(name), err


def test_finalize_polishes_only_a_loose_point_and_keeps_it_where_the_polish_fails(
    monkeypatch,
) -> None:
    import solvers.polish
    from solvers._finalize import finalize

    problem = ICBFProblem([[1.0, 0.0], [0.0, 2.0]], [1.0, 1.0])  # optimum (1, 0.5)
    calls: list[np.ndarray] = []
    real = solvers.polish.polish

    def counting(prob: ICBFProblem, w: np.ndarray) -> tuple[np.ndarray | None, str]:
        calls.append(np.array(w))
        return real(prob, w)

    monkeypatch.setattr(solvers.polish, "polish", counting)
    tight = finalize(problem, np.array([1.0, 0.5]), "test", 0.0)
    assert tight.optimal and not calls  # an exact point costs no polish
    loose = finalize(problem, np.array([1.0 - 1e-8, 0.5]), "test", 0.0)
    assert loose.optimal and len(calls) == 1
    np.testing.assert_array_equal(loose.v, [1.0, 0.5])  # refined to the optimum
    raw = finalize(problem, np.array([1.0 - 1e-8, 0.5]), "test", 0.0, refine=False)
    np.testing.assert_array_equal(raw.v, [1.0 - 1e-8, 0.5])
    monkeypatch.setattr(solvers.polish, "polish", lambda prob, w: (None, "no active set"))
    kept = finalize(problem, np.array([1.0 - 1e-8, 0.5]), "test", 0.0)
    assert kept.optimal  # the polish finding nothing does not overturn the honesty rule
    np.testing.assert_array_equal(kept.v, [1.0 - 1e-8, 0.5])


def test_finalize_refines_a_point_loose_in_a_bound_or_in_its_kkt_residual_alone() -> None:
    from solvers._finalize import finalize

    # box side violated by 1e-8 (scaled 5e-9), rows exactly held: looseness from the bound
    boxed = ICBFProblem([[1.0, 0.0]], [1.0], v_lb=[-1.0, 0.5], v_ub=[2.0, 1.0])  # optimum (1, .5)
    sol = finalize(boxed, np.array([1.0, 0.5 - 1e-8]), "test", 0.0)
    assert sol.optimal
    np.testing.assert_array_equal(sol.v, [1.0, 0.5])
    # feasible, every row held, but 1e-8 short of stationary: looseness from the KKT residual
    interior = ICBFProblem([[1.0, 0.0]], [-1.0])  # optimum v = 0, the row inactive
    sol = finalize(interior, np.array([1e-8, 0.0]), "test", 0.0)
    assert sol.optimal
    np.testing.assert_array_equal(sol.v, [0.0, 0.0])


def test_a_polished_point_that_fails_the_rule_leaves_the_raw_point(monkeypatch) -> None:
    import solvers.polish
    from solvers._finalize import finalize

    problem = ICBFProblem([[1.0, 0.0], [0.0, 2.0]], [1.0, 1.0])
    # the "polished" point violates the first row by 0.5: it must not replace the raw one
    monkeypatch.setattr(solvers.polish, "polish", lambda prob, w: (np.array([0.5, 0.5]), ""))
    sol = finalize(problem, np.array([1.0 - 1e-8, 0.5]), "test", 0.0)
    assert sol.optimal
    np.testing.assert_array_equal(sol.v, [1.0 - 1e-8, 0.5])


def test_the_refinement_is_silent_and_cannot_raise_on_overflowing_rows() -> None:
    from solvers._finalize import finalize

    # a short hard row with a huge, inactive right-hand side: q/‖p‖ overflows in the polish
    problem = ICBFProblem([[2e-6, 0.0], [0.0, 1.0]], [-1e308, 1.0])
    with warnings.catch_warnings(), np.errstate(all="raise"):
        warnings.simplefilter("error")
        sol = finalize(problem, np.array([0.0, 1.0 - 1e-8]), "test", 0.0)
    assert sol.optimal and abs(sol.v[1] - 1.0) <= 2e-8  # the raw point or the polished one


# --------------------------------------------------------------------------- exactness
# A soft row against the exactly opposite hard row (as the fuzz draws them): with
# t = pᵀv the problem is min t²/‖p‖² + ρ(q₁ − t)² over t ≤ −q₂, so v* = t*·p/‖p‖² with
# t* = min(ρq₁‖p‖²/(1 + ρ‖p‖²), −q₂): a closed form in rational arithmetic. At ρ‖p‖² ~ 1e11
# the active-set solve in float64 is some 1e-7 off it (every float64 method, the float64
# reference included); the polish's refinement and the fuzz's exact reference are not.
OPPOSITE_P = np.array(
    [-96.11052693212098, 244.34586406087556, -593.4404131347487, -55.2300402846252]
)


def _opposite(rho: float) -> tuple[ICBFProblem, np.ndarray]:
    from fractions import Fraction

    q1, q2 = 0.6780694938653441, 2.2085897191976
    problem = ICBFProblem(
        p=[OPPOSITE_P, -OPPOSITE_P], q=[q1, q2], soft=[True, False], slack_weight=rho,
        slack_mode="penalty",
    )  # fmt: skip
    norm2 = sum(Fraction(x) ** 2 for x in OPPOSITE_P.tolist())
    t = min(Fraction(rho) * Fraction(q1) * norm2 / (1 + Fraction(rho) * norm2), -Fraction(q2))
    return problem, np.array([float(t * Fraction(x) / norm2) for x in OPPOSITE_P.tolist()])


@pytest.mark.parametrize("rho", [1e3, 1e5, 1e6])
def test_exact_optimum_matches_the_rational_closed_form(rho: float) -> None:
    from solvers.study.exact import exact_optimum

    problem, v_star = _opposite(rho)
    ref = reference_solution(problem)
    w = exact_optimum(problem, [np.concatenate([ref.v, ref.slack[:1]])])
    assert w is not None
    np.testing.assert_array_equal(w[:4], v_star)  # both are the rounded rational optimum


@pytest.mark.parametrize("rho", [1e5, 1e6])
def test_refined_polish_reaches_the_exact_optimum_of_opposite_rows(rho: float) -> None:
    problem, v_star = _opposite(rho)
    claimed = 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for name in ("quadprog", "clarabel", "highs", "piqp"):
            if name not in solvers.available_solvers():
                continue
            sol = solve(problem, name)
            if sol.optimal:
                claimed += 1
                err = float(np.abs(sol.v - v_star).max()) / max(1.0, float(np.abs(v_star).max()))
                assert err <= 1e-14, (name, err)  # was ~1e-7 without the refinement
    assert claimed, "no back-end claimed an optimum"


# Found by bench/fuzz_solvers.py: a soft row asking for q ≈ 4e7 with ρ ≈ 7e3 against a box
# of size ~30. The optimum is the box corner along −p_1; quadprog's point stopped 7.1e-7
# inside the bound v_3 ≤ 39.79 (1.8e-8 relative, over the 1e-8 bar), which the KKT test
# counts as active, so nothing refined it; and the polish's plain solve, with the slack
# ~4e7 in the same vector as v ~ 40, was itself off by ~2e-7 in v.
CORNER = ICBFProblem(
    p=[
        [-2.3772380919083327, -0.34502161422154415, 0.2250383742622228],
        [0.9853504205442697, -1.99427842428212, -0.9321688970651476],
        [-0.6012968629191286, -0.6353461498427171, 1.6173976958691607],
    ],
    q=[37572012.198476225, -22062241.414723173, -17191446.427996267],
    soft=[True, False, False],
    v_lb=[-26.67680722405425, -28.06916756468983, -30.038508626835178],
    v_ub=[32.38856266093456, 28.788240645671078, 39.78874036092213],
    slack_weight=7073.628941037654,
    slack_mode="penalty",
)


def test_a_point_near_a_bound_it_should_be_on_is_polished_onto_it() -> None:
    from solvers._finalize import finalize
    from solvers.study.exact import exact_optimum

    corner = np.array([CORNER.v_lb[0], CORNER.v_lb[1], CORNER.v_ub[2]])
    inside = corner - np.array([0.0, 0.0, 7.06466047e-07])  # quadprog's point
    w = np.concatenate([inside, CORNER.minimal_slack(inside)[CORNER.soft]])
    exact = exact_optimum(CORNER, [w])
    assert exact is not None
    np.testing.assert_array_equal(exact[:3], corner)  # the optimum is the corner, exactly
    sol = finalize(CORNER, w, "test", 0.0)
    assert sol.optimal and sol.status is solvers.Status.RELAXED, sol
    np.testing.assert_array_equal(sol.v, corner)
    unrefined = finalize(CORNER, w, "test", 0.0, refine=False)
    assert unrefined.optimal  # the rule alone accepts the point 1.8e-8 off
    assert float(np.abs(unrefined.v - corner).max()) / 40.0 > 1e-8


@pytest.mark.parametrize("norm", [1e-3, 1.0, 1e3])
def test_a_point_near_a_row_it_should_be_on_is_polished_onto_it(norm: float) -> None:
    from solvers._finalize import finalize

    # ‖v‖² s.t. norm·v_1 ≥ norm: the optimum is (1, 0), on the row; the point lies 3e-8
    # inside it, a distance the KKT test counts as active (the residual is 3e-8·norm)
    problem = ICBFProblem(p=[[norm, 0.0]], q=[norm])
    inside = np.array([1.0 + 3e-8, 0.0])
    assert finalize(problem, inside, "test", 0.0, refine=False).optimal
    sol = finalize(problem, inside, "test", 0.0)
    assert sol.optimal, sol
    np.testing.assert_allclose(sol.v, [1.0, 0.0], rtol=0.0, atol=1e-15)


# Found by bench/fuzz_solvers.py: a soft row of norm 1e30 beside a soft row of norm 2e-12
# that sets v ~ 3e-7. The float64 residual of the 1e30 row is ~5e22, rounding error of
# terms ~1e23, so the row looked 4.9e-8 away; polished onto it, v moved 2.8e-8 off the
# exact optimum, which every exact back-end had returned.
ROUNDED_ROW = ICBFProblem(
    p=[
        [-5.65375643732692e-13, 1.0922427877407087e-12,
         1.7119286161185662e-12, -1.255197493320156e-12],
        [1.1281069711398553, -0.025890326913061774, -0.19839372818155973, 1.1534412471798148],
        [0.24131509997329806, 0.07030409108873618, 0.004895425968596645, 0.21189444956979178],
        [5.3323828539755196e29, 6.050190996210485e29, 3.949257510389005e29, 6.330126079874125e29],
    ],
    q=[0.37755232890978724, -0.7789607776968598, -1.7700291139992734, -0.2086672109061963],
    soft=[True, True, False, True],
    v_lb=[-242238505690.78033, -75975981865.23674, -173048561072.19766, -np.inf],
    v_ub=[346980251121.2717, 191319474943.4583, 45863472233.09757, 108120528949.9528],
    slack_weight=597461.2756255879,
    slack_mode="penalty",
)  # fmt: skip


def test_a_row_near_only_by_its_rounding_error_is_not_polished_onto() -> None:
    from solvers._finalize import finalize
    from solvers.fallback import null_rows_as_zero
    from solvers.study.exact import exact_optimum

    problem = null_rows_as_zero(ROUNDED_ROW)
    ref = reference_solution(problem)
    exact = exact_optimum(problem, [np.concatenate([ref.v, ref.slack[problem.soft]])])
    assert exact is not None
    sol = finalize(problem, exact, "test", 0.0)
    assert sol.optimal, sol
    np.testing.assert_array_equal(sol.v, exact[: problem.m])  # the optimum is kept as it is
    for name in ("daqp_direct", "quadprog"):
        answer = solve(ROUNDED_ROW, name)
        assert answer.optimal, answer
        assert float(np.abs(answer.v - exact[: problem.m]).max()) <= 1e-20, name


def test_a_point_within_tolerance_of_an_infeasible_problem_is_called_infeasible() -> None:
    from solvers._finalize import finalize

    problem = NEARLY_FEASIBLE
    corner = np.where(problem.p[0] > 0, problem.upper, problem.lower)  # misses by 1e-9..1e-6
    w = np.concatenate([corner, [0.0]]) if problem.n_vars > problem.m else corner
    sol = finalize(problem, w, "test", 0.0)
    assert sol.status is solvers.Status.INFEASIBLE and not sol.optimal, sol
    assert finalize(problem, w, "test", 0.0, refine=False).optimal  # the rule alone accepts it


# Found by bench/fuzz_solvers.py: rows of norm 3e30 and 2e150 beside rows of norm 1e-150 and
# 2e12. The exact optimum, rounded to float64, misses the 3e30 row by ~5e7 in its own units
# (‖p‖·ulp(v)), 72 times FEASIBILITY_TOL·(1 + |q|): without the allowance for a residual's
# rounding the rule rejected it and kept daqp_direct's point, 2.2e-7 from the optimum.
HUGE_ROWS = ICBFProblem(
    p=[
        [1.5580328792398792e30, 1.6633117981416203e30,
         1.3041469845529534e30, -6.647140370830414e29],
        [-3.335273815928861e149, -8.439143488187443e149,
         -1.8753904023013586e150, 9.193677058849356e149],
        [8.165480755062053e-152, 1.8153391836748207e-151,
         -7.253357945071547e-151, -5.1448909554370827e-151],
        [-949151921032.1046, -82335993039.309, -460726632791.50165, 2084007812603.5232],
    ],
    q=[702630.0399337568, 431910.82419854956, -3146906.736977025, 1837956.2175882724],
    v_lb=[-9.388951660282753e156, -np.inf, -2.2099789907790182e156, -np.inf],
    v_ub=[2.0216311115150566e156, np.inf, 1.2824560949825312e156, 9.436978913667049e156],
    slack_weight=495615.33025893924,
)  # fmt: skip


def test_the_rule_allows_a_residual_its_own_rounding_error() -> None:
    from solvers._finalize import finalize
    from solvers.study.exact import exact_optimum

    ref = reference_solution(HUGE_ROWS)
    exact = exact_optimum(HUGE_ROWS, [ref.v])
    assert exact is not None
    row = HUGE_ROWS.p[0] @ exact - HUGE_ROWS.q[0]
    assert row < -1e-6 * (1.0 + abs(HUGE_ROWS.q[0]))  # "violated" in the rule's units
    assert finalize(HUGE_ROWS, exact, "test", 0.0, refine=False).optimal
    sol = solve(HUGE_ROWS, "daqp_direct")
    assert sol.optimal
    err = float(np.abs(sol.v - exact).max()) / max(1.0, float(np.abs(exact).max()))
    assert err <= 1e-8, err


def test_a_claim_off_a_wrong_float_reference_is_judged_on_the_exact_optimum() -> None:
    from dataclasses import replace

    problem, v_star = _opposite(1e3)
    sol = solve(problem, "daqp_direct")
    assert sol.optimal
    ref = reference_solution(problem)
    counts = FuzzCounts()
    check_solution("daqp_direct", problem, sol, replace(ref, v=ref.v + 1e-6), counts)
    row = counts.counts["daqp_direct"]
    assert row["exact_reference"] == 1 and counts.failures() == 0 and row["within_tolerance"] == 0
    # a claim that is off the exact optimum still counts against it
    off = replace(sol, v=sol.v + 1e-6 * np.sign(OPPOSITE_P) * -1.0)
    counts = FuzzCounts()
    check_solution("daqp_direct", problem, off, replace(ref, v=ref.v + 1e-6), counts)
    assert counts.counts["daqp_direct"]["exact_reference"] == 1
    assert (
        counts.total("disagree") + counts.total("dishonest") + counts.total("within_tolerance") == 1
    )


def test_the_polish_and_the_rounding_allowance_survive_overflowing_rows() -> None:
    from solvers._finalize import finalize
    from solvers.polish import polish

    # rows whose norm overflows float64 (1.4e200 · √2 is fine, Σ p² is not): the polish
    # normalises them by their largest entry and finds the optimum v = (1e100, ~0)
    problem = ICBFProblem([[1e200, -1e200], [1e200, 1e200]], [1e300, 1e300])
    with np.errstate(all="raise"):
        x, why = polish(problem, np.array([1e150, 1e150]))
    assert why == "" and x is not None
    assert np.all((problem.p @ x - problem.q) / problem.q >= -1e-12), problem.p @ x
    # a row whose residual terms overflow (Σ|p_ij v_j| = 3e308): no allowance, no exception
    wide = ICBFProblem([[1.5e308, -1.5e308]], [1.0])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sol = finalize(wide, np.array([1.0, 1.0]), "test", 0.0)
    assert sol.status is solvers.Status.FALLBACK, sol  # p·v = 0 misses q = 1
