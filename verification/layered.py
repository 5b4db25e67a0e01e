"""Reading a torch module as a chain ``A_out · W_L σ … σ W_1 A_in`` of layers.

The weight-norm Lipschitz bounds of ``verification.lipschitz`` hold for networks
of the form::

    f(z) = A_out · W_L σ_{L−1}(W_{L−1} … σ_1(W_1 A_in z + b_1) …) + c

with ``z = (x, u)``, an affine pre-map ``A_in`` (or the standardized
(cos ψ, sin ψ) angle features of ``learning.networks``), an affine post-map
``A_out``, Linear layers ``W_i`` and activations σ_i with constants
``c_i = sup|σ_i'|`` and ``d_i = Lip(σ_i')`` (``ACTIVATION_CONSTANTS``).
``layered_network`` checks that a module has that form (by replaying its chain at
random points and testing that the pre- and post-maps have constant Jacobians)
and returns the numbers the bounds need: the spectral norms ‖W_i‖₂, the
activation constants and the norms of the pre- and post-maps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from solvers.exceptions import ProblemError

__all__ = ["ACTIVATION_CONSTANTS", "LayeredNetwork", "layered_network"]

# (sup |σ'|, Lip(σ')) per activation; Lip(σ') = inf where σ' is discontinuous.
ACTIVATION_CONSTANTS: dict[str, tuple[float, float]] = {
    "ReLU": (1.0, math.inf),
    "Tanh": (1.0, 4.0 / (3.0 * math.sqrt(3.0))),
    "Sigmoid": (0.25, 1.0 / (6.0 * math.sqrt(3.0))),
    "Identity": (1.0, 0.0),
    "Dropout": (1.0, 0.0),  # identity in eval mode
}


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
    its Jacobian is computed by autograd at three random points and checked to be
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
