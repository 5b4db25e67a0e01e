"""Executors: run a job's independent tasks serially, on local processes or on Ray.

One interface for every job that fans out (data-generation shards, benchmark
starts, verification chunks, solver-study configurations)::

    from solvers.executors import ExecutorOptions, make_executor

    with make_executor(ExecutorOptions(kind="local", workers=4)) as executor:
        for index, result in executor.map_unordered(make_shard, specs, progress=True):
            write(index, result)  # in the parent, atomically
    executor.retries  # task attempts rerun after their worker died

Specs are small (names, presets, seeds, indices) and the function a module-level
one; the caller writes results as they arrive. Results never depend on the kind
or the number of workers, since seeds come from each task's job and index.
Ray is imported only by the ``ray`` executor, when it first runs.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

from .base import Executor, TaskLostError
from .options import EXECUTOR_KINDS, ExecutorOptions, available_cores, threads_per_worker
from .worker import limit_threads, tie_to_parent

__all__ = [
    "EXECUTOR_KINDS",
    "Executor",
    "ExecutorOptions",
    "TaskLostError",
    "available_cores",
    "limit_threads",
    "make_executor",
    "threads_per_worker",
    "tie_to_parent",
    "use_executor",
]


def make_executor(options: ExecutorOptions | None = None) -> Executor:
    """The executor ``options`` describe (default: ``local``, one worker per core).

    Parameters
    ----------
    options : ExecutorOptions or None

    Returns
    -------
    Executor
        Use it as a context manager (or call ``close``) to release its workers.
    """
    options = ExecutorOptions() if options is None else options
    if not isinstance(options, ExecutorOptions):
        raise TypeError(f"options must be ExecutorOptions or None, got {type(options).__name__}")
    if options.kind == "serial":
        from .local import SerialExecutor

        return SerialExecutor(options)
    if options.kind == "local":
        from .local import LocalExecutor

        return LocalExecutor(options)
    from .ray_ import RayExecutor

    return RayExecutor(options)


@contextlib.contextmanager
def use_executor(
    executor: Executor | ExecutorOptions | None, workers: int | None = None
) -> Iterator[Executor]:
    """The executor a library call runs on, closed after only when made here.

    Parameters
    ----------
    executor : Executor, ExecutorOptions or None
        An executor is used as given and left open (the caller owns it); options
        make one for the block. None: ``workers == 1`` serial, else ``local`` with
        ``workers`` processes (None: one per core).
    workers : int or None
        Used only when ``executor`` is None.
    """
    if isinstance(executor, Executor):
        yield executor
        return
    if executor is None:
        kind = "serial" if workers == 1 else "local"
        executor = ExecutorOptions(kind=kind, workers=workers)
    made = make_executor(executor)
    try:
        yield made
    finally:
        made.close()
