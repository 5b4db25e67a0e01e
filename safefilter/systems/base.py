"""What a benchmark system provides (a Protocol) and helpers shared by systems."""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from ..protocols import Barrier
from ..sets import Ball, Box
from .obstacles import Obstacles

__all__ = ["PositionGoalSystem", "position_index"]


@runtime_checkable
class PositionGoalSystem(Protocol):
    """A system whose task is to bring its position to a goal among obstacles.

    ``dynamics(x, u)`` works batched: x (..., n), u (..., m) -> (..., n).
    """

    name: str
    state_dim: int
    input_dim: int
    obstacles: Obstacles
    input_set: Ball
    goal: np.ndarray

    def dynamics(self, x: np.ndarray, u: np.ndarray) -> np.ndarray: ...

    def position(self, x: np.ndarray) -> np.ndarray: ...

    def state_box(self) -> Box: ...

    def analytic_barrier(self) -> Barrier: ...

    def sample_initial_states(self, count: int, rng: np.random.Generator) -> np.ndarray: ...


def position_index(system: Any) -> tuple[int, ...]:
    """The state coordinates that ``system.position`` reads, found by probing with the
    identity (works for any linear selection of the state)."""
    pos = np.asarray(system.position(np.eye(system.state_dim)))  # (n, d)
    return tuple(int(np.argmax(np.abs(pos[:, j]))) for j in range(pos.shape[1]))
