"""ProxQP (proximal augmented Lagrangian), from proxsuite, at tight tolerances."""

from __future__ import annotations

import proxsuite  # noqa: F401  (absent package: this back-end is not registered)

from ._qpsolvers_base import register_qpsolvers

# eps_abs = 1e-10 still returned a "solved" point with a KKT residual of 0.3 on one
# slack instance of the test suite; 1e-12 brings the worst to ~3e-7. The iteration cap
# bounds the 20–30 s calls the solver study saw on some hard instances.
SETTINGS = dict(eps_abs=1e-12, eps_rel=0.0, max_iter=10_000)

register_qpsolvers("proxqp", SETTINGS, sparse=False)
