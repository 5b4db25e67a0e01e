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
few points by ``verification.layered``) or their constants are supplied; γ is
linear (L_γ = γ₀) unless ``gamma_lipschitz`` is given.

``margin_constants`` is the verifier's bounding step: both margins (g and h),
each by the weight-norm bound and by the empirical estimate.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from solvers.exceptions import ProblemError

from .layered import layered_network
from .samplers import ProductBox, VerificationWarning
from .settings import CheckSettings, LipschitzSettings

__all__ = [
    "LipschitzBound",
    "network_lipschitz",
    "network_gradient_lipschitz",
    "margin_lipschitz_bound",
    "empirical_lipschitz",
    "bounded_margin",
    "margin_constants",
]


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


def margin_constants(
    h: Any,
    F: Any,
    phi: Any,
    box: ProductBox,
    checks: CheckSettings,
    options: LipschitzSettings,
    *,
    seed: int,
    dtype: torch.dtype,
    scale: float | None,
) -> dict[str, LipschitzBound]:
    """Lipschitz constants on the box of the bounded-ICBF margin g and of h, two ways each.

    ``g(z) = v_max‖p(z)‖ − q(z)`` (units of h/s) and ``h(z)`` (units of h), with
    ``z = (x, u)`` of shape (n + m,) in the box; constants are with respect to ‖z − z'‖₂.

    Parameters
    ----------
    h, F, phi : callables of x (N, n), u (N, m)
        Barrier (N,), dynamics (N, n) and integral law (N, m), torch in and out.
    box : ProductBox
        The verified box of z.
    checks : CheckSettings
        γ and v_max of g.
    options : LipschitzSettings
        Pairs of the empirical estimate and known constants of F, φ, γ.
    seed : int
        Seed of the empirical pairs.
    dtype : torch.dtype
        Dtype the pairs are evaluated in.
    scale : float or None
        Largest distance of the close pairs (the grid cell diameter 2r; None: 2 %
        of the box diagonal).

    Returns
    -------
    dict[str, LipschitzBound]
        ``"bounded_icbf_margin/empirical"``, ``"h/empirical"`` (largest slopes over
        random pairs: estimates from below, no proof), ``"bounded_icbf_margin/weight-norm"``
        (bound (3)) and ``"h/weight-norm"`` (bound (1); ``inf`` when h is not a layered
        network). A ``VerificationWarning`` says when an empirical slope exceeds its
        weight-norm bound (an assumption of the bound does not hold).
    """
    lo, hi = box.lo, box.hi

    def g_of_z(zt: torch.Tensor) -> torch.Tensor:
        x, u = box.split(zt)
        return bounded_margin(h, F, phi, x, u, checks.gamma, checks.v_max)

    def h_of_z(zt: torch.Tensor) -> torch.Tensor:
        x, u = box.split(zt)
        with torch.no_grad():
            out = h(x, u)
        return out.reshape(-1)

    def empirical(fn: Any, quantity: str) -> LipschitzBound:
        return empirical_lipschitz(
            fn, lo, hi, pairs=options.pairs, scale=scale, seed=seed, dtype=dtype, quantity=quantity
        )

    lips: dict[str, LipschitzBound] = {
        "bounded_icbf_margin/empirical": empirical(g_of_z, "bounded_icbf_margin"),
        "h/empirical": empirical(h_of_z, "h"),
    }
    lips["bounded_icbf_margin/weight-norm"] = margin_lipschitz_bound(
        h,
        F,
        phi,
        lo,
        hi,
        box.n,
        checks.gamma,
        checks.v_max,
        options.F_lipschitz,
        options.phi_lipschitz,
        options.gamma_lipschitz,
    )
    try:
        lips["h/weight-norm"] = network_lipschitz(h, box.n, box.m, quantity="h")
    except ProblemError as exc:
        lips["h/weight-norm"] = LipschitzBound(math.inf, "h", "weight-norm", f"unavailable: {exc}")
    for key in ("bounded_icbf_margin", "h"):
        emp, wn = lips[f"{key}/empirical"], lips[f"{key}/weight-norm"]
        if wn.finite and emp.value > wn.value * (1 + 1e-6):
            warnings.warn(
                f"the empirical Lipschitz slope of {key} ({emp.value:.4g}) exceeds its "
                f"weight-norm bound ({wn.value:.4g}): an assumption of the bound does not hold",
                VerificationWarning,
                stacklevel=3,
            )
    return lips
