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


def test_a_filter_on_the_default_back_end_imports_that_solver_alone() -> None:
    # one ICBFFilter step with the default QP back-end: DAQP is imported, none of the other
    # eleven adapters nor their packages; available_solvers() then imports every one
    code = (
        "import sys, numpy as np, safefilter as sf, solvers; "
        "veh = sf.Vehicle(); "
        "f = sf.ICBFFilter(veh.dynamics, veh.analytic_barrier(), veh.tracking_law(), dt=0.1, "
        "gamma=5.0, mode='qp'); "
        "f.step(np.array([0.42, 0.55, np.pi]), np.array([0.2, 0.0])); "
        "loaded = sorted(m for m in sys.modules if m.startswith('solvers.backends.')); "
        "assert loaded == ['solvers.backends.daqp_direct_'], loaded; "
        "assert not {'cvxpy', 'clarabel', 'scs', 'highspy', 'piqp'} & set(sys.modules); "
        "assert len(solvers.available_solvers()) > 1, solvers.available_solvers()"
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


COMPOSERS = ("safefilter/cli.py", "safefilter/commands/", "safefilter/experiments/")
"""The CLI and the paper's experiments compose across packages; nothing else does."""


def _module_imports(path: Path) -> set[str]:
    """Every module ``path`` imports, relative imports resolved to absolute names."""
    tree = ast.parse(path.read_text())
    package = path.relative_to(ROOT).with_suffix("").parts[:-1]
    if path.name == "__init__.py":
        package = path.relative_to(ROOT).parts[:-1]
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = list(package[: len(package) - node.level + 1])
                module = ".".join([*base, *([node.module] if node.module else [])])
            else:
                module = node.module or ""
            names.add(module)
            names.update(f"{module}.{a.name}" for a in node.names)
    return names


def test_imports_flow_one_way() -> None:
    """solvers ← safefilter ← learning, safefilter ← verification; cli/commands cross."""
    offenders = []
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            rel = path.relative_to(ROOT).as_posix()
            if rel.startswith(COMPOSERS):
                continue
            bad = (_imports(path) & set(PACKAGES)) - ALLOWED[pkg] - {pkg}
            if bad:
                offenders.append(f"{rel} imports {sorted(bad)}")
    assert not offenders, offenders


LAYERS = (
    "safefilter.navigation",
    "safefilter.experiments",
    "safefilter.commands",
    "safefilter.cli",
)


def test_filter_core_imports_neither_navigation_nor_experiments_nor_the_cli() -> None:
    """The core (every safefilter module outside navigation/, experiments/, commands/,
    cli.py) imports none of those; navigation, learning and verification import neither
    the experiments nor the CLI."""
    offenders = []
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            rel = path.relative_to(ROOT).as_posix()
            module = rel.removesuffix(".py").removesuffix("/__init__").replace("/", ".")
            if module == "learning.commands":
                continue  # the CLI's datagen / train / simulate
            own = next((layer for layer in LAYERS if module.startswith(layer)), None)
            if module.startswith("safefilter") and own is None:
                forbidden = LAYERS  # the filter core
            elif own == "safefilter.navigation" or not module.startswith("safefilter"):
                forbidden = LAYERS[1:]
            else:
                continue  # experiments and the CLI compose
            bad = {
                name
                for name in _module_imports(path)
                if any(name == f or name.startswith(f + ".") for f in forbidden)
            }
            if bad:
                offenders.append(f"{rel} imports {sorted(bad)}")
    assert not offenders, offenders


def test_bench_scripts_import_no_cli_module() -> None:
    offenders = []
    for path in (ROOT / "bench").glob("*.py"):
        for name in _module_imports(path):
            if name.startswith(("safefilter.cli", "safefilter.commands", "learning.commands")):
                offenders.append(f"{path.name} imports {name}")
    assert not offenders, offenders


def test_cli_help_and_unknown_command() -> None:
    from safefilter.cli import main

    assert main(["--help"]) == 0
    assert main(["no-such-command"]) == 2


def test_compiled_step_builds_where_a_c_compiler_is(tmp_path: Path) -> None:
    """``learning.export.compile_filter`` generates and compiles the learned step at run
    time, into an empty cache folder; where a compiler is on PATH a failed build must
    not pass unnoticed as skipped compiled-step tests, and the benchmark's closed-form
    rows run it."""
    pytest.importorskip("torch")
    pytest.importorskip("casadi")
    from learning.export import c_compiler, compile_filter

    if c_compiler() is None:
        pytest.skip("no C compiler on PATH: the numpy step is the only one")
    import numpy as np
    import torch

    from learning.fast_inference import NumpyBarrier, NumpyDynamics, NumpyPolicy
    from learning.networks import BarrierNet, DynamicsNet, PolicyNet
    from safefilter.experiments.methods import learned_step
    from safefilter.filter import ICBFFilter
    from safefilter.integral_law import TrackingLaw

    torch.manual_seed(0)
    F = NumpyDynamics(DynamicsNet(3, 2, hidden=(8,)))
    pi = NumpyPolicy(PolicyNet(3, 2, hidden=(8,)))
    h = NumpyBarrier(BarrierNet(3, 2, hidden=(8,)))
    ref = ICBFFilter(F, h, TrackingLaw(pi, F, 10.0), dt=0.1, mode="closed_form")
    fast = compile_filter(ref, tmp_path / "cache")
    assert fast.library.parent == tmp_path / "cache" and fast.library.exists()
    x, u = np.array([0.1, 0.2, 0.3]), np.array([0.05, -0.05])
    np.testing.assert_allclose(fast.step(x, u)[0], ref.step(x, u)[0], atol=1e-12)
    assert learned_step("learned-cf") == "compiled"
