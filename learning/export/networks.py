"""F_θ, h_θ and π_θ as CasADi expressions, read from the numpy adapters' weights.

The adapters of ``learning.fast_inference`` hold each network as float64 weights with
the input normalization and the output scaling folded into the end layers, and the
feature map (angles as cos, sin; docs/design.md §3)::

    r = (x_plain, cos x_angles, sin x_angles, u),   a_0 = r,
    a_l = σ(W_l a_{l−1} + b_l),   y = W_L a_{L−1} + b_L.

Here the same maps are written on CasADi MX symbols, with every weight matrix a dense
constant, so code generation emits one array and one matrix product per layer. The
Jacobians the filter needs (∂h/∂x, ∂h/∂u, ∂π/∂x·F) are left to CasADi's automatic
differentiation: nothing here is differentiated by hand.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from solvers.exceptions import ProblemError

__all__ = ["features", "fold_constant_transposes", "mlp", "policy_output"]

SOFTPLUS_THRESHOLD = 20.0
"""torch's ``Softplus(beta=1, threshold=20)``: linear above 20."""


def features(adapter_features: Any, x: ca.MX, u: ca.MX | None) -> ca.MX:
    """The raw feature vector (dim,) of a ``fast_inference._Features`` at symbols x (n,)
    and u (m,) (None for π_θ, which sees x only)."""
    plain = [int(i) for i in adapter_features.plain]
    angles = [int(i) for i in adapter_features.angles]
    parts = [x[i] for i in plain]
    parts += [ca.cos(x[i]) for i in angles]
    parts += [ca.sin(x[i]) for i in angles]
    if u is not None and adapter_features.m:
        parts.append(u)
    return ca.vertcat(*parts)


def _activation(kind: int, pre: ca.MX) -> ca.MX:
    if kind == 0:
        return ca.tanh(pre)
    if kind == 1:
        return ca.fmax(pre, 0.0)
    if kind == 2:
        # log1p(exp(·)) capped at the threshold: torch's softplus, and no overflow
        return ca.if_else(
            pre > SOFTPLUS_THRESHOLD,
            pre,
            ca.log1p(ca.exp(ca.fmin(pre, SOFTPLUS_THRESHOLD))),
        )
    raise ProblemError(f"unsupported activation code {kind} (tanh 0, relu 1, softplus 2)")


def mlp(network: Any, r: ca.MX) -> ca.MX:
    """``y = W_L σ(… σ(W_1 r + b_1) …) + b_L`` of a ``fast_inference._MLP`` at r (in,)."""
    weights = [np.asarray(w, dtype=float) for w in network.weights]
    biases = [np.asarray(b, dtype=float) for b in network.biases]
    if weights[0].shape[1] != r.shape[0]:
        raise ProblemError(
            f"the network takes {weights[0].shape[1]} features, the feature map gives {r.shape[0]}"
        )
    a = r
    for W, b in zip(weights[:-1], biases[:-1]):
        a = _activation(int(network._kind), ca.mtimes(ca.DM(W), a) + ca.DM(b))
    return ca.mtimes(ca.DM(weights[-1]), a) + ca.DM(biases[-1])


def _soft_ball(z: ca.MX, c: Any, knee: float) -> ca.MX:
    """``learning.networks.soft_knee_saturation`` of z with radius c (a number or an
    expression): ``ψ(s)·z/s``, s = √(‖z‖² + 1e-12), ψ(s) = a + w·tanh((s − a)/w) above
    a = knee·c, w = c − a; z itself below a."""
    s = ca.sqrt(ca.dot(z, z) + 1e-12)
    a = knee * c
    w = c - a
    psi = a + w * ca.tanh((s - a) / w)
    return ca.if_else(s <= a, 1.0, psi / s) * z


def policy_output(policy: Any, raw: ca.MX) -> ca.MX:
    """π_θ's saturation of its regression output raw (m,) (``NumpyPolicy``): none, radial
    (``soft_knee_saturation``) or priority first (``priority_saturation``)."""
    if policy.saturation is None:
        return raw
    r = float(policy.saturation)
    if not policy.priority:
        return _soft_ball(raw, r, float(policy.knee))
    keep = [int(i) for i in policy._keep]
    rest = [int(i) for i in policy._rest]
    p = _soft_ball(raw[keep], float(policy.fraction) * r, 0.0)
    b = ca.sqrt(r * r - ca.dot(p, p))
    o = _soft_ball(raw[rest], b, 0.0)
    parts: list[Any] = [None] * raw.shape[0]
    for j, i in enumerate(keep):
        parts[i] = p[j]
    for j, i in enumerate(rest):
        parts[i] = o[j]
    return ca.vertcat(*parts)


def fold_constant_transposes(symbols: list[ca.MX], expr: ca.MX) -> ca.MX:
    """``expr`` with every transpose of a constant matrix replaced by the transposed
    constant.

    [choice] Reverse-mode AD of ``W a`` needs ``Wᵀ``, and CasADi (3.6) keeps it as a
    transpose node evaluated at every call: for a 128×128 layer that strided copy costs
    more than the product itself (h_θ's gradient: ~10× slower in the generated C). The
    folded graph computes the same products on constants transposed once, here.
    """
    probe = ca.Function("fold_probe", symbols, [expr])
    nodes, values = [], []
    for k in range(probe.n_instructions()):
        node = probe.instruction_MX(k)
        if node.op() == ca.OP_TRANSPOSE and node.dep(0).is_constant():
            nodes.append(node)
            values.append(ca.MX(ca.evalf(node.dep(0)).T))
    if not nodes:
        return expr
    return ca.graph_substitute([expr], nodes, values)[0]
