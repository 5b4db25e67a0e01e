"""What runs inside a worker before its tasks: thread limits and the tie to its parent.

A local worker must not outlive the process that spawned it: a parent killed with
SIGKILL runs no clean-up, and its spawned workers (and the multiprocessing resource
tracker, which waits for them) would otherwise linger. On Linux the worker asks the
kernel for SIGKILL when its parent dies (``prctl(PR_SET_PDEATHSIG)``); elsewhere a
daemon thread polls ``os.getppid()``.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import sys
import threading
import time

__all__ = [
    "THREAD_VARIABLES",
    "initialize_local_worker",
    "limit_threads",
    "thread_environment",
    "tie_to_parent",
]

THREAD_VARIABLES = (
    "OMP_NUM_THREADS",
    "MKL_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "NUMEXPR_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
)
"""Environment variables the BLAS and OpenMP runtimes read when they load."""

_PR_SET_PDEATHSIG = 1


def thread_environment(threads: int) -> dict[str, str]:
    """``THREAD_VARIABLES`` set to ``threads``: the environment of a spawned worker."""
    return {name: str(int(threads)) for name in THREAD_VARIABLES}


def limit_threads(threads: int) -> None:
    """Use ``threads`` threads in this process: the environment (read by BLAS, OpenMP and
    torch when they load) and, when torch is already loaded, ``torch.set_num_threads``."""
    os.environ.update(thread_environment(threads))
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(int(threads))


def _watch_parent(parent: int, period: float) -> None:
    while os.getppid() == parent:
        time.sleep(period)
    os._exit(1)


def tie_to_parent(parent: int, period: float = 1.0) -> None:
    """End this process when ``parent`` (the pid that spawned it) dies.

    Linux: ``prctl(PR_SET_PDEATHSIG, SIGKILL)``; other systems: a daemon thread that
    checks ``os.getppid()`` every ``period`` seconds. Either way, a parent that is
    already gone ends this process at once.
    """
    armed = False
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            armed = libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0
        except (OSError, AttributeError):
            armed = False
    if os.getppid() != parent:  # died before the signal was armed
        os._exit(1)
    if not armed:
        threading.Thread(
            target=_watch_parent, args=(parent, period), daemon=True, name="parent-watch"
        ).start()


def initialize_local_worker(parent: int, threads: int) -> None:
    """Initializer of every local pool worker: tie it to ``parent``, limit its threads."""
    tie_to_parent(parent)
    limit_threads(threads)
