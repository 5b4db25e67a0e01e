"""``QPOptions``: the extended filter QP's bounds, soft rows and slack (docs/design.md §2).

With ``w = (v, s)`` the filter solves::

    minimize    ‖v‖² + ρ‖s‖²
    subject to  p_iᵀ v + s_i ≥ q_i        (s_i only on soft rows, s ≥ 0)
                v_lb ≤ v ≤ v_ub
                u_lb ≤ u + Δt(φ + v) ≤ u_ub

These options are the QP mode's only; the closed-form mode has one hard row and
no bounds.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from solvers.exceptions import ProblemError

__all__ = ["QPOptions", "SLACK_MODES"]

SLACK_MODES = ("exact", "penalty")


@dataclass(frozen=True, eq=False)
class QPOptions:
    """Options of the filter's QP (``ICBFFilter(mode="qp", qp=QPOptions(...))``).

    Attributes
    ----------
    v_lb, v_ub : (m,) array or None
        Rate bounds on the correction v (units of u per second); None: unbounded.
    u_lb, u_ub : (m,) array or None
        Bounds on the next input ``u + Δt(φ + v)`` (units of u); None: unbounded.
    soft : bool or bool array (k,) or None
        Barrier rows that may be relaxed by a slack s_i ≥ 0; a single bool applies to
        every row; None: all rows hard.
    slack_weight : float
        ρ > 0, the slack penalty.
    slack_mode : {"exact", "penalty"}
        "exact": soft rows are solved as hard first and relaxed only when that QP is
        infeasible, so a slack is nonzero only when it must be; "penalty": the single
        penalised QP above.
    solver_options : mapping
        Passed to the back-end's ``solve``.
    """

    v_lb: Any = None
    v_ub: Any = None
    u_lb: Any = None
    u_ub: Any = None
    soft: Any = None
    slack_weight: float = 1e4
    slack_mode: str = "exact"
    solver_options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        weight = float(self.slack_weight)
        if not math.isfinite(weight) or weight <= 0:
            raise ProblemError(
                f"QPOptions slack_weight must be a finite positive float, got {self.slack_weight!r}"
            )
        object.__setattr__(self, "slack_weight", weight)
        if self.slack_mode not in SLACK_MODES:
            raise ProblemError(
                f"QPOptions slack_mode must be one of {SLACK_MODES}, got {self.slack_mode!r}"
            )
        if not isinstance(self.solver_options, Mapping):
            raise ProblemError(
                f"QPOptions solver_options must be a mapping, got {type(self.solver_options)}"
            )
        object.__setattr__(self, "solver_options", dict(self.solver_options))

    @property
    def extended(self) -> bool:
        """True when a bound or a soft row is set (the closed form cannot take it)."""
        bounds = (self.v_lb, self.v_ub, self.u_lb, self.u_ub)
        return any(b is not None for b in bounds) or self.soft is not None
