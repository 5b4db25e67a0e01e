"""Build the benchmark systems by name, with docs/design.md §4's default obstacle layouts.

``make_system("vehicle")`` is the vehicle among the two paper obstacles;
``make_system("quadrotor")`` and ``make_system("quadrotor_pendulum")`` place three seeded
random spheres (``random_layout``); ``make_system("double_integrator")`` is the planar
double integrator with its one default obstacle. Passing ``obstacles=M`` replaces the
default by M seeded random circles (2-D) or spheres (3-D); ``obstacles=0`` gives a free
workspace; an ``Obstacles`` instance is used as the layout itself (how a run folder's
recorded layout is rebuilt).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from solvers.exceptions import ProblemError

from .double_integrator import DoubleIntegrator
from .obstacles import PAPER_VEHICLE_OBSTACLES, Obstacles, random_layout
from .quadrotor import Quadrotor
from .quadrotor_pendulum import QuadrotorPendulum
from .vehicle import Vehicle

__all__ = ["make_system", "SYSTEM_NAMES", "DEFAULT_OBSTACLES"]

DEFAULT_OBSTACLES = {"vehicle": None, "quadrotor": 3, "quadrotor_pendulum": 3}
"""Default obstacle count per system; None means the system's fixed default layout."""


def _vehicle(obstacles: Obstacles | None) -> Any:
    return Vehicle(obstacles=PAPER_VEHICLE_OBSTACLES if obstacles is None else obstacles)


def _double_integrator(obstacles: Obstacles | None) -> Any:
    return DoubleIntegrator() if obstacles is None else DoubleIntegrator(obstacles=obstacles)


def _quadrotor(obstacles: Obstacles | None) -> Any:
    return Quadrotor() if obstacles is None else Quadrotor(obstacles=obstacles)


def _quadrotor_pendulum(obstacles: Obstacles | None) -> Any:
    return QuadrotorPendulum() if obstacles is None else QuadrotorPendulum(obstacles=obstacles)


_BUILDERS: dict[str, tuple[int, Callable[[Obstacles | None], Any]]] = {
    "vehicle": (2, _vehicle),
    "quadrotor": (3, _quadrotor),
    "quadrotor_pendulum": (3, _quadrotor_pendulum),
    "double_integrator": (2, _double_integrator),
}

SYSTEM_NAMES = tuple(_BUILDERS)
"""The names ``make_system`` knows."""


def make_system(name: str, obstacles: int | Obstacles | None = None, seed: int = 0) -> Any:
    """The system called ``name`` with its obstacles.

    Parameters
    ----------
    name : one of SYSTEM_NAMES
    obstacles : int, Obstacles or None
        None: docs/design.md §4's default (vehicle: the two paper circles; quadrotor and
        quadrotor_pendulum: 3 random spheres; double integrator: its one circle).
        An int M ≥ 0: M non-overlapping random balls in [0.15, 0.85]^d, clear of the goal.
        An ``Obstacles`` of the system's dimension: that layout, in place of the default
        (``dataclasses.replace``).
    seed : int
        Seed of the random layout (``numpy.random.default_rng(seed)``).

    Raises
    ------
    ProblemError
        On an unknown name, a negative or non-integer count, or a layout of another
        dimension.
    """
    if name not in _BUILDERS:
        raise ProblemError(f"unknown system name {name!r}; expected one of {list(SYSTEM_NAMES)}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise ProblemError(f"seed must be an int, got {seed!r}")
    dim, build = _BUILDERS[name]
    if isinstance(obstacles, Obstacles):
        if obstacles.count and obstacles.dim != dim:
            raise ProblemError(
                f"{name} needs {dim}-D obstacles, got a layout of dimension {obstacles.dim}"
            )
        return replace(build(None), obstacles=obstacles)
    if obstacles is not None and (
        isinstance(obstacles, bool) or not isinstance(obstacles, (int, np.integer)) or obstacles < 0
    ):
        raise ProblemError(
            f"obstacles must be None, an int >= 0 or an Obstacles layout, got {obstacles!r}"
        )
    count = DEFAULT_OBSTACLES.get(name) if obstacles is None else int(obstacles)
    layout = None if count is None else random_layout(count, dim, np.random.default_rng(seed))
    return build(layout)
