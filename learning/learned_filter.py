"""The learned safety filter: h_θ, F_θ, π_θ (and φ) plugged into ``ICBFFilter``.

``filter_from_modules`` takes any torch modules — ours or a user's own —
with the shapes ``F(x (N,n), u (N,m)) -> (N,n)``, ``π(x (N,n)) -> (N,m)``,
``h(x (N,n), u (N,m)) -> (N,)`` (or (N, 1)), h ≥ 0 safe, and builds::

    ICBFFilter(TorchDynamics(F), TorchBarrier(h), TrackingLaw(TorchPolicy(π), TorchDynamics(F), K))

so that each step solves ``min ‖v‖² s.t. pᵀv ≥ q`` with ``p = ∂h/∂u`` and
``q = −(∂h/∂x·F + ∂h/∂u·φ + γ(h))`` by autograd, in closed form or with any
QP back-end. ``filter_from_run`` does the same for a ``LearnedRun``.
"""

from __future__ import annotations

from typing import Any

import torch

from safefilter.filter import ICBFFilter
from safefilter.guards import BarrierGuard, InputSetGuard, LookaheadGuard
from safefilter.integral_law import TrackingLaw
from safefilter.navigation.supervisor import (
    DeadlockSupervisor,
    EscapeRule,
    GoalSwitchingPolicy,
    StallDetector,
)
from safefilter.torch_models import TorchBarrier, TorchDynamics, TorchPolicy
from solvers.exceptions import ProblemError

from .checkpoints import LearnedRun
from .training import BARRIER_MARGIN

__all__ = [
    "BARRIERS",
    "STRUCTURED_GAMMA",
    "check_modules",
    "filter_from_modules",
    "filter_from_run",
    "guard_options",
    "numpy_adapters",
    "run_barrier",
    "supervised_filter_from_run",
]


def check_modules(
    dynamics: Any,
    policy: Any,
    barrier: Any,
    state_dim: int,
    input_dim: int,
    dtype: torch.dtype = torch.float32,
) -> None:
    """Evaluate the three modules once on a batch of 2 zeros; wrong shapes or NaN raise."""
    x = torch.zeros(2, state_dim, dtype=dtype)
    u = torch.zeros(2, input_dim, dtype=dtype)
    try:
        with torch.no_grad():
            f, pi, h = dynamics(x, u), policy(x), barrier(x, u)
    except Exception as err:
        raise ProblemError(
            f"the modules must accept x (N, {state_dim}) and u (N, {input_dim}) tensors of "
            f"dtype {dtype}: {type(err).__name__}: {err}"
        ) from err
    h = h[:, 0] if h.dim() == 2 and h.shape[1] == 1 else h
    expected = {
        "dynamics": (f, (2, state_dim)),
        "policy": (pi, (2, input_dim)),
        "barrier": (h, (2,)),
    }
    for name, (value, shape) in expected.items():
        if tuple(value.shape) != shape:
            raise ProblemError(
                f"{name} must return shape {('N',) + shape[1:]} for N=2 "
                f"(here {shape}), got {tuple(value.shape)}"
            )
        if not bool(torch.isfinite(value).all()):
            raise ProblemError(f"{name} returned non-finite values at x = 0, u = 0")


def filter_from_modules(
    dynamics: Any,
    policy: Any,
    barrier: Any,
    *,
    dt: float,
    gamma: Any = 1.0,
    gain: float = 10.0,
    mode: str = "closed_form",
    state_dim: int | None = None,
    input_dim: int | None = None,
    dtype: torch.dtype = torch.float32,
    **filter_options: Any,
) -> ICBFFilter:
    """An ``ICBFFilter`` on user-supplied torch modules F, π, h.

    Parameters
    ----------
    dynamics, policy, barrier : torch modules (or functions of tensors), see the module doc
    dt : float
        Control period Δt (s).
    gamma : float or callable
        γ₀ of γ(h) = γ₀ h (1/s), or an extended class-K∞ function.
    gain : float
        K of the tracking law φ (1/s).
    mode : {"closed_form", "qp"}
    state_dim, input_dim : int, optional
        When both are given, the modules are evaluated once and checked.
    dtype : torch dtype the modules take
    **filter_options
        Passed to ``ICBFFilter`` (solver, input_update, bounds, ...).
    """
    if state_dim is not None and input_dim is not None:
        check_modules(dynamics, policy, barrier, state_dim, input_dim, dtype)
    for module in (dynamics, policy, barrier):
        if isinstance(module, torch.nn.Module):
            module.eval()
    F, pi, h = numpy_adapters(dynamics, policy, barrier, dtype)
    law = TrackingLaw(pi, F, float(gain))
    return ICBFFilter(F, h, law, dt=dt, gamma=gamma, mode=mode, **filter_options)


def numpy_adapters(
    dynamics: Any,
    policy: Any,
    barrier: Any,
    dtype: torch.dtype = torch.float32,
    structured_rows: str = "softmin",
) -> tuple[Any, Any, Any]:
    """Filter-protocol adapters for the three modules.

    Our own networks (``DynamicsNet``, ``PolicyNet``, ``BarrierNet``,
    ``StructuredBarrier``) get the numpy batch-1 path of
    ``learning.fast_inference`` (about 10× faster per step than torch eager);
    any other module or function gets the torch autograd adapters. A structured
    barrier gives its soft-min (``structured_rows="softmin"``, one row, for the
    closed form) or one row per obstacle plus the input row (``"multi"``, for the QP).
    """
    from .fast_inference import NumpyBarrier, NumpyDynamics, NumpyPolicy, NumpyStructuredBarrier
    from .networks import BarrierNet, DynamicsNet, PolicyNet
    from .shaping import StructuredBarrier

    F: Any = (
        NumpyDynamics(dynamics)
        if isinstance(dynamics, DynamicsNet)
        else TorchDynamics(dynamics, dtype)
    )
    pi: Any = NumpyPolicy(policy) if isinstance(policy, PolicyNet) else TorchPolicy(policy, dtype)
    if isinstance(barrier, BarrierNet):
        h: Any = NumpyBarrier(barrier)
    elif isinstance(barrier, StructuredBarrier) and isinstance(barrier.dynamics, DynamicsNet):
        h = NumpyStructuredBarrier(
            barrier, NumpyDynamics(barrier.dynamics), soft_min=structured_rows == "softmin"
        )
    else:
        h = TorchBarrier(barrier, dtype)
    return F, pi, h


BARRIERS = ("network", "structured")

STRUCTURED_GAMMA = 5.0
"""γ₀ for the structured barrier (α = 5; docs/design.md §4: γ₀ ≥ α, else the state creeps in)."""


def run_barrier(run: LearnedRun, barrier: str = "network") -> Any:
    """The run's barrier module: the neural h_θ (``"network"``, the paper's) or the
    ICBF built from the geometry and F_θ (``"structured"``, learning.shaping)."""
    if barrier == "network":
        return run.barrier
    if barrier == "structured":
        from .shaping import StructuredBarrier

        return StructuredBarrier(run.dynamics, run.system).requires_grad_(False)
    raise ProblemError(f"barrier must be one of {BARRIERS}, got {barrier!r}")


LOOKAHEAD_MARGIN = 0.25 * BARRIER_MARGIN
"""μ of the neural h_θ's look-ahead guard (``LookaheadGuard(margin=...)``, 0.005):
a quarter of the margin h_θ is trained to keep on safe samples
(``learning.training.BARRIER_MARGIN``), so the predicted state stays off the bottom of
its wall."""


def guard_options(system: Any, barrier: str = "network") -> dict[str, Any]:
    """``{"guards": [...]}``: the ``ICBFFilter`` guards every learned filter runs with.

    U is known, so the discrete step is kept in U (``InputSetGuard``) and inside
    {h(x, ·) ≥ 0} (``BarrierGuard``); the neural h_θ's wall is thinner than one step,
    so its filter also checks the predicted state (``LookaheadGuard``, backup the
    centre of U, margin ``LOOKAHEAD_MARGIN``). ``barrier`` is one of ``BARRIERS``.
    """
    if barrier not in BARRIERS:
        raise ProblemError(f"barrier must be one of {BARRIERS}, got {barrier!r}")
    guards: list[Any] = [InputSetGuard(system.input_set), BarrierGuard()]
    if barrier == "network":
        guards.append(LookaheadGuard(margin=LOOKAHEAD_MARGIN))
    return {"guards": guards}


def filter_from_run(
    run: LearnedRun,
    mode: str = "closed_form",
    barrier: str = "network",
    compiled: str | None = None,
    **filter_options: Any,
) -> Any:
    """The learned filter of a ``LearnedRun`` (its dt, γ and K unless overridden).

    ``barrier="structured"`` uses ``learning.shaping.StructuredBarrier`` on F_θ
    (γ₀ = STRUCTURED_GAMMA unless overridden) instead of the neural h_θ. Both run
    with the input-set and barrier guards; the neural h_θ also with the look-ahead
    guard (``LookaheadGuard``, backup input the centre of U).
    ``compiled="float64"`` or ``"float32"`` returns the same filter with its step in
    generated C (``learning.export.compile_filter``, docs/deployment.md; closed form and
    the neural h_θ only; needs casadi and a C compiler), else the ``ICBFFilter`` itself.
    """
    gamma = STRUCTURED_GAMMA if barrier == "structured" else run.gamma
    options = {
        "dt": run.dt,
        "gamma": gamma,
        "gain": run.gain,
        **guard_options(run.system, barrier),
        **filter_options,
    }
    filt = filter_from_modules(
        run.dynamics,
        run.policy,
        run_barrier(run, barrier),
        mode=mode,
        state_dim=run.system.state_dim,
        input_dim=run.system.input_dim,
        **options,
    )
    if compiled is None:
        return filt
    from .export import compile_filter

    return compile_filter(filt, precision=compiled)


def supervised_filter_from_run(
    run: LearnedRun,
    mode: str = "closed_form",
    barrier: str = "network",
    *,
    stall: StallDetector | None = None,
    escape: EscapeRule | None = None,
    compiled: str | None = None,
    **filter_options: Any,
) -> DeadlockSupervisor:
    """``filter_from_run`` under the deadlock supervisor: a controller ``(x, u) ->
    (u_next, info)`` whose escapes move π_θ's goal by shifting its position input
    (``GoalSwitchingPolicy``) and whose escape rollouts run on F_θ (the filter's own
    model). ``stall`` and ``escape`` configure ``DeadlockSupervisor`` (None: its
    defaults), e.g. ``escape=EscapeRule(rollouts_per_call=2)``; ``compiled`` and
    ``filter_options`` as in ``filter_from_run``; call ``reset()`` between
    trajectories."""
    if "supervisor_options" in filter_options:
        raise ProblemError(
            "supervised_filter_from_run takes the supervisor's options as stall= "
            "(a StallDetector) and escape= (an EscapeRule), not supervisor_options="
        )
    filt = filter_from_run(run, mode=mode, barrier=barrier, **filter_options)
    policy = GoalSwitchingPolicy.for_system(filt.law.policy, run.system)
    filt.law = TrackingLaw(policy, filt.dynamics, run.gain)
    if compiled is not None:
        from .export import compile_filter

        filt = compile_filter(filt, precision=compiled)
    return DeadlockSupervisor(run.system, filt, policy, dt=run.dt, stall=stall, escape=escape)
