"""Sound bounds of the ICBF quantities over boxes of X × U (docs/design.md §7.2).

For each box ``B = [lo, hi] ⊂ R^{n+m}`` (a cell of X × U) ``bound_icbf`` returns
enclosures, valid at every point of B, of::

    h(x, u),   a = ∂h/∂x (n),   p = ∂h/∂u (m),   F(x, u) (n),   φ(x, u) (m),   γ(h),
    q = −(a·F + p·φ + γ(h)),    and with model error ε:   q_ε = q + ε ‖a‖₂

(q_ε is the worst case of ``−a·(F + δ) − …`` over ‖δ‖₂ ≤ ε), and an upper bound of q_ε
over the points of B where h ≥ 0 (``CellBounds.q_safe_hi``). Values come from
interval propagation (``Jet``), where every operation's result is also tightened
by the mean-value form ``y(B) ⊂ [y(c)] + [J](B)·(B − c)``, c the box centre, with
``[y(c)]`` enclosed alongside, and by affine bounds in (x, u) carried forward and
back-substituted through the layers of the networks (``verification.bounds.affine``,
``verification.bounds.backsub``). So the bounds hold for the real-valued functions the
torch code defines (weights taken exactly, float64 interval arithmetic rounded
outward), not for one rounding of them. ``CellBounds`` also carries ``min ‖p‖₂``
and ``max ‖a‖₂`` over the enclosures.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from solvers.exceptions import ProblemError

from . import intervals as iv
from .backsub import MAX_DEPTH, depth
from .jet import Jet, UnsupportedOperation
from .rules import register_rules

__all__ = ["CellBounds", "bound_icbf", "float64_copies", "float64_copy", "idot"]

Pair = tuple[torch.Tensor, torch.Tensor]


@dataclass(frozen=True)
class CellBounds:
    """Enclosures over N boxes; each field is ``(lo, hi)`` with the shape given.

    Attributes
    ----------
    h : (N,)
    dh_dx : (N, n)
    p : (N, m)
        ∂h/∂u.
    F : (N, n)
        (−∞, ∞) on the cells where h is constant (a zero Jacobian enclosure), whose q
        needs neither F nor φ, and on those ``dynamics_on`` leaves out.
    phi : (N, m)
        As F. A φ that holds this F as its ``dynamics`` and offers ``with_flow(x, u, f)``
        (φ given f = F(x, u): ``learning.phi.LearnedPhi``) is bounded from F's enclosure.
    gamma_h : (N,)
    q : (N,)
        Including the model-error term ε‖∂h/∂x‖ in its upper end.
    q_safe_hi : (N,)
        An upper bound of q_ε over the box's points where h ≥ 0 (−∞ where h < 0 on all
        of it): there γ(h) ≥ γ(max(h_lo, 0)), so on a box that straddles ∂S the part
        outside S, where γ(h) < 0 raises q, does not count.
    p_norm_min : tensor (N,)
        A lower bound of ‖p‖₂ over the box.
    dh_dx_norm_max : tensor (N,)
        An upper bound of ‖∂h/∂x‖₂ over the box.
    """

    h: Pair
    dh_dx: Pair
    p: Pair
    F: Pair
    phi: Pair
    gamma_h: Pair
    q: Pair
    p_norm_min: torch.Tensor
    dh_dx_norm_max: torch.Tensor
    q_safe_hi: torch.Tensor


def float64_copy(fn: Any) -> Any:
    """A float64 deep copy of a torch module (a plain function is returned as it is: its
    constants are converted when the bound rules meet them)."""
    if isinstance(fn, torch.nn.Module):
        return copy.deepcopy(fn).double().eval()
    return fn


def float64_copies(fns: tuple[Any, ...]) -> tuple[Any, ...]:
    """``float64_copy`` of each of ``fns``, copied together: a module they share (the F
    that a learned φ holds as its ``dynamics``, say) stays one module in the copies."""
    copies = copy.deepcopy(tuple(fns))
    return tuple(f.double().eval() if isinstance(f, torch.nn.Module) else f for f in copies)


def idot(alo: torch.Tensor, ahi: torch.Tensor, blo: torch.Tensor, bhi: torch.Tensor) -> Pair:
    """Σ_i [a_i]·[b_i] over the last axis, widened for the rounding of the sum."""
    plo, phi = iv.imul(alo, ahi, blo, bhi)
    k = plo.shape[-1]
    mag = torch.maximum(plo.abs(), phi.abs()).sum(-1)
    return iv.widen_by(plo.sum(-1), phi.sum(-1), 2 * iv.gamma_k(k + 2) * mag)


def _scalar(y: Any, n_boxes: int, name: str) -> Jet:
    if not isinstance(y, Jet):
        raise UnsupportedOperation(
            f"{name} did not return a bounded value (it returned {type(y).__name__}): it must "
            "compute its output from its inputs with torch operations"
        )
    y.settle()
    if y.lo.dim() == 2 and y.lo.shape[1] == 1:
        y = y[:, 0]
    if tuple(y.lo.shape) != (n_boxes,):
        raise ProblemError(f"{name} must return shape (N,), got {tuple(y.lo.shape)}")
    return y


def _rows(y: Any, n_boxes: int, width: int, name: str) -> Jet:
    if not isinstance(y, Jet):
        raise UnsupportedOperation(f"{name} did not return a bounded value")
    y.settle()
    if tuple(y.lo.shape) != (n_boxes, width):
        raise ProblemError(f"{name} must return shape (N, {width}), got {tuple(y.lo.shape)}")
    return y


def _gamma_bounds(gamma: Any, h: Pair) -> Pair:
    """γ([h]) for a class-K γ: a float γ₀ (γ₀·h) or an increasing callable on tensors."""
    if callable(gamma):
        with torch.no_grad():
            lo = torch.as_tensor(gamma(h[0]), dtype=torch.float64)
            hi = torch.as_tensor(gamma(h[1]), dtype=torch.float64)
        return iv.widen(lo, hi)
    g = float(gamma)
    if not g >= 0:
        raise ProblemError(f"gamma must be a nonnegative float or a class-K callable, got {gamma}")
    return iv.widen(g * h[0], g * h[1])


def _dynamics_bounds(
    F: Callable[[Any, Any], Any],
    phi: Callable[[Any, Any], Any],
    lo: torch.Tensor,
    hi: torch.Tensor,
    rows: torch.Tensor,
    n: int,
) -> tuple[Pair, Pair]:
    """Enclosures of F (N, n) and φ (N, m) over the boxes ``rows`` of [lo, hi] (N, d);
    (−∞, ∞) on the other boxes."""
    n_boxes, d = lo.shape
    m = d - n
    F_lo = torch.full((n_boxes, n), -math.inf, dtype=torch.float64, device=lo.device)
    phi_lo = torch.full((n_boxes, m), -math.inf, dtype=torch.float64, device=lo.device)
    F_hi, phi_hi = -F_lo, -phi_lo
    if len(rows):
        sub_lo, sub_hi = lo[rows], hi[rows]
        x = Jet.variables(sub_lo[:, :n], sub_hi[:, :n], 0, d)
        u = Jet.variables(sub_lo[:, n:], sub_hi[:, n:], n, d)
        Jet.with_radius([x, u], d)
        Fj = _rows(F(x, u), len(rows), n, "F(x, u)")
        with_flow = getattr(phi, "with_flow", None)
        if getattr(phi, "dynamics", None) is F and callable(with_flow):
            # φ(x, u) = φ̃(x, u, F(x, u)) with this very F: reuse its enclosure instead
            # of bounding F a second time inside φ
            phij = _rows(with_flow(x, u, Fj), len(rows), m, "phi(x, u)")
        else:
            phij = _rows(phi(x, u), len(rows), m, "phi(x, u)")
        F_lo[rows], F_hi[rows] = Fj.lo, Fj.hi
        phi_lo[rows], phi_hi[rows] = phij.lo, phij.hi
    return (F_lo, F_hi), (phi_lo, phi_hi)


def bound_icbf(
    h: Callable[[Any, Any], Any],
    F: Callable[[Any, Any], Any],
    phi: Callable[[Any, Any], Any],
    boxes: torch.Tensor,
    n: int,
    gamma: Any = 1.0,
    model_error: float = 0.0,
    back_substitution: int = MAX_DEPTH,
    dynamics_on: Callable[[Pair], torch.Tensor] | None = None,
) -> CellBounds:
    """Enclosures of h, ∂h/∂x, p, F, φ, γ(h), q over the boxes.

    Parameters
    ----------
    h, F, phi : torch callables on batches
        ``h(x (N,n), u (N,m)) -> (N,)`` (h ≥ 0 safe), ``F -> (N, n)`` (state units / s),
        ``phi -> (N, m)`` (input units / s); float64 copies (``float64_copy``).
    boxes : float64 tensor (N, 2, n + m)
        ``boxes[:, 0]`` the lower and ``boxes[:, 1]`` the upper corners.
    n : int
        State dimension; the rest of each box is u.
    gamma : float or callable
        The class-K function γ.
    model_error : float
        ε ≥ 0 (state units / s): the certificate covers every dynamics within ε of F.
    back_substitution : int
        Links (layers) each Linear layer's output is back-substituted through
        (``verification.bounds.backsub``); 0 keeps the forward affine bounds only.
    dynamics_on : callable, optional
        Given h's enclosure ``(lo, hi)`` (N,), a boolean mask (N,) of the boxes F and φ
        are worth bounding on; on the others (where h is not constant) F, φ and q are
        (−∞, ∞). None: every box.
    """
    register_rules()
    boxes = boxes.to(torch.float64)
    n_boxes, _, d = boxes.shape
    lo, hi = boxes[:, 0], boxes[:, 1]
    x = Jet.variables(lo[:, :n], hi[:, :n], 0, d)
    u = Jet.variables(lo[:, n:], hi[:, n:], n, d)
    Jet.with_radius([x, u], d)
    # Every operation's result is already intersected with its mean-value form at the
    # box centres (verification.bounds.jet.apply_rule), the outputs' included.
    with torch.no_grad(), depth(back_substitution), iv.flush_subnormals():
        hj = _scalar(h(x, u), n_boxes, "h(x, u)")
        if hj.jlo is None or hj.jhi is None:
            raise UnsupportedOperation("h(x, u): its Jacobian was not propagated")
        # Where h is constant on a cell (a zero Jacobian enclosure, as where a capped
        # barrier sits at its cap), a·F + p·φ = 0 exactly and q = −γ(h) needs neither F
        # nor φ: they are bounded on the other cells only.
        flat = ((hj.jlo == 0) & (hj.jhi == 0)).all(-1)
        wanted = ~flat
        if dynamics_on is not None:
            wanted = wanted & torch.as_tensor(dynamics_on((hj.lo, hj.hi)), dtype=torch.bool)
        rest = torch.nonzero(wanted)[:, 0]
        F_b, phi_b = _dynamics_bounds(F, phi, lo, hi, rest, n)
    h_b = (hj.lo, hj.hi)
    a = (hj.jlo[:, :n], hj.jhi[:, :n])
    p = (hj.jlo[:, n:], hj.jhi[:, n:])
    g = _gamma_bounds(gamma, h_b)
    # a·F + p·φ: 0 where h is constant, unbounded where F and φ were not bounded
    lie_lo = torch.where(flat, 0.0, -math.inf).to(torch.float64)
    lie_hi = -lie_lo
    if len(rest):
        aF = idot(a[0][rest], a[1][rest], F_b[0][rest], F_b[1][rest])
        pphi = idot(p[0][rest], p[1][rest], phi_b[0][rest], phi_b[1][rest])
        lie_lo[rest], lie_hi[rest] = aF[0] + pphi[0], aF[1] + pphi[1]
    s_lo, s_hi = iv.widen(lie_lo + g[0], lie_hi + g[1])
    q_lo, q_hi = -s_hi, -s_lo
    # on the box's points in S: h ∈ [max(h_lo, 0), h_hi], so γ(h) ≥ γ(max(h_lo, 0))
    g_safe = _gamma_bounds(gamma, (h_b[0].clamp(min=0.0), h_b[1].clamp(min=0.0)))
    q_safe_hi = -iv.widen(lie_lo + g_safe[0], lie_hi + g_safe[1])[0]
    a_norm = torch.sqrt((iv.magnitude(*a) ** 2).sum(-1)) * (1 + 8 * iv.UNIT_ROUNDOFF)
    p_norm = torch.sqrt((iv.mignitude(*p) ** 2).sum(-1)) * (1 - 8 * iv.UNIT_ROUNDOFF)
    if model_error:
        q_hi = q_hi + float(model_error) * a_norm
        q_lo, q_hi = iv.widen(q_lo, q_hi)
        q_safe_hi = iv.widen(q_safe_hi, q_safe_hi + float(model_error) * a_norm)[1]
    q_safe_hi = torch.where(h_b[1] < 0, -math.inf, torch.minimum(q_safe_hi, q_hi))
    return CellBounds(
        h=h_b,
        dh_dx=a,
        p=p,
        F=F_b,
        phi=phi_b,
        gamma_h=g,
        q=(q_lo, q_hi),
        p_norm_min=p_norm,
        dh_dx_norm_max=a_norm,
        q_safe_hi=q_safe_hi,
    )
