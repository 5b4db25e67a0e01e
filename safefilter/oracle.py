"""The oracle: the ICBF filter with the true model and the system's analytic barrier.

The reference every learned filter is measured against (docs/design.md §5), around any
nominal policy (the hand-written go-to-goal law or a learned π_θ).
"""

from __future__ import annotations

from typing import Any

from .filter import ICBFFilter
from .guards import BarrierGuard, InputSetGuard
from .integral_law import TrackingLaw

__all__ = ["oracle_filter"]


def oracle_filter(
    system: Any,
    policy: Any,
    *,
    dt: float,
    alpha: Any = None,
    gamma: float = 5.0,
    gain: float = 10.0,
) -> ICBFFilter:
    """QP-mode ``ICBFFilter`` on ``system.dynamics`` and ``system.analytic_barrier(alpha)``
    (the system's default α when None), tracking ``policy`` with ``TrackingLaw`` (gain K,
    1/s), γ(h) = γ₀ h with γ₀ = ``gamma`` (1/s), and the input-set and barrier guards."""
    barrier = system.analytic_barrier() if alpha is None else system.analytic_barrier(alpha=alpha)
    return ICBFFilter(
        system.dynamics,
        barrier,
        TrackingLaw(policy, system.dynamics, gain),
        dt=dt,
        gamma=gamma,
        mode="qp",
        guards=[InputSetGuard(system.input_set), BarrierGuard()],
    )
