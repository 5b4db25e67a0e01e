"""quadprog (Goldfarb-Idnani dual active set; exact up to round-off).

Tight tolerances, so the plain QP matches the closed form to 1e-6.
"""

from __future__ import annotations

import quadprog  # noqa: F401  (absent package: this back-end is not registered)

from ._qpsolvers_base import register_qpsolvers

SETTINGS: dict = {}

register_qpsolvers("quadprog", SETTINGS, sparse=False, dense_only=True)
