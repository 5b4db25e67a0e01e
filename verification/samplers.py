"""Point sets over a box of X × U, generated in chunks so memory stays bounded.

Three samplers share one interface (``len(sampler)``, ``sampler.chunks(size)``
yielding ``(start, z)`` with ``z`` a float64 array ``(c, n + m)``):

- ``GridSampler``: the centres of a regular partition of the box into
  ``r_1 × … × r_d`` cells. Point ``k`` is the centre of cell ``k`` (C order),
  so every point owns a cell of half-widths ``δ_j / 2 = (hi_j − lo_j) / (2 r_j)``
  and the cells tile the box exactly; the Lipschitz certificate
  (``verification.certify``) works per cell.
- ``SobolSampler``: a scrambled Sobol' sequence (``scipy.stats.qmc.Sobol``),
  for dimensions where a full grid is out of reach.
- ``UniformSampler``: i.i.d. uniform points from a seeded generator.

A chunk is generated only when it is asked for, so a 10⁷-point pass holds one
chunk (``size × d`` floats) at a time. ``make_sampler`` is the verifier's
sampling step: the sampler a ``SamplingSettings`` describes.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from solvers.exceptions import ProblemError

from .settings import SamplingSettings

__all__ = [
    "DEFAULT_GRID_POINTS",
    "make_sampler",
    "ProductBox",
    "GridSampler",
    "SobolSampler",
    "UniformSampler",
    "Sampler",
    "VerificationWarning",
]


DEFAULT_GRID_POINTS = 2**17
"""Grid size used when neither ``resolution`` nor ``samples`` is given."""


class VerificationWarning(UserWarning):
    """Something the verifier's user should know: a weak setting, a skipped statement."""


def _as_bounds(name: str, box: Any) -> tuple[np.ndarray, np.ndarray]:
    if hasattr(box, "lo") and hasattr(box, "hi"):
        lo, hi = box.lo, box.hi
    else:
        try:
            lo, hi = box
        except (TypeError, ValueError) as exc:
            raise ProblemError(
                f"{name} must be a (lo, hi) pair of (d,) arrays or a Box, got {box!r}"
            ) from exc
    lo = np.asarray(lo, dtype=float).reshape(-1)
    hi = np.asarray(hi, dtype=float).reshape(-1)
    if lo.shape != hi.shape or lo.size == 0:
        raise ProblemError(
            f"{name} lo and hi must have equal shape (d,) with d >= 1, got {lo.shape}, {hi.shape}"
        )
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise ProblemError(f"{name} must be finite, got lo={lo}, hi={hi}")
    if np.any(lo >= hi):
        raise ProblemError(f"{name} must have lo < hi in every dimension, got lo={lo}, hi={hi}")
    return lo, hi


@dataclass(frozen=True, eq=False)
class ProductBox:
    """The box ``[x_lo, x_hi] × [u_lo, u_hi]`` of the augmented state ``z = (x, u)``.

    Parameters
    ----------
    x_box, u_box : (lo, hi) pairs of arrays (n,) and (m,), or ``safefilter.Box``
        State bounds (units of x) and input bounds (units of u); ``lo < hi``.
    """

    x_box: Any
    u_box: Any
    x_lo: np.ndarray = field(init=False)
    x_hi: np.ndarray = field(init=False)
    u_lo: np.ndarray = field(init=False)
    u_hi: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        x_lo, x_hi = _as_bounds("x_box", self.x_box)
        u_lo, u_hi = _as_bounds("u_box", self.u_box)
        object.__setattr__(self, "x_lo", x_lo)
        object.__setattr__(self, "x_hi", x_hi)
        object.__setattr__(self, "u_lo", u_lo)
        object.__setattr__(self, "u_hi", u_hi)

    @property
    def n(self) -> int:
        """State dimension n."""
        return int(self.x_lo.size)

    @property
    def m(self) -> int:
        """Input dimension m."""
        return int(self.u_lo.size)

    @property
    def lo(self) -> np.ndarray:
        """Lower corner of z, (n + m,)."""
        return np.concatenate([self.x_lo, self.u_lo])

    @property
    def hi(self) -> np.ndarray:
        """Upper corner of z, (n + m,)."""
        return np.concatenate([self.x_hi, self.u_hi])

    @property
    def dim(self) -> int:
        """n + m."""
        return self.n + self.m

    def split(self, z: Any) -> tuple[Any, Any]:
        """``(x, u)`` = ``(z[:, :n], z[:, n:])`` for z (N, n + m)."""
        return z[:, : self.n], z[:, self.n :]

    def to_json(self) -> dict[str, list[float]]:
        """The four bounds as lists."""
        return {
            "x_lo": self.x_lo.tolist(),
            "x_hi": self.x_hi.tolist(),
            "u_lo": self.u_lo.tolist(),
            "u_hi": self.u_hi.tolist(),
        }


class Sampler:
    """Common interface: a fixed number of points over a ``ProductBox``, in chunks."""

    kind: str = "abstract"
    box: ProductBox

    def __len__(self) -> int:  # pragma: no cover - overridden
        raise NotImplementedError

    def _points(self, start: int, stop: int) -> np.ndarray:  # pragma: no cover - overridden
        raise NotImplementedError

    def chunks(self, size: int = 65536) -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``(start, z)`` with ``z = points[start:start + c]`` (c ≤ size, (c, n + m))."""
        size = int(size)
        if size <= 0:
            raise ProblemError(f"chunk size must be a positive integer, got {size}")
        n = len(self)
        for start in range(0, n, size):
            yield start, self._points(start, min(start + size, n))

    def settings(self) -> dict[str, Any]:
        """What the report records about this sampler."""
        return {"kind": self.kind, "points": len(self), "box": self.box.to_json()}


class GridSampler(Sampler):
    """Centres of a regular ``r_1 × … × r_d`` partition of the box (C order over (x, u)).

    Parameters
    ----------
    box : ProductBox
    resolution : int or sequence of d ints
        Cells per dimension (the same for every dimension when an int), each ≥ 1.

    Notes
    -----
    Point ``k`` with multi-index ``(i_1, …, i_d) = unravel(k)`` is
    ``z_j = lo_j + (i_j + ½) δ_j`` with ``δ_j = (hi_j − lo_j) / r_j``. Its cell is
    ``∏_j [z_j − δ_j/2, z_j + δ_j/2]``; every point of the cell is within
    ``cell_radius = ½ ‖δ‖₂`` of the centre.
    """

    kind = "grid"

    def __init__(self, box: ProductBox, resolution: int | Sequence[int]) -> None:
        self.box = box
        d = box.dim
        if isinstance(resolution, (int, np.integer)):
            res = [int(resolution)] * d
        else:
            res = [int(r) for r in resolution]
        if len(res) != d or any(r < 1 for r in res):
            raise ProblemError(
                f"resolution must be an int >= 1 or {d} ints >= 1 (one per dimension of "
                f"(x, u)), got {resolution!r}"
            )
        self.resolution = tuple(res)
        self.spacing = (box.hi - box.lo) / np.asarray(res, dtype=float)
        self._count = math.prod(res)
        # Strides of the C-order multi-index.
        self._strides = np.array([math.prod(res[j + 1 :]) for j in range(d)], dtype=np.int64)

    def __len__(self) -> int:
        return self._count

    @property
    def cell_radius(self) -> float:
        """½‖δ‖₂: the largest distance from a cell's centre to a point of the cell."""
        return 0.5 * float(np.linalg.norm(self.spacing))

    def multi_index(self, k: Any) -> np.ndarray:
        """Multi-indices (N, d) of flat indices k (N,)."""
        k = np.asarray(k, dtype=np.int64).reshape(-1)
        res = np.asarray(self.resolution, dtype=np.int64)
        return (k[:, None] // self._strides[None, :]) % res[None, :]

    def centers(self, k: Any) -> np.ndarray:
        """Cell centres (N, d) of flat indices k (N,)."""
        idx = self.multi_index(k)
        return self.box.lo + (idx + 0.5) * self.spacing

    def _points(self, start: int, stop: int) -> np.ndarray:
        return self.centers(np.arange(start, stop, dtype=np.int64))

    def settings(self) -> dict[str, Any]:
        """Sampler settings plus resolution, spacing and cell radius."""
        out = super().settings()
        out.update(
            resolution=list(self.resolution),
            spacing=self.spacing.tolist(),
            cell_radius=self.cell_radius,
        )
        return out


class SobolSampler(Sampler):
    """A scrambled Sobol' sequence of ``count`` points scaled to the box.

    Parameters
    ----------
    box : ProductBox
    count : int
        Number of points (a power of 2 keeps Sobol's balance properties; other
        counts are allowed and a ``VerificationWarning`` says so once).
    seed : int
        Seed of the scrambling.
    """

    kind = "sobol"

    def __init__(self, box: ProductBox, count: int, seed: int = 0) -> None:
        if int(count) < 1:
            raise ProblemError(f"samples must be a positive integer, got {count!r}")
        self.box = box
        self.count = int(count)
        self.seed = int(seed)
        if self.count & (self.count - 1):
            warnings.warn(
                f"samples={self.count} is not a power of 2: the Sobol' points lose part of "
                "their balance properties (use e.g. 2**20 = 1048576)",
                VerificationWarning,
                stacklevel=2,
            )

    def __len__(self) -> int:
        return self.count

    def chunks(self, size: int = 65536) -> Iterator[tuple[int, np.ndarray]]:
        """Yield consecutive chunks of one Sobol' sequence (the engine keeps its state)."""
        from scipy.stats import qmc

        size = int(size)
        if size <= 0:
            raise ProblemError(f"chunk size must be a positive integer, got {size}")
        engine = qmc.Sobol(d=self.box.dim, scramble=True, seed=self.seed)
        lo, hi = self.box.lo, self.box.hi
        for start in range(0, self.count, size):
            c = min(size, self.count - start)
            with warnings.catch_warnings():
                # Already said once in __init__; scipy repeats it for every chunk.
                warnings.filterwarnings("ignore", message=".*balance properties.*")
                unit = engine.random(c)
            yield start, lo + unit * (hi - lo)

    def settings(self) -> dict[str, Any]:
        """Sampler settings plus the seed."""
        out = super().settings()
        out.update(seed=self.seed, scramble=True)
        return out


class UniformSampler(Sampler):
    """``count`` i.i.d. uniform points in the box from ``numpy.random.default_rng(seed)``."""

    kind = "uniform"

    def __init__(self, box: ProductBox, count: int, seed: int = 0) -> None:
        if int(count) < 1:
            raise ProblemError(f"samples must be a positive integer, got {count!r}")
        self.box = box
        self.count = int(count)
        self.seed = int(seed)

    def __len__(self) -> int:
        return self.count

    def chunks(self, size: int = 65536) -> Iterator[tuple[int, np.ndarray]]:
        """Yield consecutive chunks drawn from one seeded generator."""
        size = int(size)
        if size <= 0:
            raise ProblemError(f"chunk size must be a positive integer, got {size}")
        rng = np.random.default_rng(self.seed)
        lo, hi = self.box.lo, self.box.hi
        for start in range(0, self.count, size):
            c = min(size, self.count - start)
            yield start, rng.uniform(lo, hi, size=(c, self.box.dim))

    def settings(self) -> dict[str, Any]:
        """Sampler settings plus the seed."""
        out = super().settings()
        out.update(seed=self.seed)
        return out


def make_sampler(box: ProductBox, sampling: SamplingSettings, seed: int) -> Sampler:
    """The points of the box that ``sampling`` asks for.

    Parameters
    ----------
    box : ProductBox
        The box of z = (x, u), dimension d = n + m.
    sampling : SamplingSettings
        ``samples`` given: a ``SobolSampler`` or ``UniformSampler`` of that many points
        (``method``). Else a ``GridSampler`` of ``resolution`` cells per dimension; with
        no resolution either, ``r = max(2, ⌊DEFAULT_GRID_POINTS^(1/d)⌋)`` cells per
        dimension (r^d ≤ DEFAULT_GRID_POINTS points, except r = 2 for d > 17).
    seed : int
        Seed of the Sobol' scrambling or of the uniform generator.

    Returns
    -------
    Sampler
        ``len(sampler)`` points yielded as chunks ``(start, z (c, d))``.
    """
    if sampling.samples is not None:
        if sampling.method == "sobol":
            return SobolSampler(box, sampling.samples, seed)
        return UniformSampler(box, sampling.samples, seed)
    resolution = sampling.resolution
    if resolution is None:
        resolution = max(2, int(math.floor(DEFAULT_GRID_POINTS ** (1.0 / box.dim))))
    return GridSampler(box, resolution)
