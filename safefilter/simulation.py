"""Closed-loop simulation of a controller on a position-goal system (docs/design.md §5).

A controller is any callable ``(x, u) -> (u_next, info)`` — ``ICBFFilter.step``
fits, and so does an NMPC or a baseline wrapped the same way. The plant is
integrated with RK4 under zero-order hold of the input; controller time and
plant time are measured apart.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from solvers.exceptions import ProblemError

from .integrators import rk4_step
from .protocols import System

__all__ = ["Trajectory", "Metrics", "simulate", "trajectory_metrics"]

Controller = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, Any]]


@dataclass(frozen=True, eq=False)
class Trajectory:
    """States (K+1, n), inputs applied (K, m), times (K+1,) s, and per-step records."""

    states: np.ndarray
    inputs: np.ndarray
    times: np.ndarray
    controller_times: np.ndarray
    plant_time: float
    statuses: list[str] = field(default_factory=list)
    reached_step: int | None = None
    fallback_steps: int = 0


@dataclass(frozen=True)
class Metrics:
    """docs/design.md §5's per-trajectory metrics.

    ``cost`` J = Σ_k x_kᵀQx_k + u_kᵀRu_k up to the goal (or the horizon);
    ``collisions`` steps with a position inside an obstacle; ``input_violations``
    steps with u outside U (tolerance 1e-9); ``min_clearance`` (m) over the finite
    states (NaN if there are none);
    ``controller_time`` and ``plant_time`` in seconds; ``fallbacks`` steps whose
    controller said so (``info.fallback``: a filter fallback, an NMPC safe stop);
    ``status_counts`` per status.
    """

    success: bool
    time_to_goal: float | None
    cost: float
    collisions: int
    input_violations: int
    min_clearance: float
    controller_time: float
    plant_time: float
    fallbacks: int
    status_counts: dict[str, int]

    def as_dict(self) -> dict[str, Any]:
        """Plain-dict view (JSON-friendly)."""
        return dict(self.__dict__)


def simulate(
    system: System,
    controller: Controller,
    x0: Any,
    u0: Any = None,
    *,
    horizon: float = 10.0,
    dt: float = 0.1,
    goal_tolerance: float = 0.05,
    stop_at_goal: bool = True,
    substeps: int = 1,
) -> Trajectory:
    """Run the closed loop from ``x0`` for ``horizon`` seconds at control period ``dt``.

    ``system`` follows the ``System`` protocol (``safefilter.protocols.System``: its
    ``dynamics`` is the plant, ``position`` and ``goal`` decide when it arrived).
    ``controller(x, u)`` gets the state and the input applied last step and
    returns the next input (applied over the coming step). ``u0`` defaults to
    zero, which lies in U for every system here. The plant takes ``substeps``
    RK4 steps per control period.
    """
    x = np.asarray(x0, dtype=float).copy()
    if x.shape != (system.state_dim,):
        raise ProblemError(f"x0 must have shape ({system.state_dim},), got {x.shape}")
    u = np.zeros(system.input_dim) if u0 is None else np.asarray(u0, dtype=float).copy()
    if u.shape != (system.input_dim,):
        raise ProblemError(f"u0 must have shape ({system.input_dim},), got {u.shape}")
    steps = int(round(horizon / dt))
    states, inputs, ctrl_times, statuses = [x.copy()], [], [], []
    plant = 0.0
    fallback_steps = 0
    reached = None
    goal = np.asarray(system.goal, dtype=float)
    h = dt / substeps
    for k in range(steps):
        t0 = time.perf_counter()
        u_next, info = controller(x, u)
        ctrl_times.append(time.perf_counter() - t0)
        status = getattr(info, "status", None)
        statuses.append("" if status is None else str(status))
        fallback_steps += bool(getattr(info, "fallback", False))
        u = np.asarray(u_next, dtype=float)
        t1 = time.perf_counter()
        for _ in range(substeps):
            x = rk4_step(system.dynamics, x, u, h)
        plant += time.perf_counter() - t1
        states.append(x.copy())
        inputs.append(u.copy())
        if np.linalg.norm(system.position(x) - goal) <= goal_tolerance:
            reached = k + 1
            if stop_at_goal:
                break
    n_steps = len(inputs)
    return Trajectory(
        states=np.array(states),
        inputs=np.array(inputs).reshape(n_steps, system.input_dim),
        times=dt * np.arange(n_steps + 1),
        controller_times=np.array(ctrl_times),
        plant_time=plant,
        statuses=statuses,
        reached_step=reached,
        fallback_steps=fallback_steps,
    )


def _weight_matrix(name: str, value: Any, dim: int) -> np.ndarray:
    """A scalar w means w·I; a (dim, dim) array is used as it is."""
    w = np.asarray(value, dtype=float)
    if w.ndim == 0:
        return float(w) * np.eye(dim)
    if w.shape != (dim, dim):
        raise ProblemError(f"{name} must be a scalar or have shape ({dim}, {dim}), got {w.shape}")
    return w


def trajectory_metrics(
    system: System,
    traj: Trajectory,
    Q: Any = None,
    R: Any = 0.1,
    input_tolerance: float = 1e-9,
) -> Metrics:
    """Metrics of one trajectory of a ``System``; Q defaults to I, R to 0.1·I
    (docs/design.md §5)."""
    n, m = system.state_dim, system.input_dim
    Qm = _weight_matrix("Q", 1.0 if Q is None else Q, n)
    Rm = _weight_matrix("R", R, m)
    end = traj.reached_step if traj.reached_step is not None else len(traj.inputs)
    xs, us = traj.states[:end], traj.inputs[:end]
    cost = float(np.einsum("ki,ij,kj->", xs, Qm, xs) + np.einsum("ki,ij,kj->", us, Rm, us))
    clearance = system.obstacles.clearance(system.position(traj.states))
    finite = np.isfinite(clearance)
    in_u = (
        system.input_set.margin(traj.inputs) >= -input_tolerance
        if len(traj.inputs)
        else np.ones(0, bool)
    )
    counts = Counter(traj.statuses)
    return Metrics(
        success=traj.reached_step is not None,
        time_to_goal=None if traj.reached_step is None else float(traj.times[traj.reached_step]),
        cost=cost,
        collisions=int(np.sum(clearance < 0)),
        input_violations=int(np.sum(~in_u)),
        min_clearance=float(np.min(clearance[finite])) if finite.any() else math.nan,
        controller_time=float(traj.controller_times.sum()),
        plant_time=float(traj.plant_time),
        fallbacks=int(traj.fallback_steps),
        status_counts=dict(counts),
    )
