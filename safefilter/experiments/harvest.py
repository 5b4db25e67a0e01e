"""Harvest the filter QPs that real closed loops produce, for the solver study.

Closed loops of ``ICBFFilter`` (QP mode, every barrier row hard, the default
back-end, γ(h) = 5h) are run on

- the vehicle with its analytic barrier (one row per obstacle plus the
  input-ball row) and the nominal ``VehicleGoToGoal`` through a ``TrackingLaw``;
- the double integrator with its analytic barrier and a PD nominal
  ``π(x) = −k_p (p − g) − k_d ṗ``;
- the quadrotor-pendulum from ``safefilter.systems.registry.make_system`` with its
  analytic barrier and ``nominal()`` (skipped with a ``HarvestWarning`` and a note if
  it cannot be built).

At every step, from the step's ``FilterResult`` (p (k, m), q (k,), φ (m,),
h (k,)) and the input u (m,) it was computed at, four instances are built
(docs/design.md §2), in this order:

``plain``
    The paper's QP: one hard row, the soft-min ``h = −(1/β) log Σ exp(−β h_i)``
    of the rows (β = 15, the filter's closed-form default), no bounds. With
    ``w = softmax(−β h)`` and linear γ: ``p = Σ w_i p_i`` and
    ``q = Σ w_i (q_i + γ₀ h_i) − γ₀ h`` — what ``mode="closed_form"`` builds.
``bounded``
    Every row hard, with rate bounds ``|v| ≤ v_rate`` (``v_rate`` drawn per run,
    seeded, from ``VEHICLE_RATE`` / ``DOUBLE_INTEGRATOR_RATE``) and next-input
    bounds ``|u + Δt(φ + v)| ≤ r_U`` (the box around the input ball).
``slack``
    Obstacle rows soft, the input-set row hard, ρ = 1e4, penalty mode.
``multirow``
    Every row hard, no bounds (the QP the loop itself solved).
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from safefilter.filter import FilterResult, ICBFFilter
from safefilter.icbf import soft_min
from safefilter.integral_law import TrackingLaw
from safefilter.protocols import BarrierRows
from safefilter.simulation import simulate
from safefilter.systems.registry import make_system
from solvers import ICBFProblem
from solvers.exceptions import ProblemError
from solvers.study.instances import InstanceSet

__all__ = ["HARVEST_CLASSES", "HarvestWarning", "PDPolicy", "harvest", "soft_min_row", "variants"]

HARVEST_CLASSES = ("plain", "bounded", "slack", "multirow")
GAMMA = 5.0
"""γ₀ of the linear class-K function used by every harvested loop (1/s)."""
BETA = 15.0
"""Soft-min sharpness for the plain class (1/units of h)."""
SLACK_WEIGHT = 1e4
VEHICLE_RATE = (3.0, 4.5)
"""Range of the per-run rate bound |v_j| ≤ v_rate for the vehicle's bounded class (1/s units
of u). The vehicle's unbounded filter needs |v| up to ≈ 3.4 near obstacles, so this range
gives a few percent bound-active and infeasible instances rather than a trivial box."""
DOUBLE_INTEGRATOR_RATE = (10.0, 20.0)
"""The same for the double integrator (m/s³), whose unbounded filter needs |v| up to ≈ 15."""


class HarvestWarning(UserWarning):
    """A system could not be built for harvesting; the set is made without it."""


@dataclass(frozen=True, eq=False)
class PDPolicy:
    """``π(x) = −k_p (p − goal) − k_d ṗ`` for a state ``x = (p, ṗ)`` (2d,); input (d,)."""

    dim: int
    kp: float = 2.0
    kd: float = 2.5
    goal: Any = None

    def __call__(self, x: np.ndarray) -> np.ndarray:
        d = self.dim
        g = np.zeros(d) if self.goal is None else np.asarray(self.goal, dtype=float)
        return -self.kp * (x[:d] - g) - self.kd * x[d:]

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """∂π/∂x (d, 2d)."""
        eye = np.eye(self.dim)
        return np.hstack([-self.kp * eye, -self.kd * eye])


def soft_min_row(
    p: np.ndarray, q: np.ndarray, h: np.ndarray, gamma0: float = GAMMA, beta: float = BETA
) -> tuple[np.ndarray, float]:
    """The soft-min barrier's single row (p (m,), q) from k rows p (k, m), q (k,), h (k,).

    ``h_sm = −(1/β) log Σ exp(−β h_i)``, ``w = softmax(−β h)`` (``safefilter.icbf.soft_min``,
    the filter's own); then ``p_sm = Σ w_i p_i`` and, for γ(h) = γ₀h,
    ``q_sm = Σ w_i (q_i + γ₀ h_i) − γ₀ h_sm`` (``q_i + γ₀h_i = −(∂h_i/∂x·F + ∂h_i/∂u·φ)``
    is linear in the gradient, so it is carried through ``soft_min`` as a one-column
    ``dh_dx``).
    """
    if h.shape[0] == 1:
        return p[0].copy(), float(q[0])
    drift = (q + gamma0 * h)[:, None]
    row = soft_min(BarrierRows(h=h, dh_dx=drift, dh_du=p), beta)
    return row.dh_du[0], float(row.dh_dx[0, 0] - gamma0 * row.h[0])


def variants(
    result: FilterResult,
    u: np.ndarray,
    dt: float,
    rate: float,
    input_radius: float,
    soft: np.ndarray,
) -> list[tuple[str, ICBFProblem]]:
    """The four instances (``HARVEST_CLASSES`` order) of one filter step.

    Parameters
    ----------
    result : FilterResult
        The step (QP mode, every row): p (k, m), q (k,), φ (m,), h (k,).
    u : array (m,)
        The input the step was computed at.
    dt : float
        Control period (s).
    rate : float
        Rate bound ``|v_j| ≤ rate`` (units of u per second).
    input_radius : float
        ``|u_j| ≤ input_radius`` on the next input (the box around the input ball).
    soft : bool array (k,)
        Rows made soft in the slack class.
    """
    p, q, h, phi = result.p, result.q, result.h, result.phi
    p_sm, q_sm = soft_min_row(p, q, h)
    return [
        ("plain", ICBFProblem(p=p_sm, q=q_sm)),
        (
            "bounded",
            ICBFProblem(
                p=p,
                q=q,
                v_lb=-rate,
                v_ub=rate,
                u=u,
                phi=phi,
                dt=dt,
                u_lb=-input_radius,
                u_ub=input_radius,
            ),
        ),
        (
            "slack",
            ICBFProblem(p=p, q=q, soft=soft, slack_weight=SLACK_WEIGHT, slack_mode="penalty"),
        ),
        ("multirow", ICBFProblem(p=p, q=q)),
    ]


@dataclass
class _Run:
    name: str
    system: Any
    barrier: Any
    policy: Any
    starts: np.ndarray
    rate_range: tuple[float, float]
    input_radius: float


def _quadrotor_run(count: int, rng: np.random.Generator, notes: list[str]) -> _Run | None:
    try:
        system = make_system("quadrotor_pendulum")
        barrier, policy = system.analytic_barrier(), system.nominal()
        starts = system.sample_initial_states(count, rng)
        radius = float(system.input_set.radius)
        return _Run("quadrotor_pendulum", system, barrier, policy, starts, (5.0, 10.0), radius)
    except Exception as exc:  # the other systems' instances are still worth having
        msg = f"quadrotor_pendulum skipped: {type(exc).__name__}: {exc}"
        warnings.warn(msg, HarvestWarning, stacklevel=3)
        notes.append(msg)
        return None


def harvest(
    vehicle_starts: int = 16,
    double_integrator_starts: int = 10,
    quadrotor_starts: int = 4,
    horizon: float = 10.0,
    dt: float = 0.05,
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
) -> InstanceSet:
    """Run the closed loops and return the harvested instance set.

    Parameters
    ----------
    vehicle_starts, double_integrator_starts, quadrotor_starts : int
        Seeded initial states per system (``sample_initial_states``).
    horizon : float
        Closed-loop horizon (s); a run stops early at the goal.
    dt : float
        Control period (s).
    seed : int
        Seed of ``numpy.random.default_rng`` (one generator per system, spawned).
    progress : callable or None
        Called with a short line after each run (the CLI prints it).

    Returns
    -------
    InstanceSet named ``"harvested"`` with labels in ``HARVEST_CLASSES``; its
    ``meta`` records the seeds, counts, the harvest time (s) and notes.
    """
    from safefilter.systems import DoubleIntegrator, Vehicle, VehicleGoToGoal

    for name, value in (
        ("vehicle_starts", vehicle_starts),
        ("double_integrator_starts", double_integrator_starts),
        ("quadrotor_starts", quadrotor_starts),
    ):
        if int(value) < 0:
            raise ProblemError(f"{name} must be a non-negative int, got {value}")
    if not (math.isfinite(dt) and dt > 0 and math.isfinite(horizon) and horizon > 0):
        raise ProblemError(f"dt and horizon must be finite positive (s), got {dt}, {horizon}")
    start = time.perf_counter()
    rngs = np.random.default_rng(seed).spawn(4)  # starts per system, then the rate bounds
    notes: list[str] = []
    vehicle = Vehicle()
    di = DoubleIntegrator()
    runs = [
        _Run(
            "vehicle",
            vehicle,
            vehicle.analytic_barrier(),
            VehicleGoToGoal(),
            vehicle.sample_initial_states(vehicle_starts, rngs[0]),
            VEHICLE_RATE,
            vehicle.input_radius,
        ),
        _Run(
            "double_integrator",
            di,
            di.analytic_barrier(),
            PDPolicy(di.dim),
            di.sample_initial_states(double_integrator_starts, rngs[1]),
            DOUBLE_INTEGRATOR_RATE,
            di.input_radius,
        ),
    ]
    if quadrotor_starts:
        quad = _quadrotor_run(quadrotor_starts, rngs[2], notes)
        if quad is not None:
            runs.append(quad)
    problems: list[ICBFProblem] = []
    labels: list[str] = []
    sources: list[str] = []
    steps: dict[str, int] = {}
    rates: dict[str, list[float]] = {}
    for run in runs:
        law = TrackingLaw(run.policy, run.system.dynamics)
        steps[run.name] = 0
        run_rates = rngs[3].uniform(*run.rate_range, size=len(run.starts))
        rates[run.name] = run_rates.tolist()
        for j, x0 in enumerate(run.starts):
            filt = ICBFFilter(run.system.dynamics, run.barrier, law, dt=dt, gamma=GAMMA, mode="qp")
            records: list[tuple[np.ndarray, FilterResult]] = []

            def controller(x: np.ndarray, u: np.ndarray, filt=filt, records=records) -> Any:
                u_next, res = filt.step(x, u)
                records.append((u.copy(), res))
                return u_next, res

            simulate(run.system, controller, x0, horizon=horizon, dt=dt)
            for t, (u, res) in enumerate(records):
                if not (np.all(np.isfinite(res.p)) and np.all(np.isfinite(res.q))):
                    continue
                k = res.p.shape[0]
                soft = np.arange(k) < k - 1  # obstacle rows soft; the input-set row (last) hard
                for label, prob in variants(res, u, dt, run_rates[j], run.input_radius, soft):
                    problems.append(prob)
                    labels.append(label)
                    sources.append(f"{run.name}/run{j}/step{t}")
            steps[run.name] += len(records)
            if progress is not None:
                progress(f"{run.name} run {j}: {len(records)} steps, {len(problems)} instances")
    elapsed = time.perf_counter() - start
    meta = {
        "generator": "safefilter.experiments.harvest.harvest",
        "seed": seed,
        "dt": dt,
        "horizon": horizon,
        "gamma0": GAMMA,
        "beta": BETA,
        "slack_weight": SLACK_WEIGHT,
        "starts": {
            "vehicle": vehicle_starts,
            "double_integrator": double_integrator_starts,
            "quadrotor_pendulum": quadrotor_starts
            if any(r.name == "quadrotor_pendulum" for r in runs)
            else 0,
        },
        "steps": steps,
        "rate_bounds": rates,
        "harvest_seconds": elapsed,
        "notes": notes,
    }
    return InstanceSet("harvested", problems, labels, sources, meta)
