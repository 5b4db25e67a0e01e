"""Tiny set classes: membership, signed margin, sampling and a bounding box.

The filter constrains to these sets and the verifier samples from the same
objects. Signed margin convention: positive inside, zero on the boundary,
negative outside (the sign of a barrier: ``h ≥ 0`` is safe).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from solvers.exceptions import ProblemError

__all__ = ["Box", "Ball"]


@dataclass(frozen=True, eq=False)
class Box:
    """Axis-aligned box ``{z : lo ≤ z ≤ hi}`` in R^d."""

    lo: Any
    hi: Any

    def __post_init__(self) -> None:
        lo = np.asarray(self.lo, dtype=float).reshape(-1)
        hi = np.asarray(self.hi, dtype=float).reshape(-1)
        if lo.shape != hi.shape or lo.size == 0:
            raise ProblemError(
                f"Box lo and hi must have equal shape (d,), got {lo.shape}, {hi.shape}"
            )
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ProblemError("Box lo and hi must be finite")
        if np.any(lo > hi):
            raise ProblemError(f"empty Box: lo must be <= hi, got lo={lo}, hi={hi}")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    @property
    def dim(self) -> int:
        """Dimension d."""
        return int(self.lo.size)

    @property
    def center(self) -> np.ndarray:
        """The centre ``(lo + hi) / 2`` (d,)."""
        return 0.5 * (self.lo + self.hi)

    def project(self, z: Any) -> np.ndarray:
        """The nearest point of the box to z (..., d): ``clip(z, lo, hi)``."""
        return np.clip(np.asarray(z, dtype=float), self.lo, self.hi)

    def contains(self, z: Any) -> np.ndarray:
        """Membership of z (..., d) -> bool (...)."""
        z = np.asarray(z, dtype=float)
        return np.all((z >= self.lo) & (z <= self.hi), axis=-1)

    def margin(self, z: Any) -> np.ndarray:
        """Signed distance-like margin ``min_j min(z_j − lo_j, hi_j − z_j)`` (...)."""
        z = np.asarray(z, dtype=float)
        return np.min(np.minimum(z - self.lo, self.hi - z), axis=-1)

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """n points uniform in the box, (n, d)."""
        return rng.uniform(self.lo, self.hi, size=(n, self.dim))

    def bounding_box(self) -> Box:
        """The box itself."""
        return self

    def padded(self, pad: float) -> Box:
        """The box grown by ``pad`` on every side."""
        return Box(self.lo - pad, self.hi + pad)


@dataclass(frozen=True, eq=False)
class Ball:
    """Euclidean ball ``{z : ‖z − center‖ ≤ radius}`` in R^d."""

    center: Any
    radius: float

    def __post_init__(self) -> None:
        c = np.asarray(self.center, dtype=float).reshape(-1)
        r = float(self.radius)
        if c.size == 0 or not np.all(np.isfinite(c)):
            raise ProblemError(f"Ball center must be a finite (d,) array, got {self.center!r}")
        if not np.isfinite(r) or r <= 0:
            raise ProblemError(f"Ball radius must be a finite positive float, got {self.radius!r}")
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "radius", r)

    @property
    def dim(self) -> int:
        """Dimension d."""
        return int(self.center.size)

    def contains(self, z: Any) -> np.ndarray:
        """Membership of z (..., d) -> bool (...)."""
        return self.margin(z) >= 0

    def margin(self, z: Any) -> np.ndarray:
        """Signed distance ``radius − ‖z − center‖`` (...), positive inside."""
        z = np.asarray(z, dtype=float)
        return self.radius - np.linalg.norm(z - self.center, axis=-1)

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """n points uniform in the ball, (n, d)."""
        g = rng.standard_normal((n, self.dim))
        g /= np.linalg.norm(g, axis=1, keepdims=True)
        r = self.radius * rng.uniform(size=(n, 1)) ** (1.0 / self.dim)
        return self.center + r * g

    def project(self, z: Any) -> np.ndarray:
        """The nearest point of the ball to z (..., d) (radial projection outside)."""
        z = np.asarray(z, dtype=float)
        d = z - self.center
        norm = np.linalg.norm(d, axis=-1, keepdims=True)
        scale = np.where(norm > self.radius, self.radius / np.maximum(norm, 1e-300), 1.0)
        return self.center + d * scale

    def bounding_box(self) -> Box:
        """The smallest axis-aligned box holding the ball."""
        return Box(self.center - self.radius, self.center + self.radius)
