"""What a benchmark system provides (a Protocol) and helpers shared by systems."""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from ..protocols import Barrier
from ..sets import Ball, Box
from .obstacles import Obstacles

__all__ = ["PositionGoalSystem", "axis_labels", "position_index"]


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


def axis_labels(system: Any, n: int | None = None, m: int | None = None) -> tuple[str, ...]:
    """Labels with units of ``(x, u)``'s coordinates: the system's ``state_labels`` and
    ``input_labels`` where it has them for n states and m inputs (default: its own
    sizes), else ``x0, …, u0, …``."""
    n = int(system.state_dim if n is None else n)
    m = int(system.input_dim if m is None else m)
    states = tuple(getattr(system, "state_labels", ()) or ())
    inputs = tuple(getattr(system, "input_labels", ()) or ())
    if len(states) != n:
        states = tuple(f"x{j}" for j in range(n))
    if len(inputs) != m:
        inputs = tuple(f"u{j}" for j in range(m))
    return states + inputs
