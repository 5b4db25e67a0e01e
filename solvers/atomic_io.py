"""Atomic file writes: the one implementation every package uses.

A file is written to a temporary name in its own folder, flushed, given mode
0644 (readable by everyone, like a file ``open(path, "w")`` makes under the usual
umask; ``tempfile.mkstemp`` alone would leave 0600) and renamed over ``path`` with
``os.replace``, so a reader never sees a truncated file and an interrupted job
leaves either the old file or the new one. It lives in ``solvers``, the package
every other one may import, beside the error types (``solvers.exceptions``).

Written by hand: the standard library has the pieces (``tempfile``, ``os.replace``)
but no function that joins them with the mode and the clean-up on failure.
"""

from __future__ import annotations

import io
import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import numpy as np

__all__ = [
    "FILE_MODE",
    "atomic_savez",
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "save_figure",
]

FILE_MODE = 0o644
"""Mode of every file written here (owner read-write, everyone else read)."""


def atomic_write(path: str | os.PathLike[str], write: Callable[[IO[bytes]], Any]) -> Path:
    """Call ``write(fh)`` on a temporary binary file beside ``path``, then rename it.

    The parent folder is created. On any exception the temporary file is removed
    and the exception propagates; ``path`` is left as it was. Returns ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, FILE_MODE)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically."""
    return atomic_write(path, lambda fh: fh.write(data))


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike[str], data: Any, **dumps: Any) -> Path:
    """Write ``data`` as JSON (``indent=2, sort_keys=True`` unless given) atomically."""
    options = {"indent": 2, "sort_keys": True, **dumps}
    return atomic_write_text(path, json.dumps(data, **options) + "\n")


def atomic_savez(path: str | os.PathLike[str], **arrays: np.ndarray) -> Path:
    """``numpy.savez_compressed(path, **arrays)`` atomically."""
    return atomic_write(path, lambda fh: np.savez_compressed(fh, **arrays))  # type: ignore[arg-type]


def save_figure(fig: Any, path: str | os.PathLike[str], dpi: int = 120, **savefig: Any) -> Path:
    """Write a matplotlib figure atomically; the format follows ``path``'s suffix.

    ``savefig`` options are passed on (default ``bbox_inches="tight"``).
    """
    path = Path(path)
    options = {"dpi": dpi, "bbox_inches": "tight", **savefig}
    buf = io.BytesIO()
    fig.savefig(buf, format=path.suffix.lstrip(".") or "png", **options)
    return atomic_write_bytes(path, buf.getvalue())
