"""How a worker process gets the models it checks: a small recipe, rebuilt once per process.

A job on an executor (``solvers.executors``) ships each task a recipe, never models
held open in the parent. The recipe is either the caller's ``ModelSource`` (a run
folder, say) or the models pickled once (``model_source``); ``loaded_models`` rebuilds
it in the worker and keeps the last one, so the many tasks of one job load it once.
"""

from __future__ import annotations

import hashlib
import pickle
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from solvers.exceptions import ProblemError

__all__ = ["ModelSource", "loaded_models", "model_source"]


class ModelSource(Protocol):
    """A small picklable recipe for the models.

    ``key`` names the models (the worker's cache key); ``load()`` returns
    ``(h, F, phi, safe)`` as ``verify_icbf`` takes them (``safe`` may be None).
    """

    @property
    def key(self) -> str: ...

    def load(self) -> tuple[Any, Any, Any, Any]: ...


@dataclass(frozen=True)
class _PickledModels:
    """Models shipped as they are (picklable torch modules or module-level functions)."""

    payload: bytes
    key: str

    def load(self) -> tuple[Any, Any, Any, Any]:
        return pickle.loads(self.payload)


def model_source(h: Any, F: Any, phi: Any, safe: Any, source: ModelSource | None) -> ModelSource:
    """``source`` when given, else the models pickled once (a clear error when they cannot be)."""
    if source is not None:
        return source
    try:
        payload = pickle.dumps((h, F, phi, safe))
    except Exception as err:  # noqa: BLE001 (any pickling failure means the same)
        raise ProblemError(
            "running on an executor needs picklable h, F, phi and safe (torch modules or "
            "module-level functions), or a `source` that rebuilds them in each worker "
            f"(verification.model_source.ModelSource): {err}"
        ) from err
    return _PickledModels(payload, hashlib.sha256(payload).hexdigest())


_LOADED: dict[str, Any] = {}
"""The last models rebuilt in this process, by their recipe's key and conversion."""


def loaded_models(source: ModelSource, convert: Callable[[Any], Any] | None = None) -> Any:
    """``source.load()``, cached per process; ``convert``, when given, maps the triple
    ``(h, F, phi)`` to the triple used (``verification.bounds.float64_copies``)."""
    key = f"{source.key}:{getattr(convert, '__qualname__', None)}"
    if key not in _LOADED:
        _LOADED.clear()
        h, F, phi, safe = source.load()
        if convert is not None:
            h, F, phi = convert((h, F, phi))
        _LOADED[key] = (h, F, phi, safe)
    return _LOADED[key]
