"""The learned closed-form filter's whole step in one compiled call.

``fuse(filt)`` takes an ``ICBFFilter`` on the numpy adapters of
``learning.fast_inference`` — ``NumpyDynamics`` F_θ, ``NumpyBarrier`` h_θ, and a
``TrackingLaw`` (or ``SimpleTrackingLaw``) on ``NumpyPolicy`` π_θ, optionally inside a
``GoalSwitchingPolicy`` — in ``mode="closed_form"``, and returns a ``FusedFilter``
whose ``step(x, u)`` computes what ``filt.step(x, u)`` computes::

    p = (∂h/∂u)ᵀ,  q = −(∂h/∂x·F + ∂h/∂u·φ + γ(h)),  v* = max(q, 0)/‖p‖² · p,
    u⁺ = u + Δt(φ + v*)  (or π(x) + Δt v* in the paper's mode),

then the input-set, barrier and look-ahead guards, with the same tests in the same
order, in one call into C (``learning/_fused_step.c``, built at install). In float64
(the default) only the rounding differs (sums run in another order): on random networks
and states the next inputs agree to ~1e-12 (tests/test_fused_filter.py), so a guard's
bisection can, rarely, end one step of 2⁻¹² elsewhere. ``precision="float32"`` runs the
networks in float32 (weights, activations and sums; inputs and outputs stay float64): the
precision they were trained in, 1.6× faster again, but check it on your own model first
(``python bench/fused_precision.py RUN``: on the vehicle it moves the next input by
≤ 1.7e-6, on the quadrotors by up to 0.1, where the closed form divides by a small
‖∂h/∂u‖²).

[choice] Why: a learned step in numpy costs ~360 µs, of which the network passes are
half and Python the rest (``bench/step_floor.py``); one C call removes both overheads
(102 µs in float64, 64 µs in float32 on the vehicle's sampled states).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from safefilter.class_k import CubicClassK, LinearClassK
from safefilter.filter import (
    FilterResult,
    ICBFFilter,
    closed_form_solution,
    non_finite_solution,
)
from safefilter.guards import BarrierGuard, LookaheadGuard
from safefilter.integral_law import SimpleTrackingLaw, TrackingLaw
from safefilter.navigation.supervisor import GoalSwitchingPolicy
from safefilter.sets import Ball
from solvers.exceptions import ProblemError

from .fast_inference import NumpyBarrier, NumpyDynamics, NumpyPolicy

try:  # built by `pip install .` where a C compiler is available (setup.py, optional)
    from . import _fused_step  # type: ignore[attr-defined]
except ImportError:  # pragma: no cover - exercised only on machines without the build
    _fused_step = None

__all__ = ["FusedFilter", "FusedDynamics", "PRECISIONS", "fuse", "fused_available"]

PRECISIONS = ("float64", "float32")
"""The compiled networks' arithmetic: float64 (the numpy adapters' own, to rounding) or
float32 (the precision the networks were trained in; weights, activations and sums)."""

_ZERO_SLACK = np.zeros(1)
_ZERO_SLACK.flags.writeable = False  # one row, never slack: shared by every step's solution


def fused_available() -> bool:
    """True when the compiled step (``learning._fused_step``) is built."""
    return _fused_step is not None


def _net_spec(mlp: Any) -> tuple[int, list[np.ndarray], list[np.ndarray]]:
    weights = [np.ascontiguousarray(w, dtype=float) for w in mlp.weights]
    biases = [np.ascontiguousarray(b, dtype=float) for b in mlp.biases]
    return int(mlp._kind), weights, biases


def _feature_spec(features: Any, use_u: bool) -> tuple[int, int, int, list[int], list[int]]:
    return (
        int(features.n),
        int(features.m),
        int(use_u),
        [int(i) for i in features.plain],
        [int(i) for i in features.angles],
    )


def _saturation_spec(policy: NumpyPolicy) -> tuple[int, float, float, float, list[int], list[int]]:
    if policy.saturation is None:
        return 0, 0.0, 0.0, 0.0, [], []
    keep = [int(i) for i in policy._keep]
    rest = [int(i) for i in policy._rest]
    kind = 2 if policy.priority else 1
    return kind, float(policy.saturation), float(policy.knee), float(policy.fraction), keep, rest


def _policy_parts(law: Any) -> tuple[NumpyPolicy, GoalSwitchingPolicy | None]:
    policy = law.policy
    if isinstance(policy, GoalSwitchingPolicy):
        if not policy.shifts_input or not isinstance(policy.base, NumpyPolicy):
            raise ProblemError(
                "fuse: a GoalSwitchingPolicy must shift the position input of a NumpyPolicy "
                f"(got base {type(policy.base).__name__})"
            )
        return policy.base, policy
    if not isinstance(policy, NumpyPolicy):
        raise ProblemError(
            f"fuse: the law's policy must be a learning.fast_inference.NumpyPolicy, "
            f"got {type(policy).__name__}"
        )
    return policy, None


def _check_supported(filt: ICBFFilter) -> None:
    if not isinstance(filt, ICBFFilter):
        raise ProblemError(f"fuse takes an ICBFFilter, got {type(filt).__name__}")
    if filt.mode != "closed_form":
        raise ProblemError(
            f"fuse needs mode='closed_form' (the QP modes run a back-end), got {filt.mode!r}"
        )
    if type(filt.dynamics) is not NumpyDynamics:
        raise ProblemError(
            f"fuse: dynamics must be a NumpyDynamics, got {type(filt.dynamics).__name__}"
        )
    if type(filt.barrier) is not NumpyBarrier:
        raise ProblemError(
            f"fuse: barrier must be a NumpyBarrier (one-row h_θ), got {type(filt.barrier).__name__}"
        )
    if type(filt.law) not in (TrackingLaw, SimpleTrackingLaw):
        raise ProblemError(
            f"fuse: law must be a TrackingLaw or SimpleTrackingLaw, got {type(filt.law).__name__}"
        )
    if type(filt.gamma) not in (LinearClassK, CubicClassK):
        raise ProblemError(
            f"fuse: gamma must be a float, LinearClassK or CubicClassK, got {filt.gamma!r}"
        )
    if filt.input_set is not None and not isinstance(filt.input_set, Ball):
        raise ProblemError(
            f"fuse: input_set must be a safefilter.sets.Ball or None, got "
            f"{type(filt.input_set).__name__}"
        )


class FusedDynamics:
    """F_θ(x, u) (n,) through the compiled model (the filter's ``NumpyDynamics`` to
    float64 rounding, or in float32): the model the supervisor's rollouts integrate."""

    def __init__(self, model: Any, n: int, m: int) -> None:
        self._model, self.n, self.m = model, n, m

    def __call__(self, x: Any, u: Any) -> np.ndarray:
        x = np.ascontiguousarray(x, dtype=float)
        u = np.ascontiguousarray(u, dtype=float)
        if x.shape != (self.n,) or u.shape != (self.m,):
            raise ProblemError(
                f"x must have shape ({self.n},) and u ({self.m},), got {x.shape}, {u.shape}"
            )
        return np.frombuffer(self._model.dynamics(x, u), dtype=float).copy()


class FusedFilter:
    """A closed-form learned ``ICBFFilter`` whose ``step`` is one compiled call.

    Built by ``fuse``; ``reference`` is the filter it was built from (its settings
    are read once, at construction). ``dynamics`` is the compiled F_θ, ``law``,
    ``barrier`` and ``dt`` are the reference's. A ``GoalSwitchingPolicy`` inside the
    law is read at every step (its current position shift), so the deadlock
    supervisor can steer it.
    """

    def __init__(self, filt: ICBFFilter, precision: str = "float64") -> None:
        if _fused_step is None:
            raise ProblemError(
                "the compiled filter step (learning._fused_step) is not built: reinstall "
                "safefilter with a C compiler available (`pip install -e .`)"
            )
        _check_supported(filt)
        if precision not in PRECISIONS:
            raise ProblemError(f"precision must be one of {PRECISIONS}, got {precision!r}")
        policy, switching = _policy_parts(filt.law)
        dyn, bar = filt.dynamics, filt.barrier
        n, m = int(dyn.features.n), int(dyn.features.m)
        if bar.features.n != n or bar.features.m != m or policy.features.n != n:
            raise ProblemError("fuse: F_θ, h_θ and π_θ must share the state and input sizes")
        index = None if switching is None else switching.position_index
        shift_index = [] if index is None else [int(i) for i in np.asarray(index).reshape(-1)]
        gamma = filt.gamma
        center = np.zeros(m) if filt.input_set is None else np.asarray(filt.input_set.center)
        radius = 0.0 if filt.input_set is None else float(filt.input_set.radius)
        backup = np.zeros(m) if filt.backup_input is None else np.asarray(filt.backup_input)
        config = (
            filt.dt,
            float(gamma.gamma0),
            0 if isinstance(gamma, LinearClassK) else 1,
            float(filt.law.gain),
            0 if isinstance(filt.law, TrackingLaw) else 1,
            int(filt.input_update == "paper"),
            int(filt.input_set is not None),
            np.ascontiguousarray(center, dtype=float).reshape(-1),
            radius,
            int(filt.barrier_guard),
            int(filt.lookahead_guard),
            np.ascontiguousarray(backup, dtype=float).reshape(-1),
            float(filt.lookahead_margin),
            int(getattr(filt.guard("barrier"), "bisections", BarrierGuard.bisections)),
            int(getattr(filt.guard("lookahead"), "bisections", LookaheadGuard.bisections)),
            shift_index,
            int(filt.warm_start),
        )
        try:
            self._model = _fused_step.Model(
                _net_spec(dyn.mlp),
                _feature_spec(dyn.features, True),
                _net_spec(bar.mlp),
                _feature_spec(bar.features, True),
                _net_spec(policy.mlp),
                _feature_spec(policy.features, False),
                _saturation_spec(policy),
                config,
                float32=precision == "float32",
            )
        except ValueError as err:
            raise ProblemError(f"fuse: {err}") from err
        self.reference = filt
        self.precision = precision
        self.n, self.m = n, m
        self._switching = switching
        self.dynamics = FusedDynamics(self._model, n, m)
        self._no_bounds = np.zeros(m, dtype=bool)
        self._no_bounds.flags.writeable = False  # shared by every step's solution

    @property
    def law(self) -> Any:
        return self.reference.law

    @property
    def barrier(self) -> Any:
        return self.reference.barrier

    @property
    def dt(self) -> float:
        return self.reference.dt

    def reset(self) -> None:
        """Forget the guards' warm-start fractions (``ICBFFilter.reset``); also resets the
        reference filter."""
        self._model.reset()
        self.reference.reset()

    def passes(self) -> dict[str, int]:
        """Network passes since construction: F_θ values, h_θ values, h_θ gradients,
        π_θ Jacobians."""
        f, h, g, j = self._model.passes()
        return {"F values": f, "h values": h, "h gradients": g, "pi jacobians": j}

    def step(self, x: Any, u: Any) -> tuple[np.ndarray, FilterResult]:
        """The safe next input for state x (n,) and current input u (m,) (see
        ``ICBFFilter.step``); ``compute_time`` covers the whole call."""
        start = time.perf_counter()
        x = np.ascontiguousarray(x, dtype=float)
        u = np.ascontiguousarray(u, dtype=float)
        if x.shape != (self.n,) or u.shape != (self.m,):
            raise ProblemError(
                f"x must have shape ({self.n},) and u ({self.m},), got {x.shape}, {u.shape}"
            )
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(u))):
            return self.reference.step(x, u)  # the numpy filter's non-finite-input fallback
        shift = None if self._switching is None else self._switching.shift
        if shift is not None:
            shift = np.ascontiguousarray(shift, dtype=float)
        packed, status, guarded = self._model.step(x, u, shift)
        a = np.frombuffer(packed, dtype=float).copy()
        m = self.m
        u_next, v, p, phi = a[:m], a[m : 2 * m], a[2 * m : 3 * m], a[3 * m : 4 * m]
        h, q = a[4 * m : 4 * m + 1], a[4 * m + 1 :]
        if status == 2:
            sol = non_finite_solution(v, _ZERO_SLACK, self._no_bounds)
        else:  # the closed form ran inside the call: its time is part of compute_time
            sol = closed_form_solution(v, q[0], status == 1, 0.0, _ZERO_SLACK, self._no_bounds)
        result = FilterResult(
            u_next,
            v,
            h,
            p.reshape(1, m),
            q,
            phi,
            sol,
            time.perf_counter() - start,
            bool(guarded),
        )
        return u_next, result

    __call__ = step


def fuse(filt: ICBFFilter, precision: str = "float64") -> FusedFilter:
    """``filt`` with its step compiled (see the module doc); raises ProblemError naming
    the setting it does not support (QP mode, torch adapters, structured barrier, a
    non-ball input set) or when the extension is not built."""
    return FusedFilter(filt, precision)
