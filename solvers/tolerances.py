"""The tolerances of the honesty rule, in one place (docs/reliability.md).

Every row test is scaled by ``1 + |q_i|`` and every bound test by
``1 + |bound|``, so a tolerance reads as a relative error for large data and
an absolute one for small data. A hard row's violation is first reduced by the
rounding error of its residual, ``RESIDUAL_ROUNDING · Σ_j |p_ij v_j|``: a residual
below the error of computing it is zero.
"""

from __future__ import annotations

__all__ = [
    "ACTIVE_TOL",
    "FEASIBILITY_TOL",
    "INFEASIBILITY_MARGIN",
    "KKT_ACTIVE_TOL",
    "OPTIMALITY_TOL",
    "REFINE_TOL",
    "RESIDUAL_ROUNDING",
    "SLACK_TOL",
]

FEASIBILITY_TOL = 1e-6
"""Violation of a hard row or a bound (scaled) above which a returned point is rejected."""

ACTIVE_TOL = 1e-6
"""Residual (scaled) under which a row or bound counts as active and may carry a multiplier."""

RESIDUAL_ROUNDING = 64 * 2.0**-52
"""Relative rounding error allowed in a row residual ``p_iᵀv − q_i``: its float64 value is
within about m·ε·Σ_j |p_ij v_j| of the exact one, so a violation below
``RESIDUAL_ROUNDING · Σ_j |p_ij v_j|`` is not one. Beside a row of norm 1e30 the optimum
rounded to float64 misses the row by ~1e7 in its own units; the allowance keeps the rule
from rejecting it (and from demanding points strictly inside such rows)."""

SLACK_TOL = 1e-9
"""Slack above which a solve counts as relaxed."""

OPTIMALITY_TOL = 1e-6
"""KKT residual (``solvers.certify.stationarity_residual``: the Newton step the
stationarity residual asks of v, and the distance outside a hard row, both relative to
``1 + ‖v‖∞``) above which a feasible point is not called optimal."""

REFINE_TOL = 1e-10
"""Scaled violation of a hard row or bound, or KKT residual, above which an accepted point
is refined by the active-set polish (``solvers._finalize.finalize``): the honesty rule
accepts it, but it may be as far as ``FEASIBILITY_TOL`` from the optimum."""

KKT_ACTIVE_TOL = 1e-7
"""Distance (relative to ``1 + ‖v‖∞``; bounds: to ``1 + |bound|``) within which a row or
bound may carry a multiplier in the KKT check; tighter than ``ACTIVE_TOL`` so that a
point cannot be certified by multipliers on constraints it is not at."""

INFEASIBILITY_MARGIN = 1e-9
"""A problem is infeasible when the best scaled margin ``max_v min_i (p_iᵀv − q_i)/(1+|q_i|)``
over the box is below ``−INFEASIBILITY_MARGIN`` (LP round-off, not a modelling tolerance):
the exact slack mode relaxes only a problem no point satisfies exactly."""
