"""Escape rules of the deadlock supervisor: where a stalled vehicle is sent, and for
how long (docs/design.md §4).

An escape steers the nominal to a subgoal for a number of steps. Every rule builds
its subgoal from the goal direction ``d = (g − p)/‖g − p‖`` (planar parts; ``d = e_x``
at the goal) rotated about the vertical axis by an angle θ: ``s = p + r·R(θ)·d`` at a
reach r (m), the altitude kept in 3-D. ``EscapeRule.side`` picks θ and r:

- ``"rollout"`` (default): every angle θ of ``rollout_angles`` (±45°, ±90°, ±135°,
  180°) at every reach scale c of ``rollout_scales`` (1 and 2: subgoals
  ``c·subgoal_distance`` away, escapes of ``max(1, round(c·duration))`` steps) is a
  candidate; the supervisor scores each by a closed-loop look-ahead on the filter's
  own model and keeps the best (``safefilter.navigation.supervisor``). The far reach
  serves a car parked against an obstacle that lies between it and the goal: an
  escape to the near reach ends where the nominal drives straight back into the same
  stall (a learned π_θ reverses toward the goal rather than turn), one to the far
  reach passes the obstacle;
- ``"ccw"`` or ``"cw"``: always θ = +``angle`` or −``angle``, a roundabout rule;
- ``"away"``: θ = ±``angle`` turning away from the nearest obstacle
  (docs/design.md §4's fixed rule: 135° for 20 steps);
- ``"look-ahead"``: both signs of ``angle`` at reaches 0.6 and 1 × ``subgoal_distance``,
  scored by a straight-line look-ahead (clear segment p → s with ``clearance``, path
  length ``|p→s| + |s→g|``, 1 m penalty when s → g is blocked); the first choice per
  obstacle is kept.

On the analytic vehicle from 100 seeded starts (``default_rng(1)``), ``python
bench/supervisor_sides.py --starts 100 --seed 1`` gives success rollout 92/100, ccw
77, cw 72, away 69, look-ahead 67 (plain filter 37), the rollout at 7–9× the plain
filter's controller time and the fixed rules at about 1× (the ratios vary with the
machine's load): the fixed rules send the car back into the same dead end after the
escape, the rollout sees that and picks a subgoal from which the goal is reached.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from solvers.exceptions import ProblemError

from . import _checks

__all__ = [
    "EscapeRule",
    "SIDES",
    "ROLLOUT_ANGLES",
    "ROLLOUT_SCALES",
    "MAX_ROLLOUT_STEPS",
    "rotated",
    "segment_clearance",
]

SIDES = ("rollout", "ccw", "cw", "away", "look-ahead")
"""Rules for choosing the escape subgoal."""

ROLLOUT_ANGLES = tuple(math.radians(a) for a in (45.0, 90.0, 135.0, 180.0, -45.0, -90.0, -135.0))
"""Default candidate rotations of the goal direction for ``side="rollout"`` (rad)."""

ROLLOUT_SCALES = (1.0, 2.0)
"""Default reach scales of the rollout's candidates, in units of
(``subgoal_distance``, ``duration``)."""

MAX_ROLLOUT_STEPS = 1000
"""Rollouts must be shorter than this (steps): a rollout that reaches the goal at
step k scores ``k/1000 − 1`` < 0."""


def rotated(p: np.ndarray, goal: np.ndarray, angle: float, distance: float) -> np.ndarray:
    """``p`` with its planar part moved ``distance`` (m) along the planar goal direction
    ``goal − p[:2]`` rotated by ``angle`` (rad, counter-clockwise)."""
    d = goal - p[:2]
    norm = float(np.linalg.norm(d))
    d = d / norm if norm > 1e-9 else np.array([1.0, 0.0])
    c, s = math.cos(angle), math.sin(angle)
    out = np.array(p, dtype=float, copy=True)
    out[:2] = p[:2] + distance * np.array([d[0] * c - d[1] * s, d[0] * s + d[1] * c])
    return out


def segment_clearance(obstacles: Any, a: np.ndarray, b: np.ndarray, z: np.ndarray) -> float:
    """Least obstacle clearance (m) along the planar segment a → b (at height z in 3-D),
    skipping its first fifth: a stalled vehicle sits on an obstacle's boundary."""
    s = np.linspace(0.2, 1.0, 16)[:, None]
    pts = np.zeros((16, obstacles.dim))
    pts[:, :2] = a + s * (b - a)
    if obstacles.dim > 2:
        pts[:, 2:] = z
    return float(obstacles.clearance(pts).min())


@dataclass(frozen=True)
class EscapeRule:
    """Where and for how long a stalled closed loop escapes: the subgoal rule ``side``
    with its geometry, and the rollout search's candidates and budget."""

    side: str = "rollout"
    """How the subgoal is chosen: one of ``SIDES`` (see the module docstring)."""

    subgoal_distance: float = 0.4
    """Reach of the escape subgoal from the stalled position (m, > 0); the rollout's
    candidates lie at ``c·subgoal_distance`` for each scale c of ``rollout_scales``."""

    duration: int = 20
    """Steps spent on the escape subgoal (steps, ≥ 1); the rollout's candidates escape
    for ``max(1, round(c·duration))`` steps."""

    subgoal_tolerance: float = 0.05
    """An escape ends early once the position is this close to its subgoal (m, ≥ 0)."""

    angle: float = math.radians(135.0)
    """Rotation of the goal direction for the ``"ccw"``, ``"cw"``, ``"away"`` and
    ``"look-ahead"`` rules (rad, in (0, π))."""

    clearance: float = 0.03
    """Obstacle clearance the ``"look-ahead"`` rule keeps on its segments (m, ≥ 0)."""

    rollout_angles: tuple[float, ...] = ROLLOUT_ANGLES
    """Candidate rotations of the goal direction for ``side="rollout"`` (rad, finite;
    at least one)."""

    rollout_scales: tuple[float, ...] = ROLLOUT_SCALES
    """Reach scales c of the rollout's candidates: each angle is tried with a subgoal
    ``c·subgoal_distance`` away and an escape of ``max(1, round(c·duration))`` steps
    (finite, > 0; at least one for ``side="rollout"``)."""

    rollout_follow: int = 30
    """Steps toward the true goal after each candidate's escape in its rollout
    (steps, ≥ 0)."""

    rollouts_per_call: int | None = None
    """Candidate rollouts run per supervisor call (``side="rollout"``; ≥ 1). None runs
    them all in the call that detects the stall: one latency spike of up to
    ``Σ_c len(rollout_angles)·(round(c·duration) + rollout_follow)`` filter steps. k
    runs k in the detecting call and k in each call after it (at most
    ``1 + k·(max_c round(c·duration) + rollout_follow)`` filter steps per call), all
    from the (x, u) at detection while the filter keeps holding the stalled state; the
    escape starts when the search ends, so it comes later. The search is dropped when
    a step is no longer blocked or the position drifts more than
    ``StallDetector.drift_limit`` (``patience·speed·Δt``, m) from where it started.
    ``python
    bench/supervisor_latency.py runs/vehicle-paper`` (the learned vehicle, the
    benchmark's 100 starts): None 98/100 with the slowest call 0.46–0.53 s; 2: 95/100,
    0.09–0.11 s; 1: 88/100, 0.07–0.10 s (the delayed escapes time out; the slowest
    call varies between runs, the success counts do not)."""

    def __post_init__(self) -> None:
        name = type(self).__name__
        set_ = object.__setattr__
        if self.side not in SIDES:
            raise ProblemError(f"{name}.side must be one of {SIDES}, got {self.side!r}")
        set_(
            self,
            "subgoal_distance",
            _checks.real(name, "subgoal_distance", self.subgoal_distance, "m", low=0.0),
        )
        set_(self, "duration", _checks.integer(name, "duration", self.duration, 1, "steps"))
        set_(
            self,
            "subgoal_tolerance",
            _checks.real(
                name, "subgoal_tolerance", self.subgoal_tolerance, "m", low=0.0, strict=False
            ),
        )
        set_(
            self,
            "angle",
            _checks.real(name, "angle", self.angle, "rad, in (0, π)", low=0.0, high=math.pi),
        )
        set_(
            self,
            "clearance",
            _checks.real(name, "clearance", self.clearance, "m", low=0.0, strict=False),
        )
        rollout = self.side == "rollout"
        angles = _checks.reals(name, "rollout_angles", self.rollout_angles, "rad")
        if rollout and not angles:
            raise ProblemError(
                f"{name}.rollout_angles must hold at least one angle (rad) for "
                f"side='rollout', got {self.rollout_angles!r}"
            )
        set_(self, "rollout_angles", angles)
        scales = _checks.reals(
            name, "rollout_scales", self.rollout_scales, "reach scales", positive=True
        )
        if rollout and not scales:
            raise ProblemError(
                f"{name}.rollout_scales must hold at least one reach scale for "
                f"side='rollout', got {self.rollout_scales!r}"
            )
        set_(self, "rollout_scales", scales)
        set_(
            self,
            "rollout_follow",
            _checks.integer(name, "rollout_follow", self.rollout_follow, 0, "steps"),
        )
        if self.rollouts_per_call is not None:
            set_(
                self,
                "rollouts_per_call",
                _checks.integer(
                    name,
                    "rollouts_per_call",
                    self.rollouts_per_call,
                    1,
                    "rollouts, or None for all in one call",
                ),
            )
        if rollout and self.longest_rollout >= MAX_ROLLOUT_STEPS:
            raise ProblemError(
                f"{name}: a rollout must be shorter than {MAX_ROLLOUT_STEPS} steps (its "
                f"score counts steps as k/{MAX_ROLLOUT_STEPS}); got max_c "
                f"round(c·duration) + rollout_follow = {self.longest_rollout} with "
                f"duration={self.duration}, rollout_scales={self.rollout_scales}, "
                f"rollout_follow={self.rollout_follow}"
            )

    def steps(self, scale: float) -> int:
        """Escape steps of a candidate at reach scale ``scale``: max(1, round(scale·duration))."""
        return max(1, round(scale * self.duration))

    @property
    def longest_rollout(self) -> int:
        """Filter steps of the longest candidate rollout (steps)."""
        return max((self.steps(s) for s in self.rollout_scales), default=0) + self.rollout_follow

    def over(self, left: int, p: np.ndarray, subgoal: np.ndarray) -> bool:
        """The escape with ``left`` steps to go ends now: none left, or the position
        ``p`` within ``subgoal_tolerance`` of ``subgoal`` (planar parts)."""
        return left == 0 or float(np.linalg.norm(p[:2] - subgoal[:2])) < self.subgoal_tolerance

    def candidates(self, p: np.ndarray, goal: np.ndarray) -> list[tuple[np.ndarray, int]]:
        """The rollout's candidates (subgoal, escape steps) from position ``p`` toward the
        planar ``goal``: every scale of ``rollout_scales``, every angle of
        ``rollout_angles`` within it, in that order."""
        return [
            (rotated(p, goal, a, s * self.subgoal_distance), self.steps(s))
            for s in self.rollout_scales
            for a in self.rollout_angles
        ]

    def fixed_subgoal(
        self, p: np.ndarray, goal: np.ndarray, obstacles: Any, memory: dict[int, float]
    ) -> np.ndarray:
        """The subgoal of a fixed rule (every ``side`` but ``"rollout"``) from position
        ``p`` toward the planar ``goal``: the goal direction rotated by ±``angle``.
        ``memory`` maps an obstacle's index to the sign ``"look-ahead"`` chose for it
        (read and updated: alternating sides on repeated stalls sends the vehicle back
        into the same dead end)."""
        p2 = p[:2]
        z = p[2 : obstacles.dim]
        d = goal - p2

        def at(sign: float, distance: float) -> np.ndarray:
            return rotated(p, goal, sign * self.angle, distance)[:2]

        nearest = int(
            np.argmin(np.linalg.norm(obstacles.centers[:, :2] - p2, axis=1) - obstacles.radii)
        )
        if self.side == "away":
            to_obs = obstacles.centers[nearest, :2] - p2
            sides: tuple[float, ...] = (-1.0 if d[0] * to_obs[1] - d[1] * to_obs[0] > 0 else 1.0,)
        elif self.side in ("ccw", "cw"):
            sides = (1.0 if self.side == "ccw" else -1.0,)
        elif nearest in memory:
            sides = (memory[nearest],)
        else:
            sides = (1.0, -1.0)
        if len(sides) == 1:
            sub = at(sides[0], self.subgoal_distance)
        else:
            best, side, sub = np.inf, sides[0], at(1.0, self.subgoal_distance)
            for sign in sides:
                for dist in (0.6 * self.subgoal_distance, self.subgoal_distance):
                    cand = at(sign, dist)
                    if segment_clearance(obstacles, p2, cand, z) < self.clearance:
                        continue
                    score = dist + float(np.linalg.norm(goal - cand))
                    if segment_clearance(obstacles, cand, goal, z) < self.clearance:
                        score += 1.0
                    if score < best:
                        best, side, sub = score, sign, cand
            memory[nearest] = side
        out = p.copy()
        out[:2] = sub
        return out
