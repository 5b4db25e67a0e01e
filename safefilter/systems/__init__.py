"""Benchmark and tutorial systems with their analytic ICBFs."""

from __future__ import annotations

from .acc import ACCBarrier, AdaptiveCruiseControl
from .base import PositionGoalSystem
from .double_integrator import DoubleIntegrator, DoubleIntegratorBarrier
from .obstacles import PAPER_VEHICLE_OBSTACLES, Obstacles, random_layout
from .vehicle import Vehicle, VehicleBarrier, VehicleGoToGoal

__all__ = [
    "ACCBarrier",
    "AdaptiveCruiseControl",
    "DoubleIntegrator",
    "DoubleIntegratorBarrier",
    "Obstacles",
    "PAPER_VEHICLE_OBSTACLES",
    "PositionGoalSystem",
    "Vehicle",
    "VehicleBarrier",
    "VehicleGoToGoal",
    "random_layout",
]
