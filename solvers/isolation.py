"""Run a back-end where it can be abandoned: a daemon thread, or a worker process.

``solvers.solve`` enforces a time limit on a back-end without a native one
(docs/reliability.md) by running it here and no longer waiting once the time
is up:

- ``run_in_thread``: a daemon thread. Enough for a back-end that releases the
  GIL while it computes (quadprog) or is pure Python; an abandoned call runs
  on in its thread and its answer is dropped.
- ``ProcessWorker``: one persistent worker process per back-end, for solvers
  that hold the GIL in C++ (PIQP, ProxQP), where a waiting thread could not
  even wake up, and for quadprog, which loops without end on a few degenerate
  problems (two equal rows of norm ~1e150): an abandoned thread would spin on a
  core for the rest of the process. An abandoned call is ended by killing
  the process, so nothing of it keeps running; the next call starts a new one.
  The problem and the answer cross by pickling (a few hundred µs per call).
  ``run_in_process`` runs any module-level function the same way (the solver
  study's reference solves).
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import threading
import time
from typing import Any

__all__ = ["ProcessWorker", "run_in_process", "run_in_thread", "worker_for", "stop_workers"]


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


def _serve(conn: Any, parent_end: Any, name: str, load_backend: bool, parent_pid: int) -> None:
    """Worker loop: answer each request and send the result back. The worker dies with
    the process that started it (``executors.worker.tie_to_parent``), also in the
    middle of a solve that would not end by itself.

    A request is ``("solve", problem, options)`` (back-end ``name``'s ``solve``)
    or ``("call", fn, args)`` (``fn(*args)``). The parent's end of the pipe is
    closed here, so the loop sees end-of-file and exits when the parent dies.
    The worker's file descriptors 1 and 2 go to ``/dev/null``: what a solver prints
    from C (PIQP warns on stderr about every row with two infinite sides) would
    otherwise land in the middle of the caller's progress bar, and everything the
    caller needs comes back through the pipe.
    """
    import warnings

    from .executors.worker import tie_to_parent
    from .registry import get_backend

    tie_to_parent(parent_pid)
    parent_end.close()
    _silence_output()

    warnings.simplefilter("ignore")
    try:
        backend = get_backend(name) if load_backend else None
    except BaseException as exc:  # reported to the parent, which raises it (nothing is printed)
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ready", None))
    while True:
        try:
            request = conn.recv()
        except (EOFError, OSError):
            return
        try:
            if request[0] == "call":
                conn.send(("ok", request[1](*request[2])))
            elif backend is None:
                conn.send(("error", f"worker {name!r} serves calls only, not solves"))
            else:
                conn.send(("ok", backend.solve(request[1], **request[2])))
        except BaseException as exc:  # reported to the parent, which makes it a fallback
            conn.send(("error", f"{type(exc).__name__}: {exc}"))


def _silence_output() -> None:
    """Point file descriptors 1 and 2 of this process at ``/dev/null`` (where it can)."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
    except OSError:
        return
    for fd in (1, 2):
        try:
            os.dup2(devnull, fd)
        except OSError:
            pass
    os.close(devnull)


ABANDON_WAIT_S = 0.05
"""Seconds a call that ran out of time waits for its killed worker to exit before returning
(the process is reaped later if it has not exited by then)."""


def _reaped(proc: Any) -> bool:
    """Whether ``proc`` has exited (and is now reaped); never blocks."""
    proc.join(0)
    return proc.exitcode is not None


class ProcessWorker:
    """A persistent process that solves with one built-in back-end, killable on time-out.

    Parameters
    ----------
    name : str
        A back-end name registered by ``solvers.backends`` (the worker imports it),
        or any label when ``backend`` is False.
    startup_s : float
        Seconds allowed for the worker to start and import its solver (not counted
        in a call's time limit; it happens once per worker).
    backend : bool
        False for a worker that only runs ``call`` requests (no back-end loaded).
    """

    def __init__(self, name: str, startup_s: float = 30.0, backend: bool = True) -> None:
        self.name = name
        self.startup_s = float(startup_s)
        self.backend = bool(backend)
        self._process: Any = None
        self._conn: Any = None
        self._lock = threading.Lock()
        self._dying: list[Any] = []

    def _start(self) -> None:
        methods = mp.get_all_start_methods()
        ctx: Any = mp.get_context("fork" if "fork" in methods else "spawn")
        parent, child = ctx.Pipe()
        proc = ctx.Process(
            target=_serve,
            args=(child, parent, self.name, self.backend, os.getpid()),
            daemon=True,
        )
        proc.start()
        child.close()
        if not parent.poll(self.startup_s):
            proc.terminate()
            raise RuntimeError(f"worker for {self.name!r} did not start in {self.startup_s} s")
        try:
            kind, value = parent.recv()
        except (EOFError, OSError):
            kind, value = "error", "it exited while starting"
        if kind != "ready":
            proc.join(1.0)
            raise RuntimeError(f"worker for {self.name!r} failed to start: {value}")
        self._process, self._conn = proc, parent

    def stop(self, wait_s: float = 1.0) -> None:
        """End the worker process (the next call starts a new one).

        It is killed (SIGKILL where the OS has it: a solver looping in C ends at
        once) and waited for up to ``wait_s`` seconds; one not yet reaped then is
        reaped by a later ``stop`` or start, so a call that timed out returns
        without waiting for the process to be scheduled and exit.
        """
        if self._process is not None:
            self._process.kill()
            self._process.join(wait_s)
            if self._process.exitcode is None:
                self._dying.append(self._process)
        if self._conn is not None:
            self._conn.close()
        self._process = self._conn = None
        self._dying = [proc for proc in self._dying if not _reaped(proc)]

    @property
    def pid(self) -> int | None:
        """The worker process's id, None while no worker runs."""
        return None if self._process is None else int(self._process.pid)

    def solve(self, problem: Any, options: dict[str, Any], seconds: float) -> tuple[bool, Any]:
        """``(True, solution)`` within ``seconds``, else ``(False, None)`` and the worker killed.

        Raises RuntimeError when the worker reports an exception or dies.
        """
        return self._request(("solve", problem, options), seconds)

    def call(self, fn: Any, args: tuple[Any, ...], seconds: float) -> tuple[bool, Any]:
        """``(True, fn(*args))`` run in the worker within ``seconds``, else ``(False, None)``
        and the worker killed. ``fn`` must be a module-level function.

        Raises RuntimeError when ``fn`` raises in the worker or the worker dies.
        """
        return self._request(("call", fn, tuple(args)), seconds)

    def _request(self, request: tuple[Any, ...], seconds: float) -> tuple[bool, Any]:
        with self._lock:
            if self._process is None or not self._process.is_alive():
                self.stop()
                self._start()
            start = time.perf_counter()
            self._conn.send(request)
            wait = None if seconds == math.inf else max(seconds - (time.perf_counter() - start), 0)
            try:
                ready = self._conn.poll(wait)
            except (EOFError, OSError):
                ready = False
            if not ready:
                self.stop(wait_s=ABANDON_WAIT_S)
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


_CALL_WORKERS: dict[str, ProcessWorker] = {}


def run_in_process(key: str, fn: Any, args: tuple[Any, ...], seconds: float) -> tuple[bool, Any]:
    """``(True, fn(*args))`` if it returns within ``seconds`` in worker ``key``, else
    ``(False, None)`` with that worker terminated (nothing of the call keeps running).

    ``fn`` is a module-level function; the worker (one per ``key``, persistent)
    is started on first use. An exception raised by ``fn`` comes back as a
    RuntimeError naming it.
    """
    worker = _CALL_WORKERS.get(key)
    if worker is None:
        worker = _CALL_WORKERS[key] = ProcessWorker(key, backend=False)
    return worker.call(fn, args, seconds)


def stop_workers() -> None:
    """End every worker process."""
    for worker in [*_WORKERS.values(), *_CALL_WORKERS.values()]:
        worker.stop()
