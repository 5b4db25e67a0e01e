"""Circular (2-D) and spherical (3-D) obstacles, and seeded random layouts."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from solvers.exceptions import ProblemError

__all__ = ["Obstacles", "random_layout", "PAPER_VEHICLE_OBSTACLES"]


@dataclass(frozen=True, eq=False)
class Obstacles:
    """M balls ``‖p − c_i‖ ≤ r_i``: centers (M, d), radii (M,)."""

    centers: Any
    radii: Any

    def __post_init__(self) -> None:
        c = np.asarray(self.centers, dtype=float)
        r = np.asarray(self.radii, dtype=float).reshape(-1)
        if c.ndim != 2 or r.shape != (c.shape[0],):
            raise ProblemError(f"centers must be (M, d) and radii (M,), got {c.shape}, {r.shape}")
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(r))) or np.any(r <= 0):
            raise ProblemError("obstacle centers must be finite and radii finite and positive")
        object.__setattr__(self, "centers", c)
        object.__setattr__(self, "radii", r)

    @property
    def count(self) -> int:
        """M."""
        return int(self.radii.size)

    @property
    def dim(self) -> int:
        """d (2 for circles, 3 for spheres)."""
        return int(self.centers.shape[1])

    def clearance(self, position: Any) -> np.ndarray:
        """Signed distance to the nearest obstacle surface, (...); negative inside one."""
        p = np.asarray(position, dtype=float)
        if self.count == 0:
            return np.full(p.shape[:-1], np.inf)
        d = np.linalg.norm(p[..., None, :] - self.centers, axis=-1) - self.radii
        return d.min(axis=-1)

    def outside(self, position: Any) -> np.ndarray:
        """True where the position is outside every obstacle (...)."""
        return self.clearance(position) > 0


PAPER_VEHICLE_OBSTACLES = Obstacles(centers=[[0.25, 0.55], [0.55, 0.25]], radii=[0.1, 0.1])
"""The two-obstacle vehicle layout of docs/design.md §4."""


def random_layout(
    count: int,
    dim: int,
    rng: np.random.Generator,
    radius: tuple[float, float] = (0.08, 0.12),
    region: tuple[float, float] = (0.15, 0.85),
    keep_clear: Any = None,
    clear_radius: float = 0.15,
    max_tries: int = 10_000,
) -> Obstacles:
    """``count`` non-overlapping balls in ``region^dim``, none within ``clear_radius`` of
    ``keep_clear`` (the goal by default: the origin)."""
    keep = np.zeros(dim) if keep_clear is None else np.asarray(keep_clear, dtype=float)
    centers: list[np.ndarray] = []
    radii: list[float] = []
    for _ in range(max_tries):
        if len(centers) == count:
            break
        c = rng.uniform(region[0], region[1], size=dim)
        r = rng.uniform(*radius)
        if np.linalg.norm(c - keep) < r + clear_radius:
            continue
        if any(np.linalg.norm(c - c2) < r + r2 + 0.05 for c2, r2 in zip(centers, radii)):
            continue
        centers.append(c)
        radii.append(r)
    if len(centers) < count:
        raise ProblemError(f"could not place {count} obstacles in {max_tries} tries")
    return Obstacles(np.array(centers).reshape(count, dim), np.array(radii))
