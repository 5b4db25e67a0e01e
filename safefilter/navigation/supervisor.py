"""A deadlock supervisor above the filter, for position-goal systems (docs/design.md §4).

A min-norm filter with a myopic nominal stalls in front of an obstacle: for the
vehicle the obstacle rows have ``∂h/∂δ = 0``, so the filter can only brake, and
``ψ̇ ∝ v`` freezes the heading. The cure belongs above the filter. The supervisor
watches the closed loop and, when it detects a stall, moves the nominal's goal to an
escape subgoal for a while:

- **detect** (``StallDetector``, ``safefilter.navigation.stall``): ``patience``
  consecutive steps that moved the position less than ``speed·Δt`` while the filter
  was holding the state back (``max_i |v_i| > v_tol``, or a guard shortened the step)
  or, with ``count_idle``, while the position was outside ``goal_tolerance`` of the
  goal and within ``near_goal`` of it;
- **escape** (``EscapeRule``, ``safefilter.navigation.escape``): the goal moves to a
  subgoal, the goal direction rotated about the vertical axis. With the default
  ``side="rollout"`` every candidate (angle, reach) is scored by a closed-loop
  look-ahead on the filter's own model (``filt.dynamics``: the true F for the oracle,
  F_θ for a learned filter; RK4 at Δt): the escape's steps toward the candidate, then
  up to ``rollout_follow`` steps toward the true goal, through the same filter. A
  rollout that reaches the goal (within ``goal_tolerance``) at step k scores
  ``k/1000 − 1``, any other its final distance to the goal (m); a rollout that stalls
  again after its escape (``patience`` still steps) stops there. The lowest score
  wins, ties to the first candidate. Cost: at most ``Σ_c len(rollout_angles)·
  (round(c·duration) + rollout_follow)`` filter steps per escape, in the detecting
  call or spread over several (``rollouts_per_call``);
- **resume**: after the escape's steps, or once the subgoal is reached (within
  ``subgoal_tolerance``), the true goal is restored.

The nominal policy is a ``GoalSwitchingPolicy`` (``safefilter.navigation.goal_switching``):
a dataclass ``goal`` field replaced, or the position input shifted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from safefilter.integrators import rk4_step
from solvers.exceptions import ProblemError

from . import _checks
from .escape import MAX_ROLLOUT_STEPS, ROLLOUT_ANGLES, ROLLOUT_SCALES, SIDES, EscapeRule
from .goal_switching import GoalSwitchingPolicy
from .stall import StallDetector

__all__ = [
    "DeadlockSupervisor",
    "EscapeRule",
    "GoalSwitchingPolicy",
    "StallDetector",
    "SupervisorInfo",
    "SIDES",
    "ROLLOUT_ANGLES",
    "ROLLOUT_SCALES",
]


@dataclass(frozen=True)
class SupervisorInfo:
    """What one supervised step did: the filter's result and the supervisor's mode."""

    status: str
    filter_result: Any
    escaping: bool
    stalled_steps: int
    escapes: int
    searching: bool = False
    """A spread-out rollout search (``rollouts_per_call``) is still choosing the escape."""

    @property
    def fallback(self) -> bool:
        """True when the filter's step fell back."""
        return bool(self.filter_result.fallback)


class DeadlockSupervisor:
    """Controller ``(x, u) -> (u_next, info)``: an ICBFFilter with deadlock escapes.

    Parameters
    ----------
    system : position-goal system (``position``, ``obstacles``, ``goal``)
    filt : ICBFFilter whose law's policy is ``policy``
    policy : GoalSwitchingPolicy
    dt : float
        Control period Δt (s, > 0).
    stall : StallDetector, optional
        What counts as a stall (default ``StallDetector()``).
    escape : EscapeRule, optional
        How the escape subgoal is chosen and how long the escape lasts (default
        ``EscapeRule()``).
    goal_tolerance : float
        Distance to the goal that counts as reached (m, > 0): idle stalls within it
        are arrivals, and a rollout within it has reached the goal.
    """

    def __init__(
        self,
        system: Any,
        filt: Any,
        policy: GoalSwitchingPolicy,
        *,
        dt: float,
        stall: StallDetector | None = None,
        escape: EscapeRule | None = None,
        goal_tolerance: float = 0.05,
    ) -> None:
        name = type(self).__name__
        stall = StallDetector() if stall is None else stall
        escape = EscapeRule() if escape is None else escape
        if not isinstance(stall, StallDetector):
            raise ProblemError(f"{name}.stall must be a StallDetector, got {stall!r}")
        if not isinstance(escape, EscapeRule):
            raise ProblemError(f"{name}.escape must be an EscapeRule, got {escape!r}")
        self.system = system
        self.filt = filt
        self.policy = policy
        self.dt = _checks.real(name, "dt", dt, "s", low=0.0)
        self.stall = stall
        self.escape = escape
        self.goal_tolerance = _checks.real(name, "goal_tolerance", goal_tolerance, "m", low=0.0)
        self.reset()

    def reset(self) -> None:
        """Forget the history and restore the true goal (call between trajectories); resets
        the filter too where it has ``reset`` (its guards' warm starts)."""
        if hasattr(self.filt, "reset"):
            self.filt.reset()
        self.policy.set_goal(None)
        self._last_position: np.ndarray | None = None
        self._stalled = 0
        self._escape_left = 0
        self._sides: dict[int, float] = {}
        self._search: _RolloutSearch | None = None
        self.escapes = 0

    def _planar_goal(self) -> np.ndarray:
        return np.asarray(self.policy.base_goal, dtype=float)[:2]

    def _rollout_score(
        self,
        x: np.ndarray,
        u: np.ndarray,
        subgoal: np.ndarray,
        duration: int | None = None,
        bound: float = math.inf,
    ) -> float:
        """Closed-loop look-ahead on the filter's model: ``duration`` steps (default:
        ``escape.duration``) toward ``subgoal``, then up to ``escape.rollout_follow``
        toward the goal. Lower is better: ``k/1000 − 1`` when the goal is reached at step
        k, else the last distance to it (m, ≥ 0; rollouts are shorter than 1000 steps, so
        every reaching score is negative). Given a reaching score ``bound`` < 0 to beat,
        a rollout stops and scores inf as soon as it can no longer beat it: not at the
        goal after step k with ``(k + 1)/1000 − 1 ≥ bound``."""
        rule, stall = self.escape, self.stall
        goal = np.asarray(self.policy.base_goal, dtype=float)
        model = self.filt.dynamics
        self.policy.set_goal(subgoal[: goal.size])
        escape = rule.duration if duration is None else int(duration)
        still = 0
        last = self.system.position(x)
        dist = math.inf
        scale = float(MAX_ROLLOUT_STEPS)
        for k in range(escape + rule.rollout_follow):
            u, _ = self.filt.step(x, u)
            x = rk4_step(model, x, u, self.dt)
            p = np.asarray(self.system.position(x), dtype=float)
            dist = float(np.linalg.norm(p[: goal.size] - goal))
            if not math.isfinite(dist):
                return math.inf
            if dist < self.goal_tolerance:
                return k / scale - 1.0
            if bound < 0.0 and (k + 1) / scale - 1.0 >= bound:
                return math.inf
            if escape > 0:
                escape -= 1
                if rule.over(escape, p, subgoal):
                    escape = 0
                    self.policy.set_goal(None)
            else:  # stalled again after the escape: this candidate leads back into it
                moved = float(np.linalg.norm(p - last))
                still = still + 1 if stall.still(moved, self.dt) else 0
                if still >= stall.patience:
                    break
            last = p
        return dist

    def _rollout_candidates(self, p: np.ndarray) -> list[tuple[np.ndarray, int]]:
        """(subgoal, escape steps) of ``EscapeRule.candidates`` from position ``p``."""
        return self.escape.candidates(p, self._planar_goal())

    def _rollout_goal(self, x: np.ndarray, u: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, int]:
        """The candidate (subgoal, escape steps) whose rollout scores best
        (``side="rollout"``; ties go to the first of ``_rollout_candidates``)."""
        search = self._begin_search(x, u, p)
        self._advance(search, len(search.candidates))
        return search.result

    def _begin_search(self, x: np.ndarray, u: np.ndarray, p: np.ndarray) -> _RolloutSearch:
        """A rollout search over every candidate, from copies of the stalled (x, u)."""
        return _RolloutSearch(x, u, self._rollout_candidates(p))

    def _advance(self, search: _RolloutSearch, count: int) -> bool:
        """Roll out the search's next ``count`` candidates; True once all are scored.
        A candidate that cannot beat the best score so far stops early (same choice)."""
        try:
            for _ in range(count):
                if search.done:
                    break
                goal, steps = search.candidates[search.index]
                score = self._rollout_score(
                    np.array(search.x, dtype=float),
                    np.array(search.u, dtype=float),
                    goal,
                    steps,
                    search.best,
                )
                if score < search.best:
                    search.best, search.chosen = score, search.index
                search.index += 1
        finally:
            self.policy.set_goal(None)
        return search.done

    def _escape_goal(self, p: np.ndarray) -> np.ndarray:
        """The subgoal of the fixed rule ``escape.side`` from position ``p``
        (``EscapeRule.fixed_subgoal``; remembers the ``"look-ahead"`` choices)."""
        return self.escape.fixed_subgoal(p, self._planar_goal(), self.system.obstacles, self._sides)

    def __call__(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, SupervisorInfo]:
        rule, stall = self.escape, self.stall
        p = np.asarray(self.system.position(np.asarray(x, dtype=float)), dtype=float)
        if self._escape_left > 0:
            self._escape_left -= 1
            if rule.over(self._escape_left, p, self.policy.goal):
                self._escape_left = 0
                self.policy.set_goal(None)
        u_next, res = self.filt.step(x, u)
        moved = (
            np.inf
            if self._last_position is None
            else float(np.linalg.norm(p - self._last_position))
        )
        self._last_position = p
        # the filter is holding the state back: its correction, or a guard that shortened
        # the step (the look-ahead guard stops the car with v = 0)
        correcting = float(np.abs(res.v).max()) > stall.v_tol or res.guarded
        goal = np.asarray(self.policy.base_goal, dtype=float)
        dist = float(np.linalg.norm(p[: goal.size] - goal))
        blocked = stall.blocked(correcting, dist, self.goal_tolerance)
        search = self._search  # a spread-out search from an earlier call, if any
        if search is not None:
            start = np.asarray(self.system.position(search.x), dtype=float)
            drift = float(np.linalg.norm(p - start))
            if not blocked or drift > stall.drift_limit(self.dt):
                search = self._search = None  # the state moved on: its start is stale
        elif self._escape_left == 0 and blocked and stall.still(moved, self.dt):
            self._stalled += 1
        else:
            self._stalled = 0
        if search is None and self._stalled >= stall.patience:
            if rule.side == "rollout":
                search = self._search = self._begin_search(x, u, p)
            else:
                self._start_escape(self._escape_goal(p), rule.duration, goal.size)
            self._stalled = 0
        if search is not None and self._advance(
            search, rule.rollouts_per_call or len(search.candidates)
        ):
            self._start_escape(*search.result, goal.size)
            self._search = None
        info = SupervisorInfo(
            status=str(res.status),
            filter_result=res,
            escaping=self._escape_left > 0,
            stalled_steps=self._stalled,
            escapes=self.escapes,
            searching=self._search is not None,
        )
        return u_next, info

    def _start_escape(self, subgoal: np.ndarray, steps: int, size: int) -> None:
        """Steer to ``subgoal`` for ``steps`` steps."""
        self.policy.set_goal(subgoal[:size])
        self._escape_left = steps
        self.escapes += 1

    step = __call__


@dataclass
class _RolloutSearch:
    """A rollout search in progress: the stalled (x, u) (copies), the candidates
    (subgoal, escape steps), the index of the next one to roll out, and the best score
    so far with its candidate's index."""

    x: np.ndarray
    u: np.ndarray
    candidates: list[tuple[np.ndarray, int]]
    index: int = 0
    best: float = math.inf
    chosen: int = 0

    def __post_init__(self) -> None:
        self.x = np.array(self.x, dtype=float)
        self.u = np.array(self.u, dtype=float)

    @property
    def done(self) -> bool:
        return self.index >= len(self.candidates)

    @property
    def result(self) -> tuple[np.ndarray, int]:
        return self.candidates[self.chosen]
