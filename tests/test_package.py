"""Packaging invariants: public names, cheap imports, one-way imports, the CLI."""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ["solvers", "safefilter", "learning", "verification"]


@pytest.mark.parametrize("name", ["solvers", "safefilter"])
def test_every_public_name_imports(name: str) -> None:
    mod = importlib.import_module(name)
    assert mod.__all__, name
    for public in mod.__all__:
        assert getattr(mod, public) is not None, f"{name}.{public}"


def test_issue_public_names_work_as_written() -> None:
    from safefilter import ICBFFilter  # noqa: F401
    from solvers import ICBFProblem, ICBFSolution, available_solvers, closed_form, solve

    v = closed_form(__import__("numpy").array([1.0, 0.0]), 0.5)
    prob = ICBFProblem(
        [[1.0, 0.0]],
        [0.5],
        soft=None,
        v_lb=None,
        v_ub=None,
        u=None,
        phi=None,
        dt=None,
        u_lb=None,
        u_ub=None,
        slack_weight=1e4,
    )
    sol = solve(prob, solver="osqp_direct" if "osqp_direct" in available_solvers() else None)
    assert isinstance(sol, ICBFSolution)
    for attr in ("v", "slack", "status", "active", "solver", "solve_time"):
        assert hasattr(sol, attr)
    assert abs(sol.v[0] - v[0]) < 1e-6


def test_importing_core_packages_loads_neither_torch_nor_casadi() -> None:
    code = (
        "import safefilter, solvers, sys; "
        "assert 'torch' not in sys.modules and 'casadi' not in sys.modules, "
        "[m for m in ('torch', 'casadi') if m in sys.modules]"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


ALLOWED = {
    "solvers": set(),
    "safefilter": {"solvers"},
    "learning": {"solvers", "safefilter"},
    "verification": {"solvers", "safefilter"},
}


def test_imports_flow_one_way() -> None:
    """solvers ← safefilter ← learning, safefilter ← verification; cli/commands cross."""
    offenders = []
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            rel = path.relative_to(ROOT).as_posix()
            if rel == "safefilter/cli.py" or rel.startswith("safefilter/commands/"):
                continue
            bad = (_imports(path) & set(PACKAGES)) - ALLOWED[pkg] - {pkg}
            if bad:
                offenders.append(f"{rel} imports {sorted(bad)}")
    assert not offenders, offenders


def test_cli_help_and_unknown_command() -> None:
    from safefilter.cli import main

    assert main(["--help"]) == 0
    assert main(["no-such-command"]) == 2


def test_compiled_step_is_built_where_a_c_compiler_is() -> None:
    """setup.py's extension is optional (the install succeeds without a compiler); where
    one is on PATH a failed build must not pass unnoticed as skipped fused tests."""
    import shutil

    if not any(shutil.which(cc) for cc in ("cc", "gcc", "clang")):
        pytest.skip("no C compiler on PATH: the numpy step is the only one")
    pytest.importorskip("torch")
    from learning.fused_filter import fused_available

    assert fused_available(), "learning._fused_step did not build: see pip's build log"
