"""Executors: the same results on every kind, faults cost only their task, workers die
with their parent, thread limits reach the workers, and the jobs built on them (data
generation, benchmark starts, the solver study) write the same records and resume."""

from __future__ import annotations

import functools
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import process_alive

from solvers.exceptions import ProblemError
from solvers.executors import (
    Executor,
    ExecutorOptions,
    make_executor,
    threads_per_worker,
    use_executor,
)

ROOT = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------- task functions
def square(x: int) -> int:
    return x * x


def fail_on_three(x: int) -> int:
    if x == 3:
        raise ValueError("task 3 failed on purpose")
    time.sleep(0.01)
    return x


def die_once(spec: tuple[int, str]) -> int:
    """Kill this worker process on the first attempt of the task whose marker is absent."""
    index, marker = spec
    if index == 2 and not os.path.exists(marker):
        Path(marker).write_text("died once")
        os._exit(1)
    return index


def thread_report(_: int) -> tuple[str | None, int]:
    import torch

    return os.environ.get("OMP_NUM_THREADS"), torch.get_num_threads()


# ----------------------------------------------------------------- options
@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"kind": "dask"}, "kind"),
        ({"workers": 0}, "workers"),
        ({"workers": 1.5}, "workers"),
        ({"threads_per_worker": 0}, "threads_per_worker"),
        ({"max_retries": -1}, "max_retries"),
        ({"kind": "local", "address": "127.0.0.1:6379"}, "address"),
    ],
)
def test_bad_options_raise_naming_the_argument(kwargs: dict, name: str) -> None:
    with pytest.raises(ProblemError, match=name):
        ExecutorOptions(**kwargs)


def test_threads_are_the_cores_shared_among_the_workers() -> None:
    assert threads_per_worker(16, 4) == 4
    assert threads_per_worker(2, 4) == 1
    with pytest.raises(ProblemError, match="workers"):
        threads_per_worker(2, 0)


def test_importing_solvers_does_not_import_ray() -> None:
    code = "import solvers, solvers.executors, sys; assert 'ray' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)


# ----------------------------------------------------------------- the map
@pytest.mark.parametrize("kind", ["serial", "local"])
def test_every_task_once_with_its_own_result(kind: str) -> None:
    with make_executor(ExecutorOptions(kind=kind, workers=2)) as executor:
        got = list(executor.map_unordered(square, range(12)))
        assert sorted(i for i, _ in got) == list(range(12))  # each once
        assert all(result == i * i for i, result in got)
        assert executor.tasks == 12 and executor.retries == 0
        assert list(executor.map_unordered(square, [])) == []


def test_use_executor_leaves_a_given_executor_open_and_closes_its_own() -> None:
    with make_executor(ExecutorOptions(kind="serial")) as mine:
        with use_executor(mine) as used:
            assert used is mine
        with use_executor(None, workers=1) as made:
            assert isinstance(made, Executor) and made.options.kind == "serial"
        with use_executor(None, workers=3) as made:
            assert made.options.kind == "local" and made.workers == 3


@pytest.mark.parametrize("kind", ["serial", "local"])
def test_a_task_that_raises_stops_the_job_with_its_error(kind: str) -> None:
    done = []
    with make_executor(ExecutorOptions(kind=kind, workers=2)) as executor:
        with pytest.raises(ValueError, match="task 3 failed on purpose"):
            for index, _ in executor.map_unordered(fail_on_three, range(40)):
                done.append(index)
        assert 3 not in done and len(done) < 40
        # the executor still works after a failed job
        assert sorted(i for i, _ in executor.map_unordered(square, range(3))) == [0, 1, 2]


@pytest.mark.slow
def test_a_local_worker_killed_mid_task_costs_only_a_rerun(tmp_path: Path) -> None:
    marker = str(tmp_path / "died")
    specs = [(i, marker) for i in range(6)]
    with make_executor(ExecutorOptions(kind="local", workers=2)) as executor:
        got = [i for i, _ in executor.map_unordered(die_once, specs)]
    assert sorted(got) == list(range(6))  # none lost, none twice
    assert Path(marker).exists()
    assert 1 <= executor.retries <= 2  # the dead task, and the one beside it in the pool
    assert 2 in executor.last_retries


def test_a_local_worker_lost_too_often_raises(tmp_path: Path) -> None:
    from solvers.executors import TaskLostError

    marker = str(tmp_path / "died")
    with make_executor(ExecutorOptions(kind="local", workers=1, max_retries=0)) as executor:
        with pytest.raises(TaskLostError, match="max_retries=0"):
            list(executor.map_unordered(die_once, [(2, marker)]))


@pytest.mark.slow
def test_local_workers_get_their_share_of_the_cores() -> None:
    pytest.importorskip("torch")
    options = ExecutorOptions(kind="local", workers=2, threads_per_worker=1)
    with make_executor(options) as executor:
        got = dict(executor.map_unordered(thread_report, range(2)))
    assert set(got.values()) == {("1", 1)}


@pytest.mark.slow
def test_local_workers_exit_when_their_parent_is_killed(tmp_path: Path) -> None:
    pids = tmp_path / "pids"
    pids.mkdir()
    script = textwrap.dedent(
        f"""
        import os, time
        from pathlib import Path
        from multiprocessing import resource_tracker
        from solvers.executors import ExecutorOptions, make_executor

        def hang(i):
            Path({str(pids)!r}, str(os.getpid())).write_text("worker")
            time.sleep(600)

        if __name__ == "__main__":
            executor = make_executor(ExecutorOptions(kind="local", workers=2))
            for _ in executor.map_unordered(hang, range(2)):
                pass
        """
    )
    path = tmp_path / "parent.py"
    path.write_text(script)
    parent = subprocess.Popen([sys.executable, str(path)], cwd=ROOT)
    try:
        deadline = time.monotonic() + 120
        while len(list(pids.iterdir())) < 2 and time.monotonic() < deadline:
            assert parent.poll() is None, "the parent exited early"
            time.sleep(0.1)
        workers = [int(p.name) for p in pids.iterdir()]
        assert len(workers) == 2 and all(process_alive(pid) for pid in workers)
        children = _children(parent.pid)
        parent.send_signal(signal.SIGKILL)
        parent.wait()
        deadline = time.monotonic() + 60
        while any(process_alive(pid) for pid in children) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not [pid for pid in children if process_alive(pid)], "children outlived their parent"
        assert set(workers) <= set(children)
    finally:
        if parent.poll() is None:
            parent.kill()


def _children(pid: int) -> list[int]:
    """Every process whose parent is ``pid`` (the workers and the resource tracker)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


# ----------------------------------------------------------------- the jobs
def _tiny():
    sys.path.insert(0, str(Path(__file__).parent))
    from helpers import tiny_preset

    return tiny_preset()


@pytest.mark.slow
def test_datagen_is_the_same_on_every_executor_and_resumes_one_shard(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    from learning.data import generate_data, load_dataset
    from safefilter import Vehicle

    preset, system = _tiny(), Vehicle()
    kw = dict(seed=3, progress=False, datasets=("D_F", "D_h"))
    serial = generate_data(tmp_path / "s", system, preset, executor=ExecutorOptions("serial"), **kw)
    with make_executor(ExecutorOptions("local", workers=2)) as executor:
        local = generate_data(tmp_path / "l", system, preset, executor=executor, **kw)
        assert executor.tasks > 2
        for name in serial:
            a, b = load_dataset(serial[name]), load_dataset(local[name])
            assert a.keys() == b.keys()
            for key in a:
                np.testing.assert_array_equal(a[key], b[key], err_msg=f"{name}.{key}")
        meta = json.loads(local["D_h"].with_suffix(".json").read_text())
        assert meta["retries"] == 0
        # Lose one shard and the merged file: a rerun makes only that shard, identically.
        before = load_dataset(local["D_h"])
        (tmp_path / "l" / "data" / "shards" / "D_h" / "shard_00000.npz").unlink()
        local["D_h"].unlink()
        tasks = executor.tasks
        again = generate_data(tmp_path / "l", system, preset, executor=executor, **kw)
        assert executor.tasks == tasks + 1
        after = load_dataset(again["D_h"])
        for key in before:
            np.testing.assert_array_equal(before[key], after[key])


def _bench_builder(method: str):
    from safefilter.experiments import methods

    return methods.build(
        method, system_name="vehicle", obstacles=None, seed=0, run_dir=None, dt=0.1
    )


def _without_times(record: dict) -> dict:
    return {k: v for k, v in record.items() if "time" not in k}


@pytest.mark.slow
def test_benchmark_records_are_the_same_on_every_executor(tmp_path: Path) -> None:
    pytest.importorskip("casadi")
    from safefilter.experiments.harness import run_methods
    from safefilter.systems.registry import make_system

    starts = make_system("vehicle").sample_initial_states(3, np.random.default_rng([0, 0xBE7C]))
    run = functools.partial(
        run_methods, _bench_builder, ["oracle", "oracle+sup"], starts, horizon=1.0, progress=False
    )
    serial = run(tmp_path / "s", executor=ExecutorOptions("serial"))
    with make_executor(ExecutorOptions("local", workers=2)) as executor:
        local = run(tmp_path / "l", executor=executor)
        assert executor.tasks == 6
        run(tmp_path / "l", executor=executor)  # everything on disk: nothing rerun
        assert executor.tasks == 6
    for method in serial:
        assert [_without_times(r) for r in serial[method]] == [
            _without_times(r) for r in local[method]
        ]
    files = sorted(p.name for p in (tmp_path / "l" / "oracle").glob("start_*.json"))
    assert files == [f"start_{i:04d}.json" for i in range(3)]


def test_solver_study_outcomes_are_the_same_on_every_executor() -> None:
    from solvers.study import hard_instances, run_study

    iset = hard_instances(per_class=2, seed=0)
    serial = run_study([iset], repeats=1, progress=False)
    parallel = run_study(
        [iset], repeats=1, progress=False, executor=ExecutorOptions("local", workers=2)
    )
    assert list(serial.results[iset.name]) == list(parallel.results[iset.name])
    for name, a in serial.results[iset.name].items():
        b = parallel.results[iset.name][name]
        assert a.keys() == b.keys()
        for key in a:
            if "time" not in key:
                np.testing.assert_array_equal(a[key], b[key], err_msg=f"{name}.{key}")


# ----------------------------------------------------------------- the command line
def test_cli_executor_options_give_the_executor_options() -> None:
    import argparse

    from safefilter.cli import add_executor_options, executor_options

    parser = argparse.ArgumentParser()
    add_executor_options(parser, "tasks")
    args = parser.parse_args([])
    assert executor_options(args) == ExecutorOptions("local", workers=args.workers)
    ray = executor_options(parser.parse_args(["--executor", "ray", "--address", "auto"]))
    assert ray == ExecutorOptions("ray", workers=None, address="auto")  # the cluster's CPUs
    ray = executor_options(parser.parse_args(["--executor", "ray", "--workers", "3"]))
    assert ray.workers == 3
    with pytest.raises(SystemExit, match="--address is for --executor ray"):
        executor_options(parser.parse_args(["--address", "auto"]))
    with pytest.raises(SystemExit):
        parser.parse_args(["--executor", "dask"])
    serial = argparse.ArgumentParser()
    add_executor_options(serial, "tasks", default="serial")
    assert executor_options(serial.parse_args([])).kind == "serial"
