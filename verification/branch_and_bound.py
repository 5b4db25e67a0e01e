"""``certify_icbf``: prove the bounded ICBF condition cell by cell, or find where it fails.

The statement (docs/design.md §7.2) for a cell C ⊂ X × U is one of

* **outside**: ``h < 0`` on all of C (no point of C is in S = {h ≥ 0});
* **certified**: ``q_ε ≤ v_max · ‖p‖`` at every point of C ∩ S, where
  ``q_ε = −(∂h/∂x·F + ∂h/∂u·φ + γ(h)) + ε‖∂h/∂x‖`` — so at every point of C ∩ S a
  v with ``‖v‖ ≤ v_max`` satisfies ``pᵀv ≥ q`` for every dynamics within ε of F
  (v = v_max p/‖p‖; where q_ε ≤ 0, v = 0). Proven from sound enclosures
  (``verification.bounds.bound_icbf``): ``max_{C ∩ S} q_ε ≤ v_max · min_C ‖p‖``;
* **falsified**: a point z ∈ C with ``h(z) ≥ 0`` and ``q_ε(z) > v_max‖p(z)‖`` (a
  counterexample, evaluated in float64 with autograd, by more than a relative
  1e-9 so rounding cannot make one);
* **undecided**: neither, when the cell reached the size floor or the budget ran out.

Branch-and-bound: the domain is tiled by a grid, then each undecided cell is
halved (along its widest dimension relative to the domain, or across the direction
h changes most along: ``CertifySettings.split``) and its halves are bounded again,
those closest to a proof first (``CertifySettings.order``), until every cell is
decided, at the floor (``max_splits`` halvings), or the time or cell budget is spent.

Fractions are of the volume not proven outside (a superset of S): the part of S
where the condition is not proven is at most (falsified + undecided) of it.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from solvers.exceptions import ProblemError

from .bounds import bound_icbf, float64_copies
from .bounds import intervals as iv
from .bounds.backsub import MAX_DEPTH
from .certificate import STATUS_NAMES, Certificate
from .model_source import loaded_models, model_source

__all__ = ["CertifySettings", "certify_icbf", "point_margin"]

OUTSIDE, CERTIFIED, FALSIFIED, UNDECIDED = 0, 1, 2, 3


@dataclass(frozen=True)
class CertifySettings:
    """Options of the branch-and-bound.

    Attributes
    ----------
    initial_cells : int
        About this many cells in the first grid (resolution ⌊initial_cells^(1/d)⌋ ≥ 1
        per dimension).
    batch : int
        Cells bounded together, one round of the branch-and-bound (memory ≈ batch · width ·
        d · 8 bytes per tensor). With ``order="gap"`` each round refines one level
        deeper, so a smaller batch reaches smaller cells within a budget, at some cost in
        cells bounded a second (docs/findings.md, "Certificates of the learned barriers").
    max_splits : int
        The floor: a cell halved this many times is not split further.
    max_cells : int
        Cells bounded in all, at most.
    falsify_points : int
        Random points tested per undecided cell, besides its centre.
    seed : int
    progress : bool
        One tqdm bar over the volume decided.
    names : sequence of str, optional
        Axis labels with units (n + m of them) for the report's figures.
    device : str, optional
        Where the boxes are bounded: ``"cpu"``, ``"cuda"``; None: CUDA when torch sees
        a GPU, else the CPU. Torch modules are copied there in float64.
    order : {"gap", "volume"}, optional
        Which undecided cells are split first (None: ``"volume"`` for a barrier with a
        cap, else ``"gap"``): ``"gap"``, those whose bound came closest
        to proving the condition (the smallest ``max q_ε − v_max min ‖p‖`` of their
        parent, and for a barrier with a cap c also ``γ(c) − γ(min h)``, how far its h
        is from the cap), so a budget that cannot decide every cell refines where proofs are
        near; ``"volume"``, the largest (breadth first). Both end at the same cells when
        the budget decides everything.
    split : {"smear", "widest"}, optional
        The dimension an undecided cell is halved along (``split_dimension``): where h's
        enclosure changes most (``"smear"``) or the widest relative to the domain (None:
        ``"smear"`` for a barrier with a cap, else ``"widest"``). On the vehicle run's
        h_θ capped at 0.01, ``"volume"`` with ``"smear"`` certifies 31.7 % of S in 150 s
        against 9.5 % with ``"gap"`` (docs/findings.md, "Certificates of the learned
        barriers"): the gap order spends the budget deep in a few cells.
    back_substitution : int
        Layers each network layer's output is back-substituted through for its affine
        bounds (``verification.bounds.backsub``, CROWN); 0: forward affine bounds only,
        cheaper a cell (3–9 ms against 12–13 ms on the vehicle run's networks) and
        looser on deep networks.
    """

    initial_cells: int = 4096
    batch: int = 256
    max_splits: int = 30
    max_cells: int = 2_000_000
    falsify_points: int = 1
    seed: int = 0
    progress: bool = True
    names: tuple[str, ...] | None = None
    device: str | None = None
    order: str | None = None
    back_substitution: int = MAX_DEPTH
    split: str | None = None

    def __post_init__(self) -> None:
        for name in ("initial_cells", "batch", "max_cells"):
            if int(getattr(self, name)) < 1:
                raise ProblemError(f"{name} must be a positive int, got {getattr(self, name)!r}")
        if int(self.max_splits) < 0 or int(self.falsify_points) < 0:
            raise ProblemError("max_splits and falsify_points must be nonnegative ints")
        if self.order not in (None, "gap", "volume"):
            raise ProblemError(f'order must be "gap", "volume" or None, got {self.order!r}')
        if self.split not in (None, "smear", "widest"):
            raise ProblemError(f'split must be "smear", "widest" or None, got {self.split!r}')
        if int(self.back_substitution) < 0:
            raise ProblemError(
                f"back_substitution must be a nonnegative int, got {self.back_substitution!r}"
            )

    def resolved(self, cap: float | None) -> tuple[str, str]:
        """``(order, split)`` for a barrier with cap ``cap`` (None: no cap)."""
        order = self.order or ("gap" if cap is None else "volume")
        split = self.split or ("widest" if cap is None else "smear")
        return order, split


def _box(name: str, box: Any) -> tuple[np.ndarray, np.ndarray]:
    try:
        lo, hi = (np.atleast_1d(np.asarray(b, dtype=float)) for b in box)
    except (TypeError, ValueError) as err:
        raise ProblemError(f"{name} must be a pair (lo, hi) of float arrays") from err
    if lo.shape != hi.shape or lo.ndim != 1:
        raise ProblemError(
            f"{name}: lo and hi must be 1-D of one length, got {lo.shape}, {hi.shape}"
        )
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi > lo)):
        raise ProblemError(f"{name}: need finite lo < hi, got lo={lo}, hi={hi}")
    return lo, hi


def point_margin(
    h: Any, F: Any, phi: Any, z: torch.Tensor, n: int, gamma: Any, v_max: float, model_error: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """``h(z)`` and the bounded-condition margin ``v_max‖p‖ − q − ε‖∂h/∂x‖`` at points z (K, d)
    (float64, autograd)."""
    x = z[:, :n].detach().clone().requires_grad_(True)
    u = z[:, n:].detach().clone().requires_grad_(True)
    hv = h(x, u)
    if hv.dim() == 2 and hv.shape[1] == 1:
        hv = hv[:, 0]
    a, p = torch.autograd.grad(hv.sum(), (x, u), allow_unused=True, materialize_grads=True)
    with torch.no_grad():
        xd, ud = x.detach(), u.detach()
        f = F(xd, ud)
    ph = phi(xd, ud)
    with torch.no_grad():
        g = gamma(hv.detach()) if callable(gamma) else float(gamma) * hv.detach()
        q = -((a * f).sum(-1) + (p * ph.detach()).sum(-1) + g)
        margin = v_max * p.norm(dim=-1) - q - model_error * a.norm(dim=-1)
    return hv.detach(), margin


@dataclass(frozen=True)
class CellRule:
    """What a cell is checked for: n, γ, v_max, ε and the random points tested per cell."""

    n: int
    gamma: Any
    v_max: float
    model_error: float
    falsify_points: int
    back_substitution: int = MAX_DEPTH
    split: str = "widest"
    span: tuple[float, ...] | None = None
    """The domain's widths (d,), for ``split="widest"``."""
    cap: float | None = None
    """The barrier's cap c (h = min(ĥ, c), ``learning.networks.BarrierNet.cap``), or None."""


def classify_cells(
    models: Any, cells: torch.Tensor, rule: CellRule, seed: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Status codes (N,) of cells (N, 2, d), the counterexamples found (K, d), each
    cell's gap ``max q_ε − v_max · min ‖p‖`` (N,; ≤ 0 where certified, units of h / s)
    and the dimension to halve it along (N,; ``split_dimension``).

    ``models`` is ``(h, F, phi)`` in float64; each undecided cell is tested at its
    centre and at ``rule.falsify_points`` points of ``cell_offsets``.
    """
    h64, F64, phi64 = models
    n, d = rule.n, cells.shape[-1]
    dev = cells.device
    b = bound_icbf(
        h64,
        F64,
        phi64,
        cells,
        n,
        rule.gamma,
        rule.model_error,
        rule.back_substitution,
        dynamics_on=None if rule.cap is None else _resolved(rule.cap),
    )
    status = torch.full((len(cells),), UNDECIDED, dtype=torch.long, device=dev)
    outside = b.h[1] < 0
    # the condition is needed on C ∩ S only, where γ(h) ≥ γ(max(h_lo, 0))
    proven = (b.q_safe_hi <= rule.v_max * b.p_norm_min) & ~outside
    status[outside] = OUTSIDE
    status[proven] = CERTIFIED
    found = torch.zeros(0, d, dtype=torch.float64, device=dev)
    open_ = status == UNDECIDED
    if bool(open_.any()):
        ob = cells[open_]
        pts = [(ob[:, 0] + ob[:, 1]) / 2]
        offsets = cell_offsets(ob, rule.falsify_points, seed)
        for j in range(rule.falsify_points):
            pts.append(ob[:, 0] + offsets[:, j] * (ob[:, 1] - ob[:, 0]))
        z = torch.cat(pts)
        hv, margin = point_margin(h64, F64, phi64, z, n, rule.gamma, rule.v_max, rule.model_error)
        tol = 1e-9 * (1.0 + margin.abs())
        bad = ((hv >= 0) & (margin < -tol)).reshape(len(pts), -1)
        hit = bad.any(0)
        if bool(hit.any()):
            first = bad.float().argmax(0)
            zz = z.reshape(len(pts), -1, d)
            idx = torch.nonzero(hit)[:, 0]
            found = zz[first[idx], idx]
            status[torch.nonzero(open_)[:, 0][idx]] = FALSIFIED
    gap = torch.nan_to_num(b.q_safe_hi - rule.v_max * b.p_norm_min, nan=math.inf)
    if rule.cap is not None:
        # a capped barrier's cell is also proven once h ≥ c on all of it (h is then the
        # constant c and q = −γ(c)): its distance to that proof, in the units of q
        gap = torch.minimum(gap, _gamma_gap(rule.gamma, rule.cap, b.h[0]))
    return status, found, gap, split_dimension(cells, b, rule)


def _resolved(cap: float) -> Callable[[Any], torch.Tensor]:
    """For a capped barrier: bound F and φ only on cells where h's enclosure is narrower
    than the cap c. On a wider one γ(h) alone is uncertain by more than γ(c), the margin
    the condition has inside S, so its proof would rarely succeed there, and F and φ
    would cost the cell about three times its h; such a cell is split until h is
    resolved or h ≥ c on it."""
    return lambda hb: (hb[1] - hb[0]) < cap


def _gamma_gap(gamma: Any, cap: float, h_lo: torch.Tensor) -> torch.Tensor:
    """``γ(c) − γ(h_lo)`` (N,), ≥ 0 where h_lo ≤ c (units of h / s)."""
    if callable(gamma):
        with torch.no_grad():
            top = torch.as_tensor(gamma(torch.full_like(h_lo, cap)), dtype=torch.float64)
            return top - torch.as_tensor(gamma(h_lo), dtype=torch.float64)
    return float(gamma) * (cap - h_lo)


def split_dimension(cells: torch.Tensor, b: Any, rule: CellRule) -> torch.Tensor:
    """The dimension (N,) to halve each cell along. ``rule.split="widest"``: the largest
    width w_i relative to the domain's. ``"smear"``: the largest ``max |∂h/∂z_i| · w_i``
    over the cell's Jacobian enclosure, the first-order share of dimension i in the
    width of h's enclosure (the smear rule of interval branch-and-bound), so a cell is
    cut across the direction h changes along; where h's enclosure is flat in every
    dimension, the widest."""
    w = cells[:, 1] - cells[:, 0]
    span = torch.ones(w.shape[-1], dtype=w.dtype, device=w.device)
    if rule.span is not None:
        span = torch.as_tensor(rule.span, dtype=w.dtype, device=w.device)
    widest = (w / span).argmax(-1)
    if rule.split != "smear":
        return widest
    jac = torch.cat([iv.magnitude(*b.dh_dx), iv.magnitude(*b.p)], -1)
    smear = torch.nan_to_num(jac * w, nan=math.inf, posinf=math.inf)
    return torch.where(smear.amax(-1) > 0, smear.argmax(-1), widest)


def cell_offsets(cells: torch.Tensor, k: int, seed: int) -> torch.Tensor:
    """k pseudo-random points per cell in [0, 1)^d (N, k, d), a function of the cell's corners
    and the seed only: the test points do not depend on which batch or worker a cell is in.

    A hash, not a generator: ``frac(sin(⟨corners, a_j⟩ + b_j) · 43758.5453)`` with
    coefficients a, b drawn once from the seed.
    """
    n_cells, _, d = cells.shape
    g = np.random.default_rng([int(seed), 7])
    a = torch.as_tensor(g.normal(size=(2 * d, k * d)) * 37.0, dtype=torch.float64)
    b = torch.as_tensor(g.uniform(0, 2 * np.pi, size=k * d), dtype=torch.float64)
    flat = cells.reshape(n_cells, 2 * d).to(torch.float64)
    v = torch.sin(flat @ a.to(cells.device) + b.to(cells.device)) * 43758.5453
    return (v - torch.floor(v)).reshape(n_cells, k, d)


@dataclass(frozen=True)
class CellTask:
    """One batch of cells for a worker."""

    source: Any
    cells: np.ndarray
    rule: CellRule
    seed: int


def classify_task(task: CellTask) -> tuple[np.ndarray, ...]:
    """``classify_cells`` in a worker (the models rebuilt once per process)."""
    h, F, phi, _ = loaded_models(task.source, float64_copies)
    out = classify_cells((h, F, phi), torch.tensor(task.cells), task.rule, task.seed)
    return tuple(t.numpy() for t in out)


def _classify_on(
    runner: Any,
    recipe: Any,
    cells: torch.Tensor,
    rule: CellRule,
    seed: int,
    dev: torch.device,
) -> tuple[torch.Tensor, ...]:
    """Split a round's cells into batches, classify them on the executor, in order."""
    parts = torch.split(cells.cpu(), max(1, math.ceil(len(cells) / runner.workers)))
    tasks = [CellTask(recipe, p.numpy(), rule, seed) for p in parts]
    got: dict[int, tuple[np.ndarray, ...]] = {}
    for k, out in runner.map_unordered(classify_task, tasks):
        got[k] = out
    return tuple(
        torch.cat([torch.as_tensor(got[k][i]) for k in range(len(tasks))]).to(dev) for i in range(4)
    )


def _cap_of(h: Any) -> float | None:
    """The cap c of a barrier that declares one (``BarrierNet.cap``: h = min(ĥ, c))."""
    cap = getattr(h, "cap", None)
    return None if cap is None else float(cap)


def _on(fn: Any, device: torch.device) -> Any:
    return fn.to(device) if isinstance(fn, torch.nn.Module) else fn


def _grid(lo: np.ndarray, hi: np.ndarray, cells: int) -> torch.Tensor:
    d = lo.size
    res = max(1, int(math.floor(cells ** (1.0 / d) + 1e-9)))
    edges = [np.linspace(lo[i], hi[i], res + 1) for i in range(d)]
    idx = np.stack(np.meshgrid(*[np.arange(res)] * d, indexing="ij"), -1).reshape(-1, d)
    blo = np.stack([edges[i][idx[:, i]] for i in range(d)], -1)
    bhi = np.stack([edges[i][idx[:, i] + 1] for i in range(d)], -1)
    return torch.as_tensor(np.stack([blo, bhi], 1), dtype=torch.float64)


def certify_icbf(
    h: Callable[[Any, Any], Any],
    F: Callable[[Any, Any], Any],
    phi: Callable[[Any, Any], Any],
    x_box: Any,
    u_box: Any,
    *,
    gamma: Any = 1.0,
    v_max: float = 1.0,
    safe: Callable[[Any, Any], Any] | None = None,
    model_error: float = 0.0,
    budget_s: float = 600.0,
    settings: CertifySettings | None = None,
    model_error_source: str | None = None,
    executor: Any = None,
    source: Any = None,
) -> Certificate:
    """Certify the bounded ICBF condition over X × U by branch-and-bound.

    Parameters
    ----------
    h, F, phi : torch callables on batches
        As ``verify_icbf`` takes them: ``h(x (N,n), u (N,m)) -> (N,)`` (h ≥ 0 safe),
        ``F(x, u) -> (N, n)``, ``phi(x, u) -> (N, m)``. Modules are bounded through
        a float64 copy.
    x_box, u_box : pairs (lo, hi)
        The state box (n,) and the input box (m,) (units of x and u).
    gamma : float or callable
        γ₀ of γ(h) = γ₀ h (1/s), or a class-K callable on tensors.
    v_max : float
        The bound on ‖v‖ (input units / s²).
    safe : callable, optional
        Ground-truth labels; the certificate counts the counterexamples they call safe.
    model_error : float
        ε ≥ 0 (state units / s): certify for every dynamics within ε of F.
    budget_s : float
        Wall-clock budget (s); cells left when it runs out are undecided.
    settings : CertifySettings
    model_error_source : str, optional
        Where ε comes from (named in the report).
    executor : solvers.executors.Executor or ExecutorOptions, optional
        Where each round's cells are bounded (None: here); a round is split into tasks
        of ``settings.batch`` cells and takes one batch per worker. The cells and their
        statuses do not depend on the executor (the time budget aside).
    source : verification.model_source.ModelSource, optional
        How a worker rebuilds h, F and phi (default: they are pickled).
    """
    s = settings or CertifySettings()
    xl, xh = _box("x_box", x_box)
    ul, uh = _box("u_box", u_box)
    if not (math.isfinite(float(v_max)) and float(v_max) >= 0):
        raise ProblemError(f"v_max must be a finite float >= 0, got {v_max!r}")
    if not (math.isfinite(float(model_error)) and float(model_error) >= 0):
        raise ProblemError(f"model_error must be a finite float >= 0, got {model_error!r}")
    if not float(budget_s) > 0:
        raise ProblemError(f"budget_s must be positive (s), got {budget_s!r}")
    n, m = xl.size, ul.size
    lo, hi = np.r_[xl, ul], np.r_[xh, uh]
    d = n + m
    if s.names is not None and len(s.names) != d:
        raise ProblemError(f"settings.names must have n + m = {d} labels, got {len(s.names)}")
    dev = torch.device(s.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    cap = _cap_of(h)
    order_rule, split_rule = s.resolved(cap)
    rule = CellRule(
        n,
        gamma,
        float(v_max),
        float(model_error),
        int(s.falsify_points),
        int(s.back_substitution),
        split_rule,
        tuple(float(w) for w in hi - lo),
        cap,
    )
    span = torch.as_tensor(hi - lo, dtype=torch.float64, device=dev)
    t0 = time.perf_counter()
    runner, recipe, models = None, None, None
    stack = contextlib.ExitStack()
    if executor is not None:
        from solvers.executors import use_executor

        recipe = model_source(h, F, phi, None, source)
        runner = stack.enter_context(use_executor(executor))
    else:
        models = tuple(_on(f, dev) for f in float64_copies((h, F, phi)))

    done_boxes: list[torch.Tensor] = []
    done_status: list[torch.Tensor] = []
    cex: list[torch.Tensor] = []
    frontier = _grid(lo, hi, s.initial_cells).to(dev)
    depth = torch.zeros(len(frontier), dtype=torch.long, device=dev)
    # a cell's priority: its parent's gap (−∞ for the grid, bounded first)
    priority = torch.full((len(frontier),), -math.inf, dtype=torch.float64, device=dev)
    bounded = 0
    out_of_budget = False
    bar = None
    if s.progress:
        from tqdm.auto import tqdm

        bar = tqdm(
            total=100.0,
            desc="certify",
            unit="% volume",
            bar_format="{l_bar}{bar}| {n:.1f}/100 % [{elapsed}]",
        )
    decided_volume = 0.0

    def volume(b: torch.Tensor) -> torch.Tensor:
        return ((b[:, 1] - b[:, 0]) / span).prod(-1)

    try:
        while len(frontier):
            if time.perf_counter() - t0 > budget_s or bounded >= s.max_cells:
                out_of_budget = True
                break
            order = torch.argsort(volume(frontier), descending=True, stable=True)
            if order_rule == "gap":
                order = order[torch.argsort(priority[order], stable=True)]
            frontier, depth, priority = frontier[order], depth[order], priority[order]
            per_round = s.batch * (1 if runner is None else max(1, runner.workers))
            take = min(per_round, len(frontier), s.max_cells - bounded)
            cells, cdepth = frontier[:take], depth[:take]
            frontier, depth, priority = frontier[take:], depth[take:], priority[take:]
            bounded += take
            if runner is None:
                status, found, gap, cut = classify_cells(models, cells, rule, int(s.seed))
            else:
                status, found, gap, cut = _classify_on(
                    runner, recipe, cells, rule, int(s.seed), dev
                )
            if len(found):
                cex.append(found)
            open_ = status == UNDECIDED
            floor = open_ & (cdepth >= s.max_splits)
            final = ~open_ | floor
            done_boxes.append(cells[final])
            done_status.append(status[final])
            decided_volume += float(volume(cells[final & (status != UNDECIDED)]).sum())
            if bar is not None:
                bar.n = min(100.0, 100.0 * decided_volume)
                bar.refresh()
            split = open_ & ~floor
            if bool(split.any()):
                sc, sd, dim = cells[split], cdepth[split], cut[split]
                rows = torch.arange(len(sc), device=dev)
                mid = (sc[rows, 0, dim] + sc[rows, 1, dim]) / 2
                left, right = sc.clone(), sc.clone()
                left[rows, 1, dim] = mid
                right[rows, 0, dim] = mid
                frontier = torch.cat([frontier, left, right])
                depth = torch.cat([depth, sd + 1, sd + 1])
                priority = torch.cat([priority, gap[split], gap[split]])
        if bar is not None:
            bar.close()
    finally:
        stack.close()
    if len(frontier):
        done_boxes.append(frontier)
        done_status.append(torch.full((len(frontier),), UNDECIDED, dtype=torch.long, device=dev))
    boxes = torch.cat(done_boxes) if done_boxes else torch.zeros(0, 2, d, dtype=torch.float64)
    status = torch.cat(done_status) if done_status else torch.zeros(0, dtype=torch.long)
    points = torch.cat(cex) if cex else torch.zeros(0, d, dtype=torch.float64)
    vol = volume(boxes.to(dev)).cpu().numpy() if len(boxes) else np.zeros(0)
    boxes, status, points = boxes.cpu(), status.cpu(), points.cpu()
    st = status.numpy()
    labelled_safe = None
    if safe is not None and len(points):
        with torch.no_grad():
            labelled_safe = int(np.asarray(safe(points[:, :n], points[:, n:])).sum())
    return Certificate(
        cells=boxes.numpy(),
        status=np.asarray(STATUS_NAMES, dtype=object)[st] if len(st) else np.zeros(0, dtype=object),
        volume=vol,
        counterexamples=points.numpy(),
        n=n,
        domain=(lo, hi),
        gamma=gamma if not callable(gamma) else getattr(gamma, "__name__", repr(gamma)),
        v_max=float(v_max),
        model_error=float(model_error),
        model_error_source=model_error_source,
        budget_s=float(budget_s),
        elapsed_s=time.perf_counter() - t0,
        cells_bounded=bounded,
        out_of_budget=out_of_budget,
        max_splits=int(s.max_splits),
        search={
            "order": order_rule,
            "cells_per_round": int(s.batch),
            "initial_cells": int(s.initial_cells),
            "back_substitution": int(s.back_substitution),
            "falsify_points": int(s.falsify_points),
            "split": split_rule,
        },
        names=tuple(s.names) if s.names is not None else None,
        counterexamples_labelled_safe=labelled_safe,
        barrier_cap=cap,
    )
