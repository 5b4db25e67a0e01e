"""A nominal policy whose goal can be moved: the deadlock supervisor's handle on the
nominal (docs/design.md §4).

The supervisor escapes a stall by steering the nominal to a subgoal for a while.
``GoalSwitchingPolicy`` wraps the nominal π and exposes ``set_goal``: a dataclass
policy with a ``goal`` field (``VehicleGoToGoal``) gets the field replaced; any other
policy (a learned π_θ) has its position input shifted.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from safefilter.systems.base import position_index
from solvers.exceptions import ProblemError

__all__ = ["GoalSwitchingPolicy"]


class GoalSwitchingPolicy:
    """A nominal policy whose goal the supervisor can move: ``π(x)`` with a mutable goal.

    A dataclass policy with a ``goal`` field (``VehicleGoToGoal``) gets its goal
    replaced. Any other policy — a learned π_θ trained to reach ``goal`` —
    is steered to a subgoal ``s`` by shifting its position input,
    ``π_s(x) = π(x − E(s − goal))`` with E embedding a position into the state
    (``position_index``); exact for a translation-invariant go-to-goal law, an
    approximation for a learned one (the shifted state must stay near its
    training data). ``__call__`` and ``jacobian`` follow the current goal.
    """

    def __init__(self, policy: Any, goal: Any = None, position_index: Any = None) -> None:
        self.base: Any = policy
        self._replace = dataclasses.is_dataclass(policy) and hasattr(policy, "goal")
        if self._replace:
            self._goal = np.asarray(policy.goal, dtype=float)
        else:
            if goal is None or position_index is None:
                raise ProblemError(
                    "a policy without a 'goal' field needs goal= and position_index= "
                    "(the state indices of the position)"
                )
            self._goal = np.asarray(goal, dtype=float)
            self._index = np.asarray(position_index, dtype=int)
            if self._index.shape != self._goal.shape:
                raise ProblemError(
                    f"position_index must have the goal's shape {self._goal.shape}, "
                    f"got {self._index.shape}"
                )
        self.current: Any = policy
        self._shift: np.ndarray | None = None

    @classmethod
    def for_system(cls, policy: Any, system: Any) -> GoalSwitchingPolicy:
        """``policy`` made steerable toward subgoals of ``system``: its ``goal`` field
        replaced when it has one, else its position input shifted (``system.goal`` and
        the system's position indices)."""
        if dataclasses.is_dataclass(policy) and hasattr(policy, "goal"):
            return cls(policy)
        return cls(policy, goal=system.goal, position_index=position_index(system))

    @property
    def goal(self) -> np.ndarray:
        """The goal the policy steers to now."""
        if self._replace:
            return np.asarray(self.current.goal, dtype=float)
        return self._goal if self._shift is None else self._goal + self._shift

    @property
    def base_goal(self) -> np.ndarray:
        """The original goal."""
        return self._goal

    @property
    def shifts_input(self) -> bool:
        """True when subgoals shift the base policy's position input (no ``goal`` field)."""
        return not self._replace

    @property
    def position_index(self) -> np.ndarray | None:
        """The state indices the shift applies to (None for a goal-replacing policy)."""
        return None if self._replace else self._index

    @property
    def shift(self) -> np.ndarray | None:
        """The shift s − goal applied to the position input now (None: the original goal)."""
        return self._shift

    def set_goal(self, goal: np.ndarray | None) -> None:
        """Steer to ``goal``; None restores the original goal."""
        if self._replace:
            self.current = self.base if goal is None else dataclasses.replace(self.base, goal=goal)
        else:
            self._shift = None if goal is None else np.asarray(goal, dtype=float) - self._goal

    def _shifted(self, x: np.ndarray) -> np.ndarray:
        if self._shift is None:
            return x
        xs = np.array(x, dtype=float, copy=True)
        xs[self._index] -= self._shift
        return xs

    def __call__(self, x: np.ndarray) -> np.ndarray:
        if self._replace:
            return self.current(x)
        return self.base(self._shifted(x))

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """∂π/∂x of the current policy."""
        from safefilter.integral_law import policy_jacobian

        if self._replace:
            return policy_jacobian(self.current, x)
        return policy_jacobian(self.base, self._shifted(x))
