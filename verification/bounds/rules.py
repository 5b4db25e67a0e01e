"""The rules of bound propagation: one per torch operation, value and Jacobian enclosures.

For an operation ``y = f(a, b, …)`` each rule returns ``[y]`` ⊇ f([a], [b], …)
(interval arithmetic, rounded outward) and, when every bounded argument tracks
a Jacobian, ``[J_y]`` ⊇ {Σ ∂f/∂a · J_a + …} by the chain rule evaluated on
intervals (``∂f/∂a`` bounded over the argument's enclosure). Shapes broadcast as
in torch; Jacobians carry one more trailing axis (the d base variables).

Linear, the activations, the affine arithmetic and the structural operations also have
a rule for their affine bounds (``verification.bounds.affine.FORM_RULES``, registered
here); every other operation gets the mean-value form as its affine bounds.

Elementwise functions use their monotonicity and the extrema of their
derivatives:

======== ===================================== ====================================
function value on [l, h]                       derivative on [l, h]
======== ===================================== ====================================
ReLU     [max(l,0), max(h,0)]                  0 (h < 0), 1 (l > 0), else [0, 1]
tanh     [tanh l, tanh h]                      [1 − max(tanh²l, tanh²h), 1 − tanh²(mig)]
softplus [sp l, sp h] (+ e^{−threshold}/β)     [σ(βl), σ(βh)] (1 above the threshold)
sigmoid  [σ l, σ h]                            σ(1 − σ): max at the point nearest 0
exp, log monotone                              exp: [e^l, e^h]; log: [1/h, 1/l]
sqrt     [√l, √h] (l < 0: unbounded)           [1/(2√h), 1/(2√l)]
cos, sin the ends, ±1 where an extremum lies   −sin, cos on the same interval
======== ===================================== ====================================
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as tf

from . import affine
from . import intervals as iv
from .jet import RULES, Decision, Jet, UnsupportedOperation

__all__ = ["register_rules"]

F64 = torch.float64


# -- helpers ------------------------------------------------------------------------
_const = iv.constant


def _device(*args: Any) -> torch.device:
    for a in args:
        if isinstance(a, Jet):
            return a.device
    return torch.device("cpu")


def _expand_jac(j: torch.Tensor, shape: torch.Size) -> torch.Tensor:
    target = tuple(shape) + (j.shape[-1],)
    return j if tuple(j.shape) == target else j.expand(target)


def _d(*jets: Any) -> int | None:
    """The number of base variables, or None when some bounded argument tracks no Jacobian."""
    d = None
    for a in jets:
        if isinstance(a, Jet):
            if a.jlo is None:
                return None
            d = int(a.jlo.shape[-1])
    return d


def _norm_dim(dim: int, ndim: int) -> int:
    return dim + ndim if dim < 0 else dim


def _scale(jlo: torch.Tensor, jhi: torch.Tensor, c: torch.Tensor) -> tuple[Any, Any]:
    """[J]·c for an exact (broadcastable) c, widened."""
    a, b = jlo * c, jhi * c
    return iv.widen(torch.minimum(a, b), torch.maximum(a, b))


def _apply_derivative(x: Jet, dlo: torch.Tensor, dhi: torch.Tensor, lo: Any, hi: Any) -> Jet:
    """y = f(x) elementwise with f′ ∈ [dlo, dhi]: J_y = f′ · J_x.

    Where f′ = 0 exactly (f constant on the box, as a clamp past its bound), J_y = 0
    exactly, whatever the enclosure of J_x: the product of 0 and a real number is 0
    with no rounding, so it is not widened. Exact zeros let ``bound_icbf`` see a
    constant h."""
    if x.jlo is None or x.jhi is None:
        return Jet(lo, hi)
    jlo, jhi = iv.imul(dlo[..., None], dhi[..., None], x.jlo, x.jhi)
    constant = ((dlo == 0) & (dhi == 0))[..., None]
    if bool(constant.any()):
        jlo, jhi = jlo.masked_fill(constant, 0.0), jhi.masked_fill(constant, 0.0)
    return Jet(lo, hi, jlo, jhi)


# -- arithmetic -----------------------------------------------------------------------
def add(a: Any, b: Any, alpha: Any = 1) -> Jet:
    if alpha != 1:
        b = mul(b, alpha)
    if not isinstance(a, Jet):
        a, b = b, a
    if not isinstance(b, Jet):
        c = _const(b, a.device)
        lo, hi = iv.widen(a.lo + c, a.hi + c)
        if a.jlo is None or a.jhi is None:
            return Jet(lo, hi)
        return Jet(lo, hi, _expand_jac(a.jlo, lo.shape), _expand_jac(a.jhi, hi.shape))
    lo, hi = iv.widen(a.lo + b.lo, a.hi + b.hi)
    if _d(a, b) is None:
        return Jet(lo, hi)
    jlo, jhi = iv.widen(a.jlo + b.jlo, a.jhi + b.jhi)
    return Jet(lo, hi, jlo, jhi)


def neg(a: Jet) -> Jet:
    if a.jlo is None or a.jhi is None:
        return Jet(-a.hi, -a.lo)
    return Jet(-a.hi, -a.lo, -a.jhi, -a.jlo)


def sub(a: Any, b: Any, alpha: Any = 1) -> Jet:
    if alpha != 1:
        b = mul(b, alpha)
    if isinstance(b, Jet):
        return add(a, neg(b))
    return add(a, -_const(b, a.device))


def square(a: Jet) -> Jet:
    lo, hi = iv.isquare(a.lo, a.hi)
    two_lo, two_hi = iv.widen(2 * a.lo, 2 * a.hi)
    return _apply_derivative(a, two_lo, two_hi, lo, hi)


def mul(a: Any, b: Any) -> Jet:
    if a is b and isinstance(a, Jet):
        return square(a)
    if not isinstance(a, Jet):
        a, b = b, a
    if not isinstance(b, Jet):
        c = _const(b, a.device)
        p1, p2 = a.lo * c, a.hi * c
        lo, hi = iv.widen(torch.minimum(p1, p2), torch.maximum(p1, p2))
        if a.jlo is None or a.jhi is None:
            return Jet(lo, hi)
        jlo, jhi = _scale(a.jlo, a.jhi, c[..., None] if c.dim() else c)
        return Jet(lo, hi, _expand_jac(jlo, lo.shape), _expand_jac(jhi, hi.shape))
    lo, hi = iv.imul(a.lo, a.hi, b.lo, b.hi)
    if _d(a, b) is None:
        return Jet(lo, hi)
    l1, h1 = iv.imul(a.lo[..., None], a.hi[..., None], b.jlo, b.jhi)  # type: ignore[arg-type]
    l2, h2 = iv.imul(b.lo[..., None], b.hi[..., None], a.jlo, a.jhi)  # type: ignore[arg-type]
    jlo, jhi = iv.widen(l1 + l2, h1 + h2)
    return Jet(lo, hi, _expand_jac(jlo, lo.shape), _expand_jac(jhi, hi.shape))


def reciprocal(b: Jet) -> Jet:
    ok = (b.lo > 0) | (b.hi < 0)
    inf = torch.full_like(b.lo, torch.inf)
    lo, hi = iv.widen(torch.where(ok, 1.0 / b.hi, -inf), torch.where(ok, 1.0 / b.lo, inf))
    if b.jlo is None or b.jhi is None:
        return Jet(lo, hi)
    r2lo, r2hi = iv.isquare(lo, hi)
    jlo, jhi = iv.imul(-b.jhi, -b.jlo, r2lo[..., None], r2hi[..., None])
    return Jet(lo, hi, jlo, jhi)


def div(a: Any, b: Any, rounding_mode: Any = None) -> Jet:
    if rounding_mode is not None:
        raise UnsupportedOperation(f"division with rounding_mode={rounding_mode!r}")
    if isinstance(b, Jet):
        return mul(a, reciprocal(b))
    c = _const(b, a.device)
    p1, p2 = a.lo / c, a.hi / c
    lo, hi = iv.widen(torch.minimum(p1, p2), torch.maximum(p1, p2))
    bad = c == 0
    if bool(bad.any()):
        lo = torch.where(bad, torch.full_like(lo, -torch.inf), lo)
        hi = torch.where(bad, torch.full_like(hi, torch.inf), hi)
    if a.jlo is None or a.jhi is None:
        return Jet(lo, hi)
    cc = c[..., None] if c.dim() else c
    q1, q2 = a.jlo / cc, a.jhi / cc
    jlo, jhi = iv.widen(torch.minimum(q1, q2), torch.maximum(q1, q2))
    return Jet(lo, hi, _expand_jac(jlo, lo.shape), _expand_jac(jhi, hi.shape))


def power(a: Jet, exponent: Any) -> Jet:
    if isinstance(exponent, Jet):
        raise UnsupportedOperation("a bounded exponent")
    e = float(exponent)
    if e == 2.0:
        return square(a)
    if e == 1.0:
        return a
    if e == 0.5:
        return sqrt(a)
    if e == -1.0:
        return reciprocal(a)
    if e.is_integer() and e > 2:
        out = square(a)
        for _ in range(int(e) - 2):
            out = mul(out, a)
        return out
    raise UnsupportedOperation(f"power with exponent {exponent!r}")


def matmul(a: Any, b: Any) -> Jet:
    if isinstance(a, Jet) and not isinstance(b, Jet):
        w = _const(b, a.device)
        if w.dim() != 2:
            raise UnsupportedOperation("matmul of a bounded tensor with a non-matrix")
        return linear(a, w.T)
    raise UnsupportedOperation("matmul with a bounded right operand")


def _interval_matmul(
    alo: torch.Tensor, ahi: torch.Tensor, blo: torch.Tensor, bhi: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """[A](N, p, k) · [B](N, k, d) in midpoint-radius form (Rump's enclosure), widened."""
    ac, ar = (alo + ahi) / 2, (ahi - alo) / 2
    bc, br = (blo + bhi) / 2, (bhi - blo) / 2
    ar = torch.maximum(ahi - ac, ac - alo)
    br = torch.maximum(bhi - bc, bc - blo)
    c = ac @ bc
    r = ar.abs() @ (bc.abs() + br) + ac.abs() @ br
    k = alo.shape[-1]
    mag = ac.abs() @ bc.abs() + r
    slack = 2 * iv.gamma_k(k + 4) * mag
    lo, hi = iv.widen_by(c - r, c + r, slack)
    return lo, hi


def linear(x: Any, weight: Any, bias: Any = None) -> Jet:
    """y = x Wᵀ + b with W (o, k) exact: midpoint-radius form, the rounding of both sums
    bounded by ``2 γ_{k+2} (|c| + r)|W|ᵀ + |b|``."""
    if not isinstance(x, Jet):
        raise UnsupportedOperation("linear with a bounded weight")
    w = _const(weight, x.device)
    aw = w.abs()
    k = w.shape[-1]
    c = (x.lo + x.hi) / 2
    r = torch.maximum(x.hi - c, c - x.lo)
    yc = c @ w.T
    yr = r @ aw.T
    mag = (c.abs() + r) @ aw.T
    if bias is not None:
        bb = _const(bias, x.device)
        yc = yc + bb
        mag = mag + bb.abs()
    slack = 2 * iv.gamma_k(k + 2) * mag
    lo, hi = iv.widen_by(yc - yr, yc + yr, slack)
    if x.jlo is None or x.jhi is None:
        return Jet(lo, hi)
    if x.jlo.dim() != 3:
        raise UnsupportedOperation("linear on a bounded tensor that is not a batch of rows (N, k)")
    jc = (x.jlo + x.jhi) / 2
    jr = torch.maximum(x.jhi - jc, jc - x.jlo)
    # (N, k, d) -> (N, o, d) as batched matrix products
    zc = torch.matmul(w, jc)
    zr = torch.matmul(aw, jr)
    # rounding: Σ_k |W_ok| (|jc| + jr)_kd ≤ (Σ_k |W_ok|) · max_k (|jc| + jr)_kd
    top = (jc.abs() + jr).amax(1)  # (N, d)
    zmag = aw.sum(1)[None, :, None] * top[:, None, :]
    jlo, jhi = iv.widen_by(zc - zr, zc + zr, 2 * iv.gamma_k(k + 2) * zmag)
    return Jet(lo, hi, jlo, jhi)


# -- elementwise functions ---------------------------------------------------------
def relu(x: Jet, inplace: bool = False) -> Jet:
    lo, hi = x.lo.clamp(min=0), x.hi.clamp(min=0)
    if x.jlo is None or x.jhi is None:
        return Jet(lo, hi)
    on = (x.lo > 0)[..., None]
    off = (x.hi < 0)[..., None]
    zero = torch.zeros_like(x.jlo)
    # derivative [0, 1] where the box straddles the kink: [min(0, J), max(0, J)]
    jlo = torch.where(on, x.jlo, torch.where(off, zero, torch.minimum(zero, x.jlo)))
    jhi = torch.where(on, x.jhi, torch.where(off, zero, torch.maximum(zero, x.jhi)))
    return Jet(lo, hi, jlo, jhi)


def _not_off(x: Jet) -> torch.Tensor:
    return x.hi >= 0


# a unit whose interval is below 0 is exactly 0 with derivative 0, whatever tighter
# interval back-substitution would give it: its argument's back-substitution is needed
# only where the interval reaches 0 (backsub.settle)
relu.settle_where = _not_off  # type: ignore[attr-defined]


def tanh(x: Jet) -> Jet:
    tl, th = torch.tanh(x.lo), torch.tanh(x.hi)
    lo, hi = iv.widen(tl, th)
    lo, hi = lo.clamp(min=-1.0), hi.clamp(max=1.0)
    mig = iv.mignitude(x.lo, x.hi)
    tm = torch.tanh(mig)
    dlo, dhi = iv.widen(1 - torch.maximum(tl * tl, th * th), 1 - tm * tm)
    return _apply_derivative(x, dlo.clamp(min=0.0), dhi.clamp(max=1.0), lo, hi)


def sigmoid(x: Jet) -> Jet:
    sl, sh = torch.sigmoid(x.lo), torch.sigmoid(x.hi)
    lo, hi = iv.widen(sl, sh)
    dl = torch.minimum(sl * (1 - sl), sh * (1 - sh))
    mig = iv.mignitude(x.lo, x.hi)
    sm = torch.sigmoid(mig)
    dlo, dhi = iv.widen(dl, sm * (1 - sm))
    return _apply_derivative(x, dlo.clamp(min=0.0), dhi.clamp(max=0.25), lo.clamp(0, 1), hi)


def softplus(x: Jet, beta: float = 1.0, threshold: float = 20.0) -> Jet:
    lo, hi = iv.widen(tf.softplus(x.lo, beta, threshold), tf.softplus(x.hi, beta, threshold))
    # torch's softplus is x itself above the threshold: within e^{-threshold}/β of the
    # smooth form, and the jump there makes it non-monotone by that much.
    jump = math.exp(-threshold) / beta
    lo, hi = lo - jump, hi + jump
    dlo = torch.sigmoid(beta * x.lo)
    dhi = torch.where(x.hi * beta > threshold, torch.ones_like(x.hi), torch.sigmoid(beta * x.hi))
    dlo, dhi = iv.widen(dlo, dhi)
    return _apply_derivative(x, dlo.clamp(min=0.0), dhi.clamp(max=1.0), lo, hi)


def _tanh_critical(s: torch.Tensor) -> list[torch.Tensor]:
    """Where tanh′ = 1 − tanh² equals s ∈ [0, 1]: ±atanh(√(1 − s))."""
    y = torch.atanh(torch.sqrt((1 - s).clamp(min=0.0, max=1.0)))
    return [y, -y]


def _sigmoid_critical(s: torch.Tensor) -> list[torch.Tensor]:
    """Where σ′ = σ(1 − σ) equals s ∈ [0, ¼]: σ = (1 ± √(1 − 4s))/2."""
    r = torch.sqrt((1 - 4 * s).clamp(min=0.0, max=1.0))
    return [torch.logit((1 + r) / 2), torch.logit((1 - r) / 2)]


def _softplus_monotone(beta: float = 1.0, threshold: float = 20.0) -> affine.Monotone:
    return affine.Monotone(
        lambda y: tf.softplus(y, beta, threshold),
        lambda s: [torch.logit(s.clamp(min=0.0, max=1.0)) / beta],
        curvature=beta / 4,
        jump=math.exp(-threshold) / beta,
    )


def _on_forms(rule: Any) -> Any:
    """The affine-bounds rule of a rule that only moves or negates entries (indexing,
    cat, stack, (un)squeeze, negation, detach): the same rule run on the affine pair,
    its slopes in a Jacobian's place and its offsets in the value's."""

    def form_rule(out: Jet, *args: Any, **kwargs: Any) -> affine.Affine | None:
        missing = False

        def swap(a: Any) -> Any:
            nonlocal missing
            if isinstance(a, Jet):
                f = a.forms
                if f is None:
                    missing = True
                    return a
                return Jet(f.blo, f.bhi, f.alo, f.ahi)
            if isinstance(a, list | tuple):
                return type(a)(swap(b) for b in a)
            return a

        swapped = [swap(a) for a in args]
        if missing:
            return None
        r = rule(*swapped, **kwargs)
        return affine.Affine(r.jlo, r.lo, r.jhi, r.hi)

    return form_rule


def _softplus_forms(
    out: Jet, x: Jet, beta: float = 1.0, threshold: float = 20.0
) -> affine.Affine | None:
    return affine.monotone_forms(out, x, _softplus_monotone(beta, threshold))


TANH = affine.Monotone(torch.tanh, _tanh_critical, curvature=0.77)
SIGMOID = affine.Monotone(torch.sigmoid, _sigmoid_critical, curvature=0.1)


softplus.jump = lambda x, beta=1.0, threshold=20.0: math.exp(-threshold) / beta  # type: ignore[attr-defined]


_TANH_RATIO_SLOPE_MIN = -0.35
"""A lower bound of d/ds (tanh(s)/s) on s ≥ 0: its minimum, ≈ −0.343, lies in [0.5, 1.5]
(checked on a fine grid by the tests)."""


def _tanh_ratio_at(s: torch.Tensor) -> torch.Tensor:
    small = s < 1e-4
    safe = torch.where(small, torch.ones_like(s), s)
    return torch.where(small, 1 - s * s / 3, torch.tanh(safe) / safe)


def _tanh_ratio_slope(s: torch.Tensor) -> torch.Tensor:
    small = s < 1e-3
    safe = torch.where(small, torch.ones_like(s), s)
    th = torch.tanh(safe)
    slope = (safe * (1 - th * th) - th) / (safe * safe)
    return torch.where(small, -2 * s / 3, slope)


def tanh_ratio(x: Jet) -> Jet:
    """tanh(s)/s: even, decreasing in |s|, 1 at 0; its slope is unimodal on s ≥ 0
    (0 at 0, a minimum near 0.85, → 0 as s → ∞)."""
    al, ah = iv.mignitude(x.lo, x.hi), iv.magnitude(x.lo, x.hi)
    lo, hi = iv.widen(_tanh_ratio_at(ah), _tanh_ratio_at(al))
    lo, hi = lo.clamp(min=0.0), hi.clamp(max=1.0)
    sl, sh = _tanh_ratio_slope(x.lo.abs()), _tanh_ratio_slope(x.hi.abs())
    # on s ≥ 0 the slope's maximum is at an end and its minimum at an end or in [0.5, 1.5]
    pos = x.lo >= 0
    inner = (x.lo <= 1.5) & (x.hi >= 0.5)
    dlo = torch.where(inner, torch.full_like(sl, _TANH_RATIO_SLOPE_MIN), torch.minimum(sl, sh))
    dhi = torch.maximum(sl, sh)
    # 1e-9 covers the series used below s = 1e-3 (error < 0.6 s³) and the cancellation
    # in the closed form just above it
    dlo, dhi = dlo - 1e-9, (dhi + 1e-9).clamp(max=0.0)
    bound = -_TANH_RATIO_SLOPE_MIN
    dlo = torch.where(pos, dlo, torch.full_like(dlo, -bound))
    dhi = torch.where(pos, dhi, torch.full_like(dhi, bound))
    return _apply_derivative(x, dlo, dhi, lo, hi)


def _reciprocal_pair(lo: torch.Tensor, hi: torch.Tensor) -> tuple[Any, Any]:
    ok = (lo > 0) | (hi < 0)
    inf = torch.full_like(lo, torch.inf)
    return iv.widen(torch.where(ok, 1.0 / hi, -inf), torch.where(ok, 1.0 / lo, inf))


def imul(alo: Any, ahi: Any, blo: Any, bhi: Any) -> tuple[Any, Any]:
    return iv.imul(alo, ahi, blo, bhi)


def tanh_ball(z: Jet, radius: Any) -> Jet:
    """c·tanh(‖z‖/c)·z/‖z‖ by its operations, each component then clipped to [−c, c]
    (the output's norm is below c)."""
    from .jet import apply_rule

    zz = apply_rule(square, (z,), {})
    norm = apply_rule(
        sqrt, (apply_rule(add, (apply_rule(sum_, (zz, -1, True), {}), 1e-12), {}),), {}
    )
    if norm.jlo is not None and z.jlo is not None:
        # ∂‖z‖/∂z = zᵀ/‖z‖ has components in [−1, 1]: a Jacobian the chain rule through
        # sqrt(Σ z²) loses where z straddles 0
        rlo, rhi = imul(z.lo, z.hi, *_reciprocal_pair(norm.lo, norm.hi))
        rlo, rhi = rlo.clamp(min=-1.0), rhi.clamp(max=1.0)
        plo, phi = iv.imul(rlo[..., None], rhi[..., None], z.jlo, z.jhi)  # type: ignore[arg-type]
        jlo, _ = _sum_bounds(plo, plo, plo.dim() - 2, True)
        _, jhi = _sum_bounds(phi, phi, phi.dim() - 2, True)
        better = Jet(norm.lo, norm.hi, torch.maximum(norm.jlo, jlo), torch.minimum(norm.jhi, jhi))
        better.centre, better.rad = norm.centre, norm.rad
        norm = better
    out = apply_rule(
        mul, (z, apply_rule(tanh_ratio, (apply_rule(div, (norm, radius), {}),), {})), {}
    )
    c = radius.hi if isinstance(radius, Jet) else _const(radius, z.device)
    tight = Jet(torch.maximum(out.lo, -c), torch.minimum(out.hi, c), out.jlo, out.jhi)
    tight.centre, tight.rad = out.centre, out.rad
    return tight


def exp(x: Jet) -> Jet:
    lo, hi = iv.widen(torch.exp(x.lo), torch.exp(x.hi))
    lo = lo.clamp(min=0.0)
    return _apply_derivative(x, lo, hi, lo, hi)


def log(x: Jet) -> Jet:
    ok = x.lo > 0
    lo = torch.where(ok, torch.log(x.lo.clamp(min=iv.TINY)), torch.full_like(x.lo, -torch.inf))
    hi = torch.where(x.hi > 0, torch.log(x.hi.clamp(min=iv.TINY)), torch.full_like(x.hi, torch.inf))
    lo, hi = iv.widen(lo, hi)
    dlo, dhi = iv.widen(1.0 / x.hi, torch.where(ok, 1.0 / x.lo, torch.full_like(x.lo, torch.inf)))
    return _apply_derivative(x, dlo, dhi, lo, hi)


def sqrt(x: Jet) -> Jet:
    ok = x.lo >= 0
    inf = torch.full_like(x.lo, torch.inf)
    lo, hi = iv.widen(torch.sqrt(x.lo.clamp(min=0.0)), torch.sqrt(x.hi.clamp(min=0.0)))
    # a box reaching below 0 holds points where torch's sqrt is NaN: nothing is bounded
    lo = torch.where(ok, lo.clamp(min=0.0), -inf)
    hi = torch.where(ok, hi, inf)
    pos = x.lo > 0
    dlo, dhi = iv.widen(
        0.5 / torch.sqrt(x.hi.clamp(min=iv.TINY)), 0.5 / torch.sqrt(x.lo.clamp(min=iv.TINY))
    )
    dhi = torch.where(pos, dhi, inf)
    dlo = torch.where(ok, dlo, -inf)
    return _apply_derivative(x, dlo, dhi, lo, hi)


def _contains(lo: torch.Tensor, hi: torch.Tensor, phase: float, period: float) -> torch.Tensor:
    """Whether [lo, hi] holds a point phase + k·period (decided with slack: may say yes
    spuriously near an end, never no wrongly)."""
    k = torch.ceil((lo - phase) / period - 1e-9)
    return phase + k * period <= hi + 1e-9 * (1 + hi.abs())


def cos(x: Jet) -> Jet:
    cl, ch = torch.cos(x.lo), torch.cos(x.hi)
    wide = (x.hi - x.lo) >= 2 * math.pi
    lo = torch.minimum(cl, ch)
    hi = torch.maximum(cl, ch)
    hi = torch.where(wide | _contains(x.lo, x.hi, 0.0, 2 * math.pi), torch.ones_like(hi), hi)
    lo = torch.where(wide | _contains(x.lo, x.hi, math.pi, 2 * math.pi), -torch.ones_like(lo), lo)
    lo, hi = iv.widen(lo, hi)
    lo, hi = lo.clamp(min=-1.0), hi.clamp(max=1.0)
    if x.jlo is None:
        return Jet(lo, hi)
    s = sin(x.value_only())
    return _apply_derivative(x, -s.hi, -s.lo, lo, hi)


def sin(x: Jet) -> Jet:
    sl, sh = torch.sin(x.lo), torch.sin(x.hi)
    wide = (x.hi - x.lo) >= 2 * math.pi
    lo = torch.minimum(sl, sh)
    hi = torch.maximum(sl, sh)
    hi = torch.where(
        wide | _contains(x.lo, x.hi, math.pi / 2, 2 * math.pi), torch.ones_like(hi), hi
    )
    lo = torch.where(
        wide | _contains(x.lo, x.hi, -math.pi / 2, 2 * math.pi), -torch.ones_like(lo), lo
    )
    lo, hi = iv.widen(lo, hi)
    lo, hi = lo.clamp(min=-1.0), hi.clamp(max=1.0)
    if x.jlo is None:
        return Jet(lo, hi)
    c = cos(x.value_only())
    return _apply_derivative(x, c.lo, c.hi, lo, hi)


def tan(x: Jet) -> Jet:
    pole = _contains(x.lo, x.hi, math.pi / 2, math.pi)
    inf = torch.full_like(x.lo, torch.inf)
    lo, hi = iv.widen(torch.tan(x.lo), torch.tan(x.hi))
    lo, hi = torch.where(pole, -inf, lo), torch.where(pole, inf, hi)
    t2lo, t2hi = iv.isquare(lo, hi)
    dlo, dhi = iv.widen(1 + t2lo, 1 + t2hi)
    return _apply_derivative(x, dlo, dhi, lo, hi)


def absolute(x: Jet) -> Jet:
    lo, hi = iv.mignitude(x.lo, x.hi), iv.magnitude(x.lo, x.hi)
    pos, negative = x.lo >= 0, x.hi <= 0
    one = torch.ones_like(x.lo)
    dlo = torch.where(pos, one, -one)
    dhi = torch.where(negative, -one, one)
    return _apply_derivative(x, dlo, dhi, lo, hi)


def clamp(x: Jet, min: Any = None, max: Any = None) -> Jet:  # noqa: A002 (torch's names)
    lo, hi = x.lo, x.hi
    one = torch.ones_like(lo)
    zero = torch.zeros_like(lo)
    dlo, dhi = one, one
    if min is not None:
        m = _const(min, x.device)
        lo, hi = torch.maximum(lo, m), torch.maximum(hi, m)
        dhi = torch.where(x.hi < m, zero, dhi)
        dlo = torch.where(x.lo < m, zero, dlo)
    if max is not None:
        m = _const(max, x.device)
        lo, hi = torch.minimum(lo, m), torch.minimum(hi, m)
        dhi = torch.where(x.lo > m, zero, dhi)
        dlo = torch.where(x.hi > m, zero, dlo)
    return _apply_derivative(x, dlo, dhi, lo, hi)


# -- reductions and selections ----------------------------------------------------
def _lift(a: Any, like: Jet) -> Jet:
    if isinstance(a, Jet):
        return a
    c = _const(a, like.device)
    if like.jlo is None:
        return Jet(c, c)
    z = torch.zeros(tuple(c.shape) + (like.jlo.shape[-1],), dtype=F64, device=c.device)
    return Jet(c, c, z, z)


def _first_jet(items: Sequence[Any]) -> Jet:
    for a in items:
        if isinstance(a, Jet):
            return a
    raise UnsupportedOperation("no bounded tensor among the arguments")


def _join(items: Sequence[Any], dim: int, join: Any) -> Jet:
    ref = _first_jet(items)
    jets = [_lift(a, ref) for a in items]
    nd = jets[0].lo.dim() + (1 if join is torch.stack else 0)
    dn = _norm_dim(dim, nd)
    full = torch.broadcast_shapes(*[j.lo.shape[:1] for j in jets])
    vals_lo = [j.lo.expand(full + j.lo.shape[1:]) if j.lo.dim() else j.lo for j in jets]
    vals_hi = [j.hi.expand(full + j.hi.shape[1:]) if j.hi.dim() else j.hi for j in jets]
    lo, hi = join(vals_lo, dim=dn), join(vals_hi, dim=dn)
    if _d(*jets) is None:
        return Jet(lo, hi)
    jl = [j.jlo.expand(full + j.jlo.shape[1:]) for j in jets]  # type: ignore[union-attr]
    jh = [j.jhi.expand(full + j.jhi.shape[1:]) for j in jets]  # type: ignore[union-attr]
    return Jet(lo, hi, join(jl, dim=dn), join(jh, dim=dn))


def cat(tensors: Sequence[Any], dim: int = 0) -> Jet:
    return _join(tensors, dim, torch.cat)


def stack(tensors: Sequence[Any], dim: int = 0) -> Jet:
    return _join(tensors, dim, torch.stack)


def getitem(x: Jet, key: Any) -> Jet:
    if isinstance(key, Jet | Decision):
        raise UnsupportedOperation("indexing with a bounded index")
    lo, hi = x.lo[key], x.hi[key]
    if x.jlo is None or x.jhi is None:
        return Jet(lo, hi)
    k = key if isinstance(key, tuple) else (key,)
    if any(e is Ellipsis for e in k):
        k = k + (slice(None),)
    return Jet(lo, hi, x.jlo[k], x.jhi[k])


def index_select(x: Jet, dim: int, index: torch.Tensor) -> Jet:
    dn = _norm_dim(dim, x.lo.dim())
    idx = index.to(x.device)
    lo, hi = x.lo.index_select(dn, idx), x.hi.index_select(dn, idx)
    if x.jlo is None or x.jhi is None:
        return Jet(lo, hi)
    return Jet(lo, hi, x.jlo.index_select(dn, idx), x.jhi.index_select(dn, idx))


def index_copy(x: Any, dim: int, index: torch.Tensor, source: Any) -> Jet:
    ref = source if isinstance(source, Jet) else x
    a, s = _lift(x, ref), _lift(source, ref)
    dn = _norm_dim(dim, max(a.lo.dim(), s.lo.dim()))
    shape = torch.broadcast_shapes(a.lo.shape[:1], s.lo.shape[:1]) + a.lo.shape[1:]
    idx = index.to(s.device)
    lo = a.lo.expand(shape).clone().index_copy(dn, idx, s.lo)
    hi = a.hi.expand(shape).clone().index_copy(dn, idx, s.hi)
    if _d(a, s) is None:
        return Jet(lo, hi)
    jshape = tuple(shape) + (s.jlo.shape[-1],)  # type: ignore[union-attr]
    jlo = a.jlo.expand(jshape).clone().index_copy(dn, idx, s.jlo)  # type: ignore[union-attr,arg-type]
    jhi = a.jhi.expand(jshape).clone().index_copy(dn, idx, s.jhi)  # type: ignore[union-attr,arg-type]
    return Jet(lo, hi, jlo, jhi)


def unsqueeze(x: Jet, dim: int) -> Jet:
    dn = _norm_dim(dim, x.lo.dim() + 1)
    if x.jlo is None or x.jhi is None:
        return Jet(x.lo.unsqueeze(dn), x.hi.unsqueeze(dn))
    return Jet(x.lo.unsqueeze(dn), x.hi.unsqueeze(dn), x.jlo.unsqueeze(dn), x.jhi.unsqueeze(dn))


def squeeze(x: Jet, dim: int) -> Jet:
    dn = _norm_dim(dim, x.lo.dim())
    if x.jlo is None or x.jhi is None:
        return Jet(x.lo.squeeze(dn), x.hi.squeeze(dn))
    return Jet(x.lo.squeeze(dn), x.hi.squeeze(dn), x.jlo.squeeze(dn), x.jhi.squeeze(dn))


def _sum_bounds(lo: torch.Tensor, hi: torch.Tensor, dim: int, keepdim: bool) -> tuple[Any, Any]:
    k = lo.shape[dim]
    slo, shi = lo.sum(dim, keepdim=keepdim), hi.sum(dim, keepdim=keepdim)
    mag = torch.maximum(lo.abs(), hi.abs()).sum(dim, keepdim=keepdim)
    return iv.widen_by(slo, shi, 2 * iv.gamma_k(k + 2) * mag)


def sum_(x: Jet, dim: Any = None, keepdim: bool = False, dtype: Any = None) -> Jet:
    if dim is None:
        raise UnsupportedOperation("a sum over the batch axis (give dim)")
    dims = (dim,) if isinstance(dim, int) else tuple(dim)
    out = x
    for dd in sorted((_norm_dim(d, x.lo.dim()) for d in dims), reverse=True):
        if dd == 0:
            raise UnsupportedOperation("a sum over the batch axis")
        lo, hi = _sum_bounds(out.lo, out.hi, dd, keepdim)
        if out.jlo is None or out.jhi is None:
            out = Jet(lo, hi)
        else:
            jlo, _ = _sum_bounds(out.jlo, out.jlo, dd, keepdim)
            _, jhi = _sum_bounds(out.jhi, out.jhi, dd, keepdim)
            out = Jet(lo, hi, jlo, jhi)
    return out


def _extremum(x: Jet, dim: int, keepdim: bool, smallest: bool) -> Jet:
    dn = _norm_dim(dim, x.lo.dim())
    if smallest:
        lo = x.lo.amin(dn, keepdim=True)
        hi = x.hi.amin(dn, keepdim=True)
        active = x.lo <= hi  # components that can be the minimum somewhere in the box
    else:
        lo = x.lo.amax(dn, keepdim=True)
        hi = x.hi.amax(dn, keepdim=True)
        active = x.hi >= lo
    if not keepdim:
        lo, hi = lo.squeeze(dn), hi.squeeze(dn)
    if x.jlo is None or x.jhi is None:
        return Jet(lo, hi)
    inf = torch.inf
    a = active[..., None]
    jlo = torch.where(a, x.jlo, torch.full_like(x.jlo, inf)).amin(dn, keepdim=keepdim)
    jhi = torch.where(a, x.jhi, torch.full_like(x.jhi, -inf)).amax(dn, keepdim=keepdim)
    return Jet(lo, hi, jlo, jhi)


def amin(x: Jet, dim: int, keepdim: bool = False) -> Jet:
    return _extremum(x, dim, keepdim, True)


def amax(x: Jet, dim: int, keepdim: bool = False) -> Jet:
    return _extremum(x, dim, keepdim, False)


class _Values:
    """What ``torch.min(x, dim)`` returns: the values (bounded) and no indices."""

    def __init__(self, values: Jet) -> None:
        self.values = values

    @property
    def indices(self) -> Any:
        raise UnsupportedOperation("the indices of a minimum over boxes are not bounded")

    def __getitem__(self, i: int) -> Any:
        return self.values if i == 0 else self.indices


def _min_or_max(x: Any, other: Any, dim: Any, keepdim: bool, smallest: bool) -> Any:
    """torch.min / torch.max: over ``dim`` (values only) or of two tensors."""
    if isinstance(other, int) and dim is None:
        dim, other = other, None
    if other is None:
        if dim is None:
            raise UnsupportedOperation("a minimum or maximum over the batch axis")
        return _Values(_extremum(x, dim, keepdim, smallest))
    return _pairwise(x, other, smallest)


def minimum_(x: Any, other: Any = None, dim: Any = None, keepdim: bool = False) -> Any:
    return _min_or_max(x, other, dim, keepdim, smallest=True)


def maximum_(x: Any, other: Any = None, dim: Any = None, keepdim: bool = False) -> Any:
    return _min_or_max(x, other, dim, keepdim, smallest=False)


def _pairwise(a: Any, b: Any, smallest: bool) -> Jet:
    ref = a if isinstance(a, Jet) else b
    a, b = _lift(a, ref), _lift(b, ref)
    both = _join([a, b], -1, torch.stack)
    return _extremum(both, -1, False, smallest)


def logsumexp(x: Jet, dim: int, keepdim: bool = False) -> Jet:
    dn = _norm_dim(dim, x.lo.dim())
    llo = torch.logsumexp(x.lo, dn, keepdim=True)
    lhi = torch.logsumexp(x.hi, dn, keepdim=True)
    lo, hi = iv.widen(llo, lhi)
    out_lo, out_hi = (lo, hi) if keepdim else (lo.squeeze(dn), hi.squeeze(dn))
    if x.jlo is None or x.jhi is None:
        return Jet(out_lo, out_hi)
    # ∂lse/∂x_i = softmax_i ∈ [exp(lo_i − lse(hi)), exp(hi_i − lse(lo))] ∩ [0, 1]
    wlo, whi = iv.widen(torch.exp(x.lo - hi), torch.exp(x.hi - lo))
    wlo, whi = wlo.clamp(min=0.0), whi.clamp(max=1.0)
    plo, phi = iv.imul(wlo[..., None], whi[..., None], x.jlo, x.jhi)
    jlo, _ = _sum_bounds(plo, plo, dn, keepdim)
    _, jhi = _sum_bounds(phi, phi, dn, keepdim)
    return Jet(out_lo, out_hi, jlo, jhi)


# -- comparisons and selection --------------------------------------------------
def _compare(x: Any, other: Any, greater: bool, strict: bool) -> Decision:
    """``x > other`` (greater, strict), ``x >= other``, ``x < other`` or ``x <= other`` over
    each box: certainly true where every pair of values compares so, certainly false where
    none does."""
    if not isinstance(x, Jet):
        return _compare(other, x, not greater, strict)
    if isinstance(other, Jet):
        o_lo, o_hi = other.lo, other.hi
    else:
        o_lo = o_hi = _const(other, x.device)
    if greater:
        true = x.lo > o_hi if strict else x.lo >= o_hi
        false = x.hi <= o_lo if strict else x.hi < o_lo
    else:
        true = x.hi < o_lo if strict else x.hi <= o_lo
        false = x.lo >= o_hi if strict else x.lo > o_hi
    return Decision(true, false)


def gt(x: Any, other: Any) -> Decision:
    return _compare(x, other, greater=True, strict=True)


def ge(x: Any, other: Any) -> Decision:
    return _compare(x, other, greater=True, strict=False)


def lt(x: Any, other: Any) -> Decision:
    return _compare(x, other, greater=False, strict=True)


def le(x: Any, other: Any) -> Decision:
    return _compare(x, other, greater=False, strict=False)


def where(cond: Any, a: Any, b: Any) -> Jet:
    ref = a if isinstance(a, Jet) else b
    if not isinstance(ref, Jet):
        raise UnsupportedOperation("torch.where without a bounded branch")
    a, b = _lift(a, ref), _lift(b, ref)
    if isinstance(cond, Decision):
        true, false = cond.true, cond.false
    elif isinstance(cond, torch.Tensor) and cond.dtype == torch.bool:
        true, false = cond, ~cond
    else:
        raise UnsupportedOperation("torch.where with a condition that is not a comparison")
    hlo, hhi = iv.hull(a.lo, a.hi, b.lo, b.hi)
    lo = torch.where(true, a.lo, torch.where(false, b.lo, hlo))
    hi = torch.where(true, a.hi, torch.where(false, b.hi, hhi))
    if _d(a, b) is None:
        return Jet(lo, hi)
    # Where the box holds both branches the function may jump between them: no
    # derivative bound, so nothing downstream is tightened by a mean-value form.
    t, f = true[..., None], false[..., None]
    inf = torch.full_like(a.jlo, torch.inf)  # type: ignore[arg-type]
    jlo = torch.where(t, a.jlo, torch.where(f, b.jlo, -inf))  # type: ignore[arg-type]
    jhi = torch.where(t, a.jhi, torch.where(f, b.jhi, inf))  # type: ignore[arg-type]
    return Jet(lo, hi, jlo, jhi)


def zeros_like(x: Jet, **kwargs: Any) -> torch.Tensor:
    return torch.zeros(x.shape, dtype=F64, device=x.device)


def ones_like(x: Jet, **kwargs: Any) -> torch.Tensor:
    return torch.ones(x.shape, dtype=F64, device=x.device)


def full_like(x: Jet, fill_value: float, **kwargs: Any) -> torch.Tensor:
    return torch.full(x.shape, float(fill_value), dtype=F64, device=x.device)


def to_dtype(x: Jet, *args: Any, **kwargs: Any) -> Jet:
    """``.to(dtype)`` / ``.float()`` / ``.double()``: float64 stays exact; a float32 cast
    rounds, which widens the value by 2⁻²⁴ of its magnitude."""
    target = kwargs.get("dtype")
    for a in args:
        if isinstance(a, torch.dtype):
            target = a
    if target is None or target == F64:
        return x
    if target in (torch.float32, torch.float16, torch.bfloat16):
        rel = {torch.float32: 2.0**-24, torch.float16: 2.0**-11, torch.bfloat16: 2.0**-8}[target]
        lo, hi = iv.widen(x.lo, x.hi, rel)
        return Jet(lo, hi, x.jlo, x.jhi) if x.jlo is not None else Jet(lo, hi)
    raise UnsupportedOperation(f"conversion of a bounded tensor to {target}")


def _cast_jump(x: Jet, *args: Any, **kwargs: Any) -> float:
    """A cast's rounding is a jump of at most 2⁻²⁴ (float32) of the largest |value|."""
    target = kwargs.get("dtype", next((a for a in args if isinstance(a, torch.dtype)), None))
    if target is None or target == F64:
        return 0.0
    rel = {torch.float32: 2.0**-24, torch.float16: 2.0**-11, torch.bfloat16: 2.0**-8}.get(
        target, 1.0
    )
    return rel * float(iv.magnitude(x.lo, x.hi).max())


to_dtype.jump = _cast_jump  # type: ignore[attr-defined]


def _float(x: Jet) -> Jet:
    return to_dtype(x, torch.float32)


_float.jump = lambda x: _cast_jump(x, torch.float32)  # type: ignore[attr-defined]


def _double(x: Jet) -> Jet:
    return x


def _identity(x: Jet, *args: Any, **kwargs: Any) -> Jet:
    return x


def register_rules() -> None:
    """Fill ``RULES`` (idempotent)."""
    if RULES:
        return
    T = torch.Tensor
    table: dict[Any, Any] = {
        "add": add,
        "sub": sub,
        "mul": mul,
        "div": div,
        "neg": neg,
        "pow": power,
        "matmul": matmul,
        "getitem": getitem,
        "gt": gt,
        "ge": ge,
        "lt": lt,
        "le": le,
        "abs": absolute,
        "_interval_matmul": _interval_matmul,
        "sum": sum_,
        "unsqueeze": unsqueeze,
        "squeeze": squeeze,
        "index_select": index_select,
        "index_copy": index_copy,
        "clamp": clamp,
        "clip": clamp,
        "tanh": tanh,
        "sigmoid": sigmoid,
        "relu": relu,
        "exp": exp,
        "log": log,
        "sqrt": sqrt,
        "cos": cos,
        "sin": sin,
        "tan": tan,
        "square": square,
        "amin": amin,
        "amax": amax,
        "min": minimum_,
        "max": maximum_,
        "logsumexp": logsumexp,
        "to": to_dtype,
        "float": _float,
        "double": _double,
        "detach": _identity,
        "contiguous": _identity,
        "learning.networks.tanh_ratio": tanh_ratio,
        "learning.networks.tanh_ball": tanh_ball,
    }
    funcs: dict[Any, Any] = {
        tf.linear: linear,
        tf.relu: relu,
        torch.relu: relu,
        tf.softplus: softplus,
        tf.sigmoid: sigmoid,
        torch.sigmoid: sigmoid,
        torch.tanh: tanh,
        tf.tanh: tanh,
        torch.exp: exp,
        torch.log: log,
        torch.sqrt: sqrt,
        torch.cos: cos,
        torch.sin: sin,
        torch.tan: tan,
        torch.abs: absolute,
        torch.square: square,
        torch.clamp: clamp,
        torch.clip: clamp,
        torch.cat: cat,
        torch.concat: cat,
        torch.stack: stack,
        torch.where: where,
        torch.zeros_like: zeros_like,
        torch.ones_like: ones_like,
        torch.full_like: full_like,
        torch.add: add,
        torch.sub: sub,
        torch.mul: mul,
        torch.div: div,
        torch.neg: neg,
        torch.pow: power,
        torch.matmul: matmul,
        torch.sum: sum_,
        torch.amin: amin,
        torch.amax: amax,
        torch.min: minimum_,
        torch.max: maximum_,
        torch.minimum: lambda a, b: _pairwise(a, b, True),
        torch.maximum: lambda a, b: _pairwise(a, b, False),
        torch.logsumexp: logsumexp,
        torch.unsqueeze: unsqueeze,
        torch.squeeze: squeeze,
        torch.index_select: index_select,
        T.add: add,
        T.__add__: add,
        T.__radd__: lambda a, b: add(b, a),
        T.sub: sub,
        T.__sub__: sub,
        T.__rsub__: lambda a, b: sub(b, a),
        T.mul: mul,
        T.__mul__: mul,
        T.__rmul__: lambda a, b: mul(b, a),
        T.div: div,
        T.__truediv__: div,
        T.__rtruediv__: lambda a, b: div(b, a),
        T.__matmul__: matmul,
        T.matmul: matmul,
        T.index_copy: index_copy,
        T.__gt__: gt,
        T.__lt__: lt,
        T.__ge__: ge,
        T.__le__: le,
    }
    RULES.update(table)
    RULES.update(funcs)
    affine.register(sys.modules[__name__])
    structural: tuple[Any, ...] = (
        neg,
        getitem,
        index_select,
        cat,
        stack,
        unsqueeze,
        squeeze,
        _identity,
    )
    forms: dict[Any, Any] = {rule: _on_forms(rule) for rule in structural}
    forms[tanh] = lambda out, x: affine.monotone_forms(out, x, TANH)
    forms[sigmoid] = lambda out, x: affine.monotone_forms(out, x, SIGMOID)
    forms[softplus] = _softplus_forms
    affine.FORM_RULES.update(forms)
