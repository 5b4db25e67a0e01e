"""safefilter.batch.step_batch against N single steps: a built-in system's analytic
filter (the loop path) and a learned filter compiled from its CasADi step (the C path)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

import safefilter as sf
from safefilter.batch import BatchResult, step_batch


def _vehicle_filter(**options: Any) -> sf.ICBFFilter:
    """The vehicle's analytic ICBF under a go-to-goal law, all three guards."""
    veh = sf.Vehicle()
    U = veh.input_set
    return sf.ICBFFilter(
        veh.dynamics,
        veh.analytic_barrier(alpha=5.0),
        sf.TrackingLaw(sf.VehicleGoToGoal(), veh.dynamics, 10.0),
        dt=0.1,
        gamma=5.0,
        mode="closed_form",
        guards=[sf.InputSetGuard(U), sf.BarrierGuard(), sf.LookaheadGuard(margin=0.01)],
        **options,
    )


def _vehicle_rows(count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    veh = sf.Vehicle()
    rng = np.random.default_rng(seed)
    x = veh.sample_initial_states(count, rng)
    return x, rng.uniform(-0.45, 0.45, (count, 2))


def _single_steps(filt: Any, X: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, list, list]:
    """The naive reference: each row stepped by a freshly reset filter."""
    out, status, guarded = [], [], []
    for x, u in zip(X, U):
        filt.reset()
        u_next, result = filt.step(x, u)
        out.append(u_next)
        status.append(str(result.status.value))
        guarded.append(result.guarded)
    filt.reset()
    return np.array(out), status, guarded


def test_step_batch_equals_single_steps_on_a_built_in_system() -> None:
    filt = _vehicle_filter()
    X, U = _vehicle_rows(300, 0)
    expected, status, guarded = _single_steps(filt, X, U)
    filt.reset()
    got = step_batch(filt, X, U)
    assert isinstance(got, BatchResult)
    np.testing.assert_array_equal(got.u_next, expected)
    assert got.status.tolist() == status
    assert got.guarded.tolist() == guarded
    assert 0 < sum(guarded) < len(guarded)  # some rows guarded, some not


def test_step_batch_starts_every_row_from_the_current_warm_start_and_keeps_it() -> None:
    """Rows in any order give the same answers; the filter's fractions are untouched."""
    filt = _vehicle_filter()
    X, U = _vehicle_rows(200, 1)
    for x, u in zip(X[:50], U[:50]):  # leave the filter with some fractions
        filt.step(x, u)
    before = dict(filt._hints)
    first = step_batch(filt, X, U)
    assert filt._hints == before
    order = np.random.default_rng(2).permutation(len(X))
    again = step_batch(filt, X[order], U[order])
    np.testing.assert_array_equal(again.u_next, first.u_next[order])
    for i in range(0, len(X), 20):  # each row as one step from the same fractions
        filt._hints = dict(before)
        u_next, _ = filt.step(X[i], U[i])
        np.testing.assert_array_equal(first.u_next[i], u_next)


def test_step_batch_takes_torch_tensors_and_keeps_their_dtype() -> None:
    torch = pytest.importorskip("torch")
    filt = _vehicle_filter()
    X, U = _vehicle_rows(40, 3)
    ref = step_batch(filt, X, U)
    got = step_batch(filt, torch.tensor(X, dtype=torch.float32), torch.tensor(U))
    assert isinstance(got.u_next, torch.Tensor) and got.u_next.dtype == torch.float64
    X32, U32 = X.astype(np.float32), U.astype(np.float32)
    got32 = step_batch(filt, torch.from_numpy(X32), torch.from_numpy(U32))
    assert got32.u_next.dtype == torch.float32
    ref32 = step_batch(filt, X32, U32)
    assert ref32.u_next.dtype == np.float32
    np.testing.assert_allclose(got32.u_next.numpy(), ref32.u_next)
    np.testing.assert_allclose(got.u_next.numpy(), step_batch(filt, X32, U).u_next)
    assert ref.u_next.shape == (40, 2)


def test_step_batch_names_bad_shapes() -> None:
    from solvers.exceptions import ProblemError

    filt = _vehicle_filter()
    with pytest.raises(ProblemError, match="X must have shape"):
        step_batch(filt, np.zeros(3), np.zeros((1, 2)))
    with pytest.raises(ProblemError, match="same number of rows"):
        step_batch(filt, np.zeros((2, 3)), np.zeros((3, 2)))


def test_compiled_step_batch_equals_single_numpy_steps(tmp_path: Any) -> None:
    """The learned filter: step_batch on its compiled CasADi step (chunks of
    ``BATCH_CHUNK`` on every core, the last one padded) against the numpy filter's
    single steps from a reset filter, 1,300 rows, and again from a warm start."""
    pytest.importorskip("torch")
    pytest.importorskip("casadi")
    from learning.export import c_compiler, compile_filter

    if c_compiler() is None:
        pytest.skip("no C compiler (cc/gcc)")
    from test_export import _filter, _modules, _samples

    ref = _filter(_modules(h_shift=0.05, steep=1.0), margin=0.05)
    fast = compile_filter(ref, tmp_path)
    X, U = _samples(1300, 4, u_range=0.3)
    expected, status, guarded = _single_steps(ref, X, U)
    got = step_batch(fast, X, U)
    np.testing.assert_allclose(got.u_next, expected, rtol=0, atol=1e-12)
    assert got.status.tolist() == status
    assert got.guarded.tolist() == guarded
    assert 100 < sum(guarded) < len(guarded)
    for x, u in zip(X[:200], U[:200]):  # the same filter, now with warm-start fractions
        fast.step(x, u)
        ref.step(x, u)
    hints = fast.hints
    warm = step_batch(fast, X, U)
    np.testing.assert_array_equal(fast.hints, hints)
    saved = dict(ref._hints)
    for i in range(0, len(X), 50):
        ref._hints = dict(saved)
        np.testing.assert_allclose(warm.u_next[i], ref.step(X[i], U[i])[0], atol=1e-12)
    bad = X.copy()
    bad[5, 1] = np.nan
    fallback = step_batch(fast, bad, U)
    ref.reset()
    np.testing.assert_array_equal(fallback.u_next[5], ref.step(bad[5], U[5])[0])
    assert fallback.status[5] == "solver-failed"
