"""Fuzzing the filter's promises: never NaN, never silent, never anything but ProblemError.

Every built-in system (``safefilter.systems.make_system`` names, and the adaptive
cruise control), under ``step`` and ``filter``, in the QP mode (default back-end and
osqp_direct) and the closed form, with and without guards, and one torch barrier:
the harness is ``bench/filter_fuzz.py`` (which also runs it at scale).
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from solvers import ProblemError

HARNESS = Path(__file__).resolve().parents[1] / "bench" / "filter_fuzz.py"


def _load_harness():
    spec = importlib.util.spec_from_file_location("filter_fuzz", HARNESS)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


fuzz = _load_harness()
CASES = fuzz.build_cases(seed=0)
special = st.sampled_from(fuzz.SPECIAL_VALUES)
entry = st.one_of(special, st.floats(allow_nan=True, allow_infinity=True, width=64))


def test_every_system_and_call_is_fuzzed() -> None:
    names = {case.name.split("/")[0] for case in CASES}
    assert {"vehicle", "quadrotor", "quadrotor_pendulum", "double_integrator", "acc"} <= names
    calls = {case.name.rsplit("/", 1)[1] for case in CASES}
    assert calls == {"step", "filter"}
    if "torch-vehicle" not in names:
        pytest.skip("torch is not installed: the learned barrier case is absent")


@pytest.mark.slow
def test_seeded_fuzz_breaks_no_promise() -> None:
    report = fuzz.run(steps=2500, seed=1)
    assert report["broken"] == 0, report["examples"]
    counts = report["counts"]
    # the run reached the fallbacks and the shape checks, not only clean steps
    assert counts.get("fallback", 0) > 100 and counts.get("problem_error", 0) > 10
    assert sum(counts.values()) == 2500


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), index=st.integers(0, len(CASES) - 1))
def test_any_values_in_any_argument_break_no_promise(data, index) -> None:
    case = CASES[index]
    x, u = case.sample(np.random.default_rng(index))
    mask_x = data.draw(st.lists(st.booleans(), min_size=case.n, max_size=case.n))
    mask_u = data.draw(st.lists(st.booleans(), min_size=case.m, max_size=case.m))
    for i, hit in enumerate(mask_x):
        if hit:
            x[i] = data.draw(entry)
    for j, hit in enumerate(mask_u):
        if hit:
            u[j] = data.draw(entry)
    outcome, detail = fuzz.classify(case, x, u)
    assert outcome not in fuzz.BROKEN, f"{case.name} x={x.tolist()} u={u.tolist()}: {detail}"
    if outcome == "problem_error":  # only a shape is refused without strict
        assert "shape" in detail or "first call" in detail, detail


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf, 1e300])
def test_strict_filters_name_the_bad_argument(value) -> None:
    import safefilter as sf

    veh = sf.Vehicle()
    x, u = np.array([0.5, 0.5, 0.1]), np.array([0.1, 0.0])
    for where in ("x", "u", "u_nominal"):
        law = None if where == "u_nominal" else veh.tracking_law()
        filt = sf.ICBFFilter(veh.dynamics, veh.analytic_barrier(), law, dt=0.1, strict=True)
        bad_x, bad_u = x.copy(), u.copy()
        (bad_x if where == "x" else bad_u)[0] = value
        call = filt.filter if where == "u_nominal" else filt.step
        with pytest.raises(ProblemError, match=f"^{where} (is not finite|has a norm)"):
            call(bad_x, bad_u)
