"""Stall detection for the deadlock supervisor (docs/design.md §4).

A step is **still** when the position p moved less than ``speed·Δt``:
``‖p_k − p_{k−1}‖ < speed·Δt`` (m). A still step is **blocked** when the filter held
the state back — its correction is nonzero, ``max_i |v_i| > v_tol``, or a guard
shortened the step — or, with ``count_idle``, when the position is outside the goal
(``‖p − g‖ > goal_tolerance``) and within ``near_goal`` of it. ``patience``
consecutive still, blocked steps make a **stall**.

Idle stalls (the filter not acting) are the car-like nominal's Brockett stall near
the goal and a learned π_θ's spurious equilibria away from it; ``near_goal = None``
counts them everywhere.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from solvers.exceptions import ProblemError

from . import _checks

__all__ = ["StallDetector"]


@dataclass(frozen=True)
class StallDetector:
    """When the supervised closed loop counts as stalled: ``patience`` consecutive
    steps that moved the position less than ``speed·Δt`` while blocked (the filter
    correcting, or an idle step with ``count_idle``)."""

    speed: float = 0.05
    """Speed below which a step counts as still: the position moved less than
    ``speed·Δt`` in it (m/s, > 0)."""

    patience: int = 5
    """Consecutive still, blocked steps that make a stall (steps, ≥ 1)."""

    v_tol: float = 1e-6
    """The filter counts as correcting when ``max_i |v_i|`` of its correction exceeds
    this (the input's units, ≥ 0)."""

    count_idle: bool = True
    """Count still steps with the filter idle as blocked too (outside the goal
    tolerance, within ``near_goal`` of the goal)."""

    near_goal: float | None = None
    """Distance to the goal within which idle still steps count (m, > 0); None:
    everywhere."""

    def __post_init__(self) -> None:
        name = type(self).__name__
        set_ = object.__setattr__
        set_(self, "speed", _checks.real(name, "speed", self.speed, "m/s", low=0.0))
        set_(self, "patience", _checks.integer(name, "patience", self.patience, 1, "steps"))
        set_(
            self,
            "v_tol",
            _checks.real(name, "v_tol", self.v_tol, "input units", low=0.0, strict=False),
        )
        if not isinstance(self.count_idle, bool | np.bool_):
            raise ProblemError(f"{name}.count_idle must be True or False, got {self.count_idle!r}")
        set_(self, "count_idle", bool(self.count_idle))
        if self.near_goal is not None:
            set_(
                self,
                "near_goal",
                _checks.real(
                    name,
                    "near_goal",
                    self.near_goal,
                    "m, or None for everywhere",
                    low=0.0,
                    finite=False,
                ),
            )

    def still(self, moved: float, dt: float) -> bool:
        """A step of period ``dt`` (s) that moved the position ``moved`` (m) is still."""
        return moved < self.speed * dt

    def blocked(self, correcting: bool, distance: float, goal_tolerance: float) -> bool:
        """A step counts toward a stall: the filter was ``correcting``, or (``count_idle``)
        the position is ``distance`` (m) from the goal with ``goal_tolerance < distance <
        near_goal``."""
        near = math.inf if self.near_goal is None else self.near_goal
        return correcting or (self.count_idle and goal_tolerance < distance < near)

    def drift_limit(self, dt: float) -> float:
        """How far the position may creep during ``patience`` still steps (m):
        ``patience·speed·Δt``."""
        return self.patience * self.speed * dt
