"""Time limits: every solve returns within its limit, with status time-limit when it ran out."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

import solvers
from solvers import DEFAULT_TIME_LIMIT, ICBFProblem, ProblemError, Status, solve
from solvers.fallback import fallback_v
from solvers.solution import ICBFSolution

# HiGHS's QP solver ran on this for over 20 s without its time limit.
HIGHS_STALL = ICBFProblem(
    [
        [1.246e-07, -6.829e-06, 0, 1.007e-06, -4.467e-06],
        [-1.214e-06, 1.466e-06, -5.736e-08, 1.378e-06, 1.500e-06],
    ],
    [6139819116.5, 9788943791.1],
)


class _Sleeper:
    """A back-end that takes ``seconds`` and then claims an (exact) solution."""

    def __init__(self, name: str, seconds: float, native: bool = False) -> None:
        self.name = name
        self.seconds = seconds
        self.native_time_limit = native
        self.calls = 0
        self.finished = threading.Event()

    def solve(self, problem, **options):
        self.calls += 1
        time.sleep(self.seconds)
        self.finished.set()
        return solvers.get_backend("daqp_direct").solve(problem)


@pytest.fixture
def sleeper():
    backend = _Sleeper("test_sleeper", 0.5)
    solvers.register(backend)
    try:
        yield backend
    finally:
        solvers.registry._BACKENDS.pop(backend.name)


def test_default_time_limit_is_finite_and_documented() -> None:
    assert 0.0 < DEFAULT_TIME_LIMIT <= 1.0
    assert "time_limit" in solve.__doc__ and "time-limit" in solve.__doc__


@pytest.mark.parametrize("soft", [False, True])
def test_sleeping_backend_is_abandoned_with_time_limit_status(sleeper, soft) -> None:
    prob = ICBFProblem([[1.0, 0.0], [0.0, 1.0]], [1.0, -1.0], soft=[False, soft])
    sol = solve(prob, sleeper.name, time_limit=0.05)
    assert sol.status is Status.TIME_LIMIT and sol.fallback and not sol.optimal
    assert "time limit" in sol.message and sleeper.name in sol.message
    np.testing.assert_array_equal(sol.v, fallback_v(prob))
    assert sleeper.calls == 1  # exact mode: no second phase once the time is spent
    assert not sleeper.finished.is_set()  # it was abandoned, not waited for


def test_sleeping_backend_within_its_limit_is_used(sleeper) -> None:
    prob = ICBFProblem([[1.0, 0.0]], [1.0])
    sleeper.seconds = 0.0
    sol = solve(prob, sleeper.name, time_limit=5.0)
    assert sol.status is Status.SOLVED
    np.testing.assert_allclose(sol.v, [1.0, 0.0], atol=1e-12)


def test_native_backend_gets_the_remaining_time_as_an_option() -> None:
    seen: list[float] = []

    class Native:
        name = "test_native"
        native_time_limit = True

        def solve(self, problem, **options):
            seen.append(options["time_limit"])
            return solvers.get_backend("daqp_direct").solve(problem)

    solvers.register(Native())
    try:
        sol = solve(ICBFProblem([[1.0]], [2.0]), "test_native", time_limit=0.7)
    finally:
        solvers.registry._BACKENDS.pop("test_native")
    assert sol.status is Status.SOLVED and len(seen) == 1
    assert 0.0 < seen[0] <= 0.7


def test_native_backend_that_runs_out_reports_time_limit() -> None:
    class OutOfTime:
        name = "test_out_of_time"
        native_time_limit = True

        def solve(self, problem, **options):
            time.sleep(options["time_limit"])
            from solvers._finalize import finalize

            return finalize(problem, None, self.name, options["time_limit"], message="stopped")

    solvers.register(OutOfTime())
    try:
        sol = solve(ICBFProblem([[1.0]], [2.0]), "test_out_of_time", time_limit=0.02)
    finally:
        solvers.registry._BACKENDS.pop("test_out_of_time")
    assert sol.status is Status.TIME_LIMIT and sol.fallback and "stopped" in sol.message


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), "1", True])
def test_bad_time_limit_is_rejected(bad) -> None:
    with pytest.raises(ProblemError, match="time_limit must be a positive number"):
        solve(ICBFProblem([[1.0]], [1.0]), "closed_form", time_limit=bad)


def test_no_time_limit_is_allowed() -> None:
    sol = solve(ICBFProblem([[1.0]], [1.0]), "closed_form", time_limit=None)
    assert sol.status is Status.SOLVED


def test_highs_stall_returns_flagged_within_its_limit() -> None:
    if "highs" not in solvers.available_solvers():
        pytest.skip("highspy not installed")
    sol = solve(HIGHS_STALL, "highs", time_limit=0.2)
    # The point: the call comes back within its limit (HiGHS alone runs over 20 s) and says why.
    assert sol.status in (Status.TIME_LIMIT, Status.SOLVER_FAILED, Status.INFEASIBLE)
    assert sol.fallback and np.all(np.isfinite(sol.v))
    if sol.status is Status.TIME_LIMIT:
        assert "time limit" in sol.message


def test_every_backend_accepts_a_time_limit(qp_solver) -> None:
    prob = ICBFProblem([[1.0, 0.0], [0.0, 1.0]], [1.0, 0.5], v_lb=[-3, -3], v_ub=[3, 3])
    sol = solve(prob, qp_solver, time_limit=5.0)
    assert sol.status is Status.SOLVED, sol.message
    np.testing.assert_allclose(sol.v, [1.0, 0.5], atol=1e-6)


def test_native_time_limit_is_declared_where_the_solver_has_one() -> None:
    from solvers.backends._qpsolvers_base import TIME_LIMIT_OPTIONS

    for name in solvers.available_solvers():
        backend = solvers.get_backend(name)
        native = bool(getattr(backend, "native_time_limit", False))
        if name in ("quadprog", "piqp", "proxqp"):
            assert not native, name  # no option of their own: run in a worker process
        elif name in TIME_LIMIT_OPTIONS or name in (
            "closed_form",
            "daqp_direct",
            "osqp_direct",
            "cvxpy",
        ):
            assert native, name


def test_result_of_solution_with_time_limit_status_is_well_formed(sleeper) -> None:
    prob = ICBFProblem([[1.0, 1.0]], [1.0], v_lb=[-0.1, -0.1], v_ub=[2.0, 2.0])
    sol = solve(prob, sleeper.name, time_limit=0.01)
    assert isinstance(sol, ICBFSolution)
    assert sol.v.shape == (2,) and sol.slack.shape == (1,) and sol.bound_active.shape == (2,)
    assert np.all(sol.v >= prob.lower) and np.all(sol.v <= prob.upper)


@pytest.mark.parametrize("name", ["piqp", "proxqp"])
def test_gil_holding_backend_runs_in_a_worker_process(name) -> None:
    if name not in solvers.available_solvers():
        pytest.skip(f"{name} not installed")
    from solvers.isolation import worker_for

    assert solvers.get_backend(name).isolation == "process"
    prob = ICBFProblem([[1.0, 0.0], [0.0, 1.0]], [1.0, 0.5])
    sol = solve(prob, name, time_limit=30.0)
    assert sol.status is Status.SOLVED
    np.testing.assert_allclose(sol.v, [1.0, 0.5], atol=1e-6)
    worker = worker_for(name)
    assert worker._process is not None and worker._process.is_alive()
    solvers.reset_solver_state()
    assert worker._process is None


@pytest.mark.skipif(
    "fork" not in __import__("multiprocessing").get_all_start_methods(),
    reason="the worker sees a test back-end only when it is forked",
)
def test_worker_process_past_its_limit_is_killed_and_replaced() -> None:
    from solvers.isolation import worker_for

    backend = _Sleeper("test_process_sleeper", 5.0)
    backend.isolation = "process"
    solvers.register(backend)
    try:
        prob = ICBFProblem([[1.0, 0.0]], [1.0])
        sol = solve(prob, backend.name, time_limit=0.1)
        assert sol.status is Status.TIME_LIMIT and sol.fallback
        worker = worker_for(backend.name)
        assert worker._process is None  # terminated, not left running
        backend.seconds = 0.0
        solvers.reset_solver_state()
        again = solve(prob, backend.name, time_limit=30.0)  # a new worker, forked now
        assert again.status is Status.SOLVED
    finally:
        solvers.registry._BACKENDS.pop(backend.name)
        solvers.reset_solver_state()


# quadprog (Goldfarb-Idnani) loops without end on this: two equal rows of norm ~6e149.
QUADPROG_LOOP = ICBFProblem(
    p=[
        [6.1680861050293915e149, -7.734161559841127e148],
        [6.1680861050293915e149, -7.734161559841127e148],
        [-2.1153761717341917, 0.4202130337583965],
        [-0.7004190412068755, -1.3708929070085272],
    ],
    q=[0.7314898992687191, 2.1405926199313208, -1.1142285766436433, 1.2765432898785936],
    v_lb=[-23.848672641997847, -32.35134929634695],
    v_ub=[29.108213743387847, 38.513232453109815],
    slack_weight=529.583986176925,
)


def test_looping_quadprog_is_stopped_and_releases_the_cpu() -> None:
    if "quadprog" not in solvers.available_solvers():
        pytest.skip("quadprog not installed")
    from solvers.isolation import worker_for

    assert solvers.get_backend("quadprog").isolation == "process"
    easy = ICBFProblem([[1.0, 0.0], [0.0, 1.0]], [1.0, 0.5])
    assert solve(easy, "quadprog", time_limit=30.0).status is Status.SOLVED
    worker = worker_for("quadprog")
    process = worker._process
    assert process is not None and process.is_alive()
    threads = threading.active_count()
    start = time.perf_counter()
    sol = solve(QUADPROG_LOOP, "quadprog", time_limit=0.3)
    elapsed = time.perf_counter() - start
    assert sol.status is Status.TIME_LIMIT and sol.fallback, sol.message
    assert elapsed < 0.3 + 0.5
    # the solve was ended, not abandoned: its process is gone and no thread was left behind
    process.join(2.0)
    assert not process.is_alive() and process.exitcode is not None
    assert worker._process is None
    assert threading.active_count() <= threads  # (a thread of an earlier test may end meanwhile)
    cpu = time.process_time()
    time.sleep(0.3)
    assert time.process_time() - cpu < 0.1  # nothing of the call spins in this process
    # and the next call starts a fresh worker that answers
    assert solve(easy, "quadprog", time_limit=30.0).status is Status.SOLVED
    assert worker._process is not None and worker._process.pid != process.pid


@pytest.mark.skipif(
    "fork" not in __import__("multiprocessing").get_all_start_methods(),
    reason="the worker is forked",
)
def test_run_in_process_returns_raises_and_kills_on_time_out() -> None:
    import math

    from solvers.isolation import _CALL_WORKERS, run_in_process

    try:
        assert run_in_process("test-calls", math.sqrt, (9.0,), 30.0) == (True, 3.0)
        with pytest.raises(RuntimeError, match="ValueError"):
            run_in_process("test-calls", math.sqrt, (-1.0,), 30.0)
        worker = _CALL_WORKERS["test-calls"]
        process = worker._process
        start = time.perf_counter()
        assert run_in_process("test-calls", time.sleep, (30.0,), 0.2) == (False, None)
        assert time.perf_counter() - start < 0.2 + 0.5
        process.join(2.0)
        assert process.exitcode is not None and worker._process is None
        with pytest.raises(RuntimeError, match="serves calls only"):
            worker.solve(ICBFProblem([[1.0]], [1.0]), {}, 30.0)
    finally:
        solvers.reset_solver_state()


def _print_from_c_level(text: str) -> int:
    """Write to file descriptors 1 and 2 as a solver's C code would; returns bytes written."""
    import os

    return os.write(1, text.encode()) + os.write(2, text.encode())


def test_what_a_worker_process_prints_does_not_reach_the_callers_output(capfd) -> None:
    from solvers.isolation import run_in_process

    try:
        done, written = run_in_process("test-prints", _print_from_c_level, ("PIQP-like\n",), 30.0)
        assert done and written == 20  # the writes happened, to /dev/null
        out, err = capfd.readouterr()
        assert "PIQP-like" not in out and "PIQP-like" not in err
    finally:
        solvers.reset_solver_state()


def test_a_worker_process_dies_with_its_parent_in_the_middle_of_a_call(tmp_path) -> None:
    """A parent killed (SIGKILL) while its isolation worker runs a call that would not
    end by itself leaves no worker behind."""
    import os
    import signal
    import subprocess
    import sys

    from helpers import process_alive

    pid_file = tmp_path / "worker.pid"
    code = f"""
import time
from solvers.isolation import ProcessWorker
worker = ProcessWorker("spin", backend=False)
worker._start()
open({str(pid_file)!r}, "w").write(str(worker.pid))
worker.call(time.sleep, (600.0,), 600.0)
"""
    parent = subprocess.Popen([sys.executable, "-c", code])
    try:
        deadline = time.monotonic() + 60
        while not pid_file.exists() or not pid_file.read_text():
            assert time.monotonic() < deadline, "the worker did not start"
            time.sleep(0.05)
        worker = int(pid_file.read_text())
        os.kill(worker, 0)  # alive, in the middle of its call
        time.sleep(0.3)
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        deadline = time.monotonic() + 10
        while process_alive(worker) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not process_alive(worker), "the isolation worker outlived its parent"
    finally:
        parent.kill()


def test_a_worker_that_cannot_start_says_why() -> None:
    # its output goes to /dev/null, so the reason must come back through the pipe
    from solvers.isolation import ProcessWorker

    worker = ProcessWorker("no_such_backend_for_test")
    try:
        with pytest.raises(RuntimeError, match="failed to start: SolverNotFoundError"):
            worker.solve(ICBFProblem([[1.0]], [1.0]), {}, 30.0)
    finally:
        worker.stop()
