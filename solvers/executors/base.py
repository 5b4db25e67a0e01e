"""``Executor``: the interface every back-end implements, and the parent's progress bar.

A job hands an executor a picklable module-level function and a list of small specs
(names, presets, seeds, indices: never models); the executor yields
``(index, result)`` as tasks finish, in whatever order they finish. The caller, in
the parent process, writes each result (atomically) as it arrives, so an
interrupted job keeps every finished task and a rerun makes only the rest.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Sequence
from typing import Any, TypeVar

from ..exceptions import SafeFilterError
from .options import ExecutorOptions

__all__ = ["Executor", "TaskLostError"]

S = TypeVar("S")
R = TypeVar("R")


class TaskLostError(SafeFilterError, RuntimeError):
    """A task's worker died more often than ``ExecutorOptions.max_retries`` allows."""


class Executor(ABC):
    """Runs independent tasks and yields their results as they finish.

    Attributes
    ----------
    options : ExecutorOptions
        What the executor was made from.
    retries : int
        Task attempts rerun because the worker running them died, over this
        executor's life.
    tasks : int
        Tasks finished over this executor's life.
    last_retries : dict[int, int]
        Index → reruns, for the tasks of the latest ``map_unordered`` that were rerun.
    """

    def __init__(self, options: ExecutorOptions) -> None:
        self.options = options
        self.retries = 0
        self.tasks = 0
        self.last_retries: dict[int, int] = {}

    @property
    @abstractmethod
    def workers(self) -> int:
        """Tasks run at once."""

    @property
    @abstractmethod
    def threads(self) -> int | None:
        """torch and BLAS threads per worker (None: the process's own setting)."""

    @abstractmethod
    def _run(self, fn: Callable[[Any], Any], specs: Sequence[Any]) -> Iterator[tuple[int, Any]]:
        """Yield ``(index, fn(specs[index]))`` as tasks finish; count reruns."""

    def map_unordered(
        self,
        fn: Callable[[S], R],
        specs: Sequence[S],
        *,
        progress: bool = False,
        desc: str = "tasks",
        unit: str = "task",
        total: int | None = None,
        initial: int = 0,
    ) -> Iterator[tuple[int, R]]:
        """Run ``fn(spec)`` for every spec; yield ``(index, result)`` as each finishes.

        Parameters
        ----------
        fn : callable
            A module-level function (it is pickled by reference and run in a worker).
        specs : sequence
            Small picklable task descriptions; ``index`` is a position in ``specs``.
        progress : bool
            Show one tqdm bar in this process over all the tasks.
        desc, unit : str
            The bar's label and unit.
        total, initial : int or None, int
            The bar's length (default ``initial + len(specs)``) and its starting count
            (tasks done before this call, e.g. found on disk).

        Yields
        ------
        (int, result)
            In the order tasks finish. A task that raises stops the map: the
            tasks not yet finished are cancelled and its exception is raised here.
        """
        specs = list(specs)
        if not callable(fn):
            raise TypeError(f"fn must be callable, got {type(fn).__name__}")
        self.last_retries = {}
        from tqdm.auto import tqdm

        bar = tqdm(
            total=initial + len(specs) if total is None else total,
            initial=initial,
            desc=desc,
            unit=unit,
            disable=not progress,
            leave=False,
        )
        try:
            for index, result in self._run(fn, specs):
                self.tasks += 1
                bar.update(1)
                if self.retries:
                    bar.set_postfix(retries=self.retries, refresh=False)
                yield index, result
        finally:
            bar.close()

    def _count_retry(self, index: int) -> None:
        self.retries += 1
        self.last_retries[index] = self.last_retries.get(index, 0) + 1

    def describe(self) -> dict[str, Any]:
        """JSON-able summary for reports: kind, workers, threads, tasks and retries."""
        return {
            "executor": self.options.kind,
            "address": self.options.address,
            "workers": self.workers,
            "threads_per_worker": self.threads,
            "tasks": self.tasks,
            "retries": self.retries,
        }

    def close(self) -> None:
        """Release the workers (a closed executor can still be used: it starts again)."""
        return None

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
