"""Exception hierarchy shared by every safefilter package.

``SafeFilterError`` is the single root: catch it to catch anything this
library raises on purpose. Subclasses say what went wrong.
"""

from __future__ import annotations

__all__ = [
    "SafeFilterError",
    "ProblemError",
    "SolverNotFoundError",
    "SolverError",
    "InfeasibleError",
    "MissingDependencyError",
]


class SafeFilterError(Exception):
    """Root of every exception raised by safefilter, solvers, learning and verification."""


class ProblemError(SafeFilterError, ValueError):
    """The data handed in is malformed: wrong shape, non-finite, bad bounds or weights."""


class SolverNotFoundError(SafeFilterError, LookupError):
    """The requested back-end is unknown or its package is not installed."""


class SolverError(SafeFilterError, RuntimeError):
    """A back-end raised or returned something unusable."""


class InfeasibleError(SafeFilterError):
    """The hard constraints admit no solution (raised only where a caller asks for it)."""


class MissingDependencyError(SafeFilterError, ImportError):
    """An optional package a feature needs is not installed; the message names the pip
    extra that installs it."""
