"""Affine enclosures: forward linear bound propagation alongside the intervals of ``Jet``.

Over N boxes B_k with centres c (N, d) and radii r (N, d), a bounded quantity y (shape
(N, ...)) carries, besides its interval and its Jacobian enclosure, two affine functions
of the base variables z::

    alo·(z − c) + blo  ≤  y(z)  ≤  ahi·(z − c) + bhi        for every z ∈ B_k

(slopes ``alo, ahi`` of shape y.shape + (d,), offsets ``blo, bhi`` of y's shape). An
interval forgets how y depends on z, so ``y − y`` or a layer that cancels its inputs
is bounded by the sum of their widths; the affine pair keeps that dependence through
every affine operation and loses it only where a nonlinearity is relaxed. Its
concretization ``[blo − |alo|·r, bhi + |ahi|·r]`` then tightens y's interval, and a
ReLU whose input interval is tighter is more often decided (0 or 1), which tightens
the Jacobian as well. This is the forward mode of linear relaxation (DeepPoly, Singh et
al. 2019; CROWN's forward mode, Xu et al. 2020); with d ≤ 20 base variables it costs
about what the Jacobian enclosure costs.

Rules (``FORM_RULES`` maps a ``verification.bounds.rules`` function to its rule here):

* variables ``z_j``: slope ``e_j``, offset ``c_j`` (exact);
* affine operations (Linear, +, −, scaling by a constant, indexing, cat, stack,
  (un)squeeze): composed exactly, e.g. Linear ``y = W x + b``: lower slope
  ``W⁺ alo + W⁻ ahi``, lower offset ``W⁺ blo + W⁻ bhi + b``;
* ReLU on an input interval [l, u] with l < 0 < u: upper ``λ (y − l)``, λ = u/(u − l)
  (the chord of the triangle relaxation), lower ``α y`` with α = 1 where u ≥ −l, else 0;
  decided units exactly (y or 0);
* a nondecreasing σ (tanh, sigmoid, softplus) on [l, u]: the chord's slope
  s = (σ(u) − σ(l))/(u − l) with ``t⁻ ≤ σ(y) − s y ≤ t⁺``, the extremes of σ − s y
  found at the ends and where σ′ = s (``chord_relaxation``); the lower side takes y's
  lower form and the upper side its upper form (s ≥ 0);
* every other operation (and any argument without forms): the mean-value form of its
  result, ``y(z) ∈ y(c) + [J](z − c) ⊂ y(c) + J̄ (z − c) ± Σ_j J̃_j r_j``, J̄, J̃ the midpoint
  and radius of the Jacobian enclosure (Clarke's mean-value theorem for the Lipschitz
  functions the rules cover; a rule's ``jump`` widens it by its discontinuity).

Rounding: each composition computes its slopes and offsets in float64 and adds to the
offsets a bound of that rounding (``γ_k`` times the magnitudes, Higham §3.1), so the
affine functions stored bound the exact ones; concretization rounds outward. Non-finite
slopes or offsets make the pair vacuous (slope 0, offsets ∓∞) instead of NaN. Written
by hand for the reason of ``verification.bounds.intervals``: no maintained library
propagates outward-rounded linear bounds through arbitrary torch code in float64.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from . import intervals as iv

__all__ = [
    "Affine",
    "FORM_RULES",
    "Monotone",
    "chord_relaxation",
    "concretize",
    "from_mean_value",
    "monotone_forms",
    "register",
    "variables",
]

F64 = torch.float64


@dataclass(frozen=True)
class Affine:
    """``alo·(z − c) + blo ≤ y(z) ≤ ahi·(z − c) + bhi`` on each box (shapes in the module doc)."""

    alo: torch.Tensor
    blo: torch.Tensor
    ahi: torch.Tensor
    bhi: torch.Tensor


FORM_RULES: dict[Callable[..., Any], Callable[..., Affine | None]] = {}
"""rule of ``verification.bounds.rules`` -> ``form_rule(out, *args, **kwargs)``: the affine
pair of the rule's result ``out`` (a ``Jet`` with its interval already computed) from its
arguments' pairs, or None where it has none (the mean-value form is used then)."""


def _spread(a: torch.Tensor, rad: torch.Tensor) -> torch.Tensor:
    """Σ_j |a_j| r_j over the last axis, rounded up."""
    r = rad.reshape(rad.shape[:1] + (1,) * (a.dim() - 2) + rad.shape[1:])
    s = (a.abs() * r).sum(-1)
    return s * (1 + 2 * iv.gamma_k(int(rad.shape[-1]) + 2)) + iv.TINY


def _clean(f: Affine) -> Affine:
    """Vacuous (slope 0, offsets ∓∞) wherever a slope or offset is not finite."""
    bad_lo = ~torch.isfinite(f.blo) | ~torch.isfinite(f.alo).all(-1)
    bad_hi = ~torch.isfinite(f.bhi) | ~torch.isfinite(f.ahi).all(-1)
    if not bool(bad_lo.any() or bad_hi.any()):
        return f
    inf = torch.inf
    return Affine(
        torch.where(bad_lo[..., None], torch.zeros_like(f.alo), f.alo),
        torch.where(bad_lo, torch.full_like(f.blo, -inf), f.blo),
        torch.where(bad_hi[..., None], torch.zeros_like(f.ahi), f.ahi),
        torch.where(bad_hi, torch.full_like(f.bhi, inf), f.bhi),
    )


def _with_slack(alo: Any, blo: Any, ahi: Any, bhi: Any, slack: torch.Tensor) -> Affine:
    return _clean(Affine(alo, blo - slack, ahi, bhi + slack))


def concretize(f: Affine, rad: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The interval the pair implies on the boxes: ``[blo − |alo|·r, bhi + |ahi|·r]``."""
    lo = f.blo - _spread(f.alo, rad)
    hi = f.bhi + _spread(f.ahi, rad)
    lo, hi = iv.widen(lo, hi)
    return lo, hi


def variables(centre: torch.Tensor, offset: int, d: int) -> Affine:
    """``z[offset:offset+k]`` over boxes with these centres (N, k): slope rows of the identity."""
    n, k = centre.shape
    eye = torch.zeros(k, d, dtype=F64, device=centre.device)
    eye[torch.arange(k), offset + torch.arange(k)] = 1.0
    a = eye.expand(n, k, d)
    return Affine(a, centre, a, centre)


def from_mean_value(
    jlo: torch.Tensor,
    jhi: torch.Tensor,
    clo: torch.Tensor,
    chi: torch.Tensor,
    rad: torch.Tensor,
    extra: float = 0.0,
) -> Affine:
    """``y(c) + J̄ (z − c) ± (Σ J̃ r + extra)`` from a Jacobian enclosure [jlo, jhi] over the
    boxes and an enclosure [clo, chi] of y at their centres."""
    jm = (jlo + jhi) / 2
    jr = torch.maximum(jhi - jm, jm - jlo)
    slack = _spread(jr, rad) + 2 * iv.gamma_k(4) * (clo.abs() + chi.abs()) + extra
    return _with_slack(jm, clo, jm, chi, slack)


# -- affine operations -----------------------------------------------------------------
def _forms_of(a: Any) -> Affine | None:
    return getattr(a, "forms", None)


def _const(a: Any, like: torch.Tensor) -> torch.Tensor:
    return iv.constant(a, like.device)


def _expand(f: Affine, shape: torch.Size) -> Affine:
    d = f.alo.shape[-1]
    return Affine(
        f.alo.expand(tuple(shape) + (d,)),
        f.blo.expand(shape),
        f.ahi.expand(tuple(shape) + (d,)),
        f.bhi.expand(shape),
    )


def _add(out: Any, a: Any, b: Any, alpha: Any = 1, sign: float = 1.0) -> Affine | None:
    if alpha != 1:
        return None
    fa, fb = _forms_of(a), _forms_of(b)
    if (fa is None and hasattr(a, "lo")) or (fb is None and hasattr(b, "lo")):
        return None  # a bounded argument without forms
    if fa is None and fb is None:
        return None
    rad = out.rad
    if fa is not None and fb is not None:
        if sign > 0:
            lo_a, lo_b, hi_a, hi_b = (
                fa.alo + fb.alo,
                fa.blo + fb.blo,
                fa.ahi + fb.ahi,
                fa.bhi + fb.bhi,
            )
        else:
            lo_a, lo_b = fa.alo - fb.ahi, fa.blo - fb.bhi
            hi_a, hi_b = fa.ahi - fb.alo, fa.bhi - fb.blo
        mags = lo_b.abs() + hi_b.abs() + _spread(lo_a, rad) + _spread(hi_a, rad)
        f = _with_slack(lo_a, lo_b, hi_a, hi_b, 2 * iv.UNIT_ROUNDOFF * mags + iv.TINY)
        return _expand(f, out.lo.shape)
    if fa is not None:  # a bounded value ± a constant
        c = sign * _const(b, fa.blo)
        f = Affine(fa.alo, fa.blo + c, fa.ahi, fa.bhi + c)
    else:  # a constant ± a bounded value
        assert fb is not None
        c = _const(a, fb.blo)
        if sign > 0:
            f = Affine(fb.alo, fb.blo + c, fb.ahi, fb.bhi + c)
        else:
            f = Affine(-fb.ahi, c - fb.bhi, -fb.alo, c - fb.blo)
    slack = 2 * iv.UNIT_ROUNDOFF * (f.blo.abs() + f.bhi.abs()) + iv.TINY
    return _expand(_with_slack(f.alo, f.blo, f.ahi, f.bhi, slack), out.lo.shape)


def _scale(f: Affine, c: torch.Tensor, out: Any, rel: float = 0.0) -> Affine:
    """c·y for a constant c (broadcastable to y), sides swapped where c < 0; ``rel`` bounds
    the relative error of c itself (its product with |y| is charged to the offsets)."""
    cc = c[..., None] if c.dim() else c
    pos = c >= 0
    pos_j = pos[..., None] if c.dim() else pos
    alo = torch.where(pos_j, f.alo * cc, f.ahi * cc)
    ahi = torch.where(pos_j, f.ahi * cc, f.alo * cc)
    blo = torch.where(pos, f.blo * c, f.bhi * c)
    bhi = torch.where(pos, f.bhi * c, f.blo * c)
    # each product errs by u of itself; the slopes' errors act through |z − c| ≤ r
    rad = out.rad
    mag = blo.abs() + bhi.abs() + _spread(alo, rad) + _spread(ahi, rad)
    slack = 2 * iv.UNIT_ROUNDOFF * mag + iv.TINY
    if rel:
        slack = slack + rel * torch.maximum(out.lo.abs(), out.hi.abs())
    return _expand(_with_slack(alo, blo, ahi, bhi, slack), out.lo.shape)


def _mul(out: Any, a: Any, b: Any) -> Affine | None:
    if a is b:
        return None
    if _forms_of(a) is None:
        a, b = b, a
    fa = _forms_of(a)
    if fa is None or _forms_of(b) is not None or hasattr(b, "lo"):
        return None  # a product of two bounded values is not affine
    return _scale(fa, _const(b, fa.blo), out)


def _div(out: Any, a: Any, b: Any, rounding_mode: Any = None) -> Affine | None:
    fa = _forms_of(a)
    if fa is None or hasattr(b, "lo") or rounding_mode is not None:
        return None
    c = _const(b, fa.blo)
    if bool((c == 0).any()):
        return None
    # 1/c is rounded: y/c = y·fl(1/c)(1 + δ), |δ| ≤ u, so 2u·max|y/c| goes to the offsets
    return _scale(fa, 1.0 / c, out, rel=2 * iv.UNIT_ROUNDOFF)


def _linear(out: Any, x: Any, weight: Any, bias: Any = None) -> Affine | None:
    fx = _forms_of(x)
    if fx is None or fx.alo.dim() != 3:
        return None
    w = _const(weight, fx.blo)
    wp, wm = w.clamp(min=0), w.clamp(max=0)
    k = w.shape[-1]
    alo = torch.matmul(wp, fx.alo) + torch.matmul(wm, fx.ahi)
    ahi = torch.matmul(wp, fx.ahi) + torch.matmul(wm, fx.alo)
    blo = fx.blo @ wp.T + fx.bhi @ wm.T
    bhi = fx.bhi @ wp.T + fx.blo @ wm.T
    aw = w.abs()
    rad = getattr(x, "rad", None)
    if rad is None:
        return None
    # rounding of the slopes (|Δa| ≤ γ_k |W| max|a|) acts through |z − c| ≤ r
    slope_mag = torch.maximum(_spread(fx.alo, rad), _spread(fx.ahi, rad))  # (N, k)
    off_mag = torch.maximum(fx.blo.abs(), fx.bhi.abs())
    mag = (slope_mag + off_mag) @ aw.T
    if bias is not None:
        bb = _const(bias, fx.blo)
        blo, bhi = blo + bb, bhi + bb
        mag = mag + bb.abs()
    slack = 2 * iv.gamma_k(k + 2) * mag + iv.TINY
    forward = _with_slack(alo, blo, ahi, bhi, slack)
    from . import backsub  # (backsub builds on this module)

    bias_t = _const(bias, fx.blo) if bias is not None else None
    out.link = backsub.LinearLink(w, bias_t, x)
    links = backsub.current_depth()
    if getattr(x, "link", None) is not None and links >= 1:
        # back-substituted when the result is next used (backsub.settle)
        out.pending = backsub.Pending(w, bias_t, x, links)
    return forward


def _matmul(out: Any, a: Any, b: Any) -> Affine | None:
    if _forms_of(a) is None or hasattr(b, "lo"):
        return None
    w = _const(b, a.lo)
    if w.dim() != 2:
        return None
    return _linear(out, a, w.T)


# -- elementwise nonlinearities ---------------------------------------------------------
def _relu(out: Any, x: Any, inplace: bool = False) -> Affine | None:
    fx = _forms_of(x)
    rad = getattr(x, "rad", None)
    if fx is None or rad is None:
        return None
    lo, hi = x.lo, x.hi
    on, off = lo >= 0, hi <= 0
    mid = ~on & ~off
    width = (hi - lo).clamp(min=iv.TINY)
    # λ rounded up: λ(y − l) ≥ relu(y) on [l, u] for any λ ≥ u/(u − l)
    lam = torch.where(mid, hi / width * (1 + 4 * iv.UNIT_ROUNDOFF), on.to(F64))
    alpha = torch.where(mid, (hi >= -lo).to(F64), on.to(F64))
    ahi = fx.ahi * lam[..., None]
    bhi = torch.where(mid, lam * (fx.bhi - lo), fx.bhi * lam)
    alo = fx.alo * alpha[..., None]
    blo = fx.blo * alpha
    slack_hi = (
        torch.where(
            mid,
            4 * iv.UNIT_ROUNDOFF * (lam * (fx.bhi.abs() + lo.abs()) + lam * _spread(fx.ahi, rad)),
            torch.zeros_like(bhi),
        )
        + iv.TINY
    )
    if lo.dim() == 2:
        from . import backsub

        # relu(y) ≤ λ y − λ l: fl(λ l) is rounded up by u of itself
        t_hi = torch.where(
            mid, -lam * lo * (1 + 2 * iv.UNIT_ROUNDOFF) + iv.TINY, torch.zeros_like(lo)
        )
        out.link = backsub.ActivationLink(alpha, torch.zeros_like(lo), lam, t_hi, x)
    return _clean(Affine(alo, blo - iv.TINY, ahi, bhi + slack_hi))


@dataclass(frozen=True)
class Monotone:
    """A nondecreasing elementwise function for its chord relaxation.

    ``fn`` evaluates it on tensors; ``critical(s)`` returns the points where its
    derivative equals s (a list of tensors, NaN where there is none); ``curvature``
    bounds |σ″|; ``jump`` bounds its distance from the smooth function those are of
    (torch's softplus switches to the identity above its threshold)."""

    fn: Callable[[torch.Tensor], torch.Tensor]
    critical: Callable[[torch.Tensor], list[torch.Tensor]]
    curvature: float
    jump: float = 0.0


def chord_relaxation(
    f: Monotone, lo: torch.Tensor, hi: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(s, t⁻, t⁺)`` with ``s y + t⁻ ≤ σ(y) ≤ s y + t⁺`` for y ∈ [lo, hi]: s the chord's
    slope, t± the extremes of g = σ − s·y, which lie at the ends or where σ′ = s.

    A computed critical point within δ of the true one changes g by at most
    ½ max|σ″| δ² (g′ vanishes there); δ ≤ 1e-6 is covered by the absolute slack
    ``curvature · 1e-12``. Where an end is not finite, s = 0 and t± are σ's bounds."""
    w = hi - lo
    flo, fhi = f.fn(lo), f.fn(hi)
    ok = torch.isfinite(lo) & torch.isfinite(hi) & (w > 0)
    s = torch.where(ok, (fhi - flo) / torch.where(ok, w, torch.ones_like(w)), torch.zeros_like(w))
    s = s.clamp(min=0.0)
    g_lo = torch.minimum(flo - s * lo, fhi - s * hi)
    g_hi = torch.maximum(flo - s * lo, fhi - s * hi)
    mag = torch.maximum(flo.abs() + (s * lo).abs(), fhi.abs() + (s * hi).abs())
    for y in f.critical(s):
        inside = ok & (y >= lo) & (y <= hi)
        safe = torch.where(inside, y, lo)
        fy = f.fn(safe)
        gy = fy - s * safe
        g_lo = torch.where(inside, torch.minimum(g_lo, gy), g_lo)
        g_hi = torch.where(inside, torch.maximum(g_hi, gy), g_hi)
        mag = torch.where(inside, torch.maximum(mag, fy.abs() + (s * safe).abs()), mag)
    # g of the function evaluated and of the smooth one differ by ≤ jump at each point
    slack = iv.REL * 2 * mag + f.curvature * 1e-12 + iv.TINY + 2 * f.jump
    t_lo = torch.where(ok, g_lo - slack, f.fn(lo) - slack)
    t_hi = torch.where(ok, g_hi + slack, f.fn(hi) + slack)
    t_lo = torch.where(torch.isnan(t_lo), torch.full_like(t_lo, -torch.inf), t_lo)
    t_hi = torch.where(torch.isnan(t_hi), torch.full_like(t_hi, torch.inf), t_hi)
    return s, t_lo, t_hi


def monotone_forms(out: Any, x: Any, f: Monotone) -> Affine | None:
    """The pair of σ(x) for the rule's result ``out`` (its interval already enclosing σ on
    x's): the chord relaxation ``s·lower(x) + t⁻ ≤ σ(x) ≤ s·upper(x) + t⁺`` (s ≥ 0), or the
    constant pair of ``out``'s interval where that is not finite. ``out`` gets the chosen
    relaxation as its back-substitution link."""
    fx = _forms_of(x)
    rad = getattr(x, "rad", None)
    if fx is None or rad is None:
        return None
    s, t_lo, t_hi = chord_relaxation(f, x.lo, x.hi)
    alo, ahi = fx.alo * s[..., None], fx.ahi * s[..., None]
    blo, bhi = s * fx.blo + t_lo, s * fx.bhi + t_hi
    mag = s * (fx.blo.abs() + fx.bhi.abs()) + t_lo.abs() + t_hi.abs()
    mag = mag + s * torch.maximum(_spread(fx.alo, rad), _spread(fx.ahi, rad))
    relaxed = _with_slack(alo, blo, ahi, bhi, 4 * iv.UNIT_ROUNDOFF * mag + iv.TINY)
    # the relaxation keeps y's dependence on z even where its own concretization is no
    # narrower than σ's interval; the constant pair only where it is vacuous (not finite)
    flat = ~torch.isfinite(relaxed.blo) | ~torch.isfinite(relaxed.bhi)
    zero = torch.zeros_like(relaxed.alo)
    if x.lo.dim() == 2:
        from . import backsub

        s_l = torch.where(flat, torch.zeros_like(s), s)
        out.link = backsub.ActivationLink(
            s_l, torch.where(flat, out.lo, t_lo), s_l, torch.where(flat, out.hi, t_hi), x
        )
    return _clean(
        Affine(
            torch.where(flat[..., None], zero, relaxed.alo),
            torch.where(flat, out.lo, relaxed.blo),
            torch.where(flat[..., None], zero, relaxed.ahi),
            torch.where(flat, out.hi, relaxed.bhi),
        )
    )


def register(rules: Any) -> None:
    """Fill ``FORM_RULES`` for the arithmetic, Linear and ReLU rules of
    ``verification.bounds.rules`` (which adds its activations' and its structural
    operations' own)."""
    FORM_RULES.update(
        {
            rules.add: _add,
            rules.sub: lambda out, a, b, alpha=1: _add(out, a, b, alpha, sign=-1.0),
            rules.mul: _mul,
            rules.div: _div,
            rules.linear: _linear,
            rules.matmul: _matmul,
            rules.relu: _relu,
        }
    )
