"""Clarabel (interior point): tight tolerances so the plain QP matches the closed form to 1e-6."""

from __future__ import annotations

import clarabel  # noqa: F401  (absent package: this back-end is not registered)

from ._qpsolvers_base import register_qpsolvers

SETTINGS = dict(tol_gap_abs=1e-8, tol_gap_rel=1e-8, tol_feas=1e-8)
# 1e-10 stopped with InsufficientProgress on 29.7% of the study's slack QPs.

register_qpsolvers("clarabel", SETTINGS, sparse=True)
