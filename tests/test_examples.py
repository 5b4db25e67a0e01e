"""Examples run as scripts and print what they found."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_filter_one_input_example_runs_and_filters() -> None:
    out = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "filter_one_input.py")],
        check=True,
        capture_output=True,
        text=True,
        cwd=ROOT,
    ).stdout
    assert "status: solved" in out and "active rows (0,)" in out


def test_readme_example_runs() -> None:
    text = (ROOT / "README.md").read_text()
    code = text.split("```python\n", 1)[1].split("```", 1)[0]
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)
    u_next, result = scope["u_next"], scope["result"]
    assert u_next.shape == (2,) and result.solution.optimal
    assert result.solution.active == (0,)  # the obstacle row is what changed the input
