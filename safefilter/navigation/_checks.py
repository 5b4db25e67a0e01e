"""Validation of the supervisor's option fields: each error names the option, the
field, the value given and what is expected."""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable
from typing import Any

from solvers.exceptions import ProblemError

__all__ = ["integer", "real", "reals"]


def _fail(owner: str, name: str, expected: str, value: Any) -> ProblemError:
    return ProblemError(f"{owner}.{name} must be {expected}, got {value!r}")


def integer(owner: str, name: str, value: Any, low: int, unit: str) -> int:
    """``value`` as an int ≥ ``low`` (bool and non-integral numbers are refused)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < low:
        raise _fail(owner, name, f"an integer >= {low} ({unit})", value)
    return int(value)


def real(
    owner: str,
    name: str,
    value: Any,
    unit: str,
    *,
    low: float = -math.inf,
    high: float = math.inf,
    strict: bool = True,
    finite: bool = True,
) -> float:
    """``value`` as a float above ``low`` and below ``high`` (or equal to them unless
    ``strict``); finite unless ``finite`` is False (then +inf passes an infinite
    ``high``). NaN never passes."""
    what = "a finite number" if finite else "a number (inf allowed)"
    gt, lt = (">", "<") if strict else (">=", "<=")
    bounds = [f"{gt} {low:g}"] * (low > -math.inf) + [f"{lt} {high:g}"] * (high < math.inf)
    expected = " ".join([what, " and ".join(bounds)]).strip() + f" ({unit})"
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise _fail(owner, name, expected, value)
    v = float(value)
    above = low < v if strict else low <= v
    below = v < high if strict else v <= high
    if not finite and v == math.inf == high:
        below = True
    if math.isnan(v) or (finite and not math.isfinite(v)) or not (above and below):
        raise _fail(owner, name, expected, value)
    return v


def reals(owner: str, name: str, values: Any, unit: str, *, positive: bool = False) -> tuple:
    """``values`` as a tuple of finite floats (each > 0 with ``positive``)."""
    expected = f"a sequence of finite{' positive' if positive else ''} numbers ({unit})"
    if isinstance(values, str | bytes) or not isinstance(values, Iterable):
        raise _fail(owner, name, expected, values)
    items = tuple(values)
    if not all(isinstance(v, numbers.Real) and not isinstance(v, bool) for v in items):
        raise _fail(owner, name, expected, values)
    out = tuple(float(v) for v in items)
    if not all(math.isfinite(v) and (v > 0 or not positive) for v in out):
        raise _fail(owner, name, expected, values)
    return out
