"""The sampled-data margin: the ICBF condition tightened for a filter that runs every Δt.

Background: docs/design.md §2.3 (and §1 for the condition itself).

The filter enforces the continuous-time condition (docs/design.md §1) only at the
sampling instants ``t_k = kΔt``, and applies ``u_{k+1} = u_k + Δt w`` (``w = φ + v``)
for the whole period. Two things move between samples.

**ψ drifts.** With ``z = (x, u)`` (n + m,) and

    ψ_w(z) = ∂h/∂x(z)·F(x, u) + ∂h/∂u(z)·w + γ(h(z))          (units of h per second)

the filter asks for ``ψ_w(z_k) ≥ 0`` (the row ``pᵀv ≥ q``). Along the integral law's
own path ``z̃(t) = (x̃(t), u_k + (t − t_k) w)`` let ``L_j ≥ sup |∂ψ_w/∂z_j|`` and
``R_j ≥ sup |ż_j|`` on the operating region (``ż = (F(x, u), w)``). For
``τ ∈ [0, Δt]`` the mean-value theorem gives, coordinate by coordinate,

    |z̃_j(t_k + τ) − z_j(t_k)| ≤ τ R_j ≤ Δt R_j,
    ψ_w(z̃(t_k + τ)) ≥ ψ_w(z_k) − Σ_j L_j Δt R_j = ψ_w(z_k) − δ,
    δ = Δt Σ_j L_j R_j                                          (units of h per second).

**The input jumps.** The plant sees ``u_{k+1}`` from ``t_k`` on, not the ramp; on
the period ``|u_{k+1} − ũ(t)| ≤ Δt |w|``, so with ``H_j ≥ sup |∂h/∂u_j|``

    h(x(t), u_{k+1}) ≥ h(z̃(t)) − ε,     ε = Δt Σ_j H_j R_{n+j}      (units of h),

to first order in Δt (the states under the held and the ramped input differ by
``O(Δt² R_u)``, which ε does not cover).

**The tightened row.** The filter asks for ``ψ_w ≥ δ`` with ``γ(h)`` replaced by
``γ(h − ε)``, i.e. ``pᵀv ≥ q + δ + γ(h) − γ(h − ε)``. By the first bound
``ḣ ≥ −γ(h − ε)`` holds along ``z̃`` over the whole period, so (comparison lemma)
``h(z̃) ≥ ε`` once ``h(z_k) ≥ ε``; by the second, the plant's own
``h(x(t), u_{k+1}) ≥ 0`` between samples as well as at them. This is the
sampled-data argument of Breeden, Garg & Panagou (IEEE L-CSS 2022) applied to the
ICBF's augmented state, with the input's zero-order hold as the extra term ε.

**Cost.** At an equilibrium where a row is active (``ḣ = 0``) the condition reads
``γ(h − ε) = δ``: the state rests at ``h = ε + γ⁻¹(δ)`` inside the safe set instead
of on its boundary. For the adaptive cruise control (``h = ḃ + α b``, b the
headway, linear γ₀) the headway settles at ``b = (ε + δ/γ₀)/α`` instead of 0.

``SampledDataMargin(delta=δ, offset=ε)`` takes δ and ε themselves (one value, or
one per barrier row); ``SampledDataMargin(lipschitz=L, rates=R, input_gradient=H)``
computes them from bounds of the model. ``ACCBarrier.sampled_data_margin`` derives
L, R and H for the cruise control.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from solvers.exceptions import ProblemError

__all__ = ["SampledDataMargin"]


def _non_negative(name: str, value: Any, max_ndim: int) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ProblemError(
            f"SampledDataMargin {name} must be an array of floats, got {value!r}"
        ) from exc
    if array.size == 0 or not np.all(np.isfinite(array)) or np.any(array < 0):
        raise ProblemError(
            f"SampledDataMargin {name} must hold finite values >= 0, got {array.tolist()}"
        )
    if array.ndim > max_ndim:
        raise ProblemError(
            f"SampledDataMargin {name} must have at most {max_ndim} dimensions, got {array.shape}"
        )
    return array


def _per_row(name: str, value: np.ndarray, k: int) -> np.ndarray:
    """A scalar or (k,) array as (k,)."""
    if value.size == 1:
        return np.full(k, float(value.reshape(-1)[0]))
    if value.shape != (k,):
        raise ProblemError(
            f"SampledDataMargin gives {value.size} values of {name}; the barrier has k = {k} rows"
        )
    return np.array(value, dtype=float)


@dataclass(frozen=True, eq=False)
class SampledDataMargin:
    """The tightened row ``pᵀv ≥ q + δ + γ(h) − γ(h − ε)`` (see the module docstring).

    Attributes
    ----------
    delta : float or (k,) array or None
        δ ≥ 0 (units of h per second): how far ψ = ḣ + γ(h) may fall within a period.
    offset : float or (k,) array or None
        ε ≥ 0 (units of h): how far the input's zero-order hold may lower h; with
        ``delta`` given, None is 0.
    lipschitz : (n + m,) or (k, n + m) array or None
        ``L_j ≥ sup |∂ψ_w/∂z_j|`` over z = (x, u), per row when two-dimensional
        (units of h per second per unit of z_j).
    rates : (n + m,) array or None
        ``R_j ≥ sup |ż_j|`` (units of z_j per second): the model's speeds, then the
        largest input rate ``|φ + v|`` per input.
    input_gradient : (m,) or (k, m) array or None
        ``H_j ≥ sup |∂h/∂u_j|`` (units of h per unit of u_j); None is 0 (no ε).

    Give either ``delta`` (with ``offset``) or ``lipschitz`` with ``rates`` (and
    ``input_gradient``); then ``δ = Δt L·R`` and ``ε = Δt H·R_u``.
    """

    delta: Any = None
    offset: Any = None
    lipschitz: Any = None
    rates: Any = None
    input_gradient: Any = None

    def __post_init__(self) -> None:
        by_bounds = any(v is not None for v in (self.lipschitz, self.rates, self.input_gradient))
        if (self.delta is None) == (not by_bounds) or (by_bounds and self.offset is not None):
            raise ProblemError(
                "SampledDataMargin takes either delta=δ (and offset=ε) or lipschitz=L with "
                "rates=R (and input_gradient=H)"
            )
        if self.delta is not None:
            object.__setattr__(self, "delta", _non_negative("delta", self.delta, 1))
            offset = 0.0 if self.offset is None else self.offset
            object.__setattr__(self, "offset", _non_negative("offset", offset, 1))
            return
        if self.lipschitz is None or self.rates is None:
            raise ProblemError("SampledDataMargin needs both lipschitz=L and rates=R")
        lipschitz = _non_negative("lipschitz", self.lipschitz, 2)
        rates = _non_negative("rates", self.rates, 1)
        if lipschitz.shape[-1] != rates.size:
            raise ProblemError(
                "SampledDataMargin lipschitz must have shape (n + m,) or (k, n + m) to match "
                f"rates (n + m,), got {lipschitz.shape} and {rates.shape}"
            )
        object.__setattr__(self, "lipschitz", lipschitz)
        object.__setattr__(self, "rates", rates)
        if self.input_gradient is not None:
            gradient = _non_negative("input_gradient", self.input_gradient, 2)
            if gradient.shape[-1] >= rates.size:
                raise ProblemError(
                    f"SampledDataMargin input_gradient must have shape (m,) or (k, m) with "
                    f"m < n + m = {rates.size}, got {gradient.shape}"
                )
            object.__setattr__(self, "input_gradient", gradient)

    def margins(self, dt: float, k: int, n: int, m: int) -> tuple[np.ndarray, np.ndarray]:
        """δ (k,) and ε (k,) for k barrier rows at period ``dt`` (s), x (n,), u (m,).

        Raises ``ProblemError`` when the given shapes do not fit k rows, x or u.
        """
        if not (math.isfinite(dt) and dt > 0):
            raise ProblemError(f"dt must be a finite positive float (seconds), got {dt}")
        if self.delta is not None:
            return _per_row("delta", self.delta, k), _per_row("offset", self.offset, k)
        if self.rates.size != n + m:
            raise ProblemError(
                f"SampledDataMargin rates must have shape (n + m,) = ({n + m},), "
                f"got {self.rates.shape}"
            )
        delta = _per_row("delta", dt * (self.lipschitz @ self.rates), k)
        if self.input_gradient is None:
            return delta, np.zeros(k)
        if self.input_gradient.shape[-1] != m:
            raise ProblemError(
                f"SampledDataMargin input_gradient must have shape (m,) or (k, m) with m = {m}, "
                f"got {self.input_gradient.shape}"
            )
        offset = _per_row("offset", dt * (self.input_gradient @ self.rates[n:]), k)
        return delta, offset
