"""safefilter: provably safe inputs for unknown nonlinear systems with input constraints.

Neural integral control barrier functions (Zinage, Chandra & Bakolas, L4DC
2024): ``u̇ = φ(x,u) + v`` with v the minimum-norm correction that keeps an
ICBF h(x, u) ≥ 0 (h ≥ 0 is safe). Importing this package loads neither torch
nor casadi.
"""

from __future__ import annotations

from . import _packaging  # noqa: F401  # isort: skip
from solvers.exceptions import (
    InfeasibleError,
    MissingDependencyError,
    ProblemError,
    SafeFilterError,
    SolverError,
    SolverNotFoundError,
)

from .cbf import cbf_row
from .certified_region import CertifiedRegion
from .class_k import CubicClassK, LinearClassK
from .filter import FilterResult, ICBFFilter
from .guards import BarrierGuard, InputSetGuard, LookaheadGuard
from .icbf import p_q, soft_min
from .integral_law import SimpleTrackingLaw, TrackingLaw, policy_jacobian
from .integrators import euler_step, rk4_step
from .oracle import oracle_filter
from .plugins import FunctionBarrier, check_gradients
from .protocols import Barrier, BarrierRows, ClassK, Dynamics, IntegralLaw, Policy, System
from .qp_options import QPOptions
from .sampled_data import SampledDataMargin
from .sets import Ball, Box
from .simulation import Metrics, Trajectory, simulate, trajectory_metrics
from .systems import (
    AdaptiveCruiseControl,
    DoubleIntegrator,
    Obstacles,
    Quadrotor,
    QuadrotorPendulum,
    Vehicle,
    VehicleBarrier,
    VehicleGoToGoal,
    make_system,
)

__version__ = "0.1.0"

__all__ = [
    "oracle_filter",
    "AdaptiveCruiseControl",
    "Ball",
    "Barrier",
    "BarrierGuard",
    "BarrierRows",
    "Box",
    "ClassK",
    "CubicClassK",
    "CertifiedRegion",
    "DoubleIntegrator",
    "Dynamics",
    "FilterResult",
    "FunctionBarrier",
    "ICBFFilter",
    "InfeasibleError",
    "InputSetGuard",
    "IntegralLaw",
    "LinearClassK",
    "LookaheadGuard",
    "Metrics",
    "MissingDependencyError",
    "Obstacles",
    "Policy",
    "Quadrotor",
    "QuadrotorPendulum",
    "ProblemError",
    "QPOptions",
    "SampledDataMargin",
    "SafeFilterError",
    "SimpleTrackingLaw",
    "SolverError",
    "SolverNotFoundError",
    "System",
    "TrackingLaw",
    "Trajectory",
    "Vehicle",
    "VehicleBarrier",
    "VehicleGoToGoal",
    "__version__",
    "cbf_row",
    "check_gradients",
    "euler_step",
    "make_system",
    "p_q",
    "policy_jacobian",
    "rk4_step",
    "simulate",
    "soft_min",
    "trajectory_metrics",
]
