"""Fixed-step integration of ``ẋ = F(x, u)`` with u held over the step."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

__all__ = ["rk4_step", "euler_step"]


def rk4_step(
    f: Callable[[np.ndarray, np.ndarray], np.ndarray], x: np.ndarray, u: np.ndarray, dt: float
) -> np.ndarray:
    """One classical Runge–Kutta step, zero-order hold on u. Works batched (..., n)."""
    k1 = f(x, u)
    k2 = f(x + 0.5 * dt * k1, u)
    k3 = f(x + 0.5 * dt * k2, u)
    k4 = f(x + dt * k3, u)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def euler_step(
    f: Callable[[np.ndarray, np.ndarray], np.ndarray], x: np.ndarray, u: np.ndarray, dt: float
) -> np.ndarray:
    """One explicit Euler step."""
    return x + dt * f(x, u)
