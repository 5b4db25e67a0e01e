"""The report's diagnostics: a QP cross-check of ``qp_feasibility`` and the figure data.

- ``crosscheck_qp``: at some points (kept QP counterexamples and uniform points of
  the box) the exact feasibility test of ``checks.qp_feasibility`` is compared with
  a solve of the filter QP (docs/design.md §2) by ``solvers.solve``;
- ``figure_data``: h and the violations over two planes of z through the box centre
  (or the worst counterexample's state), subsampled margins for histograms, and
  the fraction of certified S cells per (x₀, x₁) column of a grid.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from .certify import CellCertificate
from .checks import evaluate_points, qp_feasibility, run_checks, v_bounds
from .samplers import GridSampler, ProductBox, Sampler, VerificationWarning
from .settings import CheckSettings, VerifySettings
from .sweep import SweepResult

__all__ = ["crosscheck_qp", "figure_data", "plane", "PLANE_POINTS"]

PLANE_POINTS = 121
"""Points per axis of the figure planes."""

Labels = Callable[[torch.Tensor, torch.Tensor], Any]


def _compare_with_solver(
    h: Any,
    F: Any,
    phi: Any,
    x: np.ndarray,
    u: np.ndarray,
    checks: CheckSettings,
    dtype: torch.dtype,
    solver: str | None,
) -> dict[str, Any]:
    """Solve the filter QP at x (K, n), u (K, m) with ``solvers.solve`` and compare feasibility."""
    from solvers import ICBFProblem, Status, available_solvers, solve
    from solvers.registry import default_solver

    if solver is None:
        # the default back-end (imported alone), else any installed QP back-end
        solver = default_solver()
        if solver == "closed_form":
            solver = next((s for s in available_solvers() if s != "closed_form"), None)
    if solver is None or len(x) == 0:
        return {"checked": 0, "agreed": 0, "solver": solver, "disagreements": []}
    xt = torch.as_tensor(x, dtype=dtype)
    ut = torch.as_tensor(u, dtype=dtype)
    batch = evaluate_points(h, F, phi, xt, ut, checks.gamma, need_phi=True)
    bounds = checks.bounds(ut.shape[1])
    lower, upper = v_bounds(batch.u, batch.phi, bounds, checks.dt)
    ones = torch.ones(len(x), dtype=torch.bool)
    out = qp_feasibility(batch.p, batch.q, ones, lower, upper)
    checked = agreed = 0
    disagreements: list[dict[str, Any]] = []
    for i in range(len(x)):
        p_i = batch.p[i].double().numpy()
        q_i = float(batch.q[i])
        mi = float(out.margin[i])
        if not (np.all(np.isfinite(p_i)) and np.isfinite(q_i)):
            continue
        if np.isfinite(mi) and abs(mi) <= 1e-6 * (1.0 + abs(q_i)):
            continue  # on the boundary: either answer is within solver tolerance
        kwargs: dict[str, Any] = dict(v_lb=bounds["v_lb"], v_ub=bounds["v_ub"])
        if checks.has_input_bounds and batch.phi is not None:
            kwargs.update(
                u=batch.u[i].double().numpy(),
                phi=batch.phi[i].double().numpy(),
                dt=checks.dt,
                u_lb=bounds["u_lb"],
                u_ub=bounds["u_ub"],
            )
        problem = ICBFProblem(p=p_i, q=q_i, **kwargs)
        name = "closed_form" if problem.closed_form_applies else solver
        sol = solve(problem, solver=name)
        feasible_solver = sol.status != Status.INFEASIBLE and problem.violation(sol.v) <= 1e-5 * (
            1.0 + abs(q_i)
        )
        feasible_exact = mi >= 0
        checked += 1
        if feasible_solver == feasible_exact:
            agreed += 1
        else:
            disagreements.append(
                {"x": x[i].tolist(), "u": u[i].tolist(), "margin": mi, "status": str(sol.status)}
            )
    if checked != agreed:
        warnings.warn(
            f"qp_feasibility: the exact box test and solvers.solve ({solver}) disagree at "
            f"{checked - agreed} of {checked} points",
            VerificationWarning,
            stacklevel=4,
        )
    return {"checked": checked, "agreed": agreed, "solver": solver, "disagreements": disagreements}


def crosscheck_qp(
    h: Any,
    F: Any,
    phi: Any,
    box: ProductBox,
    sweep: SweepResult,
    settings: VerifySettings,
    dtype: torch.dtype,
) -> dict[str, Any]:
    """Compare the exact box test of ``qp_feasibility`` with ``solvers.solve``.

    With ``K = settings.report.qp_crosscheck``: the first ``min(K // 2, kept)`` kept
    ``qp_feasibility`` counterexamples and ``K − k_bad`` uniform points of the box
    (``numpy.random.default_rng(seed + 2)``). At each point with finite p, q and a
    margin not within ``1e-6 (1 + |q|)`` of 0, the QP ``min ‖v‖² s.t. pᵀv ≥ q,
    lower ≤ v ≤ upper`` is solved (``ReportSettings.qp_solver``; the closed form
    where it applies) and its feasibility (status not infeasible, row violation at
    most ``1e-5 (1 + |q|)``) compared with ``margin ≥ 0``.

    Returns
    -------
    dict
        ``checked``, ``agreed`` (ints), ``solver`` (name or None) and ``disagreements``
        (list of ``{"x", "u", "margin", "status"}``); all zero when K = 0.
    """
    k = settings.report.qp_crosscheck
    if k <= 0:
        return {"checked": 0, "agreed": 0, "solver": settings.report.qp_solver, "disagreements": []}
    cex = sweep.accumulators["qp_feasibility"].counterexamples()
    k_bad = min(k // 2, len(cex["index"]))
    xs = [cex["x"][:k_bad]] if k_bad else []
    us = [cex["u"][:k_bad]] if k_bad else []
    rng = np.random.default_rng(settings.seed + 2)
    zr = rng.uniform(box.lo, box.hi, size=(k - k_bad, box.dim))
    xs.append(zr[:, : box.n])
    us.append(zr[:, box.n :])
    return _compare_with_solver(
        h,
        F,
        phi,
        np.concatenate(xs),
        np.concatenate(us),
        settings.checks,
        dtype,
        settings.report.qp_solver,
    )


def plane(
    h: Any,
    F: Any,
    phi: Any,
    box: ProductBox,
    dims: tuple[int, int],
    base: np.ndarray,
    checks: CheckSettings,
    dtype: torch.dtype,
    safe: Labels | None,
) -> dict[str, Any]:
    """h and the violations over the plane of z through ``base`` spanned by ``dims``.

    A ``PLANE_POINTS × PLANE_POINTS`` grid from ``lo`` to ``hi`` in the coordinates
    ``dims = (i, j)`` of z = (x, u), every other coordinate at ``base`` (n + m,).

    Returns
    -------
    dict
        ``dims``, ``base``, axes ``a`` and ``b`` (121,), and (121, 121) arrays (row:
        b, column: a) ``h``, ``bounded_violation``, ``icbf_violation`` and, with labels,
        ``safe`` and ``label_violation``.
    """
    lo, hi = box.lo, box.hi
    a = np.linspace(lo[dims[0]], hi[dims[0]], PLANE_POINTS)
    b = np.linspace(lo[dims[1]], hi[dims[1]], PLANE_POINTS)
    A, B = np.meshgrid(a, b, indexing="xy")
    z = np.tile(base, (A.size, 1))
    z[:, dims[0]] = A.reshape(-1)
    z[:, dims[1]] = B.reshape(-1)
    x, u = box.split(torch.as_tensor(z, dtype=dtype))
    batch = evaluate_points(h, F, phi, x, u, checks.gamma, safe, need_phi=checks.has_input_bounds)
    res = run_checks(batch, checks)
    shape = A.shape
    out = {
        "dims": list(dims),
        "base": base.tolist(),
        "a": a.tolist(),
        "b": b.tolist(),
        "h": batch.h.double().numpy().reshape(shape),
        "bounded_violation": res["bounded_icbf_condition"].violated.numpy().reshape(shape),
        "icbf_violation": res["icbf_condition"].violated.numpy().reshape(shape),
    }
    if batch.safe is not None:
        out["safe"] = batch.safe.numpy().reshape(shape)
        out["label_violation"] = res["label_agreement"].violated.numpy().reshape(shape)
    return out


def figure_data(
    h: Any,
    F: Any,
    phi: Any,
    sampler: Sampler,
    sweep: SweepResult,
    certificates: dict[str, CellCertificate],
    settings: VerifySettings,
    safe: Labels | None,
    dtype: torch.dtype,
) -> dict[str, Any]:
    """The arrays behind report.html's figures.

    Returns
    -------
    dict
        ``planes``: with ``ReportSettings.figures``, ``"x"`` (the (x₀, x₁) plane through
        the box centre, n ≥ 2) and ``"u"`` (the (u₀, u₁) plane, or (x₀, u₀) when m = 1,
        at the state of the worst bounded-condition counterexample, else the centre);
        ``hist_bounded_margin``, ``hist_h``: the sweep's subsamples;
        ``certified_projection``: for a grid with n ≥ 2, the fraction (r₀, r₁) of S cells
        certified with the empirical constant per (x₀, x₁) column (NaN where a column has
        no S cell), with ``x_lo``, ``x_hi`` (2,); else None.
    """
    box = sampler.box
    lo, hi = box.lo, box.hi
    checks = settings.checks
    planes: dict[str, Any] = {}
    if settings.report.figures:
        centre_z = 0.5 * (lo + hi)
        if box.n >= 2:
            planes["x"] = plane(h, F, phi, box, (0, 1), centre_z, checks, dtype, safe)
        base_u = centre_z.copy()
        bounded = sweep.accumulators["bounded_icbf_condition"]
        worst_b = bounded.worst()
        if worst_b["x"] is not None and bounded.count:
            base_u[: box.n] = worst_b["x"]
        if box.m >= 2:
            planes["u"] = plane(h, F, phi, box, (box.n, box.n + 1), base_u, checks, dtype, safe)
        elif box.n >= 1:
            planes["u"] = plane(h, F, phi, box, (0, box.n), base_u, checks, dtype, safe)
    projection = None
    if isinstance(sampler, GridSampler) and box.n >= 2:
        mask = certificates["bounded_icbf_margin/empirical"].certified_mask
        shape = tuple(sampler.resolution)
        s_grid = sweep.cell_in_S.reshape(shape)
        c_grid = np.asarray(mask).reshape(shape)
        other = tuple(range(2, len(shape)))
        cells_s = s_grid.sum(axis=other)
        cells_c = c_grid.sum(axis=other)
        with np.errstate(invalid="ignore", divide="ignore"):
            frac = np.where(cells_s > 0, cells_c / np.maximum(cells_s, 1), np.nan)
        projection = {"fraction": frac, "x_lo": lo[:2].tolist(), "x_hi": hi[:2].tolist()}
    return {
        "planes": planes,
        "hist_bounded_margin": sweep.hist_margin,
        "hist_h": sweep.hist_h,
        "certified_projection": projection,
    }
