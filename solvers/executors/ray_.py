"""The ``ray`` executor: ``workers`` Ray actors on a cluster or a private local instance.

``ExecutorOptions.address`` picks the cluster (``ray.init(address=...)``: ``HOST:PORT``,
``auto`` for the one ``ray start`` left running here); None starts a private instance
for the job (``ray.init(address="local")``), shut down again by ``close``. Ray is
imported only here, when the executor first runs, so ``import solvers`` stays cheap.

[choice] The tasks run on ``workers`` long-lived actors (``TaskRunner``), one task at
a time each, not as one Ray task per spec. A call to a running actor skips Ray's
per-task scheduling and worker lease: on 2 idle cores an empty task costs 1.2–1.9 ms
through an actor against 2.6–2.7 ms as a Ray task, which was 10–20 % of a small
datagen shard or verification chunk (``bench/scale_out.py``, docs/scale-out.md). Each actor
reserves ``threads_per_worker`` CPUs for its life (default: the cluster's CPUs divided
by the workers, at least 1 and at most one node's CPUs), is spread over the nodes
(``scheduling_strategy="SPREAD"``), and runs with that many torch and BLAS threads,
in the driver's working directory where that folder exists on its machine (so
relative paths in specs mean the same on every node of a single-machine or
shared-filesystem cluster).

An actor that dies (its process killed, out of memory, its node lost:
``RayActorError``, ``WorkerCrashedError``, ``NodeDiedError``, ``ObjectLostError``,
``OutOfMemoryError``) is replaced by a new one and the task it was running is rerun,
up to ``ExecutorOptions.max_retries`` times per task, each rerun counted in
``retries``. A task that raises is not rerun; its exception is raised in the caller.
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

__all__ = ["RayExecutor", "TaskRunner"]


class TaskRunner:
    """The body of each Ray actor: its thread limit and folder once, then ``fn(spec)``
    per call."""

    def __init__(self, threads: int, cwd: str) -> None:
        limit_threads(threads)
        if os.path.isdir(cwd):
            os.chdir(cwd)

    def run(self, fn: Callable[[Any], Any], spec: Any) -> Any:
        return fn(spec)

    def ready(self) -> int:
        return os.getpid()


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
    """Ray actors on the cluster at ``options.address`` (None: a private local instance)."""

    def __init__(self, options: ExecutorOptions) -> None:
        super().__init__(options)
        self._ray: Any = None
        self._owns = False
        self._actor_class: Any = None
        self._actors: list[Any] = []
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
        # Each actor reserves the cores its threads use, and its process starts with the
        # thread variables set (BLAS reads them once, when numpy loads).
        self._actor_class = ray.remote(
            num_cpus=self._threads,
            max_restarts=0,
            max_task_retries=0,
            scheduling_strategy="SPREAD",
            runtime_env={"env_vars": thread_environment(self._threads)},
        )(TaskRunner)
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

    def _new_actor(self) -> Any:
        return self._actor_class.remote(self._threads, os.getcwd())

    def _lost_errors(self, ray: Any) -> tuple[type[BaseException], ...]:
        names = (
            "RayActorError",
            "WorkerCrashedError",
            "NodeDiedError",
            "ObjectLostError",
            "OutOfMemoryError",
        )
        return tuple(getattr(ray.exceptions, n) for n in names if hasattr(ray.exceptions, n))

    def _run(self, fn: Callable[[Any], Any], specs: Sequence[Any]) -> Iterator[tuple[int, Any]]:
        ray = self._connect()
        lost_errors = self._lost_errors(ray)
        while len(self._actors) < min(self._workers, len(specs)):
            self._actors.append(self._new_actor())
        fn_ref = ray.put(fn)
        queue = deque(range(len(specs)))
        idle = deque(range(len(self._actors)))
        pending: dict[Any, tuple[int, int]] = {}  # ref → (task index, actor slot)
        reruns: dict[int, int] = {}
        try:
            while queue or pending:
                while queue and idle:
                    slot, index = idle.popleft(), queue.popleft()
                    ref = self._actors[slot].run.remote(fn_ref, specs[index])
                    pending[ref] = (index, slot)
                ready, _ = ray.wait(list(pending), num_returns=1)
                for ref in ready:
                    index, slot = pending.pop(ref)
                    try:
                        result = ray.get(ref)
                    except ray.exceptions.RayTaskError as err:
                        idle.append(slot)
                        cause = getattr(err, "cause", None)
                        if isinstance(cause, Exception):
                            raise cause from err
                        raise
                    except lost_errors as err:
                        reruns[index] = reruns.get(index, 0) + 1
                        self._actors[slot] = self._new_actor()  # the old one is gone
                        idle.append(slot)
                        if reruns[index] > self.options.max_retries:
                            raise TaskLostError(
                                f"task {index} was lost with its worker {reruns[index]} times "
                                f"(max_retries={self.options.max_retries}): {err}"
                            ) from err
                        self._count_retry(index)
                        queue.appendleft(index)
                        continue
                    idle.append(slot)
                    yield index, result
        finally:
            for ref, (_, slot) in pending.items():  # a task raised, or the caller stopped
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=False)
                # A cancelled call may still be running: its actor is not reused.
                with contextlib.suppress(Exception):
                    ray.kill(self._actors[slot])
                self._actors[slot] = self._new_actor()

    def close(self) -> None:
        ray, self._ray = self._ray, None
        for actor in self._actors:
            with contextlib.suppress(Exception):
                ray.kill(actor)
        self._actors = []
        if ray is not None and self._owns:
            ray.shutdown()
        self._owns = False
