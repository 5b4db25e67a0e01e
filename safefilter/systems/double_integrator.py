"""Double integrator ``p̈ = u`` in d dimensions, with a second-order analytic ICBF.

State ``x = (p, ṗ)`` (2d,), input ``u`` (d,) acceleration (m/s²). The input
enters ``b = ‖p − c‖² − r²`` at second order, so the ICBF is the chain
``h = b̈ + 2α ḃ + α² b`` with ``b̈ = 2‖ṗ‖² + 2(p − c)·u``: ``∂h/∂u = 2(p − c)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..protocols import BarrierRows
from ..sets import Ball, Box
from .obstacles import Obstacles

__all__ = ["DoubleIntegrator", "DoubleIntegratorBarrier"]


_AXES = ("x", "y", "z")


@dataclass(frozen=True, eq=False)
class DoubleIntegrator:
    """``ẋ = (ṗ, u)`` in ``dim`` dimensions; U is the ball of ``input_radius``."""

    dim: int = 2
    obstacles: Obstacles = field(
        default_factory=lambda: Obstacles(centers=[[0.5, 0.5]], radii=[0.15])
    )
    input_radius: float = 1.0
    goal: np.ndarray = field(default_factory=lambda: np.zeros(2))
    name: str = "double_integrator"

    @property
    def state_dim(self) -> int:
        """2d."""
        return 2 * self.dim

    @property
    def input_dim(self) -> int:
        """d."""
        return self.dim

    @property
    def state_labels(self) -> tuple[str, ...]:
        """Names of x's coordinates with their units (axis labels of figures, reports)."""
        axes = _AXES if self.dim <= len(_AXES) else tuple(f"p{i}" for i in range(self.dim))
        return tuple(f"{a} (m)" for a in axes[: self.dim]) + tuple(
            f"{a}̇ (m/s)" for a in axes[: self.dim]
        )

    @property
    def input_labels(self) -> tuple[str, ...]:
        """Names of u's coordinates with their units."""
        axes = _AXES if self.dim <= len(_AXES) else tuple(f"p{i}" for i in range(self.dim))
        return tuple(f"a_{a} (m/s²)" for a in axes[: self.dim])

    @property
    def input_set(self) -> Ball:
        """U = {‖u‖ ≤ input_radius}."""
        return Ball(np.zeros(self.dim), self.input_radius)

    def dynamics(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """ẋ (..., 2d)."""
        return np.concatenate([x[..., self.dim :], u], axis=-1)

    def position(self, x: np.ndarray) -> np.ndarray:
        """p (..., d)."""
        return x[..., : self.dim]

    def state_box(self) -> Box:
        """Positions in [−0.2, 1.2]^d, velocities in [−1, 1]^d."""
        d = self.dim
        return Box([-0.2] * d + [-1.0] * d, [1.2] * d + [1.0] * d)

    def analytic_barrier(self, alpha: float = 2.0) -> DoubleIntegratorBarrier:
        """One row per obstacle plus the input-ball row."""
        return DoubleIntegratorBarrier(self, alpha)

    def sample_initial_states(self, count: int, rng: np.random.Generator) -> np.ndarray:
        """At rest, positions uniform in [0,1]^d and 0.05 clear of every obstacle."""
        out: list[np.ndarray] = []
        while len(out) < count:
            p = rng.uniform(size=self.dim)
            if self.obstacles.clearance(p) > 0.05:
                out.append(np.concatenate([p, np.zeros(self.dim)]))
        return np.array(out)


@dataclass(frozen=True, eq=False)
class DoubleIntegratorBarrier:
    """``h_i = 2‖ṗ‖² + 2(p−c_i)·u + 4α(p−c_i)·ṗ + α²(‖p−c_i‖² − r_i²)``, ``h_U = r_U² − ‖u‖²``."""

    system: DoubleIntegrator
    alpha: float = 2.0

    def rows(self, x: np.ndarray, u: np.ndarray) -> BarrierRows:
        """h (M+1,), dh_dx (M+1, 2d), dh_du (M+1, d)."""
        d = self.system.dim
        obs = self.system.obstacles
        p, pd = x[:d], x[d:]
        e = p - obs.centers  # (M, d)
        a = self.alpha
        k = obs.count
        h = np.empty(k + 1)
        h[:k] = 2 * pd @ pd + 2 * e @ u + 4 * a * e @ pd + a * a * ((e * e).sum(1) - obs.radii**2)
        h[k] = self.system.input_radius**2 - u @ u
        dh_dx = np.zeros((k + 1, 2 * d))
        dh_dx[:k, :d] = 2 * u + 4 * a * pd + 2 * a * a * e
        dh_dx[:k, d:] = 4 * pd + 4 * a * e
        dh_du = np.zeros((k + 1, d))
        dh_du[:k] = 2 * e
        dh_du[k] = -2 * u
        return BarrierRows(h, dh_dx, dh_du)
