"""What users plug in, as ``typing.Protocol``s: a hand-written function, a CasADi
expression wrapped in a function, or a torch network all fit.

Shapes: state x (n,), input u (m,); batched variants accept (N, n), (N, m).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = ["Dynamics", "Barrier", "BarrierRows", "IntegralLaw", "ClassK", "Policy", "System"]


@runtime_checkable
class Dynamics(Protocol):
    """``ẋ = F(x, u)``: x (n,), u (m,) -> ẋ (n,), units of state per second."""

    def __call__(self, x: np.ndarray, u: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class BarrierRows:
    """k barrier values and their gradients at one (x, u).

    ``h`` (k,), ``dh_dx`` (k, n), ``dh_du`` (k, m). ``h_i ≥ 0`` means safe.
    """

    h: np.ndarray
    dh_dx: np.ndarray
    dh_du: np.ndarray


@runtime_checkable
class Barrier(Protocol):
    """An ICBF ``h(x, u)`` with k rows (k = 1 for a single learned barrier)."""

    def rows(self, x: np.ndarray, u: np.ndarray) -> BarrierRows: ...


@runtime_checkable
class Policy(Protocol):
    """Nominal policy ``π(x)``: x (n,) -> u (m,)."""

    def __call__(self, x: np.ndarray) -> np.ndarray: ...


@runtime_checkable
class IntegralLaw(Protocol):
    """``φ(x, u)`` in ``u̇ = φ(x, u) + v``; ``f`` is F(x, u) when the caller has it."""

    def __call__(self, x: np.ndarray, u: np.ndarray, f: np.ndarray | None = None) -> np.ndarray: ...


@runtime_checkable
class ClassK(Protocol):
    """Extended class-K∞ function γ: R -> R, γ(0) = 0, strictly increasing."""

    def __call__(self, h: np.ndarray) -> np.ndarray: ...


@runtime_checkable
class System(Protocol):
    """A plant for ``simulate`` and ``trajectory_metrics``: a position goal among obstacles.

    Attributes
    ----------
    state_dim : int
        n.
    input_dim : int
        m.
    input_set : Box or Ball
        U ⊂ Rᵐ (``trajectory_metrics`` counts steps with u outside it).
    obstacles : Obstacles
        Balls in position space (``safefilter.systems.Obstacles``: ``centers`` (M, d)
        m, ``radii`` (M,) m); ``trajectory_metrics`` counts steps inside one.
    goal : (d,) array
        Goal position (m); ``simulate`` stops within ``goal_tolerance`` of it.
    """

    @property
    def state_dim(self) -> int: ...
    @property
    def input_dim(self) -> int: ...
    @property
    def input_set(self) -> Any: ...
    @property
    def obstacles(self) -> Any: ...
    @property
    def goal(self) -> np.ndarray: ...

    def dynamics(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """ẋ = F(x (n,), u (m,)) -> (n,), the true plant."""
        ...

    def position(self, x: np.ndarray) -> np.ndarray:
        """The position part (..., d) of states x (..., n), in metres."""
        ...
