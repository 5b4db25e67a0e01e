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
