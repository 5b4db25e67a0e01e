"""HiGHS (active-set QP): tight tolerances so the plain QP matches the closed form to 1e-6."""

from __future__ import annotations

import highspy  # noqa: F401  (absent package: this back-end is not registered)

from ._qpsolvers_base import register_qpsolvers

SETTINGS = dict(
    primal_feasibility_tolerance=1e-10, dual_feasibility_tolerance=1e-10, output_flag=False
)

register_qpsolvers("highs", SETTINGS, sparse=True)
