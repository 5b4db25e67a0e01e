"""Batch-1 inference of the three networks in numpy, with exact Jacobians.

In the control loop the filter evaluates one (x, u) per step. PyTorch eager
costs ~10 µs per op and an autograd pass per gradient, which made the
learned filter step ~2–3 ms (measured: about as slow per trajectory as the
CasADi NMPC). These adapters read the weights of ``DynamicsNet``,
``PolicyNet`` and ``BarrierNet`` once and compute values and Jacobians with a
handful of numpy matrix products:

    z = (φ(x, u) − μ)/σ,  a_0 = z,  a_l = σ_l(W_l a_{l−1} + b_l),  y = W_L a_{L−1} + b_L
    ∂y/∂z = W_L D_{L−1} W_{L−1} ⋯ D_1 W_1,   D_l = diag(σ_l′)

with φ the feature map (angles as cos, sin); the input normalization and the
output scaling are folded into the first and last layers once, at load. Measured
side by side (one process, the vehicle's networks): value calls ~25% faster than
with the affine maps applied per call. They implement the filter's
protocols (``Dynamics``, ``Policy`` with ``jacobian``, ``Barrier.rows``) and match
the torch modules to float32 round-off (tests/test_learning_fast.py).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from safefilter.protocols import BarrierRows
from solvers.exceptions import ProblemError

__all__ = ["NumpyDynamics", "NumpyPolicy", "NumpyBarrier", "NumpyStructuredBarrier"]


_ACTIVATIONS = {"tanh": 0, "relu": 1, "softplus": 2}


class _MLP:
    """Weights of an ``MLP`` (Linear / activation stack) as float64 arrays, with an affine
    map folded into each end: ``y = s ⊙ MLP((r − μ)/σ) + o`` is evaluated on the raw
    features r directly (W₁ ← W₁ diag(1/σ), b₁ ← b₁ − W₁ μ/σ; W_L ← diag(s) W_L,
    b_L ← s ⊙ b_L + o), which saves four array operations per call."""

    def __init__(
        self,
        mlp: Any,
        in_mean: np.ndarray,
        in_std: np.ndarray,
        out_scale: Any = 1.0,
        out_offset: Any = 0.0,
    ) -> None:
        layers = list(mlp.net)
        weights: list[np.ndarray] = []
        biases: list[np.ndarray] = []
        self.activation = ""
        for layer in layers:
            if isinstance(layer, torch.nn.Linear):
                weights.append(layer.weight.detach().double().numpy().copy())
                biases.append(layer.bias.detach().double().numpy().copy())
            else:
                name = type(layer).__name__.lower()
                if name not in _ACTIVATIONS:
                    raise ProblemError(f"unsupported activation {type(layer).__name__}")
                if isinstance(layer, torch.nn.Softplus) and (
                    layer.beta != 1 or layer.threshold != 20
                ):
                    raise ProblemError("only Softplus(beta=1, threshold=20) is supported")
                self.activation = name
        self._kind = _ACTIVATIONS.get(self.activation, 0)
        inv = 1.0 / np.asarray(in_std, dtype=float)
        weights[0] = weights[0] * inv
        biases[0] = biases[0] - weights[0] @ np.asarray(in_mean, dtype=float)
        scale = np.broadcast_to(np.asarray(out_scale, dtype=float), biases[-1].shape)
        weights[-1] = scale[:, None] * weights[-1]
        biases[-1] = scale * biases[-1] + np.asarray(out_offset, dtype=float)
        self.weights, self.biases = weights, biases
        self._hidden = list(zip(weights[:-1], biases[:-1]))

    def _forward(self, r: np.ndarray, derivs: list[np.ndarray] | None) -> np.ndarray:
        """y (out,) at raw features r (in,); appends each hidden layer's σ′ to ``derivs``
        when given."""
        a = r
        kind = self._kind
        for W, b in self._hidden:
            pre = W @ a
            pre += b
            if kind == 1:  # relu
                if derivs is not None:
                    derivs.append(pre > 0.0)
                a = np.maximum(pre, 0.0, out=pre)
            elif kind == 0:  # tanh
                a = np.tanh(pre, out=pre)
                if derivs is not None:
                    derivs.append(1.0 - a * a)
            else:  # softplus, torch's threshold: linear above 20
                big = pre > 20.0
                if derivs is not None:
                    derivs.append(np.where(big, 1.0, 1.0 / (1.0 + np.exp(-pre))))
                a = np.where(big, pre, np.log1p(np.exp(np.minimum(pre, 20.0))))
        out = self.weights[-1] @ a
        out += self.biases[-1]
        return out

    def value(self, r: np.ndarray) -> np.ndarray:
        """y (out,) at one raw feature vector r (in,)."""
        return self._forward(r, None)

    def value_and_jacobian(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """y (out,) and ∂y/∂r (out, in) at one r (in,)."""
        derivs: list[np.ndarray] = []
        y = self._forward(r, derivs)
        J = self.weights[-1]
        for W, d in zip(reversed(self.weights[:-1]), reversed(derivs)):
            J = (J * d) @ W
        return y, J


class _Features:
    """The raw ``_Features`` map (angles as cos, sin; before its normalization, which
    ``_MLP`` folds into its first layer) and its Jacobian with respect to (x, u)."""

    def __init__(self, features: Any) -> None:
        self.n, self.m = int(features.state_dim), int(features.input_dim)
        self.angles = np.asarray(features.angle_indices, dtype=int)
        self.plain = np.asarray(
            [i for i in range(self.n) if i not in set(self.angles.tolist())], dtype=int
        )
        self.mean = features.mean.detach().double().numpy().copy()
        self.std = features.std.detach().double().numpy().copy()
        # d raw / d (x, u): constant rows for plain coordinates and u, filled per call for angles
        dim = self.mean.size
        self._J = np.zeros((dim, self.n + self.m))
        self._J[np.arange(self.plain.size), self.plain] = 1.0
        k0 = self.plain.size + 2 * self.angles.size
        self._J[k0 + np.arange(self.m), self.n + np.arange(self.m)] = 1.0
        self._rows_cos = self.plain.size + np.arange(self.angles.size)
        self._rows_sin = self._rows_cos + self.angles.size
        self._k0, self.dim = k0, dim

    def raw(self, x: np.ndarray, u: np.ndarray | None) -> np.ndarray:
        """The raw features (dim,) at one (x, u) (a fresh array)."""
        r = np.empty(self.dim)
        p, k = self.plain.size, self.angles.size
        r[:p] = x[self.plain]
        a = x[self.angles]
        r[p : p + k] = np.cos(a)
        r[p + k : p + 2 * k] = np.sin(a)
        if u is not None and self.m:
            r[self._k0 :] = u
        return r

    def raw_and_jacobian(
        self, x: np.ndarray, u: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The raw features and their Jacobian (dim, n + m) at one (x, u)."""
        r = self.raw(x, u)
        p, k = self.plain.size, self.angles.size
        J = self._J.copy()
        J[self._rows_cos, self.angles] = -r[p + k : p + 2 * k]
        J[self._rows_sin, self.angles] = r[p : p + k]
        return r, J


def _as_float(x: Any) -> np.ndarray:
    return np.asarray(x, dtype=float).reshape(-1)


class NumpyDynamics:
    """``F_θ(x, u)`` (n,) from a ``DynamicsNet``; ``jacobian`` gives ∂F/∂(x, u) (n, n+m)."""

    def __init__(self, module: Any) -> None:
        self.features = f = _Features(module.features)
        out_mean = module.out_mean.detach().double().numpy()
        out_std = module.out_std.detach().double().numpy()
        self.mlp = _MLP(module.mlp, f.mean, f.std, out_std, out_mean)
        self._key: bytes | None = None
        self._last: tuple[np.ndarray, np.ndarray] = (np.zeros(0), np.zeros((0, 0)))

    def value_and_jacobian(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """F (n,) and ∂F/∂(x, u) (n, n+m); the last point's result is reused."""
        x, u = _as_float(x), _as_float(u)
        key = x.tobytes() + u.tobytes()
        if key != self._key:
            r, Jr = self.features.raw_and_jacobian(x, u)
            y, Jy = self.mlp.value_and_jacobian(r)
            self._key = key
            self._last = (y, Jy @ Jr)
        return self._last

    def __call__(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        if x.ndim == 2:  # batched callers (plots, data checks) take the exact same map
            return np.stack([self(xi, ui) for xi, ui in zip(x, np.asarray(u, dtype=float))])
        u = _as_float(u)
        if x.tobytes() + u.tobytes() == self._key:
            return self._last[0].copy()
        return self.mlp.value(self.features.raw(x, u))


def _soft_ball(
    z: np.ndarray, c: float, knee: float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``y = ψ(s)·z/s`` (s = ‖z‖; ``learning.networks.soft_knee_saturation`` of radius c),
    ∂y/∂z and ∂y/∂c. ψ(s) = s up to a = knee·c, then a + w·tanh(τ), w = c − a,
    τ = (s − a)/w.

    ``∂y/∂z = g I + (g'/s) z zᵀ`` with g = ψ/s, g' = (ψ' s − ψ)/s²;
    ``∂y/∂c = (knee + (1 − knee)·t − (1 − t²)(knee + (1 − knee)τ)) z/s``, t = tanh τ.
    """
    s = float(np.sqrt(z @ z + 1e-12))
    a = knee * c
    if s <= a:
        return z, np.eye(z.size), np.zeros(z.size)
    w = c - a
    tau = (s - a) / w
    t = np.tanh(tau)
    psi, dpsi = a + w * t, 1.0 - t * t
    g = psi / s
    dg = (dpsi * s - psi) / (s * s)
    jac = g * np.eye(z.size) + (dg / s) * np.outer(z, z)
    dpsi_dc = knee + (1.0 - knee) * t - dpsi * (knee + (1.0 - knee) * tau)
    return g * z, jac, dpsi_dc * z / s


class NumpyPolicy:
    """``π_θ(x)`` (m,) from a ``PolicyNet`` (with its smooth radial or priority saturation)
    and ∂π/∂x."""

    def __init__(self, module: Any) -> None:
        self.features = f = _Features(module.features)
        out_mean = module.out_mean.detach().double().numpy()
        out_std = module.out_std.detach().double().numpy()
        self.mlp = _MLP(module.mlp, f.mean, f.std, out_std, out_mean)
        self.saturation = None if module.saturation is None else float(module.saturation)
        self.knee = float(module.saturation_knee)
        self.priority = tuple(getattr(module, "saturation_priority", ()))
        self.fraction = float(getattr(module, "saturation_priority_fraction", 0.8))
        rest = [i for i in range(module.input_dim) if i not in self.priority]
        # index arrays of the priority form, built once (``_priority`` runs every step)
        self._keep, self._rest = np.asarray(self.priority, dtype=int), np.asarray(rest, dtype=int)
        self._blocks = (
            np.ix_(self._keep, self._keep),
            np.ix_(self._rest, self._rest),
            np.ix_(self._rest, self._keep),
        )
        self._key: bytes | None = None
        self._last: tuple[np.ndarray, np.ndarray] = (np.zeros(0), np.zeros((0, 0)))

    def value_and_jacobian(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """π (m,) and ∂π/∂x (m, n); the last point's result is reused (φ asks for both)."""
        x = _as_float(x)
        key = x.tobytes()
        if key == self._key:
            return self._last
        self._key, self._last = key, self._evaluate(x)
        return self._last

    def _evaluate(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        feats, Jr = self.features.raw_and_jacobian(x, None)
        raw, Jy = self.mlp.value_and_jacobian(feats)
        J = Jy @ Jr
        if self.saturation is None:
            return raw, J
        if self.priority:
            out, S = self._priority(raw)
            return out, S @ J
        out, S, _ = _soft_ball(raw, self.saturation, self.knee)
        return out, S @ J

    def _priority(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``learning.networks.priority_saturation`` of z (m,) and its Jacobian (m, m)."""
        r = float(self.saturation)  # type: ignore[arg-type]
        keep, rest = self._keep, self._rest
        p, Sp, _ = _soft_ball(z[keep], self.fraction * r)
        b = float(np.sqrt(r * r - p @ p))
        o, So, dodb = _soft_ball(z[rest], b)
        db = -(p @ Sp) / b  # ∂b/∂z_p (k,)
        out = np.empty_like(z)
        out[keep], out[rest] = p, o
        S = np.zeros((z.size, z.size))
        pp, oo, op = self._blocks
        S[pp], S[oo], S[op] = Sp, So, np.outer(dodb, db)
        return out, S

    def __call__(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        if x.ndim == 2:
            return np.stack([self.value_and_jacobian(xi)[0] for xi in x])
        return self.value_and_jacobian(x)[0].copy()

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """∂π/∂x (m, n)."""
        return self.value_and_jacobian(x)[1]


class NumpyBarrier:
    """``h_θ(x, u)`` from a ``BarrierNet`` as a one-row ``Barrier`` (h ≥ 0 safe)."""

    def __init__(self, module: Any) -> None:
        self.features = f = _Features(module.features)
        self.mlp = _MLP(module.mlp, f.mean, f.std, float(module.out_scale))
        self.n = self.features.n
        self.cap: float | None = getattr(module, "cap", None)
        """c of h = min(ĥ, c) (``BarrierNet.cap``); None: h = ĥ."""

    def rows(self, x: np.ndarray, u: np.ndarray) -> BarrierRows:
        """h (1,), dh_dx (1, n), dh_du (1, m); where ĥ > cap, h = cap and both are 0."""
        r, Jr = self.features.raw_and_jacobian(_as_float(x), _as_float(u))
        y, Jy = self.mlp.value_and_jacobian(r)
        g = Jy @ Jr
        if self.cap is not None and y[0] > self.cap:
            y, g = np.full_like(y, self.cap), np.zeros_like(g)
        return BarrierRows(y, g[:, : self.n], g[:, self.n :])

    def values(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """h (1,) alone (one forward pass, no Jacobian): the filter's barrier guard."""
        y = self.mlp.value(self.features.raw(_as_float(x), _as_float(u)))
        return y if self.cap is None else np.minimum(y, self.cap)


class NumpyStructuredBarrier:
    """``learning.shaping.StructuredBarrier`` in numpy, as one row per obstacle plus the
    input row (so the QP mode keeps them apart) or their soft-min (``soft_min=True``)."""

    def __init__(self, structured: Any, dynamics: NumpyDynamics, soft_min: bool = False) -> None:
        self.dynamics = dynamics
        self.index = structured.index.numpy().astype(int)
        self.centers = structured.centers.double().numpy()
        self.radii = structured.radii.double().numpy()
        self.u_center = structured.u_center.double().numpy()
        self.r_u = float(structured.r_u)
        self.alpha, self.beta = float(structured.alpha), float(structured.beta)
        self.soft_min = bool(soft_min)

    def rows(self, x: np.ndarray, u: np.ndarray) -> BarrierRows:
        x, u = _as_float(x), _as_float(u)
        n = x.size
        f, J = self.dynamics.value_and_jacobian(x, u)
        p, pdot, Jp = x[self.index], f[self.index], J[self.index]  # Jp: (d, n+m)
        d = p - self.centers  # (M, d)
        h = 2.0 * d @ pdot + self.alpha * ((d * d).sum(1) - self.radii**2)
        grad = 2.0 * d @ Jp  # through ṗ_θ(x, u)
        grad[:, self.index] += 2.0 * pdot + 2.0 * self.alpha * d
        e = u - self.u_center
        h_u = self.r_u**2 - e @ e
        g_u = np.concatenate([np.zeros(n), -2.0 * e])
        rows = BarrierRows(
            np.append(h, h_u),
            np.vstack([grad[:, :n], g_u[None, :n]]),
            np.vstack([grad[:, n:], g_u[None, n:]]),
        )
        if self.soft_min:
            from safefilter.icbf import soft_min

            return soft_min(rows, self.beta)
        return rows

    def values(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The rows' values alone (F_θ's value, no Jacobian): the filter's barrier guard."""
        x, u = _as_float(x), _as_float(u)
        f = self.dynamics(x, u)
        d = x[self.index] - self.centers
        h = 2.0 * d @ f[self.index] + self.alpha * ((d * d).sum(1) - self.radii**2)
        e = u - self.u_center
        h = np.append(h, self.r_u**2 - e @ e)
        if self.soft_min:
            from safefilter.icbf import soft_min_value

            return np.array([soft_min_value(h, self.beta)])
        return h
