"""The three networks of docs/design.md §3, each mapping raw tensors to raw outputs.

- ``DynamicsNet`` F_θ(x (N,n), u (N,m)) -> ẋ (N,n): MLP 4×128, tanh;
- ``PolicyNet`` π_θ(x (N,n)) -> u (N,m): MLP 2×128, ReLU;
- ``BarrierNet`` h_θ(x (N,n), u (N,m)) -> h (N,): MLP 4×128, ReLU (the paper) or
  Softplus / tanh (smooth ∂h/∂u); h ≥ 0 means safe; optionally capped,
  h = min(ĥ, c) (``BarrierNet.cap``, ``capped_barrier``).

Normalization lives inside each module as buffers (saved in its state dict):
inputs are standardized with the training data's mean and standard deviation,
outputs are de-standardized, so a caller never sees normalized values. State
coordinates listed in ``angle_indices`` enter as (cos, sin), which makes every
network 2π-periodic in them. The standard deviation a feature is divided by is at least
``FEATURE_STD_FLOOR`` times the feature's range: 2 for a cos or a sin, and, given
``FeatureSpans``, the state box's width for a coordinate and the input box's for an
input. Dividing a feature that hardly moves in the data (the cos of an angle that stays
near 0, a yaw rate the expert never excites: spread ~1e-4) by its own spread would
multiply every change of it, and every rounding error carried along it, by ~1e4.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn
from torch.overrides import (
    handle_torch_function,
    has_torch_function_unary,
    has_torch_function_variadic,
)

from safefilter.torch_models import jvp
from solvers._validate import as_positive_float
from solvers.exceptions import ProblemError

FEATURE_STD_FLOOR = 0.0025
"""Least standard deviation a feature is standardized with, as a fraction of its range."""


@dataclass(frozen=True)
class FeatureSpans:
    """The ranges of the raw coordinates: ``state`` (n,) the state box's widths, ``input``
    (m,) the input box's (units of x and u); the floors of the standardization."""

    state: tuple[float, ...]
    input: tuple[float, ...]


__all__ = [
    "FEATURE_STD_FLOOR",
    "FeatureSpans",
    "MLP",
    "DynamicsNet",
    "PolicyNet",
    "BarrierNet",
    "build_network",
    "capped_barrier",
    "check_cap",
    "state_shapes",
    "check_state_shapes",
    "NETWORKS",
]

_ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU, "softplus": nn.Softplus}


class MLP(nn.Module):
    """Fully connected network ``in_dim -> hidden... -> out_dim`` with one activation."""

    def __init__(self, in_dim: int, out_dim: int, hidden: tuple[int, ...], activation: str):
        super().__init__()
        if activation not in _ACTIVATIONS:
            raise ProblemError(
                f"activation must be one of {sorted(_ACTIVATIONS)}, got {activation!r}"
            )
        layers: list[nn.Module] = []
        width = in_dim
        for h in hidden:
            layers += [nn.Linear(width, h), _ACTIVATIONS[activation]()]
            width = h
        layers.append(nn.Linear(width, out_dim))
        self.net = nn.Sequential(*layers)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.net(z)

    def tangent(self, z: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``MLP(z)`` (N, out) and its directional derivative ``J(z)·t`` (N, out).

        One forward pass carrying the tangent: a Linear layer maps t ↦ W t, an
        activation σ maps t ↦ σ'(a) ⊙ t at its argument a, with the derivatives
        autograd uses (ReLU: 1 where a > 0, else 0; tanh: 1 − tanh²(a); Softplus:
        sigmoid(βa), 1 above its threshold). About two forward passes, against about
        four for the double-backward product, and differentiable like any torch code.
        """
        # the activations' own backward kernels (what autograd runs): one fused pass
        # each, where spelling σ' out (compare, cast, multiply) takes about 4×
        aten = torch.ops.aten
        for layer in self.net:
            if isinstance(layer, nn.Linear):
                z = layer(z)
                t = nn.functional.linear(t, layer.weight)
            elif isinstance(layer, nn.ReLU):
                t = aten.threshold_backward(t, z, 0)
                z = torch.relu(z)
            elif isinstance(layer, nn.Tanh):
                z = torch.tanh(z)
                t = aten.tanh_backward(t, z)
            elif isinstance(layer, nn.Softplus):
                t = aten.softplus_backward(t, z, layer.beta, layer.threshold)
                z = layer(z)
            else:  # a layer this pass does not know: not built by this class
                raise ProblemError(f"MLP.tangent: no tangent rule for {type(layer).__name__}")
        return z, t


class _Features(nn.Module):
    """Raw (x[, u]) -> standardized features, angles as (cos, sin)."""

    plain: torch.Tensor
    angles: torch.Tensor
    mean: torch.Tensor
    std: torch.Tensor

    def __init__(self, state_dim: int, input_dim: int, angle_indices: tuple[int, ...]):
        super().__init__()
        bad = [i for i in angle_indices if not 0 <= i < state_dim]
        if bad:
            raise ProblemError(f"angle_indices {bad} out of range for state_dim={state_dim}")
        self.state_dim = state_dim
        self.input_dim = input_dim
        self.angle_indices = tuple(int(i) for i in angle_indices)
        plain = [i for i in range(state_dim) if i not in self.angle_indices]
        self.register_buffer("plain", torch.tensor(plain, dtype=torch.long), persistent=False)
        self.register_buffer(
            "angles", torch.tensor(self.angle_indices, dtype=torch.long), persistent=False
        )
        self.dim = len(plain) + 2 * len(self.angle_indices) + input_dim
        self.register_buffer("mean", torch.zeros(self.dim))
        self.register_buffer("std", torch.ones(self.dim))

    def raw(self, x: torch.Tensor, u: torch.Tensor | None = None) -> torch.Tensor:
        parts = [x.index_select(-1, self.plain)]
        if self.angle_indices:
            a = x.index_select(-1, self.angles)
            parts += [torch.cos(a), torch.sin(a)]
        if u is not None:
            parts.append(u)
        return torch.cat(parts, dim=-1)

    def forward(self, x: torch.Tensor, u: torch.Tensor | None = None) -> torch.Tensor:
        return (self.raw(x, u) - self.mean) / self.std

    def tangent(self, x: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Features of x (N, n) (no input part) and their derivative along v (N, n):
        plain coordinates carry v, an angle a carries (−sin a, cos a)·v_a, all over std."""
        parts = [v.index_select(-1, self.plain)]
        if self.angle_indices:
            a = x.index_select(-1, self.angles)
            va = v.index_select(-1, self.angles)
            parts += [-torch.sin(a) * va, torch.cos(a) * va]
        return self(x), torch.cat(parts, dim=-1) / self.std

    def fit(
        self, x: torch.Tensor, u: torch.Tensor | None = None, spans: FeatureSpans | None = None
    ) -> None:
        """Mean and standard deviation of the raw features of x (N, n)[, u (N, m)]; the
        deviation at least 1e-6 and ``FEATURE_STD_FLOOR`` times the feature's range (2
        for cos and sin; with ``spans``, the box's width for a coordinate or an input)."""
        z = self.raw(x, u)
        rng = torch.zeros(z.shape[1], dtype=z.dtype, device=z.device)
        first = len(self.plain)
        rng[first : first + 2 * len(self.angle_indices)] = 2.0
        if spans is not None:
            rng[:first] = _widths("state", spans.state, self.state_dim, z).index_select(
                0, self.plain
            )
            if u is not None:
                rng[first + 2 * len(self.angle_indices) :] = _widths(
                    "input", spans.input, self.input_dim, z
                )
        floor = torch.clamp(FEATURE_STD_FLOOR * rng, min=1e-6)
        self.mean.copy_(z.mean(0))
        self.std.copy_(torch.maximum(z.std(0), floor))


def _widths(name: str, widths: tuple[float, ...], size: int, like: torch.Tensor) -> torch.Tensor:
    """``FeatureSpans.<name>`` as a tensor like ``like`` (size,); ``ProblemError`` otherwise."""
    t = torch.as_tensor(widths, dtype=like.dtype, device=like.device)
    if t.shape != (size,):
        raise ProblemError(f"spans.{name} must hold {size} widths, got {tuple(t.shape)}")
    return t


def _check_batch(name: str, t: torch.Tensor, dim: int) -> None:
    if t.dim() != 2 or t.shape[1] != dim:
        raise ProblemError(f"{name} must have shape (N, {dim}), got {tuple(t.shape)}")


class DynamicsNet(nn.Module):
    """F_θ(x, u) = μ_f + σ_f ⊙ MLP(features(x, u)), (N, n) in state units per second."""

    kind = "dynamics"
    out_mean: torch.Tensor
    out_std: torch.Tensor

    def __init__(
        self,
        state_dim: int,
        input_dim: int,
        hidden: tuple[int, ...] = (128,) * 4,
        activation: str = "tanh",
        angle_indices: tuple[int, ...] = (),
    ):
        super().__init__()
        self.state_dim, self.input_dim = int(state_dim), int(input_dim)
        self.hidden, self.activation = tuple(int(h) for h in hidden), activation
        self.features = _Features(self.state_dim, self.input_dim, tuple(angle_indices))
        self.mlp = MLP(self.features.dim, self.state_dim, self.hidden, activation)
        self.register_buffer("out_mean", torch.zeros(self.state_dim))
        self.register_buffer("out_std", torch.ones(self.state_dim))

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        _check_batch("x", x, self.state_dim)
        _check_batch("u", u, self.input_dim)
        return self.out_mean + self.out_std * self.mlp(self.features(x, u))

    def fit_normalization(
        self,
        x: torch.Tensor,
        u: torch.Tensor,
        xdot: torch.Tensor,
        spans: FeatureSpans | None = None,
    ) -> None:
        """Standardize with samples x (N,n), u (N,m) and ẋ estimates (N,n) (``spans``:
        the floors of ``_Features.fit``)."""
        with torch.no_grad():
            self.features.fit(x, u, spans)
            self.out_mean.copy_(xdot.mean(0))
            self.out_std.copy_(xdot.std(0).clamp(min=1e-6))

    def architecture(self) -> dict[str, Any]:
        """JSON-able constructor arguments."""
        return _arch(self)


def soft_knee_saturation(z: torch.Tensor, radius: float, knee: float = 0.0) -> torch.Tensor:
    """Radial saturation of z (..., m): ``ψ(‖z‖) z/‖z‖`` with ψ(s) = s for s ≤ a and
    ψ(s) = a + (r − a)·tanh((s − a)/(r − a)) above, a = knee·r: direction kept,
    ‖output‖ < r, identity inside the knee, C¹ at it. knee = 0 is r·tanh(s/r)."""
    r = float(radius)
    a = float(knee) * r
    norm = torch.sqrt((z * z).sum(-1, keepdim=True) + 1e-12)
    if a == 0.0:
        return z * tanh_ratio(norm / r)
    bent = a + (r - a) * torch.tanh((norm - a) / (r - a))
    return z * torch.where(norm > a, bent / norm, torch.ones_like(norm))


def tanh_ratio(s: torch.Tensor) -> torch.Tensor:
    """``tanh(s)/s`` elementwise for s > 0 (in (0, 1], decreasing).

    Written as one function, overridable through torch's ``__torch_function__``
    protocol, so that bound propagation (the verifier's ``Jet``) can bound it as one
    function: its pieces ``tanh(s)`` and ``1/s`` bounded apart lose everything near 0.
    """
    if has_torch_function_unary(s):
        return handle_torch_function(tanh_ratio, (s,), s)
    return torch.tanh(s) / s


def tanh_ball(z: torch.Tensor, radius: torch.Tensor | float) -> torch.Tensor:
    """``c·tanh(‖z‖/c)·z/‖z‖`` (radius c may be a tensor broadcasting against ‖z‖);
    its norm is below c. Overridable like ``tanh_ratio``, so a bound can use that."""
    if has_torch_function_variadic(z, radius):
        return handle_torch_function(tanh_ball, (z, radius), z, radius)
    norm = torch.sqrt((z * z).sum(-1, keepdim=True) + 1e-12)
    return z * tanh_ratio(norm / radius)


def priority_saturation(
    z: torch.Tensor, radius: float, priority: tuple[int, ...], fraction: float
) -> torch.Tensor:
    """Saturate z (..., m) into the ball ‖·‖ < r, the ``priority`` coordinates first.

    With z = (z_p, z_o): ``p = a·tanh(‖z_p‖/a)·z_p/‖z_p‖``, a = ``fraction``·r, then
    ``o = b·tanh(‖z_o‖/b)·z_o/‖z_o‖`` with the radius left over, b = √(r² − ‖p‖²). The
    priority inputs keep their value while it is small against a; the others give way.
    [choice] On the vehicle the steering δ alone sets the path's curvature tan δ / L:
    a radial saturation of the expert's (v, δ) ≈ (2, 0.8) keeps its direction in input
    space and so cuts δ to ~0.17 (turning radius 0.18 → 0.6 m), and the car circles
    the goal; keeping δ and slowing down follows the expert's path.
    """
    r, a = float(radius), float(fraction) * float(radius)
    m = z.shape[-1]
    keep = torch.as_tensor(priority, dtype=torch.long, device=z.device)
    rest = torch.as_tensor([i for i in range(m) if i not in priority], dtype=torch.long)
    rest = rest.to(z.device)
    p = tanh_ball(z.index_select(-1, keep), a)
    b = torch.sqrt(r * r - (p * p).sum(-1, keepdim=True))
    o = tanh_ball(z.index_select(-1, rest), b)
    return torch.zeros_like(z).index_copy(-1, keep, p).index_copy(-1, rest, o)


class PolicyNet(nn.Module):
    """π_θ(x) = sat(μ_u + σ_u ⊙ MLP(features(x))), (N, m) in input units.

    ``saturation`` r (optional) bounds the output smoothly, ``‖π_θ‖ < r``: the expert
    ignores U, and tracking a policy far outside U makes u̇ so large that the
    zero-order-hold step leaves U between samples (see learning.training). With the
    knee a = ``saturation_knee``·r the output is untouched up to ‖z‖ = a and bends
    smoothly (C¹) toward r above it (``soft_knee_saturation``); a = 0 is r·tanh(‖z‖/r).
    With ``saturation_priority`` (input indices) the saturation is
    ``priority_saturation`` instead: those inputs first, within
    ``saturation_priority_fraction``·r, the rest in the radius left (knee 0 only).
    """

    kind = "policy"
    out_mean: torch.Tensor
    out_std: torch.Tensor

    def __init__(
        self,
        state_dim: int,
        input_dim: int,
        hidden: tuple[int, ...] = (128,) * 2,
        activation: str = "relu",
        angle_indices: tuple[int, ...] = (),
        saturation: float | None = None,
        saturation_knee: float = 0.0,
        saturation_priority: tuple[int, ...] = (),
        saturation_priority_fraction: float = 0.8,
    ):
        super().__init__()
        self.state_dim, self.input_dim = int(state_dim), int(input_dim)
        priority = tuple(sorted({int(i) for i in saturation_priority}))
        if priority and not (
            all(0 <= i < self.input_dim for i in priority) and len(priority) < self.input_dim
        ):
            raise ProblemError(
                f"saturation_priority must be input indices in [0, {self.input_dim}) leaving "
                f"at least one input out, got {saturation_priority!r}"
            )
        if priority and float(saturation_knee) != 0.0:
            raise ProblemError("saturation_priority needs saturation_knee = 0 (tanh form)")
        if not (0.0 < float(saturation_priority_fraction) < 1.0):
            raise ProblemError(
                "saturation_priority_fraction must lie in (0, 1), got "
                f"{saturation_priority_fraction!r}"
            )
        self.saturation_priority = priority
        self.saturation_priority_fraction = float(saturation_priority_fraction)
        self.hidden, self.activation = tuple(int(h) for h in hidden), activation
        if saturation is not None and not (float(saturation) > 0):
            raise ProblemError(f"saturation must be None or a positive radius, got {saturation}")
        if not (0.0 <= float(saturation_knee) < 1.0):
            raise ProblemError(f"saturation_knee must lie in [0, 1), got {saturation_knee}")
        self.saturation = None if saturation is None else float(saturation)
        self.saturation_knee = float(saturation_knee)
        self.features = _Features(self.state_dim, 0, tuple(angle_indices))
        self.mlp = MLP(self.features.dim, self.input_dim, self.hidden, activation)
        self.register_buffer("out_mean", torch.zeros(self.input_dim))
        self.register_buffer("out_std", torch.ones(self.input_dim))

    def raw(self, x: torch.Tensor) -> torch.Tensor:
        """The regression output, before the optional saturation (N, m)."""
        _check_batch("x", x, self.state_dim)
        return self.out_mean + self.out_std * self.mlp(self.features(x))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.saturate(self.raw(x))

    def jvp(self, x: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``π_θ(x)`` (N, m) and ``(∂π_θ/∂x)(x)·v`` (N, m) for x, v (N, n).

        The features and the MLP carry the tangent forward (``MLP.tangent``); the
        saturation, a function of the m outputs only, is differentiated by
        ``safefilter.torch_models.jvp`` on that small graph. As that function, the
        results are part of the graph only when grad mode is on and x or v requires
        grad; v is taken in x's dtype.
        """
        _check_batch("x", x, self.state_dim)
        _check_batch("v", v, self.state_dim)
        # as safefilter.torch_models.jvp: part of the graph only when x or v asks for it
        outer = torch.is_grad_enabled() and (x.requires_grad or v.requires_grad)
        with torch.set_grad_enabled(outer):
            f, tf = self.features.tangent(x, v.to(x.dtype))
            y, ty = self.mlp.tangent(f, tf)
            z, tz = self.out_mean + self.out_std * y, self.out_std * ty
        if self.saturation is None:
            return z, tz
        return jvp(self.saturate, z, tz)

    def saturate(self, z: torch.Tensor) -> torch.Tensor:
        """The optional saturation of the regression output z (N, m)."""
        if self.saturation is None:
            return z
        if self.saturation_priority:
            return priority_saturation(
                z, self.saturation, self.saturation_priority, self.saturation_priority_fraction
            )
        return soft_knee_saturation(z, self.saturation, self.saturation_knee)

    def fit_normalization(
        self, x: torch.Tensor, u: torch.Tensor, spans: FeatureSpans | None = None
    ) -> None:
        """Standardize with expert states x (N,n) and inputs u (N,m) (``spans``: the
        floors of ``_Features.fit``)."""
        with torch.no_grad():
            self.features.fit(x, None, spans)
            self.out_mean.copy_(u.mean(0))
            self.out_std.copy_(u.std(0).clamp(min=1e-6))

    def architecture(self) -> dict[str, Any]:
        """JSON-able constructor arguments."""
        return _arch(self)


class BarrierNet(nn.Module):
    """h_θ(x, u) = min(ĥ, c), ĥ = scale · MLP(features(x, u)), (N,); h ≥ 0 safe.

    ``cap`` c > 0 (units of h; None: no cap, h = ĥ). The cap leaves S = {h ≥ 0} =
    {ĥ ≥ 0} as it is. Where ĥ > c, h is the constant c, so ∂h/∂x = ∂h/∂u = 0 and the
    ICBF condition reads 0 ≥ −γ(c), true for every class-K γ: the condition has to hold
    only on {ĥ ≤ c}, which holds ∂S, and a certificate proves it on any cell where
    ĥ ≥ c from the bounds of ĥ's value alone (docs/design.md §7.2, "Capped barrier").
    """

    kind = "barrier"
    out_scale: torch.Tensor

    def __init__(
        self,
        state_dim: int,
        input_dim: int,
        hidden: tuple[int, ...] = (128,) * 4,
        activation: str = "relu",
        angle_indices: tuple[int, ...] = (),
        cap: float | None = None,
    ):
        super().__init__()
        self.state_dim, self.input_dim = int(state_dim), int(input_dim)
        self.hidden, self.activation = tuple(int(h) for h in hidden), activation
        self.features = _Features(self.state_dim, self.input_dim, tuple(angle_indices))
        self.mlp = MLP(self.features.dim, 1, self.hidden, activation)
        self.register_buffer("out_scale", torch.ones(()))
        self.cap = check_cap(cap)

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        _check_batch("x", x, self.state_dim)
        _check_batch("u", u, self.input_dim)
        h = self.out_scale * self.mlp(self.features(x, u))[:, 0]
        return h if self.cap is None else torch.clamp(h, max=self.cap)

    def fit_normalization(
        self,
        x: torch.Tensor,
        u: torch.Tensor,
        scale: float = 1.0,
        spans: FeatureSpans | None = None,
    ) -> None:
        """Standardize with samples x (N,n), u (N,m); ``scale`` sets the units of h
        (``spans``: the floors of ``_Features.fit``)."""
        with torch.no_grad():
            self.features.fit(x, u, spans)
            self.out_scale.fill_(float(scale))

    def architecture(self) -> dict[str, Any]:
        """JSON-able constructor arguments."""
        return _arch(self)


def check_cap(cap: Any) -> float | None:
    """``cap`` as a finite float c > 0 (units of h; a cap ≤ 0 would change the safe set
    {h ≥ 0}), or None for no cap; anything else raises ProblemError naming ``cap``."""
    return None if cap is None else as_positive_float("cap", cap, "units of h")


def capped_barrier(barrier: BarrierNet, cap: float | None) -> BarrierNet:
    """A copy of ``barrier`` with h = min(ĥ, cap) (``BarrierNet``); the original is kept."""
    if not isinstance(barrier, BarrierNet):
        raise ProblemError(f"barrier must be a BarrierNet, got {type(barrier).__name__}")
    out = copy.deepcopy(barrier)
    out.cap = check_cap(cap)
    return out


NETWORKS: dict[str, type[nn.Module]] = {
    "dynamics": DynamicsNet,
    "policy": PolicyNet,
    "barrier": BarrierNet,
}


def _arch(module: Any) -> dict[str, Any]:
    extra = (
        {
            "saturation": module.saturation,
            "saturation_knee": module.saturation_knee,
            "saturation_priority": list(module.saturation_priority),
            "saturation_priority_fraction": module.saturation_priority_fraction,
        }
        if module.kind == "policy"
        else {"cap": module.cap}
        if module.kind == "barrier" and module.cap is not None
        else {}
    )
    return {
        **extra,
        "kind": module.kind,
        "state_dim": module.state_dim,
        "input_dim": module.input_dim,
        "hidden": list(module.hidden),
        "activation": module.activation,
        "angle_indices": list(module.features.angle_indices),
    }


def _positive_int(value: Any, field: str, source: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ProblemError(f"{source}: {field} must be a positive integer, got {value!r}")
    return value


def state_shapes(arch: dict[str, Any], source: str = "architecture") -> dict[str, tuple[int, ...]]:
    """The tensor shapes of the state dict of the network ``arch`` describes.

    Checks the fields that fix the sizes (``kind``, ``state_dim``, ``input_dim``,
    ``hidden``, ``angle_indices``) without allocating anything; a bad value raises
    ProblemError naming ``source`` and the field.
    """
    if not isinstance(arch, dict):
        raise ProblemError(f"{source}: the architecture must be a JSON object, got {arch!r}")
    kind = arch.get("kind")
    if kind not in NETWORKS:
        raise ProblemError(f"{source}: kind must be one of {sorted(NETWORKS)}, got {kind!r}")
    n = _positive_int(arch.get("state_dim"), "state_dim", source)
    m = _positive_int(arch.get("input_dim"), "input_dim", source)
    hidden = arch.get("hidden")
    if not isinstance(hidden, (list, tuple)):
        raise ProblemError(f"{source}: hidden must be a list of layer widths, got {hidden!r}")
    widths = [_positive_int(h, f"hidden[{i}]", source) for i, h in enumerate(hidden)]
    angles = arch.get("angle_indices", [])
    if not isinstance(angles, (list, tuple)) or not all(
        isinstance(i, int) and not isinstance(i, bool) and 0 <= i < n for i in angles
    ):
        raise ProblemError(
            f"{source}: angle_indices must be state indices in [0, {n}), got {angles!r}"
        )
    plain = sum(1 for i in range(n) if i not in set(angles))
    in_dim = plain + 2 * len(angles) + (0 if kind == "policy" else m)
    out_dim = {"dynamics": n, "policy": m, "barrier": 1}[kind]
    shapes: dict[str, tuple[int, ...]] = {
        "features.mean": (in_dim,),
        "features.std": (in_dim,),
    }
    width = in_dim
    for i, h in enumerate([*widths, out_dim]):
        shapes[f"mlp.net.{2 * i}.weight"] = (h, width)
        shapes[f"mlp.net.{2 * i}.bias"] = (h,)
        width = h
    if kind == "barrier":
        shapes["out_scale"] = ()
    else:
        shapes["out_mean"] = (out_dim,)
        shapes["out_std"] = (out_dim,)
    return shapes


def check_state_shapes(
    arch: dict[str, Any], state: dict[str, Any], source: str = "architecture"
) -> None:
    """Raise ProblemError unless ``state`` (a state dict) has the tensors ``arch`` implies.

    The message names ``source``, the architecture field that disagrees and what the
    state dict holds, so a wrong or tampered file fails before any network is built.
    """
    want = state_shapes(arch, source)
    missing = sorted(set(want) - set(state))
    extra = sorted(set(state) - set(want))
    if missing or extra:
        raise ProblemError(
            f"{source}: hidden={arch.get('hidden')!r} does not match the weights: the "
            f"architecture expects the tensors {sorted(want)}, the state dict has "
            f"{sorted(state)} (missing {missing}, unexpected {extra})"
        )
    n_hidden = len(arch["hidden"])
    for key, shape in want.items():
        got = tuple(getattr(state[key], "shape", ()))
        if got == shape:
            continue
        field = "state_dim/input_dim"
        if key.startswith("features."):
            field = "state_dim/input_dim/angle_indices"
        elif key.startswith("mlp.net."):
            layer = int(key.split(".")[2]) // 2
            rows_differ = got[:1] != shape[:1]
            if not rows_differ:  # the input width of this layer
                layer -= 1
            if 0 <= layer < n_hidden:
                field = f"hidden[{layer}]"
            elif layer < 0:
                field = "state_dim/input_dim/angle_indices"
        raise ProblemError(
            f"{source}: {field} does not match the weights: the architecture expects "
            f"{key} of shape {shape}, the state dict has {got}"
        )


def build_network(arch: dict[str, Any]) -> nn.Module:
    """A fresh network from its ``architecture()`` dict (its sizes checked first)."""
    state_shapes(arch)
    try:
        cls = NETWORKS[arch["kind"]]
        extra = (
            {
                "saturation": arch.get("saturation"),
                "saturation_knee": float(arch.get("saturation_knee", 0.0)),
                "saturation_priority": tuple(arch.get("saturation_priority", ())),
                "saturation_priority_fraction": float(
                    arch.get("saturation_priority_fraction", 0.8)
                ),
            }
            if arch["kind"] == "policy"
            else {"cap": arch.get("cap")}
            if arch["kind"] == "barrier"
            else {}
        )
        return cls(  # type: ignore[call-arg]
            int(arch["state_dim"]),
            int(arch["input_dim"]),
            tuple(arch["hidden"]),
            str(arch["activation"]),
            tuple(arch.get("angle_indices", ())),
            **extra,
        )
    except (KeyError, TypeError, ValueError) as err:
        raise ProblemError(f"not a valid network architecture {arch!r}: {err}") from err
