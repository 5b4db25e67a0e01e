"""The ``ray`` executor: every task a Ray task, on a cluster or a private local instance.

``ExecutorOptions.address`` picks the cluster (``ray.init(address=...)``: ``HOST:PORT``,
``auto`` for the one ``ray start`` left running here); None starts a private instance
for the job (``ray.init(address="local")``), shut down again by ``close``. Ray is
imported only here, when the executor first runs, so ``import solvers`` stays cheap.

At most ``workers`` tasks are in flight (default: the cluster's CPUs), so stopping a
job cancels little. Each task asks Ray for ``threads_per_worker`` CPUs (default: the
cluster's CPUs divided by the workers, at least 1 and at most one node's CPUs) and
runs with that many torch and BLAS threads. Tasks are submitted with Ray's own
retries off (``max_retries=0``) and rerun here when the worker or node running them
dies (``WorkerCrashedError``, ``NodeDiedError``, ``ObjectLostError``,
``OutOfMemoryError``), up to ``ExecutorOptions.max_retries`` times: the same
behaviour as Ray's task retries, with each rerun counted in ``retries``. A task that
raises is not rerun; its exception is raised in the caller.

Every task runs in the driver's working directory where that folder exists on the
worker's machine (so relative paths in specs mean the same on every node of a
single-machine or shared-filesystem cluster), with ``threads_per_worker`` torch and
BLAS threads.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from ..exceptions import MissingDependencyError
from .base import Executor, TaskLostError
from .options import ExecutorOptions, available_cores, threads_per_worker
from .worker import limit_threads, thread_environment

__all__ = ["RayExecutor", "run_ray_task"]


def run_ray_task(fn: Callable[[Any], Any], spec: Any, threads: int, cwd: str) -> Any:
    """What each Ray task runs: thread limits, the driver's folder, then ``fn(spec)``."""
    limit_threads(threads)
    if os.path.isdir(cwd):
        os.chdir(cwd)
    return fn(spec)


def _import_ray() -> Any:
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    try:
        import ray
    except ImportError as err:
        raise MissingDependencyError(
            "executor kind='ray' needs Ray: pip install 'safefilter[distributed]' "
            "(or pip install 'ray>=2.9')"
        ) from err
    return ray


class RayExecutor(Executor):
    """Ray tasks on the cluster at ``options.address`` (None: a private local instance)."""

    def __init__(self, options: ExecutorOptions) -> None:
        super().__init__(options)
        self._ray: Any = None
        self._owns = False
        self._remote: Any = None
        self._workers = options.workers or 0
        self._threads = options.threads_per_worker or 0

    def _connect(self) -> Any:
        if self._ray is not None:
            return self._ray
        ray = _import_ray()
        if not ray.is_initialized():
            if self.options.address is None:
                ray.init(
                    address="local",
                    num_cpus=self.options.workers or available_cores(),
                    include_dashboard=False,
                    logging_level=logging.WARNING,
                )
            else:
                ray.init(address=self.options.address, logging_level=logging.WARNING)
            self._owns = True
        cpus = max(1, int(ray.cluster_resources().get("CPU", 1)))
        per_node = [int(n.get("Resources", {}).get("CPU", 0)) for n in ray.nodes() if n["Alive"]]
        self._workers = self.options.workers or cpus
        threads = self.options.threads_per_worker or threads_per_worker(cpus, self._workers)
        self._threads = max(1, min(threads, max(per_node, default=1)))
        # Each task asks for the cores its threads use, and its worker process starts
        # with the thread variables set (BLAS reads them once, when numpy loads).
        self._remote = ray.remote(
            num_cpus=self._threads,
            max_retries=0,
            retry_exceptions=False,
            runtime_env={"env_vars": thread_environment(self._threads)},
        )(run_ray_task)
        self._ray = ray
        return ray

    @property
    def workers(self) -> int:
        self._connect()
        return self._workers

    @property
    def threads(self) -> int | None:
        self._connect()
        return self._threads

    def _lost_errors(self, ray: Any) -> tuple[type[BaseException], ...]:
        names = ("WorkerCrashedError", "NodeDiedError", "ObjectLostError", "OutOfMemoryError")
        return tuple(getattr(ray.exceptions, n) for n in names if hasattr(ray.exceptions, n))

    def _run(self, fn: Callable[[Any], Any], specs: Sequence[Any]) -> Iterator[tuple[int, Any]]:
        ray = self._connect()
        lost_errors = self._lost_errors(ray)
        cwd = os.getcwd()
        fn_ref = ray.put(fn)
        queue = deque(range(len(specs)))
        pending: dict[Any, int] = {}
        reruns: dict[int, int] = {}
        try:
            while queue or pending:
                while queue and len(pending) < self._workers:
                    index = queue.popleft()
                    ref = self._remote.remote(fn_ref, specs[index], self._threads, cwd)
                    pending[ref] = index
                ready, _ = ray.wait(list(pending), num_returns=1)
                for ref in ready:
                    index = pending.pop(ref)
                    try:
                        result = ray.get(ref)
                    except lost_errors as err:
                        reruns[index] = reruns.get(index, 0) + 1
                        if reruns[index] > self.options.max_retries:
                            raise TaskLostError(
                                f"task {index} was lost with its worker {reruns[index]} times "
                                f"(max_retries={self.options.max_retries}): {err}"
                            ) from err
                        self._count_retry(index)
                        queue.appendleft(index)
                        continue
                    except ray.exceptions.RayTaskError as err:
                        cause = getattr(err, "cause", None)
                        if isinstance(cause, Exception):
                            raise cause from err
                        raise
                    yield index, result
        finally:
            for ref in pending:  # a task raised, or the caller stopped early
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)

    def close(self) -> None:
        ray, self._ray = self._ray, None
        if ray is not None and self._owns:
            ray.shutdown()
        self._owns = False
