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
from dataclasses import dataclass
from typing import Any

import torch

from solvers.exceptions import ProblemError

from . import intervals as iv
from .affine import Affine, concretize

__all__ = [
    "ActivationLink",
    "LinearLink",
    "MAX_DEPTH",
    "back_substitute",
    "current_depth",
    "depth",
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
    w: torch.Tensor, bias: torch.Tensor | None, x: Any, lower: bool, depth: int
) -> Affine | None:
    """One side of the bound of ``x Wᵀ + b``: back-substituted through at most ``depth``
    links, finished with the affine bounds of the quantity reached; None without them."""
    n = x.lo.shape[0]
    lam = w.expand(n, *w.shape)  # (N, o, k)
    if bias is not None:
        beta = bias.expand(n, -1).clone()
    else:
        beta = torch.zeros(n, w.shape[0], dtype=w.dtype, device=w.device)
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
    """Boxes i:j of a chain of bounded values (their intervals, forms and links), lazily."""

    def __init__(self, node: Any, i: int, j: int) -> None:
        self._node, self._i, self._j = node, i, j

    @property
    def lo(self) -> torch.Tensor:
        return self._node.lo[self._i : self._j]

    @property
    def hi(self) -> torch.Tensor:
        return self._node.hi[self._i : self._j]

    @property
    def rad(self) -> Any:
        r = getattr(self._node, "rad", None)
        return None if r is None else r[self._i : self._j]

    @property
    def forms(self) -> Any:
        f = getattr(self._node, "forms", None)
        if f is None:
            return None
        i, j = self._i, self._j
        return Affine(f.alo[i:j], f.blo[i:j], f.ahi[i:j], f.bhi[i:j])

    @property
    def link(self) -> Any:
        link = getattr(self._node, "link", None)
        i, j = self._i, self._j
        if isinstance(link, ActivationLink):
            return ActivationLink(
                link.slo[i:j],
                link.tlo[i:j],
                link.shi[i:j],
                link.thi[i:j],
                _Slice(link.parent, i, j),
            )
        if isinstance(link, LinearLink):
            return LinearLink(link.weight, link.bias, _Slice(link.parent, i, j))
        return None


def back_substitute(
    weight: torch.Tensor, bias: torch.Tensor | None, x: Any, depth: int = MAX_DEPTH
) -> Affine | None:
    """Affine bounds in the base variables of ``x Wᵀ + b`` (N, o) by back-substitution
    through at most ``depth`` of x's links; None where x has none."""
    if getattr(x, "link", None) is None or depth < 1:
        return None
    n = x.lo.shape[0]
    step = max(1, CHUNK // max(1, weight.shape[0] * weight.shape[1]))
    parts = []
    for i in range(0, n, step):
        view = _Slice(x, i, i + step)
        lo = _one_side(weight, bias, view, lower=True, depth=depth)
        hi = _one_side(weight, bias, view, lower=False, depth=depth)
        if lo is None or hi is None:
            return None
        parts.append(Affine(lo.alo, lo.blo, hi.ahi, hi.bhi))
    if len(parts) == 1:
        return parts[0]
    return Affine(
        *(torch.cat([getattr(p, f) for p in parts]) for f in ("alo", "blo", "ahi", "bhi"))
    )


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
