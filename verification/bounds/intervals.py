"""Interval arithmetic on torch tensors, widened outward so rounding cannot shrink a bound.

An interval is a pair of float64 tensors ``(lo, hi)`` of one shape with
``lo ≤ hi`` elementwise (±inf allowed). Every function here returns an
enclosure of the exact real-valued result, widened outward after rounding:

* one IEEE-754 operation (``+ − × ÷ √``) errs by at most ``u = 2⁻⁵³`` of its
  result, so ``widen`` moves each end out by ``REL·|end| + TINY``, with
  ``REL = 64 u`` (room for the few ulps of a library's ``tanh``, ``exp``, ``cos``,
  which are not correctly rounded) and ``TINY = 1e-300`` for underflow;
* a sum of k terms errs by at most ``γ_k Σ|terms|`` with ``γ_k = k u / (1 − k u)``
  (Higham, *Accuracy and Stability of Numerical Algorithms*, §3.1), in any order
  of summation, FMA or not: ``widen_sum`` moves the ends out by ``2 γ_{k+2}``
  times a bound on that magnitude.

A product of intervals containing ``0 × ∞`` gives ``[−∞, ∞]``, never NaN.
Written by hand: no maintained torch library offers outward-rounded interval
arithmetic with the first-order bounds (``verification.bounds.jet``) built on it.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch

__all__ = [
    "REL",
    "SUBNORMAL_WEIGHT_LIMIT",
    "TINY",
    "flush_subnormals",
    "UNIT_ROUNDOFF",
    "constant",
    "gamma_k",
    "hull",
    "imul",
    "isquare",
    "mignitude",
    "magnitude",
    "widen",
    "widen_by",
]

UNIT_ROUNDOFF = 2.0**-53
"""u: the unit roundoff of float64."""

REL = 64 * UNIT_ROUNDOFF
"""Relative outward widening after one elementary operation or function (≈ 7.1e-15)."""

TINY = 1e-300
"""Absolute outward widening (covers underflow to zero and subnormal results)."""

SUBNORMAL_WEIGHT_LIMIT = 1e7
"""``flush_subnormals`` is sound while every sum's absolute weights (Σ|w| of a Linear
row, of a Jacobian product) stay below this: the flushes then move a result by less
than ``SUBNORMAL_WEIGHT_LIMIT · 2⁻¹⁰²² ≈ 2.2e-301 < TINY``."""


@contextmanager
def flush_subnormals() -> Iterator[None]:
    """Within the block, the CPU flushes subnormal operands and results to zero.

    Bounds of wide boxes produce subnormals (a sigmoid derivative of −720, a product of
    two TINY widenings), and each costs the x86 CPU a microcode assist: a batch of
    boxes of a softplus barrier ran 80× slower. A flush moves an operand or result by
    less than 2⁻¹⁰²² ≈ 2.2e-308, which the TINY widening of each result covers (see
    ``SUBNORMAL_WEIGHT_LIMIT``). The mode is switched off again on leaving (torch has
    no getter for it; off is its default)."""
    supported = torch.set_flush_denormal(True)
    try:
        yield
    finally:
        if supported:
            torch.set_flush_denormal(False)


def constant(a: object, device: torch.device) -> torch.Tensor:
    """A constant (a tensor or a number) as a float64 tensor on ``device`` (float64 and
    float32 values convert exactly)."""
    if isinstance(a, torch.Tensor):
        return a.detach().to(device=device, dtype=torch.float64)
    return torch.as_tensor(a, dtype=torch.float64, device=device)


def gamma_k(k: int) -> float:
    """γ_k = k u / (1 − k u): the relative error bound of a k-term floating-point sum."""
    ku = k * UNIT_ROUNDOFF
    return ku / (1.0 - ku)


def widen(
    lo: torch.Tensor, hi: torch.Tensor, rel: float = REL
) -> tuple[torch.Tensor, torch.Tensor]:
    """``[lo − rel·|lo| − TINY, hi + rel·|hi| + TINY]`` (infinite ends stay infinite).

    The widening's own rounding moves an end by at most u of it, far less than rel.
    """
    return torch.add(lo, lo.abs(), alpha=-rel).sub_(TINY), torch.add(hi, hi.abs(), alpha=rel).add_(
        TINY
    )


def widen_by(
    lo: torch.Tensor, hi: torch.Tensor, slack: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``[lo − slack, hi + slack]`` after ``widen`` (slack ≥ 0, an error bound of the ends)."""
    lo, hi = widen(lo, hi)
    return lo.sub_(slack), hi.add_(slack)


def _no_nan(lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    bad = torch.isnan(lo) | torch.isnan(hi)
    if bool(bad.any()):
        lo = torch.where(bad, torch.full_like(lo, -torch.inf), lo)
        hi = torch.where(bad, torch.full_like(hi, torch.inf), hi)
    return lo, hi


def imul(
    alo: torch.Tensor, ahi: torch.Tensor, blo: torch.Tensor, bhi: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """[a]·[b] (broadcasting): the min and max of the four end products, widened.

    ``0 × ±∞`` (NaN in IEEE arithmetic) makes the product ``[−∞, ∞]``.
    """
    p1, p2, p3, p4 = alo * blo, alo * bhi, ahi * blo, ahi * bhi
    lo = torch.minimum(torch.minimum(p1, p2), torch.minimum(p3, p4))
    hi = torch.maximum(torch.maximum(p1, p2), torch.maximum(p3, p4))
    nan = torch.isnan(p1) | torch.isnan(p2) | torch.isnan(p3) | torch.isnan(p4)
    if bool(nan.any()):
        lo = torch.where(nan, torch.full_like(lo, -torch.inf), lo)
        hi = torch.where(nan, torch.full_like(hi, torch.inf), hi)
    return widen(lo, hi)


def isquare(lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """[a]² ⊂ [0, ∞): ``[mig², mag²]`` (tighter than [a]·[a] when 0 ∈ [a])."""
    out_lo = mignitude(lo, hi) ** 2
    out_hi = magnitude(lo, hi) ** 2
    return widen(out_lo, out_hi)


def magnitude(lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """max |a| over [a]."""
    return torch.maximum(lo.abs(), hi.abs())


def mignitude(lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """min |a| over [a] (0 when the interval contains 0)."""
    zero = torch.zeros_like(lo)
    return torch.where(lo > 0, lo, torch.where(hi < 0, -hi, zero))


def hull(
    alo: torch.Tensor, ahi: torch.Tensor, blo: torch.Tensor, bhi: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The smallest interval holding [a] and [b]."""
    return _no_nan(torch.minimum(alo, blo), torch.maximum(ahi, bhi))
