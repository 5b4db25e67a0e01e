"""Back-end adapters: ``load(name)`` imports one (it registers itself), ``load_all()``
every one whose solver is installed (``solvers.available_solvers``)."""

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


def load(name: str) -> bool:
    """Import the adapter of back-end ``name`` (``NAME_.py``, which registers itself);
    False when its solver package is not installed."""
    try:
        importlib.import_module(f"{__name__}.{name}_")
    except ImportError:
        return False  # optional back-end not installed: simply absent from available_solvers()
    return True


def load_all() -> None:
    """Import every adapter whose solver is installed, except where a back-end of that
    name is registered already (a user's own ``register`` under a built-in name stays)."""
    from ..registry import _BACKENDS

    for module in _MODULES:
        if module[:-1] not in _BACKENDS:
            load(module[:-1])


__all__ = ["load", "load_all"]
