"""Multi-agent navigation baselines of the paper's Tables 1–2, from real packages
(docs/design.md §6).

- :class:`ORCAMAPF` — a global shortest path (``extremitypathfinder`` visibility graph in
  2-D, ``pathfinding3d`` grid A* in 3-D) tracked by ORCA (``pyrvo``/RVO2 in 2-D,
  ``rvo23d``/jt-pyrvo23d in 3-D).
- :class:`CADRL` — the pretrained SA-CADRL network shipped in ``gym-collision-avoidance``
  (planar; in 3-D with an altitude loop, labelled so).

Both return velocity commands that a tracking law (:mod:`.tracking`) maps onto the
system's own inputs inside U, so costs are scored on the same model as every other
method. Both are controllers ``(x, u_prev) -> (u_next, info)`` for
:func:`safefilter.simulate`.

The packages are an optional extra, ``pip install 'safefilter[baselines]'``; importing
this package does not import them. :func:`make_baseline` for a baseline whose package
is missing raises ``solvers.exceptions.MissingDependencyError`` (an ``ImportError``)
naming that command,
and :func:`available_baselines` lists the baselines that can be built here.
"""

from __future__ import annotations

import importlib.util
from typing import Any

from solvers.exceptions import ProblemError

from .cadrl import CADRL, CADRLSettings
from .orca_mapf import ORCAMAPF, ORCAMAPFSettings, circle_polygon, signed_area
from .tracking import (
    INSTALL_HINT,
    BaselineInfo,
    QuadrotorVelocityTracker,
    VehicleVelocityTracker,
    make_tracker,
)

__all__ = [
    "BASELINE_PACKAGES",
    "BaselineInfo",
    "CADRL",
    "CADRLSettings",
    "INSTALL_HINT",
    "ORCAMAPF",
    "ORCAMAPFSettings",
    "QuadrotorVelocityTracker",
    "VehicleVelocityTracker",
    "available_baselines",
    "circle_polygon",
    "make_baseline",
    "make_tracker",
    "signed_area",
]

BASELINE_PACKAGES: dict[str, tuple[str, ...]] = {
    "orca_mapf": ("pyrvo", "extremitypathfinder", "rvo23d", "pathfinding3d"),
    "cadrl": ("gym", "gym_collision_avoidance"),
}
"""Importable modules each baseline needs (2-D and 3-D together for ORCA-MAPF)."""

_CLASSES: dict[str, Any] = {"orca_mapf": ORCAMAPF, "cadrl": CADRL}


def _found(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def available_baselines() -> list[str]:
    """Names of the baselines whose packages are all installed (without importing them)."""
    return [name for name, mods in BASELINE_PACKAGES.items() if all(map(_found, mods))]


def make_baseline(name: str, system: Any, **settings: Any) -> Any:
    """Build the baseline called ``name`` (``"orca_mapf"`` or ``"cadrl"``) for ``system``.

    Keyword arguments are fields of that baseline's settings dataclass.

    Raises
    ------
    ProblemError
        On an unknown name.
    solvers.exceptions.MissingDependencyError
        When a package the baseline needs for ``system`` is not installed.
    """
    if name not in _CLASSES:
        raise ProblemError(f"unknown baseline {name!r}; expected one of {sorted(_CLASSES)}")
    config = (ORCAMAPFSettings if name == "orca_mapf" else CADRLSettings)(**settings)
    return _CLASSES[name](system, config)
