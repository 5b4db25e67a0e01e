"""PIQP (proximal interior point).

Tight tolerances, so the plain QP matches the closed form to 1e-6.
"""

from __future__ import annotations

import piqp  # noqa: F401  (absent package: this back-end is not registered)

from ._qpsolvers_base import register_qpsolvers

SETTINGS = dict(eps_abs=1e-10, eps_rel=1e-10)

register_qpsolvers("piqp", SETTINGS, sparse=True)
