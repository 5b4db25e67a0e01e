"""Every ```python block of README.md runs as written, and computes what the text says.

The blocks run top to bottom in one namespace (each may use what the earlier ones
defined), as a reader pasting them into one interpreter would. A block that imports torch
or gymnasium is skipped when that package is missing; the others still run.
"""

from __future__ import annotations

import ast
import importlib.util
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
OPTIONAL = ("torch", "gymnasium")
"""Packages a README block may need that the core install does not have."""


def python_blocks(text: str) -> list[str]:
    """The contents of every ```python fenced block, in order."""
    return re.findall(r"^```python\n(.*?)^```", text, flags=re.S | re.M)


def imported_modules(code: str) -> set[str]:
    """Top-level names of the modules a block imports."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(code)):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


BLOCKS = python_blocks(README.read_text(encoding="utf-8"))


def _block(marker: str) -> int:
    """The index of the only block that contains ``marker``."""
    found = [i for i, code in enumerate(BLOCKS) if marker in code]
    assert len(found) == 1, f"{marker!r} is in blocks {found} of README.md, expected one"
    return found[0]


def _missing(code: str) -> list[str]:
    """Optional packages a block (or a module it imports) needs that are not installed."""
    needs = set(imported_modules(code))
    if "verification" in needs:
        needs.add("torch")  # the verifier's array library
    if "safefilter" in needs and "safefilter.gym" in code:
        needs.add("gymnasium")
    return [name for name in OPTIONAL if name in needs and importlib.util.find_spec(name) is None]


class Readme:
    """Runs README blocks in order, once each, in one shared namespace."""

    def __init__(self) -> None:
        self.namespace: dict[str, Any] = {"__name__": "readme"}
        self.ran: set[int] = set()

    def run_through(self, index: int) -> dict[str, Any]:
        """Run every block up to ``index``; skip the test when block ``index`` needs a
        missing optional package (earlier such blocks are left out)."""
        for i in range(index + 1):
            if i in self.ran:
                continue
            missing = _missing(BLOCKS[i])
            if missing:
                if i == index:
                    pytest.skip(f"README block {i} needs {', '.join(missing)}")
                continue
            exec(compile(BLOCKS[i], f"README.md block {i}", "exec"), self.namespace)
            self.ran.add(i)
        return self.namespace


@pytest.fixture(scope="module")
def readme() -> Readme:
    return Readme()


def test_readme_has_the_documented_blocks() -> None:
    assert len(BLOCKS) == 6, f"README.md has {len(BLOCKS)} python blocks, this test knows 6"
    assert "sf.Vehicle()" in BLOCKS[0], "the first block must stay the built-in vehicle"


def test_filter_an_input(readme: Readme) -> None:
    ns = readme.run_through(0)
    u_next, result = ns["u_next"], ns["result"]
    assert u_next.shape == (2,) and np.all(np.isfinite(u_next))
    assert result.solution.optimal and result.solution.active == (0,)
    # the obstacle row changed the input: the correction v is nonzero
    assert float(np.linalg.norm(result.v)) > 1e-6


def test_your_own_system_is_safe_respects_the_box_and_reaches_the_goal(readme: Readme) -> None:
    ns = readme.run_through(_block("robot.filter(x, u_nominal)"))
    center, radius, box = ns["center"], ns["radius"], ns["box"]
    path, inputs, hs = np.array(ns["path"]), np.array(ns["inputs"]), np.array(ns["hs"])
    goal = ns["goal"]

    assert np.all(hs >= 0.0), f"the ICBF went negative: min h = {hs.min()}"
    clearance = np.linalg.norm(path - center, axis=1) - radius
    assert clearance.min() > 0.0, f"the robot entered the obstacle: {clearance.min()}"
    assert np.all(inputs >= box.lo - 1e-12) and np.all(inputs <= box.hi + 1e-12)
    start_distance = np.linalg.norm(path[0] - goal)
    end_distance = np.linalg.norm(path[-1] - goal)
    assert end_distance < 0.05 < start_distance

    # the filter is what kept it out: the same nominal unfiltered crosses the obstacle
    x, dt = path[0].copy(), ns["robot"].dt
    deepest = np.inf
    for _ in range(len(inputs)):
        x = x + dt * np.clip(2.0 * (goal - x), box.lo, box.hi)
        deepest = min(deepest, float(np.linalg.norm(x - center)) - radius)
    assert deepest < 0.0


def test_torch_barrier_gradients_and_qp_mode(readme: Readme) -> None:
    ns = readme.run_through(_block('differentiation="autograd"'))
    assert ns["errors"]["max"] < 1e-6, ns["errors"]
    res_qp, u_qp, box = ns["res_qp"], ns["u_qp"], ns["box"]
    assert res_qp.solution.optimal, res_qp.status
    assert np.all(u_qp >= box.lo - 1e-9) and np.all(u_qp <= box.hi + 1e-9)

    # the torch barrier and the numpy one give the same filter
    x, u = np.array([0.2, 0.1]), np.array([0.5, 0.4])
    a = ns["torch_barrier"].rows(x, u)
    b = ns["barrier"].rows(x, u)
    np.testing.assert_allclose(a.h, b.h, atol=1e-12)
    np.testing.assert_allclose(a.dh_du, b.dh_du, atol=1e-7)
    np.testing.assert_allclose(a.dh_dx, b.dh_dx, atol=1e-7)


def test_verify_your_own_barrier(readme: Readme) -> None:
    ns = readme.run_through(_block("verify_icbf("))
    report = ns["report"]
    assert report.points_checked == 10**4  # resolution 10 on (x, u) in R⁴
    assert 0 < report.points_in_S < report.points_checked
    assert report.violations["finite_values"] == 0
    assert report.violations["icbf_condition"] == 0  # p = 2(x − c) ≠ 0 on S
    assert report.rates["bounded_icbf_condition"] < 0.01


def test_certify_your_own_barrier(readme: Readme) -> None:
    """The disc barrier holds the bounded condition on all of S (2xu − 2u² − h ≤ 2|u| there):
    no counterexample, and only the cells at the margin-0 tangency points (±1, 0) undecided."""
    ns = readme.run_through(_block("certify_icbf("))
    cert = ns["cert"]
    assert len(cert.counterexamples) == 0 and cert.falsified_fraction == 0.0
    assert cert.certified_fraction > 0.99
    assert cert.verdict().startswith("certified on ")


def test_gymnasium_wrapper_stops_the_car_at_the_obstacle(readme: Readme) -> None:
    ns = readme.run_through(_block("SafeActionWrapper("))
    clearances, info, veh = ns["clearances"], ns["info"], ns["veh"]
    assert len(clearances) == 100 and ns["truncated"]  # no collision ended the episode
    assert 0.0 <= min(clearances) < 0.01, min(clearances)  # it braked at the obstacle
    assert not info["safefilter_clipped"]
    action = np.asarray(info["safefilter_action"], dtype=float)
    assert float(np.linalg.norm(action - veh.input_set.center)) <= veh.input_set.radius + 1e-9

    # unfiltered, the same agent drives into the obstacle
    gym = ns["gym"]
    env = gym.make("safefilter/Vehicle-v0")
    env.reset(options={"state": np.array([0.25, 0.95, -np.pi / 2])})
    for _ in range(100):
        *_, terminated, truncated, raw = env.step(np.array([0.5, 0.0]))
        if terminated or truncated:
            break
    env.close()
    assert raw["collision"]


def test_docs_home_page_block_runs() -> None:
    (code,) = python_blocks((ROOT / "docs" / "index.md").read_text(encoding="utf-8"))
    ns: dict[str, Any] = {"__name__": "docs_index"}
    exec(compile(code, "docs/index.md", "exec"), ns)
    u_safe, result = ns["u_safe"], ns["result"]
    assert result.solution.optimal and np.linalg.norm(u_safe) <= 0.5 + 1e-9
