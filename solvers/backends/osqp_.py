"""OSQP (ADMM), through qpsolvers.

Tight tolerances, so the plain QP matches the closed form to 1e-6.
"""

from __future__ import annotations

import osqp  # noqa: F401  (absent package: this back-end is not registered)

from ._qpsolvers_base import register_qpsolvers

SETTINGS = dict(eps_abs=1e-9, eps_rel=1e-9, polishing=False, max_iter=50000)

register_qpsolvers("osqp", SETTINGS, sparse=True)
