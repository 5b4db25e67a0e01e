"""Reliability of the filter QP: bad bounds, extreme scales, misbehaving back-ends."""

from __future__ import annotations

import numpy as np
import pytest

import safefilter as sf
import solvers
from solvers import ICBFProblem, ProblemError, Status, closed_form, solve
from solvers.closed_form import P_NORM_EPS
from solvers.fallback import fallback_v
from solvers.solution import ICBFSolution

# ---------------------------------------------------------------- wrong-side bounds


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(v_lb=[np.inf, 0.0]), r"v_lb may hold -inf \(no bound\) but not \+inf"),
        (dict(v_ub=[-np.inf, 1.0]), r"v_ub may hold \+inf \(no bound\) but not -inf"),
        (dict(u=[0, 0], dt=0.1, u_lb=[0.0, np.inf]), r"u_lb may hold -inf .* not \+inf"),
        (dict(u=[0, 0], dt=0.1, u_ub=-np.inf), r"u_ub may hold \+inf .* not -inf"),
    ],
)
def test_wrong_side_infinite_bound_is_rejected(kwargs, match) -> None:
    with pytest.raises(ProblemError, match=match):
        ICBFProblem([[1.0, 0.0]], [1.0], **kwargs)


def test_right_side_infinite_bound_is_accepted() -> None:
    prob = ICBFProblem([[1.0, 0.0]], [1.0], v_lb=[-np.inf, -1.0], v_ub=[np.inf, 1.0])
    assert np.isneginf(prob.lower[0]) and np.isposinf(prob.upper[0])


def test_filter_rejects_wrong_side_infinite_bound() -> None:
    with pytest.raises(ProblemError, match="v_lb may hold -inf"):
        filt = _filter(qp=sf.QPOptions(v_lb=[np.inf, 0.0]))
        filt.reset(np.zeros(2))  # the bounds are checked once m is known
        filt.filter(np.array([0.3, 0.0]), np.array([1.0, 0.0]))


# ------------------------------------------------------------- closed-form overflow


@pytest.mark.parametrize("scale", [1e154, 1e200, 1e300, 1e-160, 1e-200])
def test_closed_form_is_right_at_extreme_scales(scale) -> None:
    p = np.array([3.0, -4.0]) * scale
    q = 2.0
    ok = 25.0 * scale * scale > P_NORM_EPS
    v, infeasible = closed_form(p, q, return_info=True)
    vb, infb = closed_form(p[None, :], np.array([q]), return_info=True)
    if ok:
        expected = np.array([3.0, -4.0]) * (q / (25.0 * scale))
        assert not infeasible and not infb[0]
        np.testing.assert_allclose(v, expected, rtol=1e-12)
        np.testing.assert_allclose(vb[0], expected, rtol=1e-12)
        assert p @ v == pytest.approx(q, rel=1e-12)
    else:
        assert infeasible and infb[0]
        assert np.all(v == 0)


def test_closed_form_flags_an_answer_too_large_to_represent() -> None:
    # q / ‖p‖ beyond the float range: v cannot be represented, so it is flagged.
    p = np.array([1e-5, 0.0])
    v, infeasible = closed_form(p, 1e305, return_info=True)
    assert infeasible or np.all(np.isfinite(v)) and p @ v >= 1e305 * (1 - 1e-12)
    assert not np.any(np.isnan(v))


def test_closed_form_backend_is_right_for_huge_p() -> None:
    p = np.array([3e200, -4e200])
    sol = solve(ICBFProblem([p], [2.0]), "closed_form")
    assert sol.status is Status.SOLVED, sol.message
    np.testing.assert_allclose(sol.v, [6.0 / 25e200, -8.0 / 25e200], rtol=1e-12)


def test_closed_form_torch_is_right_at_extreme_scales() -> None:
    torch = pytest.importorskip("torch")
    p = torch.tensor([[3e200, -4e200], [3.0, -4.0]], dtype=torch.float64)
    q = torch.tensor([2.0, 2.0], dtype=torch.float64)
    v, infeasible = closed_form(p, q, return_info=True)
    assert not bool(infeasible.any())
    np.testing.assert_allclose(v[0].numpy(), [6.0 / 25e200, -8.0 / 25e200], rtol=1e-12)
    np.testing.assert_allclose(v[1].numpy(), [6.0 / 25, -8.0 / 25], rtol=1e-15)


def test_closed_form_ordinary_scale_is_unchanged(rng) -> None:
    p = rng.standard_normal((50, 3))
    q = rng.standard_normal(50)
    vb = closed_form(p, q)
    for i in range(50):
        qpos = max(q[i], 0.0)
        assert np.array_equal(closed_form(p[i], float(q[i])), p[i] * (qpos / float(p[i] @ p[i])))
        pp = np.einsum("i,i->", p[i], p[i])
        assert np.array_equal(vb[i], (qpos / pp) * p[i])


# ------------------------------------------------------------ misbehaving back-ends


class _Raises:
    name = "test_raises"

    def solve(self, problem, **options):
        raise RuntimeError("boom")


class _ReturnsNone:
    name = "test_returns_none"

    def solve(self, problem, **options):
        return None


class _NaNSolved:
    name = "test_nan_solved"

    def solve(self, problem, **options):
        v = np.full(problem.m, np.nan)
        return ICBFSolution(v, np.zeros(problem.k), Status.SOLVED, (), self.name, 0.0)


class _WrongShape:
    name = "test_wrong_shape"

    def solve(self, problem, **options):
        v = np.zeros(problem.m + 1)
        return ICBFSolution(v, np.zeros(problem.k), Status.SOLVED, (), self.name, 0.0)


_BAD = [
    (_Raises, "raised RuntimeError: boom"),
    (_ReturnsNone, "returned NoneType"),
    (_NaNSolved, "non-finite"),
    (_WrongShape, "shape"),
]


@pytest.fixture
def bad_backend(request):
    cls, msg = request.param
    backend = cls()
    solvers.register(backend)
    try:
        yield backend.name, msg
    finally:
        solvers.registry._BACKENDS.pop(backend.name)


@pytest.mark.parametrize("bad_backend", _BAD, indirect=True, ids=lambda b: b[0].__name__)
@pytest.mark.parametrize("soft", [False, True])
def test_misbehaving_backend_gives_flagged_fallback(bad_backend, soft) -> None:
    name, msg = bad_backend
    prob = ICBFProblem([[1.0, 0.0], [0.0, 1.0]], [1.0, -1.0], soft=[False, soft])
    sol = solve(prob, name)
    assert sol.status is Status.SOLVER_FAILED and sol.fallback
    assert msg in sol.message
    np.testing.assert_array_equal(sol.v, fallback_v(prob))
    assert np.all(np.isfinite(sol.v)) and sol.slack.shape == (2,)


def _disc(x, u):
    d = x - np.array([1.0, 0.0])
    return np.array([2.0 * d @ u + 2.0 * (d @ d - 0.16)])


def _filter(**kw):
    return sf.ICBFFilter(
        lambda x, u: np.asarray(u, float), sf.FunctionBarrier(_disc), dt=0.05, **kw
    )


@pytest.mark.parametrize("bad_backend", _BAD, indirect=True, ids=lambda b: b[0].__name__)
def test_filter_survives_misbehaving_backend(bad_backend) -> None:
    name, msg = bad_backend
    filt = _filter(solver=name)
    filt.reset(np.zeros(2))
    u, result = filt.filter(np.array([0.3, 0.0]), np.array([1.0, 0.0]))
    assert np.all(np.isfinite(u)) and result.fallback
    assert result.solution.status is Status.SOLVER_FAILED and msg in result.solution.message


# --------------------------------------------------------- iteration limit is not optimal


def test_osqp_iteration_limit_is_not_reported_optimal() -> None:
    if "osqp_direct" not in solvers.available_solvers():
        pytest.skip("osqp not installed")
    p = [[0.138, -0.0767], [-0.0223, -0.1085], [-9.20, 5.11]]
    q = [15.64, 21.50, 8.28]
    sol = solve(ICBFProblem(p, q), "osqp_direct")
    assert not sol.optimal and sol.status is Status.SOLVER_FAILED
    assert "iteration limit" in sol.message
    assert np.all(np.isfinite(sol.v))


# ------------------------------------------------------------------ the honesty rule


class _Dishonest:
    """Claims SOLVED for a feasible point that is not the minimum-norm one."""

    name = "test_dishonest"
    native_time_limit = True

    def solve(self, problem, **options):
        v = 3.0 * np.ones(problem.m)  # feasible for the rows below, far from optimal
        return ICBFSolution(v, np.zeros(problem.k), Status.SOLVED, (), self.name, 0.0)


class _Infeasible:
    """Claims SOLVED for a point that violates a hard row."""

    name = "test_claims_infeasible_point"
    native_time_limit = True

    def solve(self, problem, **options):
        v = np.zeros(problem.m)
        return ICBFSolution(v, np.zeros(problem.k), Status.SOLVED, (), self.name, 0.0)


@pytest.mark.parametrize(
    "cls, msg", [(_Dishonest, "KKT residual"), (_Infeasible, "violates a hard row")]
)
def test_claimed_solution_that_fails_the_honesty_rule_is_flagged(cls, msg) -> None:
    backend = cls()
    solvers.register(backend)
    try:
        prob = ICBFProblem([[1.0, 0.0], [0.0, 1.0]], [1.0, 0.5])
        sol = solve(prob, backend.name)
    finally:
        solvers.registry._BACKENDS.pop(backend.name)
    assert sol.status is Status.SOLVER_FAILED and sol.fallback
    assert "claimed solved" in sol.message and msg in sol.message


def test_finalize_rejects_a_feasible_but_suboptimal_point() -> None:
    from solvers._finalize import finalize

    prob = ICBFProblem([[1.0, 0.0]], [1.0], v_lb=[-5, -5], v_ub=[5, 5])
    ok = finalize(prob, np.array([1.0, 0.0]), "test", 0.0)
    assert ok.status is Status.SOLVED
    bad = finalize(prob, np.array([1.0, 0.2]), "test", 0.0)  # feasible, ‖v‖ too large
    assert bad.status is Status.SOLVER_FAILED and "KKT" in bad.message
    out = finalize(prob, np.array([1.0, 7.0]), "test", 0.0)  # outside the box
    assert out.status is Status.FALLBACK and "bound" in out.message


def test_osqp_far_from_optimal_is_not_called_optimal() -> None:
    # OSQP stops at its iteration limit ~85x off the optimum here; other back-ends solve it.
    p = [[0.138, -0.0767], [-0.0223, -0.1085], [-9.20, 5.11]]
    q = [15.64, 21.50, 8.28]
    prob = ICBFProblem(p, q)
    ref = solve(prob, "daqp_direct")
    assert ref.optimal and solvers.certify(prob, ref.v) == ""
    for name in ("osqp_direct", "osqp"):
        if name not in solvers.available_solvers():
            continue
        sol = solve(prob, name)
        if sol.optimal:
            np.testing.assert_allclose(sol.v, ref.v, rtol=1e-6)
        else:
            assert sol.fallback and sol.message


def test_certify_matches_an_independent_kkt_check(rng) -> None:
    from solvers.study.reference import kkt_residual

    for _ in range(60):
        k, m = int(rng.integers(1, 4)), int(rng.integers(1, 4))
        prob = ICBFProblem(
            rng.normal(size=(k, m)),
            rng.normal(size=k),
            soft=rng.random(k) < 0.3,
            v_lb=-rng.uniform(0.2, 2, m),
            v_ub=rng.uniform(0.2, 2, m),
            slack_mode="penalty",
        )
        sol = solve(prob, "quadprog" if "quadprog" in solvers.available_solvers() else None)
        if not sol.optimal:
            continue
        w = np.concatenate([sol.v, sol.slack[prob.soft]])
        assert kkt_residual(prob.matrices(), w).worst < 1e-6
        # a perturbed point: certify and the NNLS check on the full QP agree it is not optimal
        w2 = w.copy()
        w2[: prob.m] = np.clip(w2[: prob.m] + 1e-3, prob.lower, prob.upper)
        v2 = w2[: prob.m]
        w2[prob.m :] = prob.minimal_slack(v2)[prob.soft]
        independent = kkt_residual(prob.matrices(), w2)
        if independent.primal <= 1e-9 and independent.stationarity > 1e-4:
            assert solvers.certify(prob, v2) != ""


# ---------------------------------------------------------------- the exact slack mode


def test_exact_mode_relaxes_a_problem_infeasible_by_less_than_the_tolerance(qp_solver) -> None:
    prob = ICBFProblem([[1.0], [-1.0]], [1.0, -1.0 + 1e-7], soft=[True, True])
    assert not solvers.hard_feasible(prob.hardened)
    sol = solve(prob, qp_solver)
    pen = solve(prob.with_data(slack_mode="penalty"), "daqp_direct")
    assert pen.status is Status.RELAXED
    if sol.optimal:
        assert sol.v[0] == pytest.approx(pen.v[0], abs=1e-6) or sol.slack.max() <= 1e-9
        assert 0.9999 < sol.v[0] < 1.0
    else:
        assert sol.fallback and sol.message


def test_exact_mode_does_not_relax_a_feasible_problem_the_solver_failed_on() -> None:
    calls = []

    class FailsHard:
        name = "test_fails_hard"
        native_time_limit = True

        def solve(self, problem, **options):
            calls.append(problem.n_soft)
            from solvers._finalize import finalize

            return finalize(problem, None, self.name, 0.0, message="gave up")

    solvers.register(FailsHard())
    try:
        prob = ICBFProblem([[1.0, 0.0], [0.0, 1.0]], [1.0, 0.5], soft=[False, True])
        sol = solve(prob, "test_fails_hard")
        infeasible = ICBFProblem([[1.0], [-1.0]], [1.0, 0.0], soft=[False, True])
        calls.clear()
        sol2 = solve(infeasible, "test_fails_hard")
    finally:
        solvers.registry._BACKENDS.pop("test_fails_hard")
    assert sol.status is Status.SOLVER_FAILED and "gave up" in sol.message
    assert calls == [0, 1]  # the hard problem is infeasible: the penalised QP was tried
    assert sol2.fallback


def test_hard_feasible_is_exact_up_to_round_off() -> None:
    for gap, feasible in [(1e-7, False), (1e-5, False), (0.0, True), (-1e-7, True)]:
        prob = ICBFProblem([[1.0], [-1.0]], [1.0, -1.0 + gap])
        assert solvers.hard_feasible(prob) is feasible, gap


def test_hard_feasible_handles_tiny_rows_with_huge_right_hand_sides() -> None:
    p = [[1.246e-07, -6.829e-06, 0, 1.007e-06, -4.467e-06]]
    assert solvers.hard_feasible(
        ICBFProblem(
            p + [[-1.214e-06, 1.466e-06, 0, 1.378e-06, 1.5e-06]], [6139819116.5, 9788943791.1]
        )
    )
    assert solvers.hard_feasible(ICBFProblem(p, [6e9], v_lb=-1e17, v_ub=1e17))
    assert not solvers.hard_feasible(ICBFProblem(p, [6e9], v_lb=-1.0, v_ub=1.0))


# ------------------------------------------------------------------ process-wide state


def test_reset_solver_state_makes_results_independent_of_history(rng) -> None:
    if "osqp_direct" not in solvers.available_solvers():
        pytest.skip("osqp not installed")
    target = ICBFProblem([[1.0, 0.3], [0.2, 1.0]], [0.7, 0.4], v_lb=[-2, -2], v_ub=[2, 2])
    solvers.reset_solver_state()
    cold = solve(target, "osqp_direct")
    for _ in range(20):  # a different history, same structure
        solve(
            ICBFProblem(rng.normal(size=(2, 2)), rng.normal(size=2), v_lb=[-2, -2], v_ub=[2, 2]),
            "osqp_direct",
        )
    solvers.reset_solver_state()
    again = solve(target, "osqp_direct")
    assert cold.optimal and again.optimal
    np.testing.assert_array_equal(cold.v, again.v)
    assert cold.iterations == again.iterations


def test_reset_solver_state_clears_every_cache() -> None:
    solve(ICBFProblem([[1.0, 0.0], [0.0, 1.0]], [1.0, 0.5]), "daqp_direct")
    solvers.reset_solver_state()
    for name in solvers.available_solvers():
        backend = solvers.get_backend(name)
        for attr in ("_workspaces", "_buffers", "_models"):
            assert len(getattr(backend, attr, ())) == 0, (name, attr)


def test_certify_fast_path_matches_the_general_one(rng) -> None:
    from solvers.certify import _quick_residual, _residual

    checked = 0
    for _ in range(400):
        k, m = int(rng.integers(1, 4)), int(rng.integers(1, 4))
        prob = ICBFProblem(
            rng.normal(size=(k, m)) * 10.0 ** rng.uniform(-3, 3),
            rng.normal(size=k),
            soft=rng.random(k) < 0.3,
            v_lb=-rng.uniform(0.2, 2, m) if rng.random() < 0.5 else None,
            v_ub=rng.uniform(0.2, 2, m) if rng.random() < 0.5 else None,
        )
        sol = solve(prob, "quadprog" if "quadprog" in solvers.available_solvers() else None)
        for v in (sol.v, sol.v + rng.normal(size=m) * 1e-4, np.zeros(m)):
            quick = _quick_residual(prob, v)
            if quick is None:
                continue
            checked += 1
            assert quick == pytest.approx(_residual(prob, v), rel=1e-9, abs=1e-15)
    assert checked > 300
