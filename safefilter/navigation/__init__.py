"""Navigation around the safety filter: what the filter alone cannot do.

- ``supervisor``: the deadlock supervisor (a stalled filter gets an escape subgoal,
  picked by closed-loop rollouts) and the goal-switching nominal policy it drives;
- ``nmpc``: the CasADi NMPC expert and baseline (imports casadi when used);
- ``baselines``: ORCA-MAPF and CADRL from their published packages, with the
  tracking laws that turn their velocity commands into the systems' inputs.

Nothing in the filter core imports this subpackage.
"""

from __future__ import annotations

from .supervisor import DeadlockSupervisor, GoalSwitchingPolicy

__all__ = ["DeadlockSupervisor", "GoalSwitchingPolicy"]
