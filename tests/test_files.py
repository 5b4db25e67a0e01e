"""Written files: one atomic-write implementation (``solvers.atomic_io``), mode 0644 on
every output, the old file kept and no temporary file left when a write fails."""

from __future__ import annotations

import json
import re
import stat
from pathlib import Path

import numpy as np
import pytest

from solvers.atomic_io import (
    FILE_MODE,
    atomic_savez,
    atomic_write,
    atomic_write_json,
    atomic_write_text,
    save_figure,
)

ROOT = Path(__file__).resolve().parents[1]


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def _no_temporaries(folder: Path) -> None:
    left = [p.name for p in folder.rglob("*") if p.name.endswith(".tmp")]
    assert not left, left


def test_file_mode_is_0644() -> None:
    assert FILE_MODE == 0o644


def test_every_writer_gives_0644_and_creates_the_folder(tmp_path) -> None:
    plt = pytest.importorskip("matplotlib.pyplot")
    paths = [
        atomic_write_text(tmp_path / "a" / "t.txt", "x"),
        atomic_write_json(tmp_path / "b" / "j.json", {"b": 1, "a": 2}),
        atomic_savez(tmp_path / "c" / "z.npz", x=np.arange(3)),
    ]
    fig = plt.figure()
    paths.append(save_figure(fig, tmp_path / "d" / "f.png"))
    plt.close(fig)
    for path in paths:
        assert _mode(path) == 0o644, path
    assert (tmp_path / "b" / "j.json").read_text() == '{\n  "a": 2,\n  "b": 1\n}\n'
    with np.load(tmp_path / "c" / "z.npz") as z:
        assert z["x"].tolist() == [0, 1, 2]
    assert (tmp_path / "d" / "f.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    _no_temporaries(tmp_path)


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path) -> None:
    path = atomic_write_text(tmp_path / "metrics.json", "old")

    def fail(fh) -> None:
        fh.write(b"half of the new")
        raise RuntimeError("interrupted")

    with pytest.raises(RuntimeError, match="interrupted"):
        atomic_write(path, fail)
    assert path.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json"]


def test_a_failed_first_write_leaves_nothing(tmp_path) -> None:
    def fail(fh) -> None:
        fh.write(b"partial")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_write(tmp_path / "report.md", fail)
    assert list(tmp_path.iterdir()) == []


def test_demo_outputs_are_0644(tmp_path) -> None:
    pytest.importorskip("matplotlib")
    from safefilter.commands.demo import main

    out = tmp_path / "demo"
    assert main(["--out", str(out), "--starts", "2", "--analytic-only", "--no-progress"]) == 0
    for name in ("metrics.json", "trajectories.png"):
        assert _mode(out / name) == 0o644, name
    record = json.loads((out / "metrics.json").read_text())
    assert record["starts"] == 2 and len(record["analytic ICBF (qp)"]) == 2
    _no_temporaries(out)


def test_benchmark_outputs_are_0644(tmp_path) -> None:
    pytest.importorskip("matplotlib")
    import functools

    from safefilter.experiments import methods
    from safefilter.experiments.harness import run_method, write_report
    from safefilter.systems.registry import make_system

    system = make_system("vehicle")
    starts = system.sample_initial_states(2, np.random.default_rng([0, 0xBE7C]))
    builder = functools.partial(
        methods.build, system_name="vehicle", obstacles=None, seed=0, run_dir=None, dt=0.1
    )
    records = {
        "oracle": run_method(
            builder, "oracle", starts, tmp_path, horizon=1.0, workers=1, progress=False
        )
    }
    write_report(system, records, tmp_path, None, methods.PAPER_NAMES, ["note"], "cmd")
    written = [
        tmp_path / "report.md",
        tmp_path / "summary.csv",
        tmp_path / "summary.json",
        tmp_path / "trajectories.png",
        tmp_path / "oracle" / "config.json",
        *sorted((tmp_path / "oracle").glob("start_*.json")),
    ]
    for path in written:
        assert _mode(path) == 0o644, path
    _no_temporaries(tmp_path)


def test_checkpoints_are_written_atomically_with_mode_0644(tmp_path) -> None:
    torch = pytest.importorskip("torch")
    from learning.checkpoints import load_network, save_network
    from learning.networks import DynamicsNet

    torch.manual_seed(0)
    net = DynamicsNet(3, 2, hidden=(8,), angle_indices=(2,))
    pt = save_network(net, tmp_path / "models" / "dynamics")
    assert _mode(pt) == 0o644 and _mode(pt.with_suffix(".json")) == 0o644
    back = load_network(pt, kind="dynamics", state_dim=3, input_dim=2)
    x, u = torch.randn(4, 3), torch.randn(4, 2)
    assert torch.equal(net(x, u), back(x, u))
    _no_temporaries(tmp_path)


def test_no_hand_written_atomic_writes_outside_atomic_io() -> None:
    """A temporary file renamed over the target is written in one place only."""
    pattern = re.compile(r"\bos\.replace\(|\bmkstemp\(|\bNamedTemporaryFile\(")
    offenders = []
    for folder in ("solvers", "safefilter", "learning", "verification", "bench"):
        for path in (ROOT / folder).rglob("*.py"):
            rel = path.relative_to(ROOT).as_posix()
            if rel == "solvers/atomic_io.py":
                continue
            for number, line in enumerate(path.read_text().splitlines(), 1):
                if pattern.search(line):
                    offenders.append(f"{rel}:{number}: {line.strip()}")
    assert not offenders, offenders


def test_learning_data_uses_the_shared_writers() -> None:
    pytest.importorskip("torch")
    import learning.data
    import solvers.atomic_io

    assert learning.data.atomic_savez is solvers.atomic_io.atomic_savez
    assert learning.data.atomic_write_json is solvers.atomic_io.atomic_write_json
