"""Extended class-K∞ functions γ (defined on all of R, since h may be negative)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from solvers.exceptions import ProblemError

__all__ = ["LinearClassK", "CubicClassK", "as_class_k"]


@dataclass(frozen=True)
class LinearClassK:
    """``γ(h) = γ₀ h`` with γ₀ > 0 (1/s). The default, γ₀ = 1 (docs/design.md §1)."""

    gamma0: float = 1.0

    def __post_init__(self) -> None:
        if not np.isfinite(self.gamma0) or self.gamma0 <= 0:
            raise ProblemError(f"gamma0 must be a finite positive float, got {self.gamma0}")

    def __call__(self, h: Any) -> Any:
        return self.gamma0 * h


@dataclass(frozen=True)
class CubicClassK:
    """``γ(h) = γ₀ (h + h³)``: gentle near 0, strong far away."""

    gamma0: float = 1.0

    def __post_init__(self) -> None:
        if not np.isfinite(self.gamma0) or self.gamma0 <= 0:
            raise ProblemError(f"gamma0 must be a finite positive float, got {self.gamma0}")

    def __call__(self, h: Any) -> Any:
        return self.gamma0 * (h + h * h * h)


def as_class_k(gamma: Any) -> Any:
    """A float becomes ``LinearClassK(gamma)``; a callable is used as it is."""
    if callable(gamma):
        return gamma
    try:
        return LinearClassK(float(gamma))
    except (TypeError, ValueError) as exc:
        raise ProblemError(f"gamma must be a positive float or a callable, got {gamma!r}") from exc
