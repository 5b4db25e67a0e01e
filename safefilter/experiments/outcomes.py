"""Why a closed-loop trajectory failed: one outcome class per trajectory.

The cause of each failure (deadlock, time-out, collision, model error), from
the positions alone (so a saved benchmark record can be classified again)::

    collision   some position inside an obstacle (even if the goal was reached later)
    success     reached the goal within the tolerance before T, no collision
    diverged    non-finite states, or the position left the state box by > escape m
                (a model error: the learned model or policy drove it away)
    deadlock    not moving at T (path length over the last ``window`` s below
                ``still`` m) with an obstacle within ``near`` m: the min-norm filter
                holds it in front of the obstacle (docs/design.md §4)
    stall       not moving at T, no obstacle near: the nominal itself stopped short
                of the goal (e.g. a car-like nominal beside the goal, Brockett)
    time-out    still moving at T
"""

from __future__ import annotations

from collections import Counter
from typing import Any

import numpy as np

from safefilter.systems.base import position_index

__all__ = ["OUTCOMES", "classify_outcome", "count_outcomes"]

OUTCOMES = ("success", "collision", "deadlock", "stall", "time-out", "diverged")


def classify_outcome(
    system: Any,
    positions: np.ndarray,
    reached: bool,
    dt: float,
    *,
    window: float = 2.0,
    still: float = 0.02,
    near: float = 0.1,
    escape: float = 0.5,
) -> str:
    """The outcome class (one of OUTCOMES) of a trajectory's positions (K+1, d).

    ``window`` (s), ``still``, ``near`` and ``escape`` (m) are the thresholds of the
    module docstring.
    """
    pos = np.asarray(positions, dtype=float)
    if pos.ndim != 2 or len(pos) == 0:
        raise ValueError(f"positions must have shape (K+1, d) with K >= 0, got {pos.shape}")
    rows_ok = np.all(np.isfinite(pos), axis=1)
    finite = bool(rows_ok.all())
    if np.any(system.obstacles.clearance(pos[rows_ok]) < 0):
        return "collision"  # also when it went non-finite afterwards
    if reached and finite:
        return "success"
    box = system.state_box()
    index = np.asarray(position_index(system))
    lo, hi = np.asarray(box.lo)[index] - escape, np.asarray(box.hi)[index] + escape
    if not finite or np.any(pos < lo) or np.any(pos > hi):
        return "diverged"
    steps = max(1, int(round(window / dt)))
    tail = pos[-(steps + 1) :]
    path = float(np.linalg.norm(np.diff(tail, axis=0), axis=-1).sum()) if len(tail) > 1 else 0.0
    if path < still:
        if float(system.obstacles.clearance(pos[-1:])[0]) < near:
            return "deadlock"
        return "stall"
    return "time-out"


def count_outcomes(outcomes: list[str]) -> dict[str, int]:
    """Counts per class of OUTCOMES (zeros included), plus any unknown label as is."""
    counts = Counter(outcomes)
    result = {name: int(counts.pop(name, 0)) for name in OUTCOMES}
    result.update({str(k): int(v) for k, v in counts.items()})
    return result
