"""The solver study: instance storage, the KKT check, the reference, the runner and the report."""

from __future__ import annotations

import csv
import json
import math
import warnings

import numpy as np
import pytest

from solvers import ICBFProblem, ICBFSolution, Status, available_solvers
from solvers.exceptions import ProblemError
from solvers.study import (
    HARD_CLASSES,
    InstanceSet,
    SolverConfig,
    default_configs,
    hard_instances,
    kkt_residual,
    load_instances,
    reference_solution,
    run_study,
    save_instances,
    write_report,
)
from solvers.study.measure import OUTCOMES
from solvers.study.reference import REFERENCE_KKT_TOL, effective_problem

FIELDS = ("p", "q", "soft", "v_lb", "v_ub", "u", "phi", "u_lb", "u_ub", "lower", "upper")


def _same(a: ICBFProblem, b: ICBFProblem) -> bool:
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        if (x is None) != (y is None):
            return False
        if x is not None and not (x.dtype == y.dtype and np.array_equal(x, y)):
            return False
    return (a.dt, a.slack_weight, a.slack_mode) == (b.dt, b.slack_weight, b.slack_mode)


def _mixed_set() -> InstanceSet:
    """Hard instances plus hand-built ones with every optional field set or unset."""
    hard = hard_instances(per_class=3, seed=7)
    extra = [
        ICBFProblem(p=[0.3, -1e-7], q=0.2),
        ICBFProblem(
            p=[[1.0, 2.0], [0.5, -1.0]],
            q=[0.1, -0.3],
            soft=[True, False],
            v_lb=[-1.0, -np.inf],
            v_ub=[2.0, 3.0],
            u=[0.1, -0.2],
            phi=[0.5, 0.25],
            dt=0.05,
            u_lb=-0.5,
            u_ub=[0.5, np.inf],
            slack_weight=3e6,
            slack_mode="penalty",
        ),
        ICBFProblem(p=[[1.0, 0.0, 2.0]], q=[1.0], u=[0.0, 1.0, 2.0]),
    ]
    probs = hard.problems + extra
    labels = hard.labels + ["x"] * len(extra)
    return InstanceSet("mixed", probs, labels, hard.sources + ["a", "b", "c"], {"seed": 7})


# ------------------------------------------------------------------ storage
def test_npz_round_trip_reproduces_instances_exactly(tmp_path):
    iset = _mixed_set()
    path = save_instances(iset, tmp_path / "sets" / "mixed.npz")
    back = load_instances(path)
    assert len(back) == len(iset)
    bad = [i for i, (a, b) in enumerate(zip(iset.problems, back.problems)) if not _same(a, b)]
    assert not bad, f"instances {bad} changed in the round trip"
    assert back.labels == iset.labels and back.sources == iset.sources
    assert back.meta == {"seed": 7} and back.name == "mixed"
    assert back.fingerprint() == iset.fingerprint()
    meta = json.loads(path.with_suffix(".json").read_text())
    assert meta["counts"] == iset.counts() and meta["count"] == len(iset)
    # written atomically: no temporary file is left beside the set
    assert sorted(p.name for p in path.parent.iterdir()) == ["mixed.json", "mixed.npz"]
    with np.load(path, allow_pickle=False) as z:  # nothing pickled
        assert all(z[k].dtype != object for k in z.files)


def test_instance_set_rejects_mismatched_labels():
    with pytest.raises(ProblemError, match="labels"):
        InstanceSet("x", [ICBFProblem(p=[1.0], q=0.0)], ["a", "b"])


def test_hard_set_is_seeded_and_covers_every_class():
    a, b, c = hard_instances(4, seed=1), hard_instances(4, seed=1), hard_instances(4, seed=2)
    assert a.fingerprint() == b.fingerprint() != c.fingerprint()
    assert a.counts() == {name: 4 for name in HARD_CLASSES}
    refs = [reference_solution(p) for p in a.problems]
    infeasible = [not r.feasible for r, lab in zip(refs, a.labels) if lab == "infeasible"]
    assert all(infeasible), "every 'infeasible' instance must be infeasible"
    slack = [r for r, lab in zip(refs, a.labels) if lab == "huge_slack"]
    assert all(r.feasible and r.slack.max() > 1e-9 for r in slack), "huge_slack needs slack"
    weights = [p.slack_weight for p, lab in zip(a.problems, a.labels) if lab == "huge_slack"]
    assert min(weights) >= 1e6 and max(weights) <= 1e8


# --------------------------------------------------------------- KKT / reference
def _hand_qp() -> ICBFProblem:
    # min v1² + v2²  s.t.  v1 + v2 ≥ 1,  v1 ≤ 0.2.  By hand: v* = (0.2, 0.8);
    # stationarity 2v* − λ(1, 1) + μ(1, 0) = 0 gives λ = 1.6, μ = 1.2.
    return ICBFProblem(p=[1.0, 1.0], q=1.0, v_ub=[0.2, np.inf])


def test_kkt_residual_against_hand_solved_qp():
    mats = _hand_qp().matrices()
    res = kkt_residual(mats, np.array([0.2, 0.8]))
    assert res.worst < 1e-12
    np.testing.assert_allclose(res.lam, [1.6], atol=1e-12)
    np.testing.assert_allclose(res.mu_ub, [1.2, 0.0], atol=1e-12)
    np.testing.assert_allclose(res.mu_lb, [0.0, 0.0], atol=0)
    # feasible but not optimal: the row is active, the bound is not, stationarity fails
    assert kkt_residual(mats, np.array([0.1, 0.9])).stationarity > 0.1
    # infeasible (violates v1 ≤ 0.2 by 0.3): the primal residual sees it
    wrong = kkt_residual(mats, np.array([0.5, 0.5]))
    assert wrong.primal == pytest.approx(0.3 / 1.5)
    # 1e-9 off the optimum along the row: the bound still counts as active, and the
    # residual is of the size of the error (not 0, not large)
    assert 1e-10 < kkt_residual(mats, np.array([0.2 - 1e-9, 0.8 + 1e-9])).worst < 1e-8
    # 1e-3 off: the bound is inactive there, so no multiplier can fix stationarity
    assert kkt_residual(mats, np.array([0.2 - 1e-3, 0.8 + 1e-3])).stationarity > 0.1


def test_kkt_residual_rejects_bad_points():
    mats = _hand_qp().matrices()
    with pytest.raises(ProblemError, match="shape"):
        kkt_residual(mats, np.zeros(3))
    with pytest.raises(ProblemError, match="finite"):
        kkt_residual(mats, np.array([np.nan, 0.0]))


def test_reference_solves_hand_qp_and_closed_form():
    ref = reference_solution(_hand_qp())
    assert ref.feasible and ref.method in ("quadprog", "daqp", "clarabel")
    np.testing.assert_allclose(ref.v, [0.2, 0.8], atol=1e-9)
    assert ref.objective == pytest.approx(0.68) and ref.trusted
    cf = reference_solution(ICBFProblem(p=[3.0, 4.0], q=5.0))
    assert cf.method == "closed_form"
    np.testing.assert_allclose(cf.v, [0.6, 0.8], rtol=1e-15)
    soft = reference_solution(
        ICBFProblem(p=[1.0], q=1.0, soft=True, slack_weight=1.0, slack_mode="penalty")
    )
    # min v² + s², v + s ≥ 1: v = s = 1/2
    np.testing.assert_allclose([soft.v[0], soft.slack[0]], [0.5, 0.5], atol=1e-12)


def test_reference_satisfies_kkt_on_hard_and_mixed_instances():
    iset = _mixed_set()
    checked = 0
    for problem in iset.problems:
        ref = reference_solution(problem)
        if not ref.feasible:
            continue
        eff = effective_problem(problem)
        w = np.concatenate([ref.v, ref.slack[eff.soft_index]])
        assert kkt_residual(eff.matrices(), w).worst <= max(ref.kkt, REFERENCE_KKT_TOL) + 1e-12
        assert eff.violation(ref.v, ref.slack) <= 1e-7 * (1 + np.abs(eff.q).max())
        checked += 1
    assert checked >= 10


# ----------------------------------------------------------------- the runner
class _Raises:
    name = "raises"

    def solve(self, problem, **options):
        raise RuntimeError("boom")


class _Garbage:
    """Returns an ICBFSolution with NaN v, or with the wrong size, or not a solution at all."""

    def __init__(self, kind: str) -> None:
        self.name, self.kind = f"garbage-{kind}", kind

    def solve(self, problem, **options):
        if self.kind == "object":
            return {"v": np.zeros(problem.m)}
        v = np.full(problem.m, np.nan) if self.kind == "nan" else np.zeros(problem.m + 1)
        return ICBFSolution(v, np.zeros(problem.k), Status.SOLVED, (), self.name, 1e-6)


def _tiny_sets() -> list[InstanceSet]:
    from safefilter.experiments.harvest import harvest

    harvested = harvest(
        vehicle_starts=1, double_integrator_starts=1, quadrotor_starts=0, horizon=1.0
    )
    return [harvested.head(16), hard_instances(per_class=2, seed=3)]


@pytest.fixture(scope="module")
def tiny_study(tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    names = [
        n for n in ("closed_form", "osqp_direct", "daqp", "quadprog") if n in available_solvers()
    ]
    configs = default_configs(names)
    fakes = [
        SolverConfig("raises", _Raises),
        SolverConfig("garbage-nan", lambda: _Garbage("nan")),
        SolverConfig("garbage-size", lambda: _Garbage("size")),
        SolverConfig("garbage-object", lambda: _Garbage("object")),
    ]
    configs = fakes[:2] + configs + fakes[2:]
    sets = _tiny_sets()
    result = run_study(sets, configs, out=out, repeats=2, progress=False)
    paths = write_report(result, out, command="pytest tiny study")
    return out, sets, configs, result, paths


def test_tiny_study_report_is_well_formed(tiny_study):
    out, sets, configs, result, paths = tiny_study
    for key in (
        "report",
        "by_class",
        "failures",
        "csv_harvested",
        "csv_hard",
        "profile_harvested",
        "scatter_hard",
    ):
        assert paths[key].exists() and paths[key].stat().st_size > 0, key
    for iset in sets:
        with open(out / f"study_{iset.name}.csv") as fh:
            rows = list(csv.DictReader(fh))
        assert [r["solver"] for r in rows] == [c.name for c in configs]
        for r in rows:
            if r["solver"].startswith(("raises", "garbage")):
                continue
            for col in ("success_rate", "optimal_rate", "median_time_us", "p99_time_us"):
                assert math.isfinite(float(r[col])), (r["solver"], col, r[col])
            assert 0.0 <= float(r["success_rate"]) <= 1.0
            assert int(r["n"]) > 0
            counts = json.loads(r["status_counts"])
            assert sum(counts.values()) == int(r["n"])
    text = paths["report"].read_text()
    assert "pytest tiny study" in text and "CPUs" in text and "qpsolvers" in text
    for c in configs:
        assert c.name in text


def test_real_solvers_succeed_and_match_reference(tiny_study):
    _, sets, configs, result, _ = tiny_study
    harvested = result.results[sets[0].name]
    for name in ("daqp[dense]", "quadprog[dense]", "osqp_direct"):
        if name in harvested:
            r = harvested[name]
            assert r["success"].all(), name
            assert np.nanmax(r["error"]) < 1e-6, name
    cf = harvested["closed_form"]
    plain = np.array(sets[0].labels) == "plain"
    assert np.array_equal(cf["applies"].astype(bool), plain)
    assert cf["success"][plain].all()


def test_raising_and_garbage_backends_are_failures_and_the_study_goes_on(tiny_study):
    _, sets, _, result, _ = tiny_study
    for iset in sets:
        per = result.results[iset.name]
        assert (per["raises"]["outcome"] == OUTCOMES.index("raised")).all()
        assert "boom" in per["raises"]["messages"][0]
        for kind in ("nan", "size", "object"):
            r = per[f"garbage-{kind}"]
            assert (r["outcome"] == OUTCOMES.index("garbage")).all(), kind
            assert not r["success"].any()
        # configurations run after the failing ones still solved
        assert per["daqp[dense]"]["success"].mean() > 0.8


def test_rerun_resumes_from_stored_results(tiny_study):
    out, sets, configs, result, _ = tiny_study

    def never():
        raise AssertionError("a stored result was solved again")

    reuse = [SolverConfig(c.name, never, c.options, c.applies, c.settings) for c in configs]
    again = run_study(sets, reuse, out=out, repeats=2, progress=False)
    for iset in sets:
        for c in configs:
            np.testing.assert_array_equal(
                again.results[iset.name][c.name]["time"], result.results[iset.name][c.name]["time"]
            )


# ---------------------------------------------------------------- harvesting
def test_harvest_plain_row_is_the_filters_soft_min():
    from safefilter import ICBFFilter, TrackingLaw, Vehicle, VehicleGoToGoal
    from safefilter.experiments.harvest import GAMMA, soft_min_row

    vehicle = Vehicle()
    law = TrackingLaw(VehicleGoToGoal(), vehicle.dynamics)
    kw = dict(dt=0.05, gamma=GAMMA)
    qp = ICBFFilter(vehicle.dynamics, vehicle.analytic_barrier(), law, mode="qp", **kw)
    cf = ICBFFilter(vehicle.dynamics, vehicle.analytic_barrier(), law, mode="closed_form", **kw)
    x, u = np.array([0.4, 0.55, math.pi]), np.array([0.3, 0.1])  # heading at an obstacle
    _, r_qp = qp.step(x, u)
    _, r_cf = cf.step(x, u)
    assert r_qp.p.shape[0] == vehicle.obstacles.count + 1
    p, q = soft_min_row(r_qp.p, r_qp.q, r_qp.h)
    np.testing.assert_allclose(p, r_cf.p[0], rtol=1e-12, atol=1e-14)
    assert q == pytest.approx(float(r_cf.q[0]), rel=1e-12, abs=1e-12)


def test_harvest_classes_and_counts():
    from safefilter.experiments.harvest import HARVEST_CLASSES, HarvestWarning, harvest

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        iset = harvest(
            vehicle_starts=1, double_integrator_starts=1, quadrotor_starts=1, horizon=0.5
        )
    # the quadrotor-pendulum is harvested when it can be built, else skipped with a note
    if "quadrotor_pendulum" in iset.meta["steps"]:
        assert iset.meta["steps"]["quadrotor_pendulum"] > 0 and not iset.meta["notes"]
    else:
        assert any(issubclass(w.category, HarvestWarning) for w in caught)
        assert "quadrotor_pendulum skipped" in iset.meta["notes"][0]
    assert iset.classes == list(HARVEST_CLASSES)
    counts = iset.counts()
    assert len(set(counts.values())) == 1 and counts["plain"] > 0
    by = dict(zip(HARVEST_CLASSES, iset.problems[:4]))
    assert by["plain"].closed_form_applies
    assert by["bounded"].has_bounds and by["bounded"].n_soft == 0
    assert by["slack"].n_soft == by["slack"].k - 1 and by["slack"].slack_mode == "penalty"
    assert by["multirow"].k > 1 and not by["multirow"].has_bounds
    assert iset.meta["steps"]["vehicle"] > 0 and iset.meta["harvest_seconds"] >= 0


def test_command_runs_and_rejects_unknown_solver(tmp_path, capsys):
    from safefilter.commands.solver_study import main

    args = [
        "--instances",
        "6",
        "--repeats",
        "1",
        "--out",
        str(tmp_path),
        "--no-progress",
        "--hard-per-class",
        "1",
        "--vehicle-starts",
        "1",
        "--double-integrator-starts",
        "1",
        "--quadrotor-starts",
        "0",
    ]
    assert main(["--set", "all", "--solvers", "closed_form", "daqp", *args]) == 0
    assert (tmp_path / "report.md").exists()
    assert (tmp_path / "instances" / "harvested.npz").exists()
    out = capsys.readouterr().out
    assert "daqp[dense]" in out and "report:" in out
    assert main(["--solvers", "no_such_solver", *args]) == 2
    assert "no_such_solver" in capsys.readouterr().err


# ---------------------------------------------------------------- the registry's names
def test_every_known_solver_has_an_adapter_module():
    import importlib.util

    from solvers.registry import KNOWN_SOLVERS

    missing = [
        name
        for name in KNOWN_SOLVERS
        if importlib.util.find_spec(f"solvers.backends.{name}_") is None
    ]
    assert not missing, missing
    assert set(available_solvers()) <= set(KNOWN_SOLVERS)


def test_unknown_solver_error_lists_the_known_ones():
    from solvers import get_backend
    from solvers.exceptions import SolverNotFoundError
    from solvers.registry import KNOWN_SOLVERS

    with pytest.raises(SolverNotFoundError, match="unknown solver 'ecos'") as info:
        get_backend("ecos")
    assert all(name in str(info.value) for name in KNOWN_SOLVERS)


def test_harvest_soft_min_row_is_icbf_soft_min():
    from safefilter.experiments.harvest import GAMMA, soft_min_row
    from safefilter.icbf import soft_min
    from safefilter.protocols import BarrierRows

    rng = np.random.default_rng(7)
    p, q, h = rng.standard_normal((4, 2)), rng.standard_normal(4), rng.uniform(-0.5, 1.0, 4)
    row = soft_min(BarrierRows(h=h, dh_dx=np.eye(4), dh_du=p), 15.0)
    w = row.dh_dx[0]  # the soft-min weights
    p_sm, q_sm = soft_min_row(p, q, h)
    np.testing.assert_array_equal(p_sm, row.dh_du[0])
    assert q_sm == pytest.approx(float(w @ (q + GAMMA * h) - GAMMA * row.h[0]), rel=1e-14)
    one = soft_min_row(p[:1], q[:1], h[:1])
    np.testing.assert_array_equal(one[0], p[0])
    assert one[1] == float(q[0])


def test_the_study_calls_a_backend_as_solve_does():
    # a native-limit back-end gets STUDY_TIME_LIMIT, and a hard null row reaches it as p = 0
    from solvers.study.measure import STUDY_TIME_LIMIT, _solve

    seen = []

    class Recording:
        name = "recording"
        native_time_limit = True

        def solve(self, problem, **options):
            seen.append((problem.p.copy(), problem.q.copy(), dict(options)))
            return ICBFSolution(
                np.zeros(problem.m), np.zeros(problem.k), Status.SOLVED, (), self.name, 0.0
            )

    prob = ICBFProblem([[1.0, 0.0], [2e-7, 0.0]], [0.5, 1e-13])
    _solve(Recording(), prob, {})
    p, q, options = seen[0]
    assert options == {"time_limit": STUDY_TIME_LIMIT}
    np.testing.assert_array_equal(p, [[1.0, 0.0], [0.0, 0.0]])
    np.testing.assert_array_equal(q, [0.5, 0.0])
