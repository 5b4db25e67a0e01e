"""Back-substitution: linear bounds of a layer's output through the layers before it (CROWN).

Forward affine bounds (``verification.bounds.affine``) lose tightness with depth: each
Linear layer mixes lower and upper forms through ``W⁺`` and ``W⁻``, so their gap grows
by about ‖|W|‖ a layer. Back-substitution (Zhang et al., "Efficient Neural Network
Robustness Certification with General Activation Functions", 2018, CROWN) bounds the
output ``y = W_L a_{L−1} + b_L`` of a chain of Linear layers and elementwise activations
by carrying one linear function backwards::

    y ≥ Λ a_{k} + β                         (Λ = W_L, β = b_L to start)
    a_k = σ(y_k),  s⁻ y_k + t⁻ ≤ σ(y_k) ≤ s⁺ y_k + t⁺   on y_k's interval
      ⇒  y ≥ (Λ⁺ s⁻ + Λ⁻ s⁺) y_k + Λ⁺ t⁻ + Λ⁻ t⁺ + β
    y_k = W_k a_{k−1} + b_k  ⇒  Λ ← Λ W_k,  β ← β + Λ b_k

until it reaches a quantity that is not the output of such a layer (the network's
input features, say), whose own affine bounds in the base variables z finish the
bound: ``Λ⁺(alo·(z − c) + blo) + Λ⁻(ahi·(z − c) + bhi) + β``. The upper bound is the
same with the roles of s⁻, t⁻ and s⁺, t⁺ exchanged. Where the activations' relaxations
hold (the intervals of the y_k, bounded before), the result is a sound affine bound of
y in z; it is compared side by side with the forward bound and the tighter is kept.

Links: a Linear rule leaves ``LinearLink(W, b, x)`` on its result, an activation rule
``ActivationLink(s⁻, t⁻, s⁺, t⁺, x)``; ``back_substitute`` follows them.

When: a Linear rule leaves its back-substitution ``Pending`` on its result, and the
next rule that takes that result as an argument ``settle``s it first (as does reading
its interval outside a rule): every output, or only those the rule's ``settle_where``
names. A ReLU names the outputs whose interval reaches 0: a unit whose forward interval
is below 0 is exactly 0, with derivative, relaxation and affine bounds 0, whatever
tighter interval back-substitution would give it, so a ReLU network's bounds are those
of back-substituting every unit (up to the rounding terms), without the units that are
off on the box. (Settling only the units whose interval holds 0 would not do: the
active units' intervals carry the next layer's interval propagation.)

Rounding: Λ and β are float64 results of products and sums; at each step the error of
the step (``γ_k`` times the product of magnitudes, Higham §3.1) is bounded with
matrix–vector products of |Λ| against the magnitude of the quantity it multiplies, and
subtracted from (added to) the offset. Written by hand: auto_LiRPA implements CROWN
for whole modules but neither on the boxes' own base variables through arbitrary torch
code nor with outward rounding.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass, replace
from typing import Any

import torch

from solvers.exceptions import ProblemError

from . import intervals as iv
from .affine import Affine, _clean, concretize

__all__ = [
    "ActivationLink",
    "LinearLink",
    "MAX_DEPTH",
    "Pending",
    "back_substitute",
    "current_depth",
    "depth",
    "settle",
    "tighter",
]

MAX_DEPTH = 16
"""Links followed at most by default (Linear and activation layers together)."""

_DEPTH: ContextVar[int] = ContextVar("back_substitution_depth", default=MAX_DEPTH)


@contextmanager
def depth(links: int) -> Iterator[None]:
    """Within the block, back-substitute through at most ``links`` links (0: forward affine
    bounds only)."""
    links = int(links)
    if links < 0:
        raise ProblemError(f"back_substitution must be a nonnegative int, got {links}")
    token = _DEPTH.set(links)
    try:
        yield
    finally:
        _DEPTH.reset(token)


def current_depth() -> int:
    """The depth set by the innermost ``depth`` block (``MAX_DEPTH`` outside any)."""
    return _DEPTH.get()


@dataclass(frozen=True)
class LinearLink:
    """``y = x Wᵀ + b`` with W (o, k) exact, x (N, k) a bounded value (a ``Jet``)."""

    weight: torch.Tensor
    bias: torch.Tensor | None
    parent: Any


@dataclass(frozen=True)
class ActivationLink:
    """``s⁻ y + t⁻ ≤ σ(y) ≤ s⁺ y + t⁺`` for y in the parent's interval (all (N, k))."""

    slo: torch.Tensor
    tlo: torch.Tensor
    shi: torch.Tensor
    thi: torch.Tensor
    parent: Any


def _one_side(
    lam: torch.Tensor, beta: torch.Tensor, x: Any, lower: bool, depth: int
) -> Affine | None:
    """One side of the bound of ``Λ x + β`` per box (Λ (N, o, k), β (N, o): a Linear
    layer's rows, ``x`` its input): back-substituted through at most ``depth`` links,
    finished with the affine bounds of the quantity reached; None without them."""
    err = torch.zeros_like(beta)
    node = x
    for _ in range(depth):
        link = getattr(node, "link", None)
        if isinstance(link, ActivationLink):
            s_a, t_a, s_b, t_b = (
                (link.slo, link.tlo, link.shi, link.thi)
                if lower
                else (link.shi, link.thi, link.slo, link.tlo)
            )
            k = lam.shape[-1]
            sel = lam >= 0
            t = torch.where(sel, t_a[:, None, :], t_b[:, None, :])
            absl = lam.abs()
            y_mag = iv.magnitude(link.parent.lo, link.parent.hi)
            t_mag = torch.maximum(t_a.abs(), t_b.abs())
            # the offset's sum errs by γ_{k+2}|Λ||t|; the new Λ = Λ·s errs by u|Λ s| per
            # entry, acting on |y| ≤ y_mag (≤ |Λ| y_mag |s|max, with |s| ≤ 1 + u here
            # bounded by its own magnitude); the sum into β by u|β|
            s_mag = torch.maximum(s_a.abs(), s_b.abs())
            mags = torch.stack([t_mag, y_mag * s_mag], -1)  # (N, k, 2)
            e = torch.bmm(absl, mags)  # (N, o, 2)
            beta = beta + (lam * t).sum(-1)
            lam = lam * torch.where(sel, s_a[:, None, :], s_b[:, None, :])
            err = (
                err
                + iv.gamma_k(k + 2) * e[..., 0]
                + 2 * iv.UNIT_ROUNDOFF * (e[..., 1] + beta.abs())
            )
            node = link.parent
        elif isinstance(link, LinearLink):
            wk = link.weight
            inner = wk.shape[0] + 2
            x_mag = iv.magnitude(link.parent.lo, link.parent.hi)
            # |fl(ΛW) − ΛW| ≤ γ |Λ||W|, acting on |x| ≤ x_mag; |fl(Λb) − Λb| ≤ γ |Λ||b|
            vec = x_mag @ wk.abs().T  # (N, k)
            if link.bias is not None:
                vec = vec + link.bias.abs()
                beta = beta + lam @ link.bias
            err = err + iv.gamma_k(inner) * torch.bmm(lam.abs(), vec[..., None])[..., 0]
            err = err + 2 * iv.UNIT_ROUNDOFF * beta.abs()
            lam = lam @ wk
            node = link.parent
        else:
            break
    forms = getattr(node, "forms", None)
    rad = getattr(node, "rad", None)
    if node is x or forms is None or rad is None or forms.alo.dim() != 3:
        return None
    sel = lam >= 0
    a_first, b_first, a_second, b_second = (
        (forms.alo, forms.blo, forms.ahi, forms.bhi)
        if lower
        else (forms.ahi, forms.bhi, forms.alo, forms.blo)
    )
    pos, neg = torch.where(sel, lam, 0.0), torch.where(sel, 0.0, lam)
    slope = pos @ a_first + neg @ a_second  # (N, o, d)
    both = torch.stack([b_first, b_second], -1)  # (N, k, 2)
    offset = beta + (pos @ both[..., :1])[..., 0] + (neg @ both[..., 1:])[..., 0]
    k = lam.shape[-1]
    f_mag = torch.maximum(
        b_first.abs() + (a_first.abs() * rad[:, None, :]).sum(-1),
        b_second.abs() + (a_second.abs() * rad[:, None, :]).sum(-1),
    )
    err = err + 2 * iv.gamma_k(k + 2) * torch.bmm(lam.abs(), f_mag[..., None])[..., 0]
    err = err + 2 * iv.UNIT_ROUNDOFF * beta.abs() + iv.TINY
    if lower:
        return Affine(slope, offset - err, slope, offset - err)
    return Affine(slope, offset + err, slope, offset + err)


CHUNK = 1 << 18
"""Entries of Λ (boxes × outputs × inputs) handled at once: the boxes are taken in chunks
so the elementwise passes over Λ stay in cache (2 MiB of float64: a batch in one piece
is about twice as slow, one box at a time slower still, by Python's overhead)."""


class _Slice:
    """Some boxes (a slice or an index tensor) of a chain of bounded values (their
    intervals, forms and links), lazily."""

    def __init__(self, node: Any, sel: Any) -> None:
        self._node, self._sel = node, sel

    @property
    def lo(self) -> torch.Tensor:
        return self._node.lo[self._sel]

    @property
    def hi(self) -> torch.Tensor:
        return self._node.hi[self._sel]

    @property
    def rad(self) -> Any:
        r = getattr(self._node, "rad", None)
        return None if r is None else r[self._sel]

    @property
    def forms(self) -> Any:
        f = getattr(self._node, "forms", None)
        if f is None:
            return None
        k = self._sel
        return Affine(f.alo[k], f.blo[k], f.ahi[k], f.bhi[k])

    @property
    def link(self) -> Any:
        link = getattr(self._node, "link", None)
        k = self._sel
        if isinstance(link, ActivationLink):
            return ActivationLink(
                link.slo[k], link.tlo[k], link.shi[k], link.thi[k], _Slice(link.parent, k)
            )
        if isinstance(link, LinearLink):
            return LinearLink(link.weight, link.bias, _Slice(link.parent, k))
        return None


def _both_sides(lam: torch.Tensor, beta: torch.Tensor, view: Any, depth: int) -> Affine | None:
    lo = _one_side(lam, beta, view, lower=True, depth=depth)
    hi = _one_side(lam, beta, view, lower=False, depth=depth)
    if lo is None or hi is None:
        return None
    return Affine(lo.alo, lo.blo, hi.ahi, hi.bhi)


def back_substitute(
    weight: torch.Tensor,
    bias: torch.Tensor | None,
    x: Any,
    depth: int = MAX_DEPTH,
    rows: torch.Tensor | None = None,
) -> Affine | None:
    """Affine bounds in the base variables of ``x Wᵀ + b`` (N, o) by back-substitution
    through at most ``depth`` of x's links; None where x has none. With ``rows`` (N, o)
    bool, only those outputs are back-substituted; the others are vacuous (slope 0,
    offsets ∓∞)."""
    if getattr(x, "link", None) is None or depth < 1:
        return None
    n = x.lo.shape[0]
    o, k = weight.shape
    b = bias if bias is not None else torch.zeros(o, dtype=weight.dtype, device=weight.device)
    if rows is None:
        step = max(1, CHUNK // max(1, o * k))
        parts = []
        for i in range(0, n, step):
            view = _Slice(x, slice(i, i + step))
            m = len(view.lo)
            part = _both_sides(weight.expand(m, o, k), b.expand(m, o).clone(), view, depth)
            if part is None:
                return None
            parts.append(part)
        if len(parts) == 1:
            return parts[0]
        return Affine(
            *(torch.cat([getattr(p, f) for p in parts]) for f in ("alo", "blo", "ahi", "bhi"))
        )
    # the selected outputs of each box first, padded with its first one: (B, width)
    boxes = torch.nonzero(rows.any(1))[:, 0]
    d = x.rad.shape[-1]
    inf = torch.full((n, o), torch.inf, dtype=weight.dtype, device=weight.device)
    zero = torch.zeros(n, o, d, dtype=weight.dtype, device=weight.device)
    out = Affine(zero, -inf, zero.clone(), inf.clone())
    if not len(boxes):
        return out
    chosen = rows[boxes]
    count = chosen.sum(1)
    width = int(count.max())
    order = torch.argsort((~chosen).to(torch.int8), dim=1, stable=True)[:, :width]
    valid = torch.arange(width, device=rows.device)[None, :] < count[:, None]
    idx = torch.where(valid, order, order[:, :1])
    step = max(1, CHUNK // max(1, width * k))
    for i in range(0, len(boxes), step):
        sel, at = boxes[i : i + step], idx[i : i + step]
        part = _both_sides(weight[at], b[at], _Slice(x, sel), depth)
        if part is None:
            return None
        for field in ("alo", "blo", "ahi", "bhi"):
            getattr(out, field)[sel[:, None], at] = getattr(part, field)
    return out


@dataclass(frozen=True)
class Pending:
    """The back-substitution of a Linear layer's result ``x Wᵀ + b``, not yet done:
    ``done`` (N, o) marks the outputs already settled (None: none)."""

    weight: torch.Tensor
    bias: torch.Tensor | None
    x: Any
    depth: int
    done: torch.Tensor | None = None


def settle(y: Any, rows: torch.Tensor | None = None) -> None:
    """Back-substitute y's pending outputs (all, or those of ``rows`` (N, o) bool) and
    tighten its forms and interval with the result, in place (see the module doc)."""
    p = getattr(y, "pending", None)
    if p is None:
        return
    need = torch.ones_like(y.lo, dtype=torch.bool) if rows is None else rows.clone()
    if p.done is not None:
        need &= ~p.done
    if bool(need.any()):
        subset = None if rows is None and p.done is None else need
        crown = back_substitute(p.weight, p.bias, p.x, p.depth, subset)
        if crown is not None:
            forms = tighter(y.forms, _clean(crown), y.rad)
            flo, fhi = concretize(forms, y.rad)
            y.forms = forms
            y.lo, y.hi = torch.maximum(y.lo, flo), torch.minimum(y.hi, fhi)
    done = need if p.done is None else (p.done | need)
    y.pending = None if rows is None or bool(done.all()) else replace(p, done=done)


def tighter(a: Affine, b: Affine, rad: torch.Tensor) -> Affine:
    """Per entry and side, the pair whose concretization is tighter (both are sound)."""
    alo_c, ahi_c = concretize(a, rad)
    blo_c, bhi_c = concretize(b, rad)
    use_b_lo = blo_c > alo_c
    use_b_hi = bhi_c < ahi_c
    return Affine(
        torch.where(use_b_lo[..., None], b.alo, a.alo),
        torch.where(use_b_lo, b.blo, a.blo),
        torch.where(use_b_hi[..., None], b.ahi, a.ahi),
        torch.where(use_b_hi, b.bhi, a.bhi),
    )
