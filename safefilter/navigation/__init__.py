"""Navigation around the safety filter: what the filter alone cannot do.

- ``supervisor``: the deadlock supervisor ``DeadlockSupervisor`` (a stalled filter
  gets an escape subgoal, picked by closed-loop rollouts), configured by
- ``stall``: ``StallDetector``, what counts as a stall, and
- ``escape``: ``EscapeRule``, where an escape goes and for how long;
- ``goal_switching``: ``GoalSwitchingPolicy``, the nominal policy whose goal the
  supervisor moves;
- ``nmpc``: the CasADi NMPC expert and baseline (imports casadi when used);
- ``baselines``: ORCA-MAPF and CADRL from their published packages, with the
  tracking laws that turn their velocity commands into the systems' inputs.

Nothing in the filter core imports this subpackage.
"""

from __future__ import annotations

from .escape import EscapeRule
from .goal_switching import GoalSwitchingPolicy
from .stall import StallDetector
from .supervisor import DeadlockSupervisor

__all__ = ["DeadlockSupervisor", "EscapeRule", "GoalSwitchingPolicy", "StallDetector"]
