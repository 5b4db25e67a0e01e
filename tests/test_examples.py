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
