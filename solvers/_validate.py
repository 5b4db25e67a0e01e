"""Small validators that turn bad user input into clear ProblemErrors."""

from __future__ import annotations

from typing import Any

import numpy as np

from .exceptions import ProblemError


def as_float_array(name: str, value: Any, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """Return ``value`` as a finite float64 array of ``shape`` or raise ProblemError."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ProblemError(f"{name} must be numeric, got {type(value).__name__}") from exc
    if shape is not None and arr.shape != shape:
        raise ProblemError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ProblemError(f"{name} must be finite, got {arr!r}")
    return arr


def as_bound_array(name: str, value: Any, m: int, fill: float) -> np.ndarray:
    """Return a bound vector of shape (m,); None means unbounded (``fill`` = ±inf).

    NaN is rejected. Infinity is allowed only on its own side (no bound there):
    a lower bound (``fill = -inf``) may hold -inf but not +inf, an upper bound
    (``fill = +inf``) may hold +inf but not -inf; the wrong-side value would
    leave no feasible point, or would be read as "unbounded" by some back-ends.
    """
    if value is None:
        return np.full(m, fill)
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ProblemError(f"{name} must be numeric, got {type(value).__name__}") from exc
    if arr.ndim == 0:
        arr = np.full(m, float(arr))
    if arr.shape != (m,):
        raise ProblemError(f"{name} must have shape ({m},) with m={m}, got {arr.shape}")
    if np.any(np.isnan(arr)):
        raise ProblemError(f"{name} must not contain NaN, got {arr!r}")
    wrong = np.inf if fill < 0 else -np.inf
    if np.any(arr == wrong):
        ok, bad = ("-inf", "+inf") if fill < 0 else ("+inf", "-inf")
        raise ProblemError(f"{name} may hold {ok} (no bound) but not {bad}, got {arr!r}")
    return arr


def as_positive_float(name: str, value: Any, unit: str = "") -> float:
    """Return ``value`` as a finite float > 0 or raise ProblemError naming ``name``."""
    what = f"a finite positive float ({unit})" if unit else "a finite positive float"
    if isinstance(value, bool):
        raise ProblemError(f"{name} must be {what}, got {value!r}")
    try:
        x = float(value)
    except (TypeError, ValueError) as exc:
        raise ProblemError(f"{name} must be {what}, got {value!r}") from exc
    if not np.isfinite(x) or x <= 0:
        raise ProblemError(f"{name} must be {what}, got {value!r}")
    return x
