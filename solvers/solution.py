"""What a solve returns: the input correction, the slack and an honest status."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np

__all__ = ["Status", "ICBFSolution"]


class Status(str, Enum):
    """Outcome of one filter solve. Only SOLVED, BOUND_ACTIVE and RELAXED are optimal.

    - ``solved``: optimal, every row holds without slack, no bound is active.
    - ``bound-active``: optimal, a rate or input bound is active.
    - ``relaxed``: optimal, a soft row needed slack (the constraint was loosened).
    - ``infeasible``: the hard rows and bounds admit no v; ``v`` is the fallback.
    - ``solver-failed``: the back-end raised or did not converge; ``v`` is the fallback.
    - ``fallback``: the back-end returned a point that fails the feasibility check;
      ``v`` is the fallback.
    - ``time-limit``: the back-end did not return an optimal point within the call's
      ``time_limit`` (it stopped at its own limit, or was abandoned); ``v`` is the
      fallback.

    An optimal status is given only to a point that passes the honesty rule
    (``solvers.certify``, docs/reliability.md).
    """

    SOLVED = "solved"
    BOUND_ACTIVE = "bound-active"
    RELAXED = "relaxed"
    INFEASIBLE = "infeasible"
    SOLVER_FAILED = "solver-failed"
    FALLBACK = "fallback"
    TIME_LIMIT = "time-limit"

    def __str__(self) -> str:
        return self.value


OPTIMAL = (Status.SOLVED, Status.BOUND_ACTIVE, Status.RELAXED)


@dataclass(frozen=True, eq=False)
class ICBFSolution:
    """Result of ``solve``.

    Attributes
    ----------
    v : array (m,)
        The auxiliary input (never NaN; the documented fallback when not optimal).
    slack : array (k,)
        One-signed slack per row, 0 on hard rows.
    status : Status
    active : tuple of int
        Barrier rows that hold with equality (within tolerance).
    solver : str
        Back-end name.
    solve_time : float
        Wall-clock seconds spent in the back-end call.
    bound_active : bool array (m,)
        Components of v at a finite bound.
    message : str
        Why the solve fell back, or ''.
    iterations : int or None
        Iterations reported by the back-end, where it reports them.
    """

    v: np.ndarray
    slack: np.ndarray
    status: Status
    active: tuple[int, ...]
    solver: str
    solve_time: float
    bound_active: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    message: str = ""
    iterations: int | None = None

    @property
    def optimal(self) -> bool:
        """True when v is the QP's solution (possibly relaxed), not a fallback."""
        return self.status in OPTIMAL

    @property
    def fallback(self) -> bool:
        """True when v came from the fallback law, not from the QP."""
        return not self.optimal
