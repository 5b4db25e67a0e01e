"""DAQP (dual active set): tight tolerances so the plain QP matches the closed form to 1e-6."""

from __future__ import annotations

import daqp  # noqa: F401  (absent package: this back-end is not registered)

from ._qpsolvers_base import register_qpsolvers

SETTINGS = dict(primal_tol=1e-9, dual_tol=1e-12)

register_qpsolvers("daqp", SETTINGS, sparse=False)
