"""The check that ``solvers``, ``learning`` and ``verification`` are this distribution's.

The distribution installs four top-level packages side by side: ``safefilter`` and the
generic names ``solvers``, ``learning`` and ``verification``. A folder of one of those
names in the working directory (or anywhere earlier on ``sys.path``) is found first and
shadows ours; ``import safefilter`` would then fail deep inside with an unhelpful
``cannot import name ... from 'solvers' (unknown location)``. ``check_packages`` runs
first on ``import safefilter`` and raises ``ShadowedPackageError`` naming the folder.

Only import locations are compared (``importlib.util.find_spec`` of a top-level name
imports nothing), so the check loads neither torch nor casadi.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

__all__ = ["PACKAGES", "ShadowedPackageError", "check_packages", "package_location"]

PACKAGES = ("solvers", "learning", "verification")
"""The top-level packages installed beside ``safefilter``."""

ROOT = Path(__file__).resolve().parent.parent
"""The folder that holds ``safefilter`` and, when installed together, its siblings."""


class ShadowedPackageError(ImportError):
    """A folder or module of another origin is found under one of ``PACKAGES``' names.

    An ``ImportError`` (``solvers.exceptions`` cannot be imported while ``solvers`` is
    shadowed, so this does not derive from ``SafeFilterError``).
    """


def package_location(name: str) -> Path | None:
    """The folder (or file) that ``import name`` would load, or None if nothing is found."""
    try:
        spec = importlib.util.find_spec(name)
    except (ImportError, ValueError):
        return None
    if spec is None:
        return None
    if spec.origin is not None and spec.has_location:
        origin = Path(spec.origin).resolve()
        return origin.parent if origin.name == "__init__.py" else origin
    locations = list(spec.submodule_search_locations or [])  # a namespace package
    return Path(locations[0]).resolve() if locations else None


def check_packages() -> None:
    """Raise ``ShadowedPackageError`` if ``solvers`` (always) or ``learning`` /
    ``verification`` (when importable) are not the packages installed beside
    ``safefilter``."""
    for name in PACKAGES:
        found = package_location(name)
        if found is None:
            if name == "solvers":
                raise ShadowedPackageError(
                    f"safefilter needs its package 'solvers' (expected at {ROOT / name}), "
                    "which is not importable: reinstall safefilter"
                )
            continue
        expected = ROOT / name
        if found != expected:
            raise ShadowedPackageError(
                f"{found} shadows safefilter's package {name!r} (expected at {expected}): "
                f"Python finds it first on sys.path. Rename or move {found}, or run Python "
                f"from a directory without a {name!r} folder (and take its parent off "
                "PYTHONPATH)."
            )


check_packages()
