"""The executors of one machine: ``serial`` (the calling process) and ``local`` (spawned
processes).

``local`` runs a ``concurrent.futures.ProcessPoolExecutor`` with the *spawn* start
method (the parent may hold torch threads: a forked child could deadlock), one
process per worker, each tied to its parent (``worker.tie_to_parent``) and limited
to its share of the cores (``worker.limit_threads``; the BLAS variables are in the
environment the process is spawned with, since numpy loads before any initializer
runs). At most ``workers`` tasks are in flight, so a worker that dies costs only the
tasks then running: the pool is rebuilt and they are rerun (counted in
``retries``).
"""

from __future__ import annotations

import contextlib
import os
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from .base import Executor, TaskLostError
from .options import ExecutorOptions, available_cores, threads_per_worker
from .worker import initialize_local_worker, limit_threads, thread_environment

__all__ = ["LocalExecutor", "SerialExecutor"]


class SerialExecutor(Executor):
    """Every task in the calling process, in order (no pickling, no retries)."""

    @property
    def workers(self) -> int:
        return 1

    @property
    def threads(self) -> int | None:
        return self.options.threads_per_worker

    def _run(self, fn: Callable[[Any], Any], specs: Sequence[Any]) -> Iterator[tuple[int, Any]]:
        if self.options.threads_per_worker is not None:
            limit_threads(self.options.threads_per_worker)
        for index, spec in enumerate(specs):
            yield index, fn(spec)


@contextlib.contextmanager
def _environment(values: dict[str, str]) -> Iterator[None]:
    """``os.environ`` updated with ``values`` inside the block (children spawned in it
    inherit them), restored after."""
    old = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for key, value in old.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


class LocalExecutor(Executor):
    """Spawned worker processes on this machine (default: one per core, no cap)."""

    def __init__(self, options: ExecutorOptions) -> None:
        super().__init__(options)
        cores = available_cores()
        self._workers = options.workers or cores
        self._threads = options.threads_per_worker or threads_per_worker(cores, self._workers)
        self._pool: ProcessPoolExecutor | None = None

    @property
    def workers(self) -> int:
        return self._workers

    @property
    def threads(self) -> int | None:
        return self._threads

    def _submit(self, fn: Callable[[Any], Any], spec: Any) -> Future:
        if self._pool is None:
            import multiprocessing as mp

            self._pool = ProcessPoolExecutor(
                max_workers=self._workers,
                mp_context=mp.get_context("spawn"),
                initializer=initialize_local_worker,
                initargs=(os.getpid(), self._threads),
            )
        # Workers are spawned on demand inside submit: give them the thread variables.
        with _environment(thread_environment(self._threads)):
            return self._pool.submit(fn, spec)

    def _run(self, fn: Callable[[Any], Any], specs: Sequence[Any]) -> Iterator[tuple[int, Any]]:
        queue = deque(range(len(specs)))
        pending: dict[Future, int] = {}
        reruns: dict[int, int] = {}
        try:
            while queue or pending:
                while queue and len(pending) < self._workers:
                    index = queue.popleft()
                    pending[self._submit(fn, specs[index])] = index
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                lost: list[int] = []
                for future in done:
                    index = pending.pop(future)
                    try:
                        result = future.result()
                    except BrokenProcessPool as err:
                        lost.append(index)
                        broken = err
                        continue
                    yield index, result
                if lost:
                    # A dead worker breaks the whole pool: every task in flight is lost.
                    wait(pending)
                    for future, index in list(pending.items()):
                        del pending[future]
                        if future.exception() is None:
                            yield index, future.result()
                        else:
                            lost.append(index)
                    self._discard(kill=True)
                    for index in sorted(lost, reverse=True):
                        reruns[index] = reruns.get(index, 0) + 1
                        if reruns[index] > self.options.max_retries:
                            raise TaskLostError(
                                f"task {index} was lost with its worker "
                                f"{reruns[index]} times (max_retries="
                                f"{self.options.max_retries}); last error: {broken}"
                            ) from broken
                        self._count_retry(index)
                        queue.appendleft(index)
        finally:
            if pending:  # a task raised, or the caller stopped early: stop the rest now
                for future in pending:
                    future.cancel()
                self._discard(kill=True)

    def _discard(self, kill: bool) -> None:
        pool, self._pool = self._pool, None
        if pool is None:
            return
        if kill:
            for process in list(getattr(pool, "_processes", {}).values()):
                with contextlib.suppress(Exception):
                    process.kill()
        pool.shutdown(wait=not kill, cancel_futures=True)

    def close(self) -> None:
        self._discard(kill=False)
