"""ProxQP (proximal augmented Lagrangian), from proxsuite: tight tolerances so the plain QP matches the closed form to 1e-6."""

from __future__ import annotations

import proxsuite  # noqa: F401  (absent package: this back-end is not registered)

from ._qpsolvers_base import register_qpsolvers

SETTINGS = dict(eps_abs=1e-10, eps_rel=0.0)

register_qpsolvers("proxqp", SETTINGS, sparse=False)
