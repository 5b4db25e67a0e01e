"""``ExecutorOptions``: which executor runs a job's tasks, on how many workers."""

from __future__ import annotations

import os
from dataclasses import dataclass

from ..exceptions import ProblemError

__all__ = ["EXECUTOR_KINDS", "ExecutorOptions", "available_cores", "threads_per_worker"]

EXECUTOR_KINDS = ("local", "ray", "serial")
"""``local``: spawned processes on this machine; ``ray``: tasks on a Ray cluster;
``serial``: every task in the calling process, one after another."""


def available_cores() -> int:
    """The CPU cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def threads_per_worker(cores: int, workers: int) -> int:
    """Threads each of ``workers`` workers may use on ``cores`` cores: ``cores // workers``,
    at least 1."""
    if cores < 1 or workers < 1:
        raise ProblemError(f"cores and workers must be >= 1, got cores={cores}, workers={workers}")
    return max(1, cores // workers)


@dataclass(frozen=True)
class ExecutorOptions:
    """How a job's independent tasks are run.

    Results never depend on these options: a task's seed comes from its job and
    index, never from the worker that runs it or from the order tasks finish in.
    """

    kind: str = "local"
    """One of ``EXECUTOR_KINDS``."""
    workers: int | None = None
    """Tasks run at once. None: ``local`` one per core available here (no cap), ``ray``
    one per CPU of the cluster, ``serial`` 1."""
    address: str | None = None
    """``ray`` only: the cluster to attach to (``HOST:PORT``, ``auto`` for the one
    ``ray start`` left running on this machine, ``ray://HOST:PORT`` for Ray Client);
    None starts a private Ray instance on this machine for the job."""
    threads_per_worker: int | None = None
    """torch and BLAS threads per worker. None: the cores given to the workers divided
    by their number, at least 1 (``serial`` leaves the process's own setting alone)."""
    max_retries: int = 3
    """Times a task is rerun when the worker running it dies (killed, out of memory,
    its node lost); a task that raises is never rerun."""

    def __post_init__(self) -> None:
        if self.kind not in EXECUTOR_KINDS:
            raise ProblemError(f"kind must be one of {EXECUTOR_KINDS}, got {self.kind!r}")
        if self.workers is not None and (
            isinstance(self.workers, bool) or not isinstance(self.workers, int) or self.workers < 1
        ):
            raise ProblemError(f"workers must be an int >= 1 or None, got {self.workers!r}")
        if self.threads_per_worker is not None and (
            isinstance(self.threads_per_worker, bool)
            or not isinstance(self.threads_per_worker, int)
            or self.threads_per_worker < 1
        ):
            raise ProblemError(
                f"threads_per_worker must be an int >= 1 or None, got {self.threads_per_worker!r}"
            )
        if isinstance(self.max_retries, bool) or not isinstance(self.max_retries, int):
            raise ProblemError(f"max_retries must be an int >= 0, got {self.max_retries!r}")
        if self.max_retries < 0:
            raise ProblemError(f"max_retries must be >= 0, got {self.max_retries}")
        if self.address is not None and self.kind != "ray":
            raise ProblemError(
                f"address is for kind='ray' only, got address={self.address!r} with "
                f"kind={self.kind!r}; pass kind='ray' or drop the address"
            )
        if self.address is not None and not (isinstance(self.address, str) and self.address):
            raise ProblemError(f"address must be a non-empty string or None, got {self.address!r}")
