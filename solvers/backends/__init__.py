"""Back-end adapters. Importing this package registers every one whose import succeeds."""

from __future__ import annotations

import importlib

_MODULES = (
    "closed_form_",
    "daqp_direct_",
    "osqp_direct_",
    "cvxpy_",
    "osqp_",
    "daqp_",
    "quadprog_",
    "piqp_",
    "proxqp_",
    "clarabel_",
    "highs_",
    "scs_",
)

for _name in _MODULES:
    try:
        importlib.import_module(f"{__name__}.{_name}")
    except ImportError:
        pass  # optional back-end not installed: simply absent from available_solvers()

__all__: list[str] = []
