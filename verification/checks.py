"""Vectorized torch checks of an ICBF at a batch of points (docs/design.md §1, §7).

At each point ``z = (x, u)`` the barrier data are (Zinage et al. 2024, Def. 1)::

    p = (∂h/∂u)ᵀ                                     (m,)
    q = −(∂h/∂x·F(x,u) + ∂h/∂u·φ(x,u) + γ(h))        scalar

and the filter row is ``pᵀv ≥ q``. ``h ≥ 0`` is safe; ``S = {h ≥ 0}`` (with
labels, optionally also the labelled-safe points: see ``condition_set``).

Every check returns, per point, whether it *applies*, whether it is *violated*
and a *margin* (positive = satisfied with room, ``+inf`` where the check is
vacuous at an applicable point). Units: h in units of h, q in units of h/s.

Checks
------
finite_values
    h, p and q are finite (applies everywhere). Points that fail are excluded
    from every other check.
label_agreement (needs labels)
    ``h > 0`` on labelled-safe points, ``h ≤ 0`` on labelled-unsafe ones.
    Margin ``h`` on safe points, ``−h`` on unsafe ones; violated iff
    ``h ≤ 0`` (safe) or ``h > 0`` (unsafe).
icbf_condition (on S)
    The paper's definition ``p = 0 ⇒ q ≤ 0`` with ``‖p‖₂ ≤ p_tol`` read as
    ``p = 0``. Margin ``−q`` where ``‖p‖ ≤ p_tol``, ``+inf`` elsewhere.
bounded_icbf_condition (on S)
    ``q ≤ v_max ‖p‖``: some ``v`` with ``‖v‖₂ ≤ v_max`` satisfies ``pᵀv ≥ q``
    (the minimum-norm one, ``v* = max(q,0) p/‖p‖²``, has ``‖v*‖ = max(q,0)/‖p‖``).
    Margin ``v_max‖p‖ − q``; violated iff the margin is < 0. It implies
    ``icbf_condition`` whenever ``v_max p_tol`` is below the margin.
qp_feasibility (on S)
    The filter QP's hard constraints of docs/design.md §2 with one row admit a v::

        pᵀv ≥ q,   lower ≤ v ≤ upper,
        lower = max(v_lb, (u_lb − u)/Δt − φ),  upper = min(v_ub, (u_ub − u)/Δt − φ)

    Exact test: ``max_{lower ≤ v ≤ upper} pᵀv = Σ_j max(p_j lower_j, p_j upper_j)``
    (a term is 0 where ``p_j = 0``). Margin ``Σ_j max(p_j lower_j, p_j upper_j) − q``,
    ``−inf`` where the box is empty (``lower_j > upper_j``); violated iff < 0.
admissible_input (on S)
    The paper's Theorem 1 statement: the QP ``min ‖v‖² s.t. pᵀv ≥ q`` has a
    solution at every point of S, checked by constructing it with
    ``solvers.closed_form`` (``v* = max(q,0) p/‖p‖²``, infeasible where
    ``‖p‖² ≤ 1e-12`` and ``q > 0``) and evaluating the row. Margin
    ``pᵀv* − q`` (≥ 0 up to rounding); violated where the closed form reports
    infeasible, v* is not finite, or the residual is below ``−64 ε (1 + |q|)``
    (ε the dtype's machine epsilon). In exact arithmetic this equals
    ``icbf_condition`` at ``p_tol = 1e-6``; it additionally catches overflow
    of q/‖p‖².
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from safefilter.torch_models import icbf_pq_torch
from solvers.closed_form import closed_form
from solvers.exceptions import ProblemError

from .settings import CheckSettings

__all__ = [
    "CHECK_NAMES",
    "CHECK_DESCRIPTIONS",
    "CheckOutcome",
    "CheckAccumulator",
    "PointBatch",
    "evaluate_points",
    "run_checks",
    "label_agreement",
    "icbf_condition",
    "bounded_icbf_condition",
    "qp_feasibility",
    "admissible_input",
    "finite_values",
    "v_bounds",
    "in_safe_set",
]

CHECK_NAMES = (
    "finite_values",
    "label_agreement",
    "icbf_condition",
    "bounded_icbf_condition",
    "qp_feasibility",
    "admissible_input",
)
"""Every check's name, in report order."""

CHECK_DESCRIPTIONS = {
    "finite_values": "h, p and q are finite (all points)",
    "label_agreement": "h > 0 on labelled-safe points, h <= 0 on labelled-unsafe ones",
    "icbf_condition": "on S: ||p|| <= p_tol implies q <= 0 (p = 0 => q <= 0)",
    "bounded_icbf_condition": "on S: q <= v_max ||p|| (a v with ||v|| <= v_max satisfies p.v >= q)",
    "qp_feasibility": "on S: some v with lower <= v <= upper (rate and input bounds) has p.v >= q",
    "admissible_input": (
        "on S: the closed-form v* = max(q,0) p/||p||^2 exists and satisfies p.v* >= q"
    ),
}
"""One line per check: what a violation means."""


@dataclass(frozen=True)
class CheckOutcome:
    """Per-point result of one check: ``applies``, ``violated`` bool (N,), ``margin`` (N,)."""

    applies: torch.Tensor
    violated: torch.Tensor
    margin: torch.Tensor


@dataclass(frozen=True)
class PointBatch:
    """Barrier data at N points: x (N, n), u (N, m), h (N,), p (N, m), q (N,),
    phi (N, m) (the integral law, or None when not needed), safe bool (N,) or None."""

    x: torch.Tensor
    u: torch.Tensor
    h: torch.Tensor
    p: torch.Tensor
    q: torch.Tensor
    phi: torch.Tensor | None
    safe: torch.Tensor | None


class _RecordingPhi:
    """Wraps φ so the value icbf_pq_torch computes is kept (no second evaluation)."""

    def __init__(self, phi_fn: Any) -> None:
        self.phi_fn = phi_fn
        self.value: torch.Tensor | None = None

    def __call__(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        out = self.phi_fn(x, u)
        self.value = out
        return out


def _check_shapes(name: str, value: torch.Tensor, shape: tuple[int, ...]) -> None:
    if tuple(value.shape) != shape:
        raise ProblemError(f"{name} must return shape {shape}, got {tuple(value.shape)}")


def evaluate_points(
    h_fn: Any,
    F_fn: Any,
    phi_fn: Any,
    x: torch.Tensor,
    u: torch.Tensor,
    gamma: Any = 1.0,
    safe_fn: Callable[[torch.Tensor, torch.Tensor], Any] | None = None,
    need_phi: bool = False,
) -> PointBatch:
    """h, p, q (and φ, labels) at x (N, n), u (N, m) with ``icbf_pq_torch``.

    Raises ``ProblemError`` when a model returns the wrong shape.
    """
    n_pts, n = x.shape
    m = u.shape[1]
    rec = _RecordingPhi(phi_fn)
    h, p, q = icbf_pq_torch(h_fn, F_fn, rec, x, u, gamma)
    _check_shapes("h(x, u) -> p", p, (n_pts, m))
    _check_shapes("q", q, (n_pts,))
    phi = None
    if need_phi:
        phi = rec.value.detach() if rec.value is not None else None
        if phi is None:
            phi = phi_fn(x, u).detach()
        _check_shapes("phi(x, u)", phi, (n_pts, m))
    safe = None
    if safe_fn is not None:
        with torch.no_grad():
            s = safe_fn(x.detach(), u.detach())
        safe = torch.as_tensor(np.asarray(s) if not torch.is_tensor(s) else s)
        if safe.dtype != torch.bool or tuple(safe.shape) != (n_pts,):
            raise ProblemError(
                f"safe(x, u) must return a bool array of shape ({n_pts},), got "
                f"{safe.dtype} {tuple(safe.shape)}"
            )
    return PointBatch(x=x.detach(), u=u.detach(), h=h, p=p, q=q, phi=phi, safe=safe)


# --------------------------------------------------------------------------- checks


def finite_values(h: torch.Tensor, p: torch.Tensor, q: torch.Tensor) -> CheckOutcome:
    """h, p, q finite. Margin +inf where finite, −inf where not."""
    ok = torch.isfinite(h) & torch.isfinite(q) & torch.isfinite(p).all(-1)
    margin = torch.where(ok, torch.full_like(h, np.inf), torch.full_like(h, -np.inf))
    return CheckOutcome(torch.ones_like(ok), ~ok, margin)


def label_agreement(h: torch.Tensor, safe: torch.Tensor, finite: torch.Tensor) -> CheckOutcome:
    """``h > 0`` on safe, ``h ≤ 0`` on unsafe; margin h (safe) or −h (unsafe)."""
    margin = torch.where(safe, h, -h)
    violated = torch.where(safe, h <= 0, h > 0) & finite
    return CheckOutcome(finite.clone(), violated, margin)


def in_safe_set(
    h: torch.Tensor, safe: torch.Tensor | None, finite: torch.Tensor, condition_set: str
) -> torch.Tensor:
    """Membership of the set S where the ICBF checks apply (see ``CheckSettings``)."""
    in_h = (h >= 0) & finite
    if safe is None or condition_set == "h":
        return in_h
    if condition_set == "labels":
        return safe & finite
    return (in_h | safe) & finite


def icbf_condition(
    p: torch.Tensor, q: torch.Tensor, in_S: torch.Tensor, p_tol: float
) -> CheckOutcome:
    """``‖p‖ ≤ p_tol ⇒ q ≤ 0`` on S; margin −q where ‖p‖ ≤ p_tol, +inf elsewhere."""
    zero_p = p.norm(dim=-1) <= p_tol
    margin = torch.where(zero_p, -q, torch.full_like(q, np.inf))
    return CheckOutcome(in_S, in_S & zero_p & (q > 0), margin)


def bounded_icbf_condition(
    p: torch.Tensor, q: torch.Tensor, in_S: torch.Tensor, v_max: float
) -> CheckOutcome:
    """``q ≤ v_max ‖p‖`` on S; margin ``v_max‖p‖ − q``."""
    margin = v_max * p.norm(dim=-1) - q
    return CheckOutcome(in_S, in_S & (margin < 0), margin)


def v_bounds(
    u: torch.Tensor,
    phi: torch.Tensor | None,
    bounds: dict[str, np.ndarray],
    dt: float | None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The box ``lower ≤ v ≤ upper`` (N, m) of docs/design.md §2 (rate and next-input bounds)."""
    dtype = u.dtype
    lower = torch.as_tensor(bounds["v_lb"], dtype=dtype).expand_as(u).clone()
    upper = torch.as_tensor(bounds["v_ub"], dtype=dtype).expand_as(u).clone()
    u_lb = torch.as_tensor(bounds["u_lb"], dtype=dtype)
    u_ub = torch.as_tensor(bounds["u_ub"], dtype=dtype)
    if (
        dt is not None
        and phi is not None
        and bool(torch.isfinite(u_lb).any() or torch.isfinite(u_ub).any())
    ):
        lower = torch.maximum(lower, (u_lb - u) / dt - phi)
        upper = torch.minimum(upper, (u_ub - u) / dt - phi)
    return lower, upper


def qp_feasibility(
    p: torch.Tensor,
    q: torch.Tensor,
    in_S: torch.Tensor,
    lower: torch.Tensor,
    upper: torch.Tensor,
) -> CheckOutcome:
    """Exact feasibility of ``pᵀv ≥ q, lower ≤ v ≤ upper`` (see the module docstring)."""
    pl = torch.where(p == 0, torch.zeros_like(p), p * lower)
    pu = torch.where(p == 0, torch.zeros_like(p), p * upper)
    best = torch.maximum(pl, pu).sum(-1)
    empty = (lower > upper).any(-1)
    margin = torch.where(empty, torch.full_like(q, -np.inf), best - q)
    return CheckOutcome(in_S, in_S & (margin < 0), margin)


def admissible_input(p: torch.Tensor, q: torch.Tensor, in_S: torch.Tensor) -> CheckOutcome:
    """The paper's closed-form safe input exists and satisfies its row on S."""
    pf = torch.where(torch.isfinite(p), p, torch.zeros_like(p))
    qf = torch.where(torch.isfinite(q), q, torch.zeros_like(q))
    v, infeasible = closed_form(pf, qf, return_info=True)
    residual = (pf * v).sum(-1) - qf
    tol = 64.0 * torch.finfo(p.dtype).eps * (1.0 + qf.abs())
    bad_v = ~torch.isfinite(v).all(-1)
    margin = torch.where(
        infeasible | bad_v, -qf.abs().clamp(min=torch.finfo(p.dtype).tiny), residual
    )
    violated = in_S & (infeasible | bad_v | (residual < -tol))
    return CheckOutcome(in_S, violated, margin)


def run_checks(batch: PointBatch, settings: CheckSettings) -> dict[str, CheckOutcome]:
    """Every check at the points of ``batch`` (label_agreement only with labels)."""
    fin = finite_values(batch.h, batch.p, batch.q)
    finite = ~fin.violated
    h = torch.where(finite, batch.h, torch.zeros_like(batch.h))
    q = torch.where(finite, batch.q, torch.zeros_like(batch.q))
    p = torch.where(finite[:, None], batch.p, torch.zeros_like(batch.p))
    out: dict[str, CheckOutcome] = {"finite_values": fin}
    if batch.safe is not None:
        out["label_agreement"] = label_agreement(h, batch.safe, finite)
    in_S = in_safe_set(h, batch.safe, finite, settings.condition_set)
    out["icbf_condition"] = icbf_condition(p, q, in_S, settings.p_tol)
    out["bounded_icbf_condition"] = bounded_icbf_condition(p, q, in_S, settings.v_max)
    bounds = settings.bounds(p.shape[1])
    phi = batch.phi
    if phi is not None:
        phi = torch.where(torch.isfinite(phi), phi, torch.zeros_like(phi))
    lower, upper = v_bounds(batch.u, phi, bounds, settings.dt)
    out["qp_feasibility"] = qp_feasibility(p, q, in_S, lower, upper)
    out["admissible_input"] = admissible_input(p, q, in_S)
    return out


# ------------------------------------------------------------------------ accumulation


class CheckAccumulator:
    """Running count, rate, worst margin and worst points of one check over chunks.

    Parameters
    ----------
    name : str
    keep : int
        How many of the worst violating points to keep as counterexamples.
    """

    def __init__(self, name: str, keep: int = 256) -> None:
        self.name = name
        self.keep = int(keep)
        self.applicable = 0
        self.count = 0
        self.worst_margin = float("inf")
        self.worst_index: int | None = None
        self.worst_x: list[float] | None = None
        self.worst_u: list[float] | None = None
        # Counterexamples: global index, margin, x, u (numpy), at most `keep` rows.
        self._cex_index = np.zeros(0, dtype=np.int64)
        self._cex_margin = np.zeros(0)
        self._cex_x: np.ndarray | None = None
        self._cex_u: np.ndarray | None = None

    def update(self, start: int, outcome: CheckOutcome, x: torch.Tensor, u: torch.Tensor) -> None:
        """Add one chunk whose first point has global index ``start``."""
        applies = outcome.applies
        self.applicable += int(applies.sum())
        self.count += int(outcome.violated.sum())
        if not bool(applies.any()):
            return
        margin = torch.where(applies, outcome.margin, torch.full_like(outcome.margin, np.inf))
        i = int(torch.argmin(margin))
        mval = float(margin[i])
        if mval < self.worst_margin or (self.worst_index is None and np.isfinite(mval)):
            self.worst_margin = mval
            self.worst_index = start + i
            self.worst_x = x[i].double().tolist()
            self.worst_u = u[i].double().tolist()
        if self.keep > 0 and bool(outcome.violated.any()):
            idx = torch.nonzero(outcome.violated).reshape(-1)
            mv = outcome.margin[idx]
            if idx.numel() > self.keep:
                top = torch.topk(mv, self.keep, largest=False).indices
                idx, mv = idx[top], mv[top]
            xs = x[idx].double().numpy()
            us = u[idx].double().numpy()
            gi = idx.numpy().astype(np.int64) + start
            if self._cex_x is None:
                self._cex_x, self._cex_u = xs, us
                self._cex_index, self._cex_margin = gi, mv.double().numpy()
            else:
                self._cex_x = np.concatenate([self._cex_x, xs])
                self._cex_u = np.concatenate([self._cex_u, us])
                self._cex_index = np.concatenate([self._cex_index, gi])
                self._cex_margin = np.concatenate([self._cex_margin, mv.double().numpy()])
            if self._cex_index.size > self.keep:
                order = np.argsort(self._cex_margin, kind="stable")[: self.keep]
                self._cex_x, self._cex_u = self._cex_x[order], self._cex_u[order]
                self._cex_index, self._cex_margin = self._cex_index[order], self._cex_margin[order]

    @property
    def rate(self) -> float | None:
        """Violating fraction of the points the check applies to (None when it applies nowhere)."""
        return self.count / self.applicable if self.applicable else None

    def counterexamples(self) -> dict[str, np.ndarray]:
        """The worst violating points: index (K,), margin (K,), x (K, n), u (K, m), worst first."""
        order = np.argsort(self._cex_margin, kind="stable")
        if self._cex_x is None or self._cex_u is None:
            return {
                "index": np.zeros(0, dtype=np.int64),
                "margin": np.zeros(0),
                "x": np.zeros((0, 0)),
                "u": np.zeros((0, 0)),
            }
        return {
            "index": self._cex_index[order],
            "margin": self._cex_margin[order],
            "x": self._cex_x[order],
            "u": self._cex_u[order],
        }

    def worst(self) -> dict[str, Any]:
        """``{"margin", "index", "x", "u"}`` of the smallest margin (None fields if vacuous)."""
        finite = self.worst_index is not None
        return {
            "margin": self.worst_margin if finite else None,
            "index": self.worst_index,
            "x": self.worst_x,
            "u": self.worst_u,
        }
