"""The checking step of ``verify_icbf``: every check at every point of a sampler, chunk by chunk.

For each chunk of points ``z = (x, u)`` the barrier data ``h``, ``p = (∂h/∂u)ᵀ`` and
``q = −(∂h/∂x·F + ∂h/∂u·φ + γ(h))`` are computed in torch (``checks.evaluate_points``),
every check of ``verification.checks`` is run on them, and the outcomes are folded
into running counts (``checks.CheckAccumulator``). What the later steps need is kept
as well: per grid cell the bounded-ICBF margin ``g = v_max‖p‖ − q``, h, membership
of S and the label (for the certificates), a random subsample of g and h (for the
report's histograms), and ``max over S of ‖v*‖ = max(q, 0)/‖p‖``.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from .checks import (
    CHECK_NAMES,
    CheckAccumulator,
    CheckOutcome,
    PointBatch,
    evaluate_points,
    run_checks,
)
from .model_source import ModelSource, loaded_models, model_source
from .samplers import GridSampler, ProductBox, Sampler, VerificationWarning
from .settings import VerifySettings

__all__ = [
    "ChunkResult",
    "ChunkTask",
    "HIST_KEEP",
    "SweepResult",
    "check_chunk",
    "check_points",
    "model_dtype",
    "probe_centre",
]

HIST_KEEP = 200_000
"""Points (about) kept, over all chunks, for the histograms of report.html."""

Labels = Callable[[torch.Tensor, torch.Tensor], Any]


@dataclass(frozen=True, eq=False)
class SweepResult:
    """What one pass over the sampler found.

    Attributes
    ----------
    accumulators : dict[str, CheckAccumulator]
        Check name -> counts, worst margin and kept counterexamples (``label_agreement``
        only with labels).
    total : int
        Points checked, N.
    points_in_S : int
        Points where the ICBF checks apply.
    max_correction : float
        ``max over S of ‖v*‖ = max(q, 0)/‖p‖`` (units of u/s); 0 when S is empty.
    cell_margin, cell_h : float32 arrays (N,) for a grid, (0,) otherwise
        g and h at every cell centre (flat C-order grid index).
    cell_in_S, cell_safe : bool arrays (N,) for a grid, (0,) otherwise
        Centre in S; centre labelled safe (all False without labels).
    hist_margin : float64 array (K,)
        g at the subsampled points that lie in S.
    hist_h : float64 array (K',)
        h at the subsampled points.
    seconds : float
        Wall time of the pass (s).
    """

    accumulators: dict[str, CheckAccumulator]
    total: int
    points_in_S: int
    max_correction: float
    cell_margin: np.ndarray
    cell_h: np.ndarray
    cell_in_S: np.ndarray
    cell_safe: np.ndarray
    hist_margin: np.ndarray
    hist_h: np.ndarray
    seconds: float


def model_dtype(h: Any) -> torch.dtype:
    """The dtype of h's first parameter when h is a torch module with parameters, else float64."""
    if isinstance(h, torch.nn.Module):
        for prm in h.parameters():
            return prm.dtype
    return torch.float64


def probe_centre(
    h: Any,
    F: Any,
    phi: Any,
    box: ProductBox,
    settings: VerifySettings,
    safe: Labels | None,
    dtype: torch.dtype,
) -> None:
    """Evaluate the models once at the box centre ``z_c = (lo + hi)/2`` (1, n + m).

    Raises ``ProblemError`` when a model returns the wrong shape; warns
    (``VerificationWarning``) when h or q is not finite there.
    """
    checks = settings.checks
    centre = torch.as_tensor(0.5 * (box.lo + box.hi)[None, :], dtype=dtype)
    probe = evaluate_points(
        h, F, phi, *box.split(centre), checks.gamma, safe, need_phi=checks.has_input_bounds
    )
    if not bool(torch.isfinite(probe.h).all() and torch.isfinite(probe.q).all()):
        warnings.warn(
            "h or q is not finite at the centre of the box", VerificationWarning, stacklevel=3
        )


@dataclass(frozen=True)
class ChunkTask:
    """One chunk of points for a worker: the models' recipe, the points z (c, n + m), the
    chunk's index and first point, the box's split, and the settings."""

    source: Any
    index: int
    start: int
    z: np.ndarray
    n: int
    settings: VerifySettings
    dtype: str


@dataclass(frozen=True)
class ChunkResult:
    """Every check's outcome at the chunk's points, and what the sweep keeps of them."""

    start: int
    outcomes: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]
    x: np.ndarray
    u: np.ndarray
    h: np.ndarray
    p_norm: np.ndarray
    q: np.ndarray
    safe: np.ndarray | None


def _evaluate(
    h: Any,
    F: Any,
    phi: Any,
    safe: Labels | None,
    x: torch.Tensor,
    u: torch.Tensor,
    start: int,
    settings: VerifySettings,
) -> ChunkResult:
    checks = settings.checks
    step = settings.sampling.eval_batch
    parts = [
        evaluate_points(
            h,
            F,
            phi,
            x[s : s + step],
            u[s : s + step],
            checks.gamma,
            safe,
            need_phi=checks.has_input_bounds,
        )
        for s in range(0, max(x.shape[0], 1), step)
    ]
    batch = parts[0] if len(parts) == 1 else _concatenated(parts)
    res = run_checks(batch, checks)
    return ChunkResult(
        start=start,
        outcomes={
            c: (o.applies.numpy(), o.violated.numpy(), o.margin.detach().numpy())
            for c, o in res.items()
        },
        x=batch.x.numpy(),
        u=batch.u.numpy(),
        h=batch.h.detach().numpy(),
        p_norm=batch.p.detach().norm(dim=-1).numpy(),
        q=batch.q.detach().numpy(),
        safe=None if batch.safe is None else batch.safe.numpy(),
    )


def _concatenated(parts: list[PointBatch]) -> PointBatch:
    """One ``PointBatch`` of the rows of ``parts``, in order."""

    def cat(values: list[torch.Tensor | None]) -> torch.Tensor | None:
        if values[0] is None:
            return None
        return torch.cat([v for v in values if v is not None])

    return PointBatch(
        x=torch.cat([b.x for b in parts]),
        u=torch.cat([b.u for b in parts]),
        h=torch.cat([b.h for b in parts]),
        p=torch.cat([b.p for b in parts]),
        q=torch.cat([b.q for b in parts]),
        phi=cat([b.phi for b in parts]),
        safe=cat([b.safe for b in parts]),
    )


def check_chunk(task: ChunkTask) -> ChunkResult:
    """Evaluate one chunk in a worker (the models rebuilt once per process)."""
    h, F, phi, safe = loaded_models(task.source)
    # a copy: the points may come from a read-only buffer (Ray's object store)
    z = torch.tensor(task.z, dtype=getattr(torch, task.dtype))
    return _evaluate(h, F, phi, safe, z[:, : task.n], z[:, task.n :], task.start, task.settings)


def check_points(
    h: Any,
    F: Any,
    phi: Any,
    sampler: Sampler,
    settings: VerifySettings,
    safe: Labels | None,
    dtype: torch.dtype,
    *,
    executor: Any = None,
    source: ModelSource | None = None,
) -> SweepResult:
    """Run every check at every point of ``sampler``, ``settings.sampling.chunk_size`` at a time.

    At each point z = (x, u): ``h`` (units of h), ``p = (∂h/∂u)ᵀ`` (m,) and
    ``q = −(∂h/∂x·F + ∂h/∂u·φ + γ(h))`` (units of h/s) by autograd, then the checks of
    ``verification.checks`` on S (``CheckSettings.condition_set``); the bounded-ICBF
    margin is ``g = v_max‖p‖ − q`` and the smallest sufficient correction
    ``‖v*‖ = max(q, 0)/‖p‖`` (units of u/s).

    Parameters
    ----------
    h, F, phi : callables of x (c, n), u (c, m)
        Barrier (c,) or (c, 1), dynamics ẋ = F (c, n) in units of x/s, integral law
        u̇ = φ + v (c, m) in units of u/s; torch tensors in and out.
    sampler : Sampler
        The N points z = (x, u) (a grid keeps per-cell arrays for the certificates).
    settings : VerifySettings
        ``checks`` (γ, v_max, p_tol, bounds, S), ``sampling.chunk_size``,
        ``report.counterexamples`` (kept per check), ``seed`` (histogram subsample of
        chunk k: ``numpy.random.default_rng([seed + 1, k])``) and ``progress``.
    safe : callable x, u -> bool (c,), or None
        Ground-truth labels; adds ``label_agreement``.
    dtype : torch.dtype
        Dtype the points are evaluated in.
    executor : solvers.executors.Executor or ExecutorOptions, optional
        Where the chunks run (None: here). Chunks are folded in their order, so the
        result does not depend on the executor or the number of workers.
    source : ModelSource, optional
        How a worker rebuilds h, F, phi and safe (default: they are pickled).

    Returns
    -------
    SweepResult
    """
    box = sampler.box
    names = [c for c in CHECK_NAMES if c != "label_agreement" or safe is not None]
    acc = {c: CheckAccumulator(c, keep=settings.report.counterexamples) for c in names}
    total = len(sampler)
    n_cells = total if isinstance(sampler, GridSampler) else 0
    cell_margin = np.empty(n_cells, dtype=np.float32)
    cell_h = np.empty(n_cells, dtype=np.float32)
    cell_in_S = np.empty(n_cells, dtype=bool)
    cell_safe = np.zeros(n_cells, dtype=bool)
    chunk_size = settings.sampling.chunk_size
    keep_per_chunk = max(1, HIST_KEEP // max(1, math.ceil(total / chunk_size)))
    hist_g: list[np.ndarray] = []
    hist_h: list[np.ndarray] = []
    state: dict[str, Any] = {"in_S": 0, "max_vstar": 0.0}

    def fold(k: int, r: ChunkResult) -> None:
        count = len(r.h)
        for c in names:
            a, v, mg = (torch.from_numpy(np.asarray(t)) for t in r.outcomes[c])
            acc[c].update(
                r.start, CheckOutcome(a, v, mg), torch.from_numpy(r.x), torch.from_numpy(r.u)
            )
        g = r.outcomes["bounded_icbf_condition"][2]
        in_S = r.outcomes["bounded_icbf_condition"][0]
        state["in_S"] += int(in_S.sum())
        if bool(in_S.any()):
            # ‖v*‖ = max(q, 0)/‖p‖: the smallest v_max for which the bounded form holds.
            qs = np.maximum(r.q[in_S], 0.0)
            pn = r.p_norm[in_S]
            with np.errstate(divide="ignore", invalid="ignore"):
                vstar = np.where(qs > 0, qs / pn, 0.0)
            state["max_vstar"] = max(state["max_vstar"], float(vstar.max()))
        if n_cells:
            stop = r.start + count
            cell_margin[r.start : stop] = g.astype(np.float32)
            cell_h[r.start : stop] = r.h.astype(np.float32)
            cell_in_S[r.start : stop] = in_S
            if r.safe is not None:
                cell_safe[r.start : stop] = r.safe
        rng = np.random.default_rng([settings.seed + 1, k])
        sel = rng.choice(count, size=min(keep_per_chunk, count), replace=False)
        hist_g.append(np.asarray(g, dtype=np.float64)[sel][in_S[sel]])
        hist_h.append(np.asarray(r.h, dtype=np.float64)[sel])

    bar = None
    t0 = time.perf_counter()
    if executor is None:
        if settings.progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=total, desc="verify_icbf", unit="pt", unit_scale=True, leave=False)
        for k, (start, z) in enumerate(sampler.chunks(chunk_size)):
            x, u = box.split(torch.as_tensor(z, dtype=dtype))
            r = _evaluate(h, F, phi, safe, x, u, start, settings)
            fold(k, r)
            if bar is not None:
                bar.update(len(r.h))
        if bar is not None:
            bar.close()
    else:
        from solvers.executors import use_executor

        recipe = model_source(h, F, phi, safe, source)
        dname = str(dtype).replace("torch.", "")
        tasks = [
            ChunkTask(recipe, k, start, np.asarray(z), box.n, settings, dname)
            for k, (start, z) in enumerate(sampler.chunks(chunk_size))
        ]
        pending: dict[int, ChunkResult] = {}
        nxt = 0
        with use_executor(executor) as runner:
            for k, r in runner.map_unordered(
                check_chunk, tasks, progress=settings.progress, desc="verify_icbf", unit="chunk"
            ):
                pending[k] = r
                while nxt in pending:
                    fold(nxt, pending.pop(nxt))
                    nxt += 1
    return SweepResult(
        accumulators=acc,
        total=total,
        points_in_S=state["in_S"],
        max_correction=float(state["max_vstar"]),
        cell_margin=cell_margin,
        cell_h=cell_h,
        cell_in_S=cell_in_S,
        cell_safe=cell_safe,
        hist_margin=np.concatenate(hist_g) if hist_g else np.zeros(0),
        hist_h=np.concatenate(hist_h) if hist_h else np.zeros(0),
        seconds=time.perf_counter() - t0,
    )
