"""Integral laws φ(x, u) for ``u̇ = φ(x, u) + v`` (docs/design.md §1).

``TrackingLaw`` (the default): ``φ = (∂π/∂x)(x)·F(x,u) − K(u − π(x))``. With
``e = u − π(x)`` this gives ``ė = −K e + v``: with v = 0 the input tracks the
policy exponentially (rate K, 1/s), and at u = π(x) it equals d/dt π(x).
``SimpleTrackingLaw``: ``φ = −K(u − π(x))``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from solvers.exceptions import ProblemError

__all__ = ["TrackingLaw", "SimpleTrackingLaw", "policy_jacobian"]


def policy_jacobian(policy: Any, x: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """∂π/∂x (m, n): the policy's own ``jacobian(x)`` if it has one, else central differences."""
    jac = getattr(policy, "jacobian", None)
    if jac is not None:
        return np.asarray(jac(x), dtype=float)
    x = np.asarray(x, dtype=float)
    cols = []
    for j in range(x.size):
        d = np.zeros_like(x)
        d[j] = eps
        cols.append((np.asarray(policy(x + d)) - np.asarray(policy(x - d))) / (2 * eps))
    return np.stack(cols, axis=-1)


@dataclass(frozen=True, eq=False)
class TrackingLaw:
    """``φ(x,u) = (∂π/∂x)·F(x,u) − K(u − π(x))``.

    Parameters
    ----------
    policy : callable x (n,) -> u (m,), optionally with ``jacobian(x)`` (m, n)
    dynamics : callable F(x, u) (n,), used when the caller does not pass f
    gain : float
        K > 0 (1/s); default 10.
    """

    policy: Any
    dynamics: Any
    gain: float = 10.0

    def __post_init__(self) -> None:
        if not np.isfinite(self.gain) or self.gain <= 0:
            raise ProblemError(f"gain must be a finite positive float (1/s), got {self.gain}")

    def __call__(self, x: np.ndarray, u: np.ndarray, f: np.ndarray | None = None) -> np.ndarray:
        f = self.dynamics(x, u) if f is None else f
        return policy_jacobian(self.policy, x) @ f - self.gain * (u - self.policy(x))


@dataclass(frozen=True, eq=False)
class SimpleTrackingLaw:
    """``φ(x,u) = −K(u − π(x))`` (the cruder option of docs/design.md §1)."""

    policy: Any
    gain: float = 10.0

    def __post_init__(self) -> None:
        if not np.isfinite(self.gain) or self.gain <= 0:
            raise ProblemError(f"gain must be a finite positive float (1/s), got {self.gain}")

    def __call__(self, x: np.ndarray, u: np.ndarray, f: np.ndarray | None = None) -> np.ndarray:
        return -self.gain * (u - self.policy(x))
