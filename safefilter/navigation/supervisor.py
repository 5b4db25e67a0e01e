"""A deadlock supervisor above the filter, for position-goal systems (docs/design.md §4).

A min-norm filter with a myopic nominal stalls in front of an obstacle: for
the vehicle the obstacle rows have ``∂h/∂δ = 0``, so the filter can only brake,
and ``ψ̇ ∝ v`` freezes the heading. The cure belongs above the filter. This
supervisor watches the closed loop and, when it detects a stall, moves the
nominal's goal to an escape subgoal for a while:

- **detect**: the position moved less than ``stall_speed·Δt`` per step, for
  ``patience`` consecutive steps, while the filter was correcting the input
  (``‖v‖ > v_tol`` or a guard held the step) — or, with ``escape_near_goal``,
  anywhere within ``near_goal`` of the goal but outside ``goal_tolerance``
  (default: everywhere). A stall with the filter idle is the car-like nominal's
  Brockett stall near the goal, or a learned π_θ's spurious equilibrium away from
  it (measured on the vehicle benchmark's 100 starts with the rollout rule: the
  oracle 87 → 91/100, the learned filter 73 → 78/100 when idle stalls count
  everywhere instead of within 0.3 m of the goal);
- **escape**: the goal moves to a subgoal ``subgoal_distance`` away, the goal
  direction ``g − p`` rotated about the vertical axis (in the X–Y plane; altitude
  is kept in 3-D). ``side`` picks the rotation:

  - ``"rollout"`` (default): every angle of ``rollout_angles`` (±45°, ±90°, ±135°,
    180°) at every reach s of ``rollout_scales`` (1 and 2: subgoals
    s·``subgoal_distance`` away, escapes of s·``duration`` steps) is tried in a
    closed-loop look-ahead on the filter's own model (``filt.dynamics``: the true F
    for the oracle, F_θ for a learned filter; RK4 at Δt): the escape's steps toward
    the candidate, then up to ``rollout_follow`` steps toward the true goal, through
    the same filter. A rollout that reaches the goal scores by its step count, any
    other by its final distance to the goal; a rollout that stalls again after the
    escape stops there. The best candidate wins. Cost: at most
    ``Σ_s len(rollout_angles)·(s·duration + rollout_follow)`` filter steps per escape.
    The far reach is for a car parked against an obstacle that lies between it and
    the goal: a 0.4 m escape ends where the nominal drives straight back into the
    same stall (the learned π_θ reverses toward the goal rather than turn), a 0.8 m
    one passes the obstacle (measured on the vehicle benchmark's 100 starts,
    ``safefilter benchmark vehicle --preset paper``: the learned closed-form filter
    with the supervisor 84 → 98/100 with scales (1, 2) over (1,); 2 alone gave 95, and
    79 for the oracle with the hand-written nominal, which the near reach serves);
  - ``"ccw"`` or ``"cw"`` always turn the same way by ``angle``, a roundabout rule;
    ``"away"`` turns away from the nearest obstacle (the prototype of docs/design.md §4: 135° for
    20 steps); ``"look-ahead"`` scores both sides by a straight-line look-ahead
    (clear segment to the subgoal, path length to the goal) and keeps the first
    choice per obstacle.

  Measured on the analytic vehicle, 100 seeded starts (``default_rng(1)``):
  rollout 92, ccw 77, cw 72, away 69, look-ahead 67 (plain filter 37), at 6.8×
  the plain filter's controller time for the rollout, 0.9–1.0× for the others
  (``python bench/supervisor_sides.py``). The fixed rules send the car back into
  the same dead end after the escape; the rollout sees that and picks a subgoal
  from which the goal is reached;
- **resume**: after the escape's steps (``duration``, scaled by the chosen reach), or
  once the subgoal is reached, the true goal is restored.

The nominal policy either exposes its goal as a dataclass ``goal`` field
(``VehicleGoToGoal``) or is steered by shifting its position input
(``GoalSwitchingPolicy(policy, goal=..., position_index=...)``, for a learned π_θ).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from safefilter.integrators import rk4_step
from safefilter.systems.base import position_index
from solvers.exceptions import ProblemError

__all__ = [
    "GoalSwitchingPolicy",
    "DeadlockSupervisor",
    "SupervisorInfo",
    "SIDES",
    "ROLLOUT_ANGLES",
    "ROLLOUT_SCALES",
]

SIDES = ("rollout", "ccw", "cw", "away", "look-ahead")
"""Rules for choosing the escape subgoal."""

ROLLOUT_ANGLES = tuple(math.radians(a) for a in (45.0, 90.0, 135.0, 180.0, -45.0, -90.0, -135.0))
"""Default candidate rotations of the goal direction for ``side="rollout"`` (rad)."""

ROLLOUT_SCALES = (1.0, 2.0)
"""Default reaches of the rollout's candidates, in units of (``subgoal_distance``,
``duration``)."""


class GoalSwitchingPolicy:
    """A nominal policy whose goal the supervisor can move: ``π(x)`` with a mutable goal.

    A dataclass policy with a ``goal`` field (``VehicleGoToGoal``) gets its goal
    replaced. Any other policy — a learned π_θ trained to reach ``goal`` —
    is steered to a subgoal ``s`` by shifting its position input,
    ``π_s(x) = π(x − E(s − goal))`` with E embedding a position into the state
    (``position_index``); exact for a translation-invariant go-to-goal law, an
    approximation for a learned one (the shifted state must stay near its
    training data). ``__call__`` and ``jacobian`` follow the current goal.
    """

    def __init__(self, policy: Any, goal: Any = None, position_index: Any = None) -> None:
        self.base: Any = policy
        self._replace = dataclasses.is_dataclass(policy) and hasattr(policy, "goal")
        if self._replace:
            self._goal = np.asarray(policy.goal, dtype=float)
        else:
            if goal is None or position_index is None:
                raise ProblemError(
                    "a policy without a 'goal' field needs goal= and position_index= "
                    "(the state indices of the position)"
                )
            self._goal = np.asarray(goal, dtype=float)
            self._index = np.asarray(position_index, dtype=int)
            if self._index.shape != self._goal.shape:
                raise ProblemError(
                    f"position_index must have the goal's shape {self._goal.shape}, "
                    f"got {self._index.shape}"
                )
        self.current: Any = policy
        self._shift: np.ndarray | None = None

    @classmethod
    def for_system(cls, policy: Any, system: Any) -> GoalSwitchingPolicy:
        """``policy`` made steerable toward subgoals of ``system``: its ``goal`` field
        replaced when it has one, else its position input shifted (``system.goal`` and
        the system's position indices)."""
        if dataclasses.is_dataclass(policy) and hasattr(policy, "goal"):
            return cls(policy)
        return cls(policy, goal=system.goal, position_index=position_index(system))

    @property
    def goal(self) -> np.ndarray:
        """The goal the policy steers to now."""
        if self._replace:
            return np.asarray(self.current.goal, dtype=float)
        return self._goal if self._shift is None else self._goal + self._shift

    @property
    def base_goal(self) -> np.ndarray:
        """The original goal."""
        return self._goal

    @property
    def shifts_input(self) -> bool:
        """True when subgoals shift the base policy's position input (no ``goal`` field)."""
        return not self._replace

    @property
    def position_index(self) -> np.ndarray | None:
        """The state indices the shift applies to (None for a goal-replacing policy)."""
        return None if self._replace else self._index

    @property
    def shift(self) -> np.ndarray | None:
        """The shift s − goal applied to the position input now (None: the original goal)."""
        return self._shift

    def set_goal(self, goal: np.ndarray | None) -> None:
        """Steer to ``goal``; None restores the original goal."""
        if self._replace:
            self.current = self.base if goal is None else dataclasses.replace(self.base, goal=goal)
        else:
            self._shift = None if goal is None else np.asarray(goal, dtype=float) - self._goal

    def _shifted(self, x: np.ndarray) -> np.ndarray:
        if self._shift is None:
            return x
        xs = np.array(x, dtype=float, copy=True)
        xs[self._index] -= self._shift
        return xs

    def __call__(self, x: np.ndarray) -> np.ndarray:
        if self._replace:
            return self.current(x)
        return self.base(self._shifted(x))

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """∂π/∂x of the current policy."""
        from safefilter.integral_law import policy_jacobian

        if self._replace:
            return policy_jacobian(self.current, x)
        return policy_jacobian(self.base, self._shifted(x))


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
        Control period (s).
    stall_speed : float
        Speed below which the vehicle counts as stalled (m/s).
    patience : int
        Consecutive stalled, filter-active steps before an escape.
    angle : float
        Escape rotation of the goal direction (rad).
    duration : int
        Steps spent on the escape subgoal (at reach 1 of ``rollout_scales``).
    subgoal_distance : float
        Distance of the escape subgoal from the current position (m).
    v_tol : float
        ‖v‖ above which the filter counts as correcting.
    escape_near_goal : bool
        Count stalls with the filter idle too (within ``near_goal`` of the goal).
    near_goal : float
        Distance to the goal within which idle stalls count (m; default everywhere).
    clearance : float
        Obstacle clearance the ``"look-ahead"`` rule keeps on its segments (m).
    side : {"rollout", "ccw", "cw", "away", "look-ahead"}
        How the escape subgoal is chosen (see the module docstring).
    rollout_angles : sequence of float
        Candidate rotations of the goal direction for ``side="rollout"`` (rad).
    rollout_scales : sequence of float
        Reaches of the rollout's candidates: each angle is tried with a subgoal
        s·``subgoal_distance`` away and an escape of max(1, round(s·``duration``))
        steps, for every s here (``side="rollout"`` only; ignored otherwise).
    rollout_follow : int
        Steps toward the true goal after each candidate's escape in its rollout.
    rollouts_per_call : int or None
        Candidate rollouts run per call (``side="rollout"`` only; ignored otherwise).
        None (default) runs them all in the call that detects the stall: one latency
        spike of up to ``Σ_s len(rollout_angles)·(s·duration + rollout_follow)`` filter
        steps. k ≥ 1 runs the first k in the detecting call and k in each call after
        it (at most 1 + k·(max_s s·duration + rollout_follow) filter steps per call),
        all from the (x, u) at detection, while the filter keeps holding the stalled
        state; the escape starts when the search ends. The search is dropped when the
        filter stops holding the state back or the position drifts more than
        ``patience·stall_speed·Δt`` from where it started.
        Measured on the learned vehicle, the benchmark's 100 starts (``python
        bench/supervisor_latency.py runs/vehicle-paper``): None 98/100 with the slowest
        call 461 ms; 2: 95/100, 109 ms; 1: 88/100, 66 ms (the delayed escapes time out; a
        second run: 534, 92 and 96 ms — the slowest call is noisy).
    goal_tolerance : float
        Distance to the goal that counts as reached in a rollout (m).
    """

    def __init__(
        self,
        system: Any,
        filt: Any,
        policy: GoalSwitchingPolicy,
        *,
        dt: float,
        stall_speed: float = 0.05,
        patience: int = 5,
        angle: float = math.radians(135.0),
        duration: int = 20,
        subgoal_distance: float = 0.4,
        v_tol: float = 1e-6,
        escape_near_goal: bool = True,
        near_goal: float = math.inf,
        clearance: float = 0.03,
        side: str = "rollout",
        rollout_angles: Sequence[float] = ROLLOUT_ANGLES,
        rollout_scales: Sequence[float] = ROLLOUT_SCALES,
        rollout_follow: int = 30,
        goal_tolerance: float = 0.05,
        rollouts_per_call: int | None = None,
    ) -> None:
        if patience < 1 or duration < 1:
            raise ProblemError(f"patience and duration must be >= 1, got {patience}, {duration}")
        if not (0 < angle < math.pi):
            raise ProblemError(f"angle must be in (0, π) rad, got {angle}")
        self.system = system
        self.filt = filt
        self.policy = policy
        self.dt = float(dt)
        self.stall_speed = float(stall_speed)
        self.patience = int(patience)
        self.angle = float(angle)
        self.duration = int(duration)
        self.subgoal_distance = float(subgoal_distance)
        self.v_tol = float(v_tol)
        self.escape_near_goal = bool(escape_near_goal)
        self.near_goal = float(near_goal)
        self.clearance = float(clearance)
        if side not in SIDES:
            raise ProblemError(f"side must be one of {SIDES}, got {side!r}")
        self.side = side
        self.rollout_angles = tuple(float(a) for a in rollout_angles)
        if side == "rollout" and not self.rollout_angles:
            raise ProblemError("rollout_angles must hold at least one angle (rad)")
        if not all(math.isfinite(a) for a in self.rollout_angles):
            raise ProblemError(f"rollout_angles must be finite (rad), got {self.rollout_angles}")
        try:
            self.rollout_scales = tuple(float(s) for s in rollout_scales)
        except (TypeError, ValueError) as err:
            raise ProblemError(f"rollout_scales must be numbers, got {rollout_scales!r}") from err
        if side == "rollout" and not self.rollout_scales:
            raise ProblemError("rollout_scales must hold at least one reach")
        if not all(math.isfinite(s) and s > 0 for s in self.rollout_scales):
            raise ProblemError(
                f"rollout_scales must be finite and positive, got {self.rollout_scales}"
            )
        if rollout_follow < 0:
            raise ProblemError(f"rollout_follow must be >= 0, got {rollout_follow}")
        self.rollout_follow = int(rollout_follow)
        self.goal_tolerance = float(goal_tolerance)
        if rollouts_per_call is not None and (
            isinstance(rollouts_per_call, bool)
            or not isinstance(rollouts_per_call, numbers.Integral)
            or rollouts_per_call < 1
        ):
            raise ProblemError(
                f"rollouts_per_call must be None or an integer >= 1, got {rollouts_per_call!r}"
            )
        self.rollouts_per_call = None if rollouts_per_call is None else int(rollouts_per_call)
        longest = max((round(s * self.duration) for s in self.rollout_scales), default=0)
        if side == "rollout" and longest + self.rollout_follow >= 1000:
            raise ProblemError(
                "a rollout must be shorter than 1000 steps (its score counts steps as "
                f"k/1000): max round(s·duration) + rollout_follow = "
                f"{longest + self.rollout_follow}"
            )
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

    def _segment_clearance(self, a: np.ndarray, b: np.ndarray, z: np.ndarray) -> float:
        """Least obstacle clearance along the planar segment a → b (at height z in 3-D)."""
        obs = self.system.obstacles
        # Skip the first fifth: a stalled vehicle sits on an obstacle's boundary.
        s = np.linspace(0.2, 1.0, 16)[:, None]
        pts = np.zeros((16, obs.dim))
        pts[:, :2] = a + s * (b - a)
        if obs.dim > 2:
            pts[:, 2:] = z
        return float(obs.clearance(pts).min())

    SUBGOAL_REACHED = 0.05
    """An escape ends early once the position is this close to its subgoal (m)."""

    def _escape_over(self, left: int, p: np.ndarray, subgoal: np.ndarray) -> bool:
        """The escape with ``left`` steps to go ends now: none left, or subgoal reached."""
        return left == 0 or float(np.linalg.norm(p[:2] - subgoal[:2])) < self.SUBGOAL_REACHED

    def _still(self, moved: float) -> bool:
        """A step that moved the position less than ``stall_speed·Δt`` (m)."""
        return moved < self.stall_speed * self.dt

    def _rotated(self, p: np.ndarray, angle: float, distance: float) -> np.ndarray:
        """p with its planar part moved ``distance`` along the goal direction rotated by
        ``angle`` (rad)."""
        goal = np.asarray(self.policy.base_goal, dtype=float)[:2]
        d = goal - p[:2]
        norm = float(np.linalg.norm(d))
        d = d / norm if norm > 1e-9 else np.array([1.0, 0.0])
        c, s = math.cos(angle), math.sin(angle)
        out = np.array(p, dtype=float, copy=True)
        out[:2] = p[:2] + distance * np.array([d[0] * c - d[1] * s, d[0] * s + d[1] * c])
        return out

    def _rollout_score(
        self,
        x: np.ndarray,
        u: np.ndarray,
        subgoal: np.ndarray,
        duration: int | None = None,
        bound: float = math.inf,
    ) -> float:
        """Closed-loop look-ahead on the filter's model: ``duration`` steps (default: the
        supervisor's) toward ``subgoal``, then up to ``rollout_follow`` toward the goal.
        Lower is better: ``k/1000 − 1`` when the goal is reached at step k, else the last
        distance to it (≥ 0; rollouts are shorter than 1000 steps, so every reaching
        score is negative). Given a reaching score ``bound`` < 0 to beat, a rollout
        stops and scores inf as soon as it can no longer beat it: not at the goal after
        step k with ``(k + 1)/1000 − 1 ≥ bound``."""
        goal = np.asarray(self.policy.base_goal, dtype=float)
        model = self.filt.dynamics
        self.policy.set_goal(subgoal[: goal.size])
        escape = self.duration if duration is None else int(duration)
        still = 0
        last = self.system.position(x)
        dist = math.inf
        for k in range(escape + self.rollout_follow):
            u, _ = self.filt.step(x, u)
            x = rk4_step(model, x, u, self.dt)
            p = np.asarray(self.system.position(x), dtype=float)
            dist = float(np.linalg.norm(p[: goal.size] - goal))
            if not math.isfinite(dist):
                return math.inf
            if dist < self.goal_tolerance:
                return k / 1000.0 - 1.0
            if bound < 0.0 and (k + 1) / 1000.0 - 1.0 >= bound:
                return math.inf
            if escape > 0:
                escape -= 1
                if self._escape_over(escape, p, subgoal):
                    escape = 0
                    self.policy.set_goal(None)
            else:  # stalled again after the escape: this candidate leads back into it
                still = still + 1 if self._still(float(np.linalg.norm(p - last))) else 0
                if still >= self.patience:
                    break
            last = p
        return dist

    def _rollout_candidates(self, p: np.ndarray) -> list[tuple[np.ndarray, int]]:
        """(subgoal, escape steps) for every reach of ``rollout_scales`` and angle of
        ``rollout_angles``, in that order."""
        return [
            (self._rotated(p, a, s * self.subgoal_distance), max(1, round(s * self.duration)))
            for s in self.rollout_scales
            for a in self.rollout_angles
        ]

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
        """The escape subgoal: the goal direction rotated by ±``angle`` (``side`` picks the
        sign). With ``"look-ahead"`` each side is tried at two distances; a candidate
        must be reachable in a straight line with ``clearance`` margin, and the one
        minimising ``|p→s| + |s→g|`` wins (1 m penalty when s → g is blocked)."""
        goal = np.asarray(self.policy.base_goal, dtype=float)[:2]
        p2 = p[:2]
        z = p[2 : self.system.obstacles.dim]
        d = goal - p2

        def at(sign: float, distance: float) -> np.ndarray:
            return self._rotated(p, sign * self.angle, distance)[:2]

        obs = self.system.obstacles
        nearest = int(np.argmin(np.linalg.norm(obs.centers[:, :2] - p2, axis=1) - obs.radii))
        if self.side == "away":
            to_obs = obs.centers[nearest, :2] - p2
            sides: tuple[float, ...] = (-1.0 if d[0] * to_obs[1] - d[1] * to_obs[0] > 0 else 1.0,)
        elif self.side in ("ccw", "cw"):
            sides = (1.0 if self.side == "ccw" else -1.0,)
        elif nearest in self._sides:
            # keep the first choice: alternating sides on repeated stalls sends the
            # vehicle back into the same dead end
            sides = (self._sides[nearest],)
        else:
            sides = (1.0, -1.0)
        if len(sides) == 1:
            sub = at(sides[0], self.subgoal_distance)
        else:
            best, side, sub = np.inf, sides[0], at(1.0, self.subgoal_distance)
            for sign in sides:
                for dist in (0.6 * self.subgoal_distance, self.subgoal_distance):
                    cand = at(sign, dist)
                    if self._segment_clearance(p2, cand, z) < self.clearance:
                        continue
                    score = dist + float(np.linalg.norm(goal - cand))
                    if self._segment_clearance(cand, goal, z) < self.clearance:
                        score += 1.0
                    if score < best:
                        best, side, sub = score, sign, cand
            self._sides[nearest] = side
        out = p.copy()
        out[:2] = sub
        return out

    def __call__(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, SupervisorInfo]:
        p = np.asarray(self.system.position(np.asarray(x, dtype=float)), dtype=float)
        if self._escape_left > 0:
            self._escape_left -= 1
            if self._escape_over(self._escape_left, p, self.policy.goal):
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
        correcting = float(np.abs(res.v).max()) > self.v_tol or res.guarded
        goal = np.asarray(self.policy.base_goal, dtype=float)
        dist = float(np.linalg.norm(p[: goal.size] - goal))
        idle_counts = self.escape_near_goal and self.goal_tolerance < dist < self.near_goal
        blocked = correcting or idle_counts
        search = self._search  # a spread-out search from an earlier call, if any
        if search is not None:
            start = np.asarray(self.system.position(search.x), dtype=float)
            drift = float(np.linalg.norm(p - start))
            if not blocked or drift > self.patience * self.stall_speed * self.dt:
                search = self._search = None  # the state moved on: its start is stale
        elif self._escape_left == 0 and blocked and self._still(moved):
            self._stalled += 1
        else:
            self._stalled = 0
        if search is None and self._stalled >= self.patience:
            if self.side == "rollout":
                search = self._search = self._begin_search(x, u, p)
            else:
                self._start_escape(self._escape_goal(p), self.duration, goal.size)
            self._stalled = 0
        if search is not None and self._advance(
            search, self.rollouts_per_call or len(search.candidates)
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
