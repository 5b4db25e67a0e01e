"""The filter QP: closed form, every back-end, KKT conditions, statuses, bad input."""

from __future__ import annotations

import numpy as np
import pytest

import solvers
from solvers import ICBFProblem, ProblemError, SolverNotFoundError, Status, closed_form, solve

TOL = 1e-6


def _kkt_residual(prob: ICBFProblem, v: np.ndarray, s: np.ndarray) -> float:
    """Largest KKT residual of min ‖v‖²+ρ‖s‖² s.t. p v + E s ≥ q, lower ≤ v ≤ upper, s ≥ 0.

    Multipliers are recovered by non-negative least squares on the active set
    (written here, independently of every back-end).
    """
    from scipy.optimize import nnls

    m, k = prob.m, prob.k
    soft = prob.soft
    # Gradients of the constraints g(w) >= 0 at w = (v, s_soft): rows, bounds, s >= 0.
    cols, kinds = [], []
    ns = int(soft.sum())
    E = np.zeros((k, ns))
    E[np.flatnonzero(soft), np.arange(ns)] = 1.0
    s_soft = s[soft]
    res_rows = prob.p @ v + E @ s_soft - prob.q
    for i in range(k):
        if abs(res_rows[i]) < 1e-6 * (1 + abs(prob.q[i])):
            cols.append(np.concatenate([prob.p[i], E[i]]))
            kinds.append("row")
    for j in range(m):
        e = np.zeros(m + ns)
        e[j] = 1.0
        if np.isfinite(prob.lower[j]) and abs(v[j] - prob.lower[j]) < 1e-7:
            cols.append(e.copy())
        if np.isfinite(prob.upper[j]) and abs(v[j] - prob.upper[j]) < 1e-7:
            cols.append(-e)
    for j in range(ns):
        e = np.zeros(m + ns)
        e[m + j] = 1.0
        if s_soft[j] < 1e-9:
            cols.append(e)
    grad = np.concatenate([2 * v, 2 * prob.slack_weight * s_soft])
    if not cols:
        return float(np.abs(grad).max())
    A = np.array(cols).T
    _, resid = nnls(A, grad)  # stationarity: grad = Σ λ_i ∇g_i with λ >= 0
    primal = prob.violation(v, s)
    return float(max(resid / (1 + np.abs(grad).max()), primal))


@pytest.mark.parametrize("m", [1, 2, 4])
def test_plain_qp_equals_closed_form_on_every_backend(qp_solver: str, m: int, rng) -> None:
    for _ in range(20):
        p = rng.standard_normal(m) * rng.uniform(0.1, 3)
        q = rng.standard_normal()
        sol = solve(ICBFProblem(p, q), qp_solver)
        assert sol.optimal, (qp_solver, sol.status, sol.message)
        ref = closed_form(p, q)
        assert np.abs(sol.v - ref).max() <= TOL, (qp_solver, sol.v, ref)
        assert sol.solver == qp_solver and sol.solve_time >= 0


def test_closed_form_known_values() -> None:
    assert np.allclose(closed_form(np.array([3.0, 4.0]), 5.0), [0.6, 0.8])
    assert np.allclose(closed_form(np.array([3.0, 4.0]), -1.0), [0.0, 0.0])
    v, infeasible = closed_form(np.array([0.0, 0.0]), 1.0, return_info=True)
    assert np.all(v == 0) and bool(infeasible)
    v, infeasible = closed_form(np.array([0.0, 0.0]), -1.0, return_info=True)
    assert not bool(infeasible)


def test_closed_form_batched_matches_loop_and_keeps_dtype(rng) -> None:
    p = rng.standard_normal((4, 5, 3)).astype(np.float32)
    q = rng.standard_normal((4, 5)).astype(np.float32)
    p[0, 0] = 0.0
    q[0, 0] = 1.0
    v, inf = closed_form(p, q, return_info=True)
    assert v.dtype == np.float32 and v.shape == p.shape
    for i in range(4):
        for j in range(5):
            vij = closed_form(p[i, j].astype(float), float(q[i, j]))
            assert np.allclose(v[i, j], vij, atol=1e-5)
    assert inf[0, 0] and inf.sum() == 1
    assert np.all(np.isfinite(v))


def test_closed_form_torch_same_type_dtype_and_grad() -> None:
    torch = pytest.importorskip("torch")
    p = torch.tensor([[3.0, 4.0], [0.0, 0.0]], dtype=torch.float64, requires_grad=True)
    q = torch.tensor([5.0, 1.0], dtype=torch.float64)
    v, inf = closed_form(p, q, return_info=True)
    assert isinstance(v, torch.Tensor) and v.dtype == torch.float64
    assert torch.allclose(v[0], torch.tensor([0.6, 0.8], dtype=torch.float64))
    assert torch.all(v[1] == 0) and bool(inf[1]) and not bool(inf[0])
    v.sum().backward()
    assert torch.isfinite(p.grad).all()
    v32 = closed_form(p.detach().float(), q.float())
    assert v32.dtype == torch.float32


def test_closed_form_bad_input() -> None:
    with pytest.raises(ProblemError, match="finite"):
        closed_form(np.array([np.nan, 1.0]), 1.0)
    with pytest.raises(ProblemError, match="finite"):
        closed_form(np.array([1.0, 1.0]), np.inf)
    with pytest.raises(ProblemError, match="shape"):
        closed_form(np.ones((3, 2)), np.ones(4))


def test_soft_single_row_closed_form_matches_qp(rng) -> None:
    for _ in range(10):
        p = rng.standard_normal((1, 2))
        q = np.array([abs(rng.standard_normal()) + 0.1])
        prob = ICBFProblem(p, q, soft=[True], slack_weight=3.0, slack_mode="penalty")
        v, s = solvers.closed_form_slack(p[0], q[0], 3.0)
        for name in (
            "closed_form",
            "quadprog" if "quadprog" in solvers.available_solvers() else "osqp_direct",
        ):
            sol = solve(prob, name)
            assert np.allclose(sol.v, v, atol=1e-6) and np.isclose(sol.slack[0], s, atol=1e-6)
            assert sol.status is Status.RELAXED


def _extended(rng, k=3, m=2, soft=True) -> ICBFProblem:
    u = rng.uniform(-0.3, 0.3, m)
    return ICBFProblem(
        p=rng.standard_normal((k, m)),
        q=rng.standard_normal(k),
        soft=[False] * (k - 1) + [soft],
        v_lb=-np.ones(m) * 2,
        v_ub=np.ones(m) * 2,
        u=u,
        phi=rng.standard_normal(m) * 0.1,
        dt=0.1,
        u_lb=-0.5 * np.ones(m),
        u_ub=0.5 * np.ones(m),
        slack_weight=50.0,
        slack_mode="penalty",
    )


def test_extended_qp_satisfies_kkt_on_every_backend(qp_solver: str, rng) -> None:
    checked = 0
    for _ in range(15):
        prob = _extended(rng)
        sol = solve(prob, qp_solver)
        if not sol.optimal:
            assert not solvers.hard_feasible(prob) or sol.status is not Status.INFEASIBLE
            continue
        assert _kkt_residual(prob, sol.v, sol.slack) < 1e-5, (qp_solver, sol)
        checked += 1
    assert checked >= 5


def test_two_backends_agree_tightly_on_extended_qp(rng) -> None:
    names = [
        n
        for n in ("quadprog", "daqp", "clarabel", "osqp_direct")
        if n in solvers.available_solvers()
    ]
    if len(names) < 2:
        pytest.skip("needs two back-ends")
    for _ in range(20):
        prob = _extended(rng, k=4, m=3)
        a, b = solve(prob, names[0]), solve(prob, names[1])
        if a.optimal and b.optimal:
            assert np.abs(a.v - b.v).max() < 1e-6, (names, a.v, b.v)
            assert np.abs(a.slack - b.slack).max() < 1e-6


def test_exact_slack_mode_uses_slack_only_when_hard_problem_infeasible() -> None:
    exact = "quadprog" if "quadprog" in solvers.available_solvers() else "osqp_direct"
    # Feasible as hard: no slack at all, even though ρ is finite.
    prob = ICBFProblem([[1.0, 0.0], [0.0, 1.0]], [0.5, 0.5], soft=[False, True], slack_weight=1.0)
    sol = solve(prob, exact)
    assert sol.status is Status.SOLVED and np.all(sol.slack == 0)
    assert np.allclose(sol.v, [0.5, 0.5], atol=1e-6)
    # Contradictory rows: v1 >= 1 (hard) and -v1 >= 0 (soft) -> slack 1 on row 1.
    prob = ICBFProblem([[1.0, 0.0], [-1.0, 0.0]], [1.0, 0.0], soft=[False, True], slack_weight=1e4)
    sol = solve(prob, exact)
    assert sol.status is Status.RELAXED
    assert sol.slack[0] == 0 and sol.slack[1] > 0.99


def test_infeasible_hard_problem_falls_back_and_says_so(qp_solver: str) -> None:
    prob = ICBFProblem([[1.0, 0.0], [-1.0, 0.0]], [1.0, 0.0])  # v1 >= 1 and v1 <= 0
    sol = solve(prob, qp_solver)
    assert sol.status in (Status.INFEASIBLE, Status.SOLVER_FAILED, Status.FALLBACK)
    assert sol.fallback and np.all(np.isfinite(sol.v)) and sol.message
    prob = ICBFProblem([[0.0, 0.0]], [1.0])  # ‖p‖ = 0, q > 0
    sol = solve(prob, qp_solver)
    assert sol.status is Status.INFEASIBLE and np.all(sol.v == 0)


def test_empty_derived_bounds_are_infeasible_with_rate_limited_fallback() -> None:
    # u = 2 is above u_ub = 0.5 and the rate bound 1 cannot bring it back in one step.
    prob = ICBFProblem(
        [[1.0]],
        [-10.0],
        v_lb=[-1.0],
        v_ub=[1.0],
        u=[2.0],
        phi=[0.0],
        dt=0.1,
        u_lb=[-0.5],
        u_ub=[0.5],
    )
    assert prob.bounds_empty
    sol = solve(prob, "osqp_direct")
    assert sol.status is Status.INFEASIBLE
    assert np.allclose(sol.v, [-1.0])  # as fast as the rate allows, toward the input set


def test_bound_active_status_and_active_rows() -> None:
    prob = ICBFProblem([[1.0, 0.0]], [2.0], v_ub=[1.5, 1.0])  # closed form wants v1 = 2
    sol = solve(prob, "quadprog" if "quadprog" in solvers.available_solvers() else "osqp_direct")
    assert sol.status in (Status.INFEASIBLE,)  # v1 <= 1.5 < 2: infeasible hard row
    prob = ICBFProblem([[1.0, 1.0]], [2.0], v_ub=[0.5, 10.0])
    sol = solve(prob, "osqp_direct")
    assert sol.status is Status.BOUND_ACTIVE
    assert np.allclose(sol.v, [0.5, 1.5], atol=1e-6) and sol.active == (0,)
    assert sol.bound_active.tolist() == [True, False]


def test_known_answer_cbf_qp_filters_one_to_minus_point_six(qp_solver: str) -> None:
    """x = (1, 0.8), h = −x₂ + 2 − x₁, α = 1, L_f h = −0.8, L_g h = −1, u_nom = 1 ⇒ u = −0.6."""
    from safefilter import cbf_row

    x = np.array([1.0, 0.8])
    h = -x[1] + 2 - x[0]
    p, q = cbf_row(lf_h=-0.8, lg_h=[-1.0], h=h, u_nom=[1.0], alpha=1.0)
    for name in (qp_solver, "closed_form"):
        sol = solve(ICBFProblem(p, q), name)
        assert np.isclose(1.0 + sol.v[0], -0.6, atol=1e-6), (name, sol.v)


def test_osqp_direct_reuses_one_workspace_for_same_shape(rng) -> None:
    backend = solvers.get_backend("osqp_direct")
    before = len(backend._workspaces)
    probs = [
        ICBFProblem(
            rng.standard_normal((2, 3)),
            rng.standard_normal(2) - 1,
            v_lb=-np.ones(3),
            v_ub=np.ones(3),
        )
        for _ in range(30)
    ]
    sols = [solve(pr, "osqp_direct") for pr in probs]
    assert len(backend._workspaces) <= before + 1
    ws = backend.workspace(probs[0], backend.settings)
    assert ws.structure == probs[0].structure
    ref = (
        [solve(pr, "quadprog").v for pr in probs]
        if "quadprog" in solvers.available_solvers()
        else None
    )
    if ref is not None:
        for s, r in zip(sols, ref):
            assert np.abs(s.v - r).max() < 1e-6


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(p=np.ones((2, 2)), q=np.ones(3)), "q must have shape"),
        (dict(p=[[np.nan, 1.0]], q=[1.0]), "p must be finite"),
        (dict(p=[[1.0, 1.0]], q=[np.inf]), "q must be finite"),
        (dict(p=[[1.0, 1.0]], q=[1.0], slack_weight=-1.0), "slack_weight"),
        (dict(p=[[1.0, 1.0]], q=[1.0], v_lb=[1.0, 1.0], v_ub=[0.0, 2.0]), "empty bounds"),
        (dict(p=[[1.0, 1.0]], q=[1.0], v_lb=[1.0, 1.0, 1.0]), "v_lb must have shape"),
        (dict(p=[[1.0, 1.0]], q=[1.0], u_lb=[0.0, 0.0]), "need the current input"),
        (dict(p=[[1.0, 1.0]], q=[1.0], u=[0, 0], dt=-0.1, u_lb=[0.0, 0.0]), "dt must be"),
        (dict(p=[[1.0, 1.0]], q=[1.0], soft=[True, False]), "soft must be"),
        (dict(p=[[1.0, 1.0]], q=[1.0], slack_mode="lasso"), "slack_mode"),
    ],
)
def test_bad_problems_raise_clear_errors(kwargs, match) -> None:
    with pytest.raises(ProblemError, match=match):
        ICBFProblem(**kwargs)


def test_unknown_or_missing_solver_names_the_fix(monkeypatch) -> None:
    with pytest.raises(SolverNotFoundError, match="unknown solver"):
        solve(ICBFProblem([[1.0]], [1.0]), "not-a-solver")
    solvers.available_solvers()  # registers every installed back-end
    monkeypatch.delitem(solvers.registry._BACKENDS, "piqp", raising=False)
    with pytest.raises(SolverNotFoundError, match=r"pip install 'safefilter\[qp\]'"):
        solve(ICBFProblem([[1.0]], [1.0]), "piqp")
    with pytest.raises(ProblemError, match="closed_form"):
        solve(ICBFProblem([[1.0], [2.0]], [1.0, 1.0]), "closed_form")


class _Garbage:
    name = "garbage"

    def solve(self, problem, **options):
        from solvers._finalize import finalize

        return finalize(problem, np.full(problem.n_vars, np.nan), self.name, 0.0)


def test_garbage_backend_result_becomes_flagged_fallback() -> None:
    solvers.register(_Garbage())
    try:
        sol = solve(ICBFProblem([[1.0, 0.0]], [1.0]), "garbage")
        assert sol.status is Status.SOLVER_FAILED and sol.fallback
        assert np.allclose(sol.v, [1.0, 0.0])  # the documented fallback: closed form of row
    finally:
        solvers.registry._BACKENDS.pop("garbage")


def test_matrices_encode_the_problem(rng) -> None:
    prob = _extended(rng, k=3, m=2)
    mats = prob.matrices()
    w = rng.standard_normal(prob.n_vars)
    v, s = prob.split(w)
    assert np.isclose(0.5 * w @ mats.P @ w, prob.objective(v, s))
    assert np.allclose(mats.G @ w - mats.h, -(prob.p @ v + s - prob.q))
    assert np.allclose(mats.lb[: prob.m], prob.lower) and np.all(mats.lb[prob.m :] == 0)
