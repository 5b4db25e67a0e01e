"""The command line: version, one parser per subcommand, shared options, and the check
that ``import safefilter`` names a folder shadowing one of its packages."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

import safefilter
from safefilter import cli
from safefilter.cli import COMMANDS, default_workers

OWN_OPTIONS: dict[str, set[str]] = {
    "demo": {
        "--out",
        "--starts",
        "--seed",
        "--solver",
        "--analytic-only",
        "--workers",
        "--no-progress",
    },
    "datagen": {
        "--preset",
        "--out",
        "--seed",
        "--executor",
        "--address",
        "--workers",
        "--no-progress",
    },
    "train": {"--preset", "--out", "--threads", "--device", "--force", "--no-progress"},
    "simulate": {"--preset", "--out", "--threads", "--no-progress"},
    "solvers": {
        "--set",
        "--solvers",
        "--repeats",
        "--out",
        "--instances",
        "--seed",
        "--hard-per-class",
        "--vehicle-starts",
        "--double-integrator-starts",
        "--quadrotor-starts",
        "--no-resume",
        "--executor",
        "--address",
        "--workers",
        "--no-progress",
    },
    "benchmark": {
        "--preset",
        "--run",
        "--methods",
        "--starts",
        "--obstacles",
        "--seed",
        "--horizon",
        "--executor",
        "--address",
        "--workers",
        "--out",
        "--no-progress",
    },
}
"""Every option each subcommand's --help must list, and nothing else (verify's own
options belong to its module; it is checked for --no-progress only)."""

LONG_COMMANDS = ("datagen", "train", "simulate", "benchmark", "verify", "solvers", "demo")
REQUIRED_ARGS = {
    "datagen": ["vehicle"],
    "train": ["vehicle"],
    "simulate": ["vehicle"],
    "benchmark": ["vehicle"],
    "verify": ["runs/vehicle-small"],
}
WORKER_COMMANDS = ("datagen", "benchmark", "demo")


def _parser(name: str):
    """The argparse parser of subcommand ``name``."""
    if name in ("datagen", "train", "simulate"):
        pytest.importorskip("torch")
        from learning.commands import build_parser

        return build_parser(name)
    module = {
        "demo": "safefilter.commands.demo",
        "solvers": "safefilter.commands.solver_study",
        "benchmark": "safefilter.commands.benchmark",
        "verify": "safefilter.commands.verify",
    }[name]
    return __import__(module, fromlist=["build_parser"]).build_parser()


def _help(name: str, capsys: pytest.CaptureFixture[str]) -> str:
    if name in ("datagen", "train", "simulate", "verify"):
        pytest.importorskip("torch")
    with pytest.raises(SystemExit) as exit_info:
        cli.main([name, "--help"])
    assert exit_info.value.code == 0
    return capsys.readouterr().out


def test_version_prints_the_package_version(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["--version"]) == 0
    assert capsys.readouterr().out == f"safefilter {safefilter.__version__}\n"


def test_version_from_the_console_script() -> None:
    script = Path(sys.executable).with_name("safefilter")
    if not script.exists():
        pytest.skip("the safefilter console script is not installed beside this Python")
    out = subprocess.run([str(script), "--version"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == f"safefilter {safefilter.__version__}"


def test_top_level_help_lists_every_command_and_version(capsys) -> None:
    assert cli.main(["--help"]) == 0
    text = capsys.readouterr().out
    assert "--version" in text
    assert all(name in text for name in COMMANDS)


@pytest.mark.parametrize("name", sorted(OWN_OPTIONS))
def test_help_lists_only_the_commands_own_options(name: str, capsys) -> None:
    text = _help(name, capsys)
    listed = set(re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", text))
    assert listed == OWN_OPTIONS[name] | {"--help"}


def test_verify_help_exits_0(capsys) -> None:
    assert "--no-progress" in _help("verify", capsys)


def test_learning_steps_do_not_share_options(capsys) -> None:
    datagen, train = _help("datagen", capsys), _help("train", capsys)
    assert "--force" not in datagen and "--device" not in datagen
    assert "--workers" not in train and "--seed" not in train


def test_demo_help_names_the_real_default_solver(capsys) -> None:
    from solvers import DEFAULT_SOLVER

    text = _help("demo", capsys)
    assert "osqp_direct" not in text
    assert DEFAULT_SOLVER in text and "default_solver()" in text


def test_help_shows_the_defaults(capsys) -> None:
    text = " ".join(_help("solvers", capsys).split())
    assert "(default: 3)" in text and "(default: out/study)" in text


@pytest.mark.parametrize("name", LONG_COMMANDS)
def test_no_progress_is_accepted_by_every_long_command(name: str) -> None:
    parser = _parser(name)
    args = REQUIRED_ARGS.get(name, [])
    assert parser.parse_args(args).no_progress is False
    assert parser.parse_args([*args, "--no-progress"]).no_progress is True


def _cores() -> int:
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def test_default_workers_is_the_core_count() -> None:
    assert default_workers() == _cores()


@pytest.mark.parametrize("name", WORKER_COMMANDS)
def test_workers_default_is_the_core_count_and_uncapped(name: str) -> None:
    parser = _parser(name)
    args = REQUIRED_ARGS.get(name, [])
    assert parser.parse_args(args).workers == _cores()
    assert parser.parse_args([*args, "--workers", "64"]).workers == 64
    with pytest.raises(SystemExit):
        parser.parse_args([*args, "--workers", "0"])


def test_unknown_step_and_command() -> None:
    assert cli.main(["no-such-command"]) == 2
    pytest.importorskip("torch")
    from learning.commands import main

    assert main(["bogus"]) == 2


# ------------------------------------------------------------------ shadowed packages
def _import_safefilter_in(folder: Path) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    code = "import sys, safefilter; print('torch' in sys.modules, 'casadi' in sys.modules)"
    return subprocess.run(
        [sys.executable, "-c", code], cwd=folder, env=env, capture_output=True, text=True
    )


def test_import_from_a_clean_folder_loads_neither_torch_nor_casadi(tmp_path) -> None:
    out = _import_safefilter_in(tmp_path)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "False"]


@pytest.mark.parametrize("name", ["solvers", "learning", "verification"])
@pytest.mark.parametrize("regular", [False, True], ids=["empty-folder", "package"])
def test_a_folder_shadowing_a_package_is_named(tmp_path, name: str, regular: bool) -> None:
    (tmp_path / name).mkdir()
    if regular:
        (tmp_path / name / "__init__.py").write_text("")
    out = _import_safefilter_in(tmp_path)
    assert out.returncode != 0
    last = out.stderr.strip().splitlines()[-1]
    assert last.startswith("safefilter._packaging.ShadowedPackageError")
    assert str(tmp_path.resolve() / name) in last and "Rename or move" in last


def test_shadowed_package_error_is_an_import_error() -> None:
    from safefilter._packaging import ShadowedPackageError, check_packages

    assert issubclass(ShadowedPackageError, ImportError)
    check_packages()  # our own packages pass
