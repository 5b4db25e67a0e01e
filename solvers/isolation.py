"""Run a back-end where it can be abandoned: a daemon thread, or a worker process.

``solvers.solve`` enforces a time limit on a back-end without a native one
(docs/reliability.md) by running it here and no longer waiting once the time
is up:

- ``run_in_thread``: a daemon thread. Enough for a back-end that releases the
  GIL while it computes (quadprog) or is pure Python; an abandoned call runs
  on in its thread and its answer is dropped.
- ``ProcessWorker``: one persistent worker process per back-end, for solvers
  that hold the GIL in C++ (PIQP, ProxQP), where a waiting thread could not
  even wake up. An abandoned call is ended by terminating the process; the
  next call starts a new one. The problem and the answer cross by pickling
  (a few hundred µs per call).
"""

from __future__ import annotations

import math
import multiprocessing as mp
import threading
import time
from typing import Any

__all__ = ["ProcessWorker", "run_in_thread", "worker_for", "stop_workers"]


def run_in_thread(fn: Any, seconds: float) -> tuple[bool, Any]:
    """``(True, fn())`` if ``fn`` returns within ``seconds``, else ``(False, None)``.

    An exception raised by ``fn`` is re-raised in the caller's thread.
    """
    if seconds == math.inf:
        return True, fn()
    box: dict[str, Any] = {}
    done = threading.Event()

    def target() -> None:
        try:
            box["value"] = fn()
        except BaseException as exc:  # handed back to the caller's thread
            box["error"] = exc
        finally:
            done.set()

    threading.Thread(target=target, name="solvers-abandonable", daemon=True).start()
    if not done.wait(seconds):
        return False, None
    if "error" in box:
        raise box["error"]
    return True, box.get("value")


def _serve(conn: Any, parent_end: Any, name: str) -> None:
    """Worker loop: solve what arrives with back-end ``name`` and send the solution back.

    The parent's end of the pipe is closed here, so the loop sees end-of-file and
    exits when the parent dies.
    """
    import warnings

    from .registry import get_backend

    parent_end.close()

    warnings.simplefilter("ignore")
    backend = get_backend(name)
    conn.send(("ready", None))
    while True:
        try:
            problem, options = conn.recv()
        except (EOFError, OSError):
            return
        try:
            conn.send(("ok", backend.solve(problem, **options)))
        except BaseException as exc:  # reported to the parent, which makes it a fallback
            conn.send(("error", f"{type(exc).__name__}: {exc}"))


class ProcessWorker:
    """A persistent process that solves with one built-in back-end, killable on time-out.

    Parameters
    ----------
    name : str
        A back-end name registered by ``solvers.backends`` (the worker imports it).
    startup_s : float
        Seconds allowed for the worker to start and import its solver (not counted
        in a call's time limit; it happens once per worker).
    """

    def __init__(self, name: str, startup_s: float = 30.0) -> None:
        self.name = name
        self.startup_s = float(startup_s)
        self._process: Any = None
        self._conn: Any = None
        self._lock = threading.Lock()

    def _start(self) -> None:
        methods = mp.get_all_start_methods()
        ctx: Any = mp.get_context("fork" if "fork" in methods else "spawn")
        parent, child = ctx.Pipe()
        proc = ctx.Process(target=_serve, args=(child, parent, self.name), daemon=True)
        proc.start()
        child.close()
        if not parent.poll(self.startup_s):
            proc.terminate()
            raise RuntimeError(f"worker for {self.name!r} did not start in {self.startup_s} s")
        parent.recv()
        self._process, self._conn = proc, parent

    def stop(self) -> None:
        """End the worker process (the next call starts a new one)."""
        if self._process is not None:
            self._process.terminate()
            self._process.join(1.0)
        if self._conn is not None:
            self._conn.close()
        self._process = self._conn = None

    def solve(self, problem: Any, options: dict[str, Any], seconds: float) -> tuple[bool, Any]:
        """``(True, solution)`` within ``seconds``, else ``(False, None)`` and the worker killed.

        Raises RuntimeError when the worker reports an exception or dies.
        """
        with self._lock:
            if self._process is None or not self._process.is_alive():
                self.stop()
                self._start()
            start = time.perf_counter()
            self._conn.send((problem, options))
            wait = None if seconds == math.inf else max(seconds - (time.perf_counter() - start), 0)
            try:
                ready = self._conn.poll(wait)
            except (EOFError, OSError):
                ready = False
            if not ready:
                self.stop()
                return False, None
            try:
                kind, value = self._conn.recv()
            except (EOFError, OSError) as exc:
                self.stop()
                raise RuntimeError(f"worker for {self.name!r} died") from exc
            if kind == "error":
                raise RuntimeError(f"worker for {self.name!r}: {value}")
            return True, value


_WORKERS: dict[str, ProcessWorker] = {}


def worker_for(name: str) -> ProcessWorker:
    """The process worker of back-end ``name`` (created on first use)."""
    worker = _WORKERS.get(name)
    if worker is None:
        worker = _WORKERS[name] = ProcessWorker(name)
    return worker


def stop_workers() -> None:
    """End every worker process."""
    for worker in _WORKERS.values():
        worker.stop()
