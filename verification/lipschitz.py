"""Lipschitz constants of the checked quantities: weight-norm bounds and empirical estimates.

All constants are with respect to the Euclidean norm of the raw augmented
state ``z = (x, u)`` (the coordinates the grid lives in), on the verified box.

Weight-norm bound of a layered network
--------------------------------------
For ``f(z) = A_out · W_L σ_{L−1}(W_{L−1} … σ_1(W_1 A_in z + b_1) …) + c`` (affine
pre-map ``A_in``, affine post-map ``A_out``, biases anywhere) with activation
constants ``c_i = sup|σ_i'|`` and ``d_i = Lip(σ_i')``::

    Lip(f)  ≤ ‖A_out‖ ‖A_in‖ ∏_i ‖W_i‖₂ ∏_i c_i                                  (1)
    Lip(∇f) ≤ ‖A_out‖ ‖A_in‖² ∏_j ‖W_j‖₂ Σ_{i<L} d_i P_i ∏_{j≠i} c_j,
              P_i = ∏_{j≤i} ‖W_j‖₂ ∏_{j<i} c_j                                   (2)

(1) is the product of layer spectral norms. A non-affine pre-map ``a(z)`` (the
standardized (cos ψ, sin ψ) angle features of ``learning.networks``) enters
with its Lipschitz constant ``L_a`` in place of ‖A_in‖, and (2) becomes
``‖A_out‖ (L_a² Lip(∇net) + Lip(∇a) sup‖∇net‖)``. (2) telescopes
``J(z) − J(z') = Σ_i W_L D_{L−1} … (D_i − D_i') … D_1 W_1`` with
``D_i = diag σ_i'(a_i)`` and ``‖D_i − D_i'‖₂ ≤ d_i ‖a_i − a_i'‖_∞ ≤ d_i P_i ‖A_in‖‖z − z'‖``.
ReLU has ``d = ∞`` (σ' jumps), so a ReLU network's gradient has no Lipschitz
constant and (2) is ``inf``: its gradient-based margins cannot be certified by
a Lipschitz argument.

Bounded-ICBF margin
-------------------
``g(z) = v_max‖p(z)‖ − q(z)`` with ``p = ∇_u h``, ``q = −(∇h·G + γ(h))``,
``G = (F, φ)``. For z, z' in the box::

    |g(z) − g(z')| ≤ (v_max L_∇h + L_∇h M_G + L_h L_G + L_γ L_h) ‖z − z'‖          (3)

with ``L_h, L_∇h`` from (1), (2), ``L_G ≤ (L_F² + L_φ²)^½`` and
``M_G ≥ sup_box ‖G‖`` bounded by ``‖G(z_c)‖ + L_G R`` (centre z_c, half-diagonal R).
Assumptions: h, F, φ are layered networks as above (checked numerically at a
few points) or their constants are supplied; γ is linear (L_γ = γ₀) unless
``gamma_lipschitz`` is given.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from solvers.exceptions import ProblemError

__all__ = [
    "LipschitzBound",
    "ACTIVATION_CONSTANTS",
    "layered_network",
    "LayeredNetwork",
    "network_lipschitz",
    "network_gradient_lipschitz",
    "margin_lipschitz_bound",
    "empirical_lipschitz",
    "bounded_margin",
]

# (sup |σ'|, Lip(σ')) per activation; Lip(σ') = inf where σ' is discontinuous.
ACTIVATION_CONSTANTS: dict[str, tuple[float, float]] = {
    "ReLU": (1.0, math.inf),
    "Tanh": (1.0, 4.0 / (3.0 * math.sqrt(3.0))),
    "Sigmoid": (0.25, 1.0 / (6.0 * math.sqrt(3.0))),
    "Identity": (1.0, 0.0),
    "Dropout": (1.0, 0.0),  # identity in eval mode
}


@dataclass(frozen=True)
class LipschitzBound:
    """A Lipschitz constant with what it bounds and why it holds.

    Attributes
    ----------
    value : float
        The constant (``inf`` when no finite bound holds).
    quantity : str
        What is bounded, e.g. ``"h"`` or ``"bounded_icbf_margin"``.
    method : str
        ``"weight-norm"`` (a proof under ``assumptions``), ``"empirical"`` (a
        lower estimate of the true constant, no proof) or ``"user"``.
    assumptions : str
    details : dict
    """

    value: float
    quantity: str
    method: str
    assumptions: str
    details: dict[str, Any] = field(default_factory=dict)

    @property
    def finite(self) -> bool:
        """True when value is finite."""
        return bool(np.isfinite(self.value))

    def to_json(self) -> dict[str, Any]:
        """JSON-friendly dict (inf as the string 'inf')."""
        return {
            "value": float(self.value) if self.finite else "inf",
            "quantity": self.quantity,
            "method": self.method,
            "assumptions": self.assumptions,
            "details": _jsonable(self.details),
        }


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if np.isfinite(obj) else str(float(obj))
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


@dataclass(frozen=True)
class LayeredNetwork:
    """A network read as ``A_out · W_L σ … σ W_1 A_in`` (see the module docstring).

    Attributes
    ----------
    weight_norms : list of float
        ‖W_i‖₂, i = 1..L.
    activations : list of (name, sup|σ'|, Lip(σ'))
        The L − 1 activations between the layers.
    in_norm, out_norm : float
        Lipschitz constants of the pre-map (‖A_in‖₂ when affine) and of the affine
        post-map (‖A_out‖₂).
    in_curvature : float
        Lipschitz constant of the pre-map's Jacobian (0 when affine).
    pre_map : str
        ``"affine"`` or ``"angle features"``.
    """

    weight_norms: list[float]
    activations: list[tuple[str, float, float]]
    in_norm: float
    out_norm: float
    in_curvature: float = 0.0
    pre_map: str = "affine"


def _activation_constants(mod: torch.nn.Module) -> tuple[str, float, float] | None:
    name = type(mod).__name__
    if name in ACTIVATION_CONSTANTS:
        c, d = ACTIVATION_CONSTANTS[name]
        return name, c, d
    if isinstance(mod, torch.nn.Softplus):
        return "Softplus", 1.0, float(mod.beta) / 4.0
    if isinstance(mod, torch.nn.LeakyReLU):
        return "LeakyReLU", max(1.0, abs(float(mod.negative_slope))), math.inf
    return None


def layered_network(
    module: Any, n: int, m: int, dtype: torch.dtype = torch.float64
) -> LayeredNetwork:
    """Read a torch module ``f(x (N,n), u (N,m))`` as a chain of Linear layers and activations.

    Between the first and the last ``torch.nn.Linear`` leaf (registration order)
    only supported activations may appear (ReLU, Tanh, Sigmoid, Softplus,
    LeakyReLU, Identity, Dropout). What happens before the first Linear layer and
    after the last one (input concatenation, normalization, output scaling) must be
    affine, or (before) a standardized (cos, sin) angle-feature map:
    its Jacobian is measured by autograd at three random points and checked to be
    constant, and the chain is replayed and compared with the module's own output.

    Raises
    ------
    ProblemError
        When the module is not such a chain (then no weight-norm bound is given).
    """
    if not isinstance(module, torch.nn.Module):
        raise ProblemError(
            f"a weight-norm bound needs a torch.nn.Module, got {type(module).__name__}"
        )
    leaves = [mod for mod in module.modules() if len(list(mod.children())) == 0]
    where = [i for i, mod in enumerate(leaves) if isinstance(mod, torch.nn.Linear)]
    if not where:
        raise ProblemError(f"module {type(module).__name__} has no Linear layer")
    linears: list[torch.nn.Linear] = []
    acts: list[tuple[str, float, float]] = []
    chain: list[Any] = []
    # Leaves before the first / after the last Linear layer form the pre- and post-maps,
    # validated below; between them only activations are allowed.
    for mod in leaves[where[0] : where[-1] + 1]:
        if isinstance(mod, torch.nn.Linear):
            linears.append(mod)
            chain.append(mod)
            continue
        ac = _activation_constants(mod)
        if ac is None:
            raise ProblemError(
                f"module {type(module).__name__} has a {type(mod).__name__} layer between its "
                "Linear layers: only ReLU/Tanh/Sigmoid/Softplus/LeakyReLU/Identity/Dropout are "
                "supported there"
            )
        if ac[0] in ("Identity", "Dropout"):
            continue
        acts.append(ac)
        chain.append(mod)
    if len(acts) != len(linears) - 1 or any(
        isinstance(a, torch.nn.Linear) == isinstance(b, torch.nn.Linear)
        for a, b in zip(chain, chain[1:])
    ):
        raise ProblemError(
            f"module {type(module).__name__} is not Linear (act Linear)*: {len(linears)} Linear "
            f"layers, {len(acts)} activations"
        )
    first, last = linears[0], linears[-1]
    captured: dict[str, torch.Tensor] = {}

    def pre_hook(_mod: Any, inputs: tuple[torch.Tensor, ...]) -> None:
        if inputs[0].requires_grad:  # not during the replay below
            captured["a"] = inputs[0]

    def post_hook(_mod: Any, _inputs: Any, output: torch.Tensor) -> None:
        if output.requires_grad:
            output.retain_grad()
            captured["y"] = output

    rng = np.random.default_rng(0)
    handles = [first.register_forward_pre_hook(pre_hook), last.register_forward_hook(post_hook)]
    try:
        pdtype = next(module.parameters()).dtype
        jac_in: list[np.ndarray] = []
        jac_out: list[np.ndarray] = []
        for _ in range(3):
            x = torch.as_tensor(rng.standard_normal((1, n)), dtype=pdtype).requires_grad_(True)
            u = torch.as_tensor(rng.standard_normal((1, m)), dtype=pdtype).requires_grad_(True)
            captured.clear()
            out = module(x, u).reshape(-1)
            if "a" not in captured or "y" not in captured or not out.requires_grad:
                raise ProblemError(
                    f"module {type(module).__name__}: its Linear layers are not on the autograd "
                    "path from (x, u) to its output (not a plain layered network)"
                )
            a, y = captured["a"], captured["y"]
            rows = []
            for k in range(a.shape[-1]):
                gx, gu = torch.autograd.grad(a[0, k], (x, u), retain_graph=True, allow_unused=True)
                gx = torch.zeros_like(x) if gx is None else gx
                gu = torch.zeros_like(u) if gu is None else gu
                rows.append(torch.cat([gx[0], gu[0]]).detach().double().numpy())
            jac_in.append(np.stack(rows))
            cols = []
            for k in range(out.shape[0]):
                (gy,) = torch.autograd.grad(out[k], (y,), retain_graph=True, allow_unused=True)
                gy = torch.zeros_like(y) if gy is None else gy
                cols.append(gy.reshape(-1).detach().double().numpy())
            jac_out.append(np.stack(cols))
            replay = a.detach()
            for mod in chain:
                replay = mod(replay)
            if not torch.allclose(replay, y.detach(), rtol=1e-4, atol=1e-5):
                raise ProblemError(
                    f"module {type(module).__name__}: replaying its Linear/activation chain does "
                    "not reproduce its last layer's output (skip connections or hidden operations)"
                )
    finally:
        for hd in handles:
            hd.remove()

    def affine(jacs: list[np.ndarray]) -> bool:
        scale = max(1.0, float(np.abs(jacs[0]).max()))
        return all(np.abs(j - jacs[0]).max() <= 1e-4 * scale for j in jacs[1:])

    if not affine(jac_out):
        raise ProblemError(
            f"module {type(module).__name__}: the map after the last Linear layer is not affine"
        )
    in_norm = float(np.linalg.norm(jac_in[0], ord=2))
    in_curvature = 0.0
    pre_map = "affine"
    if not affine(jac_in):
        in_norm, in_curvature = _angle_feature_constants(module)
        pre_map = "angle features"
    wn = [float(torch.linalg.matrix_norm(lin.weight.detach().double(), ord=2)) for lin in linears]
    return LayeredNetwork(
        weight_norms=wn,
        activations=acts,
        in_norm=in_norm,
        out_norm=float(np.linalg.norm(jac_out[0], ord=2)),
        in_curvature=in_curvature,
        pre_map=pre_map,
    )


def _angle_feature_constants(module: Any) -> tuple[float, float]:
    """Lipschitz constants of a standardized (plain, cos a, sin a, u) feature map.

    ``raw(z) = (z_plain, cos z_a, sin z_a, u)`` is 1-Lipschitz (the pair (cos, sin)
    moves by ``2|sin(Δa/2)| ≤ |Δa|``) and its Jacobian is 1-Lipschitz; the
    standardization ``(raw − mean)/std`` multiplies both by ``max 1/std``. Recognised
    by duck typing: ``module.features`` with buffers ``std`` and ``angle_indices``.
    """
    feats = getattr(module, "features", None)
    std = getattr(feats, "std", None)
    if feats is None or std is None or not hasattr(feats, "angle_indices"):
        raise ProblemError(
            f"module {type(module).__name__}: the map before the first Linear layer is not "
            "affine, and it is not a recognised (cos, sin) angle-feature map"
        )
    scale = float((1.0 / std.detach().double()).max())
    return scale, scale


_NET_ASSUMPTIONS = (
    "the module is the chain A_out W_L s ... s W_1 A_in of its Linear layers and activations "
    "(checked by replay at 3 points), with affine pre/post-maps (Jacobian checked constant at "
    "3 points); spectral norms computed exactly in float64"
)


def network_lipschitz(module: Any, n: int, m: int, quantity: str = "h") -> LipschitzBound:
    """Bound (1) of the module docstring: Lip of the network's value on all of R^(n+m)."""
    net = layered_network(module, n, m)
    c = [a[1] for a in net.activations]
    value = net.out_norm * net.in_norm * math.prod(net.weight_norms) * math.prod(c)
    return LipschitzBound(
        value=value,
        quantity=quantity,
        method="weight-norm",
        assumptions=_NET_ASSUMPTIONS,
        details={
            "weight_norms": net.weight_norms,
            "activations": [a[0] for a in net.activations],
            "in_norm": net.in_norm,
            "out_norm": net.out_norm,
            "pre_map": net.pre_map,
        },
    )


def network_gradient_lipschitz(
    module: Any, n: int, m: int, quantity: str = "grad h"
) -> LipschitzBound:
    """Bound (2) of the module docstring: Lip of the network's gradient (inf for ReLU)."""
    net = layered_network(module, n, m)
    c = [a[1] for a in net.activations]
    d = [a[2] for a in net.activations]
    w = net.weight_norms
    total = 0.0
    for i in range(len(d)):
        if d[i] == 0.0:
            continue
        p_i = math.prod(w[: i + 1]) * math.prod(c[:i])
        total += d[i] * p_i * math.prod(c[:i] + c[i + 1 :])
    value = net.out_norm * (
        net.in_norm**2 * math.prod(w) * total + net.in_curvature * math.prod(w) * math.prod(c)
    )
    reason = ""
    if not np.isfinite(value):
        value = math.inf
        bad = sorted({a[0] for a in net.activations if not np.isfinite(a[2])})
        reason = (
            f"activation(s) {bad} have a discontinuous derivative: the gradient is not Lipschitz"
        )
    return LipschitzBound(
        value=value,
        quantity=quantity,
        method="weight-norm",
        assumptions=_NET_ASSUMPTIONS + ("; " + reason if reason else ""),
        details={"weight_norms": w, "activations": [a[0] for a in net.activations]},
    )


def bounded_margin(
    h_fn: Any, F_fn: Any, phi_fn: Any, x: torch.Tensor, u: torch.Tensor, gamma: Any, v_max: float
) -> torch.Tensor:
    """``g = v_max‖p‖ − q`` (N,) at x (N, n), u (N, m): the certified margin."""
    from safefilter.torch_models import icbf_pq_torch

    _, p, q = icbf_pq_torch(h_fn, F_fn, phi_fn, x, u, gamma)
    return v_max * p.norm(dim=-1) - q


def _value_constant(fn: Any, n: int, m: int, given: float | None, name: str) -> tuple[float, str]:
    if given is not None:
        return float(given), "user"
    try:
        return network_lipschitz(fn, n, m, quantity=name).value, "weight-norm"
    except ProblemError as exc:
        return math.inf, f"unavailable: {exc}"


def margin_lipschitz_bound(
    h_fn: Any,
    F_fn: Any,
    phi_fn: Any,
    lo: np.ndarray,
    hi: np.ndarray,
    n: int,
    gamma: Any = 1.0,
    v_max: float = 1.0,
    F_lipschitz: float | None = None,
    phi_lipschitz: float | None = None,
    gamma_lipschitz: float | None = None,
) -> LipschitzBound:
    """Bound (3) of the module docstring for ``g = v_max‖p‖ − q`` on the box [lo, hi] of z.

    Parameters
    ----------
    h_fn, F_fn, phi_fn : torch modules or functions
        Constants of F and φ come from ``F_lipschitz`` / ``phi_lipschitz`` when
        given, else from their weight norms when they are layered networks, else ``inf``.
    lo, hi : arrays (n + m,)
        The box of z.
    n : int
        State dimension.
    """
    lo = np.asarray(lo, dtype=float)
    hi = np.asarray(hi, dtype=float)
    m = lo.size - n
    details: dict[str, Any] = {}
    try:
        L_h = network_lipschitz(h_fn, n, m).value
        L_dh_bound = network_gradient_lipschitz(h_fn, n, m)
        L_dh = L_dh_bound.value
        details["h"] = "weight-norm"
        if not L_dh_bound.finite:
            details["h"] = L_dh_bound.assumptions.split("; ")[-1]
    except ProblemError as exc:
        return LipschitzBound(math.inf, "bounded_icbf_margin", "weight-norm", f"unavailable: {exc}")
    L_F, how_F = _value_constant(F_fn, n, m, F_lipschitz, "F")
    L_phi, how_phi = _value_constant(phi_fn, n, m, phi_lipschitz, "phi")
    if gamma_lipschitz is not None:
        L_gamma = float(gamma_lipschitz)
    elif callable(gamma):
        L_gamma = math.inf
        details["gamma"] = "callable gamma without gamma_lipschitz"
    else:
        L_gamma = abs(float(gamma))
    L_G = math.hypot(L_F, L_phi)
    center = 0.5 * (lo + hi)
    radius = 0.5 * float(np.linalg.norm(hi - lo))
    zc = torch.as_tensor(center[None, :], dtype=torch.float64)
    pdtype = (
        next((prm.dtype for prm in h_fn.parameters()), torch.float64)
        if isinstance(h_fn, torch.nn.Module)
        else torch.float64
    )
    zc = zc.to(pdtype)
    with torch.no_grad():
        g_c = torch.cat([F_fn(zc[:, :n], zc[:, n:]), phi_fn(zc[:, :n], zc[:, n:])], dim=-1)
    M_G = float(g_c.double().norm()) + L_G * radius
    value = v_max * L_dh + L_dh * M_G + L_h * L_G + L_gamma * L_h
    if not np.isfinite(value):
        value = math.inf
    details.update(
        L_h=L_h,
        L_grad_h=L_dh,
        L_F=L_F,
        F_from=how_F,
        L_phi=L_phi,
        phi_from=how_phi,
        L_gamma=L_gamma,
        M_G=M_G,
        box_half_diagonal=radius,
    )
    return LipschitzBound(
        value=value,
        quantity="bounded_icbf_margin",
        method="weight-norm",
        assumptions=(
            "|g(z)-g(z')| <= (v_max L_grad_h + L_grad_h M_G + L_h L_G + L_gamma L_h)|z-z'| "
            "for z, z' "
            "in the box; " + _NET_ASSUMPTIONS + " for h (and for F, phi unless given)"
        ),
        details=details,
    )


def empirical_lipschitz(
    fn: Any,
    lo: np.ndarray,
    hi: np.ndarray,
    pairs: int = 20000,
    scale: float | None = None,
    seed: int = 0,
    dtype: torch.dtype = torch.float64,
    quantity: str = "margin",
    chunk: int = 65536,
) -> LipschitzBound:
    """Largest finite-difference slope ``|f(z) − f(z')| / ‖z − z'‖`` over random pairs in the box.

    Half of the pairs are independent uniform points; the other half are
    ``z' = z + s·d`` with a uniform random direction d and ``s`` uniform in
    ``(0, scale]`` (default: 2 % of the box diagonal), clipped to the box. This is
    an estimate from below of the true constant: it is no proof.

    Parameters
    ----------
    fn : callable z (N, n + m) tensor -> (N,) tensor
    lo, hi : arrays (n + m,)
    """
    lo = np.asarray(lo, dtype=float)
    hi = np.asarray(hi, dtype=float)
    d = lo.size
    rng = np.random.default_rng(seed)
    diag = float(np.linalg.norm(hi - lo))
    scale = 0.02 * diag if scale is None else float(scale)
    best = 0.0
    where: list[float] | None = None
    done = 0
    while done < pairs:
        c = min(chunk, pairs - done)
        z = rng.uniform(lo, hi, size=(c, d))
        z2 = rng.uniform(lo, hi, size=(c, d))
        half = c // 2
        direction = rng.standard_normal((c - half, d))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        step = rng.uniform(1e-3, 1.0, size=(c - half, 1)) * scale
        z2[half:] = np.clip(z[half:] + step * direction, lo, hi)
        zt = torch.as_tensor(z, dtype=dtype)
        z2t = torch.as_tensor(z2, dtype=dtype)
        f1 = fn(zt).detach().double()
        f2 = fn(z2t).detach().double()
        dist = torch.as_tensor(np.linalg.norm(z - z2, axis=1))
        ok = (dist > 1e-12) & torch.isfinite(f1) & torch.isfinite(f2)
        slope = torch.where(ok, (f1 - f2).abs() / dist.clamp(min=1e-12), torch.zeros_like(dist))
        i = int(torch.argmax(slope))
        if float(slope[i]) > best:
            best = float(slope[i])
            where = z[i].tolist()
        done += c
    return LipschitzBound(
        value=best,
        quantity=quantity,
        method="empirical",
        assumptions=(
            f"largest slope over {pairs} random pairs (half at distance <= {scale:.3g}); a lower "
            "estimate of the true constant, not a bound"
        ),
        details={"pairs": pairs, "scale": scale, "at": where},
    )
