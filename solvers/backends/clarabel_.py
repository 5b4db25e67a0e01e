"""Clarabel (interior point): tight tolerances so the plain QP matches the closed form to 1e-6."""

from __future__ import annotations

import clarabel  # noqa: F401  (absent package: this back-end is not registered)

from ._qpsolvers_base import register_qpsolvers

SETTINGS = dict(tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10, tol_ktratio=1e-8)
# At 1e-8 Clarabel's answers on badly scaled rows were 1e-5 off the optimum (the honesty
# rule then rejects them); at 1e-10 it stops with InsufficientProgress more often, which
# is reported as solver-failed rather than as a wrong optimum.

register_qpsolvers("clarabel", SETTINGS, sparse=True)
