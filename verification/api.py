"""``verify_icbf``: check an ICBF on a grid or a low-discrepancy sample of X × U.

>>> from verification import verify_icbf                      # doctest: +SKIP
>>> report = verify_icbf(h, F, phi, x_box=(x_lo, x_hi), u_box=(u_lo, u_hi), resolution=16)
>>> report.violations["bounded_icbf_condition"], report.rates, report.worst
>>> report.write("out/verification")                          # report.json + report.html
"""

from __future__ import annotations

import math
import sys
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

import numpy as np
import torch

from solvers.exceptions import ProblemError

from .certify import certify_cells
from .checks import (
    CHECK_NAMES,
    CheckAccumulator,
    CheckSettings,
    evaluate_points,
    run_checks,
)
from .lipschitz import (
    LipschitzBound,
    bounded_margin,
    empirical_lipschitz,
    margin_lipschitz_bound,
    network_lipschitz,
)
from .report import VerificationReport
from .samplers import (
    GridSampler,
    ProductBox,
    Sampler,
    SobolSampler,
    UniformSampler,
    VerificationWarning,
)

__all__ = ["verify_icbf", "system_labels", "DEFAULT_GRID_POINTS"]

DEFAULT_GRID_POINTS = 2**17
"""Grid size used when neither ``resolution`` nor ``samples`` is given."""

_HIST_KEEP = 200_000
_PLANE = 121


@contextmanager
def _torch_threads(threads: int | None) -> Iterator[None]:
    """Set torch's intra-op thread count for the duration (None: leave it)."""
    if threads is None:
        yield
        return
    if int(threads) < 1:
        raise ProblemError(f"threads must be a positive integer, got {threads!r}")
    old = torch.get_num_threads()
    torch.set_num_threads(int(threads))
    try:
        yield
    finally:
        torch.set_num_threads(old)


def _model_dtype(h: Any) -> torch.dtype:
    if isinstance(h, torch.nn.Module):
        for prm in h.parameters():
            return prm.dtype
    return torch.float64


def _crosscheck_qp(
    h: Any,
    F: Any,
    phi: Any,
    x: np.ndarray,
    u: np.ndarray,
    settings: CheckSettings,
    dtype: torch.dtype,
    solver: str | None,
) -> dict[str, Any]:
    """Solve the filter QP at some points with ``solvers.solve`` and compare feasibility."""
    from solvers import ICBFProblem, Status, available_solvers, solve
    from solvers.registry import DEFAULT_SOLVER

    from .checks import qp_feasibility, v_bounds

    names = available_solvers()
    if solver is None:
        solver = (
            DEFAULT_SOLVER
            if DEFAULT_SOLVER in names
            else next((s for s in names if s != "closed_form"), None)
        )
    if solver is None or len(x) == 0:
        return {"checked": 0, "agreed": 0, "solver": solver, "disagreements": []}
    xt = torch.as_tensor(x, dtype=dtype)
    ut = torch.as_tensor(u, dtype=dtype)
    batch = evaluate_points(h, F, phi, xt, ut, settings.gamma, need_phi=True)
    bounds = settings.bounds(ut.shape[1])
    lower, upper = v_bounds(batch.u, batch.phi, bounds, settings.dt)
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
        if settings.has_input_bounds and batch.phi is not None:
            kwargs.update(
                u=batch.u[i].double().numpy(),
                phi=batch.phi[i].double().numpy(),
                dt=settings.dt,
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
            stacklevel=3,
        )
    return {"checked": checked, "agreed": agreed, "solver": solver, "disagreements": disagreements}


def _plane(
    h: Any,
    F: Any,
    phi: Any,
    box: ProductBox,
    dims: tuple[int, int],
    base: np.ndarray,
    settings: CheckSettings,
    dtype: torch.dtype,
    safe: Any,
) -> dict[str, Any]:
    """h and the bounded-condition violations over a 2-D plane of z through ``base``."""
    lo, hi = box.lo, box.hi
    a = np.linspace(lo[dims[0]], hi[dims[0]], _PLANE)
    b = np.linspace(lo[dims[1]], hi[dims[1]], _PLANE)
    A, B = np.meshgrid(a, b, indexing="xy")
    z = np.tile(base, (A.size, 1))
    z[:, dims[0]] = A.reshape(-1)
    z[:, dims[1]] = B.reshape(-1)
    zt = torch.as_tensor(z, dtype=dtype)
    x, u = box.split(zt)
    batch = evaluate_points(
        h, F, phi, x, u, settings.gamma, safe, need_phi=settings.has_input_bounds
    )
    res = run_checks(batch, settings)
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


def system_labels(system: Any) -> Callable[[torch.Tensor, torch.Tensor], np.ndarray]:
    """Ground-truth labels of a safefilter system: safe iff outside every obstacle and u ∈ U.

    ``safe(x (N, n), u (N, m)) -> bool (N,)`` with ``system.obstacles.outside(
    system.position(x))`` and ``system.input_set.contains(u)`` (docs/design.md §3: a pair is
    safe iff x ∈ S_x and u ∈ U).
    """

    def safe(x: torch.Tensor, u: torch.Tensor) -> np.ndarray:
        xn = x.detach().double().numpy()
        un = u.detach().double().numpy()
        outside = system.obstacles.outside(system.position(xn))
        return np.asarray(outside & system.input_set.contains(un), dtype=bool)

    return safe


def verify_icbf(
    h: Any,
    F: Any,
    phi: Any,
    x_box: Any,
    u_box: Any,
    gamma: Any = 1.0,
    v_max: float = 1.0,
    resolution: int | Sequence[int] | None = None,
    samples: int | None = None,
    p_tol: float = 1e-6,
    safe: Callable[[torch.Tensor, torch.Tensor], Any] | None = None,
    *,
    method: str = "sobol",
    seed: int = 0,
    chunk_size: int = 65536,
    threads: int | None = None,
    progress: bool = True,
    v_lb: Any = None,
    v_ub: Any = None,
    u_lb: Any = None,
    u_ub: Any = None,
    dt: float | None = None,
    condition_set: str = "union",
    counterexamples: int = 256,
    lipschitz_pairs: int = 20000,
    lipschitz_safety: float = 2.0,
    F_lipschitz: float | None = None,
    phi_lipschitz: float | None = None,
    gamma_lipschitz: float | None = None,
    qp_crosscheck: int = 32,
    qp_solver: str | None = None,
    figures: bool = True,
    dtype: torch.dtype | None = None,
    command: Sequence[str] | None = None,
) -> VerificationReport:
    """Check the ICBF conditions of ``h`` at every point of a grid or sample of X × U.

    Parameters
    ----------
    h : callable x (N, n), u (N, m) -> (N,) or (N, 1)
        The barrier, ``h ≥ 0`` safe; a torch module or a function of torch tensors.
    F : callable x, u -> (N, n)
        Dynamics ẋ = F(x, u) (units of x per second).
    phi : callable x, u -> (N, m)
        Integral law ``u̇ = φ(x, u) + v`` (units of u per second).
    x_box, u_box : (lo, hi) pairs of arrays (n,), (m,), or ``safefilter.Box``
        The verified box of X × U (usually padded around X and U).
    gamma : float or callable
        γ: a float γ₀ means ``γ(h) = γ₀ h`` (1/s).
    v_max : float
        Bound on ‖v‖ in ``bounded_icbf_condition`` (units of u/s); also the default
        rate bound ``|v_j| ≤ v_max`` of ``qp_feasibility``.
    resolution : int or sequence of ints, optional
        Full grid with this many cells per dimension of (x, u) (points at cell centres).
    samples : int, optional
        Number of Sobol' (``method="sobol"``) or uniform (``method="uniform"``) points.
        Give at most one of ``resolution`` and ``samples``; with neither, a grid of
        about ``DEFAULT_GRID_POINTS`` points.
    p_tol : float
        ‖p‖ at or below which p counts as zero in ``icbf_condition``.
    safe : callable x, u -> bool (N,), optional
        Ground-truth labels; adds ``label_agreement``. When None, S = {h ≥ 0}.
    method, seed, chunk_size, progress
        Sampler kind and seed, points per batch, tqdm progress bar on stderr.
    threads : int, optional
        torch intra-op threads while verifying (``torch.set_num_threads``; the previous
        value is restored on return). On a shared 2-core CPU one thread was about twice
        as fast as two for 128-wide MLPs (measured; see the issue's closing note).
        Chunks are not evaluated in parallel threads: ``torch.func.jvp`` (used by the
        tracking φ) keeps global forward-AD state and is not thread-safe.
    v_lb, v_ub, u_lb, u_ub, dt
        Bounds of ``qp_feasibility`` (docs/design.md §2): rate bounds on v (default ±v_max)
        and bounds on the next input ``u + Δt(φ + v)`` (need dt, seconds).
    condition_set : {"union", "h", "labels"}
        Where the ICBF checks apply when labels are given (see ``CheckSettings``).
    counterexamples : int
        Worst violating points kept per check.
    lipschitz_pairs, lipschitz_safety
        Random pairs of the empirical Lipschitz estimate, and the factor it is
        multiplied by for the (heuristic) empirical certificate.
    F_lipschitz, phi_lipschitz, gamma_lipschitz : float, optional
        Known Lipschitz constants on the box, for the weight-norm margin bound.
    qp_crosscheck : int
        Points at which the exact feasibility test is compared with ``solvers.solve``.
    qp_solver : str, optional
        Back-end of that cross-check (default ``solvers.DEFAULT_SOLVER``).
    figures : bool
        Evaluate the planes shown in report.html.
    dtype : torch.dtype, optional
        Dtype of the points (default: the dtype of h's parameters, else float64).
    command : sequence of str, optional
        Command line recorded in the report (default ``sys.argv``).

    Returns
    -------
    VerificationReport
        ``points_checked``, ``violations``, ``rates``, ``worst``, certificates,
        counterexamples; ``write(out_dir)`` writes report.json and report.html.

    Raises
    ------
    ProblemError
        On malformed boxes, both or invalid resolution/samples, bad settings, or
        models that return the wrong shape.
    """
    with _torch_threads(threads):
        t0 = time.perf_counter()
        box = ProductBox(x_box, u_box)
        settings = CheckSettings(
            gamma=gamma,
            v_max=v_max,
            p_tol=p_tol,
            v_lb=v_lb,
            v_ub=v_ub,
            u_lb=u_lb,
            u_ub=u_ub,
            dt=dt,
            condition_set=condition_set,
        )
        settings.bounds(box.m)  # validate the bound vectors now
        if resolution is not None and samples is not None:
            raise ProblemError(
                f"give resolution (grid) or samples (Sobol/uniform), not both: got "
                f"resolution={resolution!r}, samples={samples!r}"
            )
        sampler: Sampler
        if samples is not None:
            if method == "sobol":
                sampler = SobolSampler(box, samples, seed)
            elif method == "uniform":
                sampler = UniformSampler(box, samples, seed)
            else:
                raise ProblemError(f"method must be 'sobol' or 'uniform', got {method!r}")
        else:
            if resolution is None:
                resolution = max(2, int(math.floor(DEFAULT_GRID_POINTS ** (1.0 / box.dim))))
            sampler = GridSampler(box, resolution)
        dtype = dtype or _model_dtype(h)
        need_phi = settings.has_input_bounds

        # Validate the models once at the box centre (shapes and finiteness).
        centre = torch.as_tensor(0.5 * (box.lo + box.hi)[None, :], dtype=dtype)
        probe = evaluate_points(h, F, phi, *box.split(centre), gamma, safe, need_phi=need_phi)
        if not bool(torch.isfinite(probe.h).all() and torch.isfinite(probe.q).all()):
            warnings.warn(
                "h or q is not finite at the centre of the box", VerificationWarning, stacklevel=2
            )

        names = [c for c in CHECK_NAMES if c != "label_agreement" or safe is not None]
        acc = {c: CheckAccumulator(c, keep=counterexamples) for c in names}
        grid = sampler if isinstance(sampler, GridSampler) else None
        is_grid = grid is not None
        total = len(sampler)
        # Per-cell margins for the certificate (grids only; empty otherwise).
        n_store = total if is_grid else 0
        store_g = np.empty(n_store, dtype=np.float32)
        store_h = np.empty(n_store, dtype=np.float32)
        store_S = np.empty(n_store, dtype=bool)
        store_lab = np.zeros(n_store, dtype=bool)
        n_chunks = max(1, math.ceil(total / chunk_size))
        keep_per_chunk = max(1, _HIST_KEEP // n_chunks)
        hist_rng = np.random.default_rng(seed + 1)
        hist_g: list[np.ndarray] = []
        hist_h: list[np.ndarray] = []
        s_count = 0
        max_vstar = 0.0
        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=total, desc="verify_icbf", unit="pt", unit_scale=True, leave=False)
        t_check = time.perf_counter()

        def job(item: tuple[int, np.ndarray]) -> tuple[int, Any, dict[str, Any]]:
            start, z = item
            zt = torch.as_tensor(z, dtype=dtype)
            x, u = box.split(zt)
            batch = evaluate_points(h, F, phi, x, u, gamma, safe, need_phi=need_phi)
            return start, batch, run_checks(batch, settings)

        for start, batch, res in map(job, sampler.chunks(chunk_size)):
            count = len(batch.h)
            for c in names:
                acc[c].update(start, res[c], batch.x, batch.u)
            g = res["bounded_icbf_condition"].margin
            in_S = res["bounded_icbf_condition"].applies
            s_count += int(in_S.sum())
            if bool(in_S.any()):
                # ‖v*‖ = max(q, 0)/‖p‖: the smallest v_max for which the bounded form holds.
                pn = batch.p.norm(dim=-1)[in_S]
                qs = torch.relu(batch.q[in_S])
                vstar = torch.where(qs > 0, qs / pn, torch.zeros_like(qs))
                max_vstar = max(max_vstar, float(vstar.max()))
            if is_grid:
                stop = start + count
                store_g[start:stop] = g.float().numpy()
                store_h[start:stop] = batch.h.float().numpy()
                store_S[start:stop] = in_S.numpy()
                if batch.safe is not None:
                    store_lab[start:stop] = batch.safe.numpy()
            sel = hist_rng.choice(count, size=min(keep_per_chunk, count), replace=False)
            gs = g.double().numpy()[sel]
            hist_g.append(gs[in_S.numpy()[sel]])
            hist_h.append(batch.h.double().numpy()[sel])
            if bar is not None:
                bar.update(count)
        if bar is not None:
            bar.close()
        check_seconds = time.perf_counter() - t_check

        # Lipschitz constants of the certified margins.
        lo, hi = box.lo, box.hi

        def g_of_z(zt: torch.Tensor) -> torch.Tensor:
            x, u = box.split(zt)
            return bounded_margin(h, F, phi, x, u, gamma, v_max)

        def h_of_z(zt: torch.Tensor) -> torch.Tensor:
            x, u = box.split(zt)
            with torch.no_grad():
                out = h(x, u)
            return out.reshape(-1)

        scale = 2.0 * grid.cell_radius if grid is not None else None
        lips: dict[str, LipschitzBound] = {
            "bounded_icbf_margin/empirical": empirical_lipschitz(
                g_of_z,
                lo,
                hi,
                pairs=lipschitz_pairs,
                scale=scale,
                seed=seed,
                dtype=dtype,
                quantity="bounded_icbf_margin",
            ),
            "h/empirical": empirical_lipschitz(
                h_of_z,
                lo,
                hi,
                pairs=lipschitz_pairs,
                scale=scale,
                seed=seed,
                dtype=dtype,
                quantity="h",
            ),
        }
        lips["bounded_icbf_margin/weight-norm"] = margin_lipschitz_bound(
            h, F, phi, lo, hi, box.n, gamma, v_max, F_lipschitz, phi_lipschitz, gamma_lipschitz
        )
        try:
            lips["h/weight-norm"] = network_lipschitz(h, box.n, box.m, quantity="h")
        except ProblemError as exc:
            lips["h/weight-norm"] = LipschitzBound(
                math.inf, "h", "weight-norm", f"unavailable: {exc}"
            )
        for key in ("bounded_icbf_margin", "h"):
            emp, wn = lips[f"{key}/empirical"], lips[f"{key}/weight-norm"]
            if wn.finite and emp.value > wn.value * (1 + 1e-6):
                warnings.warn(
                    f"the empirical Lipschitz slope of {key} ({emp.value:.4g}) exceeds its "
                    f"weight-norm bound ({wn.value:.4g}): an assumption of the bound does not hold",
                    VerificationWarning,
                    stacklevel=2,
                )

        certificates: dict[str, Any] = {}
        if grid is not None:
            r = grid.cell_radius
            emp_g = lips["bounded_icbf_margin/empirical"]
            emp_scaled = LipschitzBound(
                emp_g.value * lipschitz_safety,
                emp_g.quantity,
                "empirical",
                f"{lipschitz_safety} x the empirical estimate ({emp_g.assumptions})",
            )
            certificates["bounded_icbf_margin"] = certify_cells(
                store_g, store_S, lips["bounded_icbf_margin/weight-norm"], r, "bounded_icbf_margin"
            )
            certificates["bounded_icbf_margin/empirical"] = certify_cells(
                store_g, store_S, emp_scaled, r, "bounded_icbf_margin"
            )
            if safe is not None:
                # h's sign on labelled cells: margin h where the centre is safe, -h where unsafe.
                sign_margin = np.where(store_lab, store_h, -store_h).astype(np.float32)
                certificates["h_sign"] = certify_cells(
                    sign_margin,
                    np.ones(total, dtype=bool),
                    lips["h/weight-norm"],
                    r,
                    "h_sign_margin",
                )
            certificates["h_sign_S"] = certify_cells(
                store_h, store_S & (store_h >= 0), lips["h/weight-norm"], r, "h"
            )
        elif total:
            warnings.warn(
                "samples (not a grid): no per-cell certificate is computed; use resolution=",
                VerificationWarning,
                stacklevel=2,
            )

        # Cross-check qp_feasibility with the QP back-end at violators and random S points.
        qp_info: dict[str, Any] = {
            "checked": 0,
            "agreed": 0,
            "solver": qp_solver,
            "disagreements": [],
        }
        if qp_crosscheck > 0:
            cex = acc["qp_feasibility"].counterexamples()
            k_bad = min(qp_crosscheck // 2, len(cex["index"]))
            xs = [cex["x"][:k_bad]] if k_bad else []
            us = [cex["u"][:k_bad]] if k_bad else []
            rng = np.random.default_rng(seed + 2)
            zr = rng.uniform(lo, hi, size=(qp_crosscheck - k_bad, box.dim))
            xs.append(zr[:, : box.n])
            us.append(zr[:, box.n :])
            qp_info = _crosscheck_qp(
                h, F, phi, np.concatenate(xs), np.concatenate(us), settings, dtype, qp_solver
            )

        planes: dict[str, Any] = {}
        if figures:
            centre_z = 0.5 * (lo + hi)
            if box.n >= 2:
                planes["x"] = _plane(h, F, phi, box, (0, 1), centre_z, settings, dtype, safe)
            base_u = centre_z.copy()
            worst_b = acc["bounded_icbf_condition"].worst()
            if worst_b["x"] is not None and acc["bounded_icbf_condition"].count:
                base_u[: box.n] = worst_b["x"]
            if box.m >= 2:
                planes["u"] = _plane(
                    h, F, phi, box, (box.n, box.n + 1), base_u, settings, dtype, safe
                )
            elif box.n >= 1:
                planes["u"] = _plane(h, F, phi, box, (0, box.n), base_u, settings, dtype, safe)

        projection = None
        if grid is not None and box.n >= 2:
            mask = certificates["bounded_icbf_margin/empirical"].certified_mask
            res_ = grid.resolution
            shape = tuple(res_)
            s_grid = store_S.reshape(shape)
            c_grid = mask.reshape(shape)
            other = tuple(range(2, len(shape)))
            cells_s = s_grid.sum(axis=other)
            cells_c = c_grid.sum(axis=other)
            with np.errstate(invalid="ignore", divide="ignore"):
                frac = np.where(cells_s > 0, cells_c / np.maximum(cells_s, 1), np.nan)
            projection = {"fraction": frac, "x_lo": lo[:2].tolist(), "x_hi": hi[:2].tolist()}

        return VerificationReport(
            points_checked=total,
            violations={c: acc[c].count for c in names},
            rates={c: acc[c].rate for c in names},
            worst={c: acc[c].worst() for c in names},
            applicable={c: acc[c].applicable for c in names},
            points_in_S=s_count,
            max_correction=max_vstar,
            settings={
                **settings.to_json(),
                "sampler": sampler.settings(),
                "chunk_size": int(chunk_size),
                "dtype": str(dtype).replace("torch.", ""),
                "labels": safe is not None,
                "seed": int(seed),
                "lipschitz_pairs": int(lipschitz_pairs),
                "lipschitz_safety": float(lipschitz_safety),
            },
            lipschitz=lips,
            certificates=certificates,
            counterexamples={c: acc[c].counterexamples() for c in names},
            qp_crosscheck=qp_info,
            timing={"check_seconds": check_seconds, "total_seconds": time.perf_counter() - t0},
            command=list(sys.argv if command is None else command),
            figure_data={
                "planes": planes,
                "hist_bounded_margin": np.concatenate(hist_g) if hist_g else np.zeros(0),
                "hist_h": np.concatenate(hist_h) if hist_h else np.zeros(0),
                "certified_projection": projection,
            },
        )
