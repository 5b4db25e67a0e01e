"""Benchmark and tutorial systems with their analytic ICBFs."""

from __future__ import annotations

from .acc import ACCBarrier, AdaptiveCruiseControl
from .base import PositionGoalSystem, axis_labels, position_index
from .double_integrator import DoubleIntegrator, DoubleIntegratorBarrier
from .obstacles import PAPER_VEHICLE_OBSTACLES, Obstacles, random_layout
from .quadrotor import HighOrderObstacleBarrier, Quadrotor, QuadrotorGoToGoal
from .quadrotor_pendulum import QuadrotorPendulum
from .registry import SYSTEM_NAMES, make_system
from .vehicle import Vehicle, VehicleBarrier, VehicleGoToGoal

__all__ = [
    "ACCBarrier",
    "AdaptiveCruiseControl",
    "DoubleIntegrator",
    "DoubleIntegratorBarrier",
    "HighOrderObstacleBarrier",
    "Obstacles",
    "PAPER_VEHICLE_OBSTACLES",
    "PositionGoalSystem",
    "Quadrotor",
    "QuadrotorGoToGoal",
    "QuadrotorPendulum",
    "SYSTEM_NAMES",
    "Vehicle",
    "VehicleBarrier",
    "VehicleGoToGoal",
    "make_system",
    "axis_labels",
    "position_index",
    "random_layout",
]
