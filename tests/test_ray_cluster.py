"""A real two-node Ray cluster on this machine: the benchmark and data generation
attached to it write the same records as a local run, and a worker killed mid-task
costs only a counted rerun.

The nodes bind to 127.0.0.1 only, with the dashboard and usage statistics off; they
are stopped (``ray stop --force``) when the module's tests end. Skipped when Ray is
not installed (``pip install 'safefilter[distributed]'``).
"""

from __future__ import annotations

import functools
import json
import os
import secrets
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from solvers.executors import ExecutorOptions, make_executor  # noqa: E402

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
RAY = Path(sys.executable).with_name("ray")
TOKEN = secrets.token_hex(32)
"""The cluster's token: Ray 2.61 and newer start a cluster only with token authentication
(``RAY_AUTH_TOKEN`` on every node and driver); older releases ignore the variable."""
ENV = {
    **os.environ,
    "RAY_USAGE_STATS_ENABLED": "0",
    "OMP_NUM_THREADS": "1",
    "RAY_AUTH_TOKEN": TOKEN,
}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _ray(*args: str) -> None:
    subprocess.run([str(RAY), *args], check=True, env=ENV, capture_output=True, timeout=180)


@pytest.fixture(scope="module")
def address():
    """``127.0.0.1:PORT`` of a head node and a second node, one CPU each."""
    if not RAY.exists():
        pytest.skip(f"no ray command beside {sys.executable}")
    port = _free_port()
    address = f"127.0.0.1:{port}"
    saved_token = os.environ.get("RAY_AUTH_TOKEN")  # the driver's token, restored after
    try:
        _ray(
            "start",
            "--head",
            "--node-ip-address",
            "127.0.0.1",
            "--port",
            str(port),
            "--num-cpus",
            "1",
            "--include-dashboard=false",
            "--disable-usage-stats",
        )
        _ray("start", f"--address={address}", "--node-ip-address", "127.0.0.1", "--num-cpus", "1")
        os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
        os.environ["RAY_AUTH_TOKEN"] = TOKEN
        ray.init(address=address, logging_level="WARNING")
        assert len([n for n in ray.nodes() if n["Alive"]]) == 2
        yield address
    finally:
        ray.shutdown()
        if saved_token is None:
            os.environ.pop("RAY_AUTH_TOKEN", None)
        else:
            os.environ["RAY_AUTH_TOKEN"] = saved_token
        subprocess.run([str(RAY), "stop", "--force"], env=ENV, capture_output=True, timeout=120)


def _records(folder: Path) -> dict[str, list[dict]]:
    """Every method's records without the timing fields (wall-clock, never identical)."""
    out = {}
    for method in sorted(p.name for p in folder.iterdir() if p.is_dir()):
        files = sorted((folder / method).glob("start_*.json"))
        out[method] = [
            {k: v for k, v in json.loads(f.read_text()).items() if "time" not in k} for f in files
        ]
    return out


def _benchmark(out: Path, *executor: str) -> subprocess.CompletedProcess:
    args = ["vehicle", "--methods", "oracle", "oracle+sup", "--starts", "4", "--horizon", "2"]
    done = subprocess.run(
        [sys.executable, "-m", "safefilter.cli", "benchmark", *args, "--out", str(out)]
        + ["--no-progress", *executor],
        cwd=ROOT,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-4000:]
    return done


def test_benchmark_on_the_cluster_writes_the_local_records(address: str, tmp_path: Path) -> None:
    pytest.importorskip("casadi")
    on_ray = _benchmark(tmp_path / "ray", "--executor", "ray", "--address", address)
    _benchmark(tmp_path / "local", "--executor", "local", "--workers", "1")
    ray_records, local_records = _records(tmp_path / "ray"), _records(tmp_path / "local")
    assert list(ray_records) == ["oracle", "oracle+sup"]
    assert all(len(recs) == 4 for recs in ray_records.values())
    assert ray_records == local_records
    assert "Executor: ray at 127.0.0.1" in (tmp_path / "ray" / "report.md").read_text()
    assert "0 rerun" in on_ray.stderr


def test_datagen_on_the_cluster_makes_the_local_data(address: str, tmp_path: Path) -> None:
    pytest.importorskip("torch")
    sys.path.insert(0, str(Path(__file__).parent))
    from helpers import tiny_preset

    from learning.data import generate_data, load_dataset
    from safefilter import Vehicle

    kw = dict(seed=5, progress=False, datasets=("D_F", "D_h"))
    ray_options = ExecutorOptions("ray", address=address)
    on_ray = generate_data(tmp_path / "r", Vehicle(), tiny_preset(), executor=ray_options, **kw)
    local_options = ExecutorOptions("local", workers=1)
    local = generate_data(tmp_path / "l", Vehicle(), tiny_preset(), executor=local_options, **kw)
    for name in on_ray:
        a, b = load_dataset(on_ray[name]), load_dataset(local[name])
        assert a.keys() == b.keys()
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=f"{name}.{key}")


def dying_builder(method: str, marker: str):
    """The benchmark builder, except that the first task to get here kills its worker."""
    try:
        fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        pass
    else:
        os.write(fd, str(os.getpid()).encode())
        os.close(fd)
        os._exit(1)
    from safefilter.experiments import methods

    return methods.build(
        method, system_name="vehicle", obstacles=None, seed=0, run_dir=None, dt=0.1
    )


def test_a_killed_ray_worker_costs_one_counted_rerun(address: str, tmp_path: Path) -> None:
    pytest.importorskip("casadi")
    from ray import cloudpickle

    from safefilter.experiments.harness import run_methods
    from safefilter.systems.registry import make_system

    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the nodes cannot import tests/
    starts = make_system("vehicle").sample_initial_states(4, np.random.default_rng([0, 0xBE7C]))
    marker = tmp_path / "killed"
    builder = functools.partial(dying_builder, marker=str(marker))
    with make_executor(ExecutorOptions("ray", address=address)) as executor:
        run_methods(
            builder, ["oracle"], starts, tmp_path / "ray", horizon=2.0, executor=executor,
            progress=False,
        )  # fmt: skip
        assert executor.retries == 1 and len(executor.last_retries) == 1
        assert executor.tasks == 4
    assert marker.exists()
    builder_ok = functools.partial(dying_builder, marker=str(marker))  # marker exists: no kill
    run_methods(
        builder_ok, ["oracle"], starts, tmp_path / "serial", horizon=2.0,
        executor=ExecutorOptions("serial"), progress=False,
    )  # fmt: skip
    got, want = _records(tmp_path / "ray"), _records(tmp_path / "serial")
    assert len(got["oracle"]) == 4  # none missing, none twice
    assert got == want
