"""The learned closed-form filter step as one CasADi function (docs/design.md §1, §2.2).

``step_function(filt)`` reads an ``ICBFFilter`` on the numpy adapters of
``learning.fast_inference`` (``filter_from_run``'s, or ``filter_from_modules``' on our
networks) and returns a ``StepFunction``: a ``casadi.Function`` that computes what
``filt.step(x, u)`` computes, in float64::

    p = (∂h/∂u)ᵀ,  q = −(∂h/∂x·F + ∂h/∂u·φ + γ(h)),  v* = max(q, 0)/‖p‖² · p,
    u⁺ = u + Δt(φ + v*)   (or π(x) + Δt v* with input_update="paper"),

then the input-set guard (a ball U), the barrier guard (b_B bisections) and the
look-ahead guard (b_L bisections), with the same tests in the same order as
``safefilter.guards``. φ is ``TrackingLaw``'s ``(∂π/∂x)·F − K(u − π)`` (∂π/∂x·F by one
forward-mode pass) or ``SimpleTrackingLaw``'s ``−K(u − π)``; γ is linear or cubic.

Signature (all float64 column vectors)::

    inputs   x (n,), u (m,), hints (2,) [, shift (k,)]
    outputs  u_next (m,), v (m,), h (1,), p (m,), q (1,), phi (m,),
             status (1,), guarded (1,), hints_next (2,)

``hints`` are the barrier and look-ahead guards' warm-start fractions (``warm_start``,
docs/design.md §2.2): −1 where there is none (a fresh or reset filter); feed
``hints_next`` back in at the next step. ``shift`` is the position shift of a
``GoalSwitchingPolicy`` (present only when the law's policy is one). ``status``:
0 solved, 1 infeasible (‖p‖² ≤ 1e-12 with q > 0, or v* beyond the float range),
2 a model value is NaN/inf (v = 0), 3 x is not finite (the input is held), 4 u is not
finite (the input restarts from the backup input) — the fallbacks of docs/design.md
§2.1. ``guarded`` is 1 when a guard changed the step.

[choice] The guards' bisections are unrolled (b network evaluations in sequence) and
sit behind short-circuit branches, so a step that passes its checks evaluates only
what the numpy step evaluates; the warm start's two tests run whenever a guard
bisects.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

import safefilter.filter as filter_module
from safefilter.class_k import CubicClassK, LinearClassK
from safefilter.filter import ICBFFilter
from safefilter.guards import BarrierGuard, LookaheadGuard
from safefilter.integral_law import SimpleTrackingLaw, TrackingLaw
from safefilter.navigation.supervisor import GoalSwitchingPolicy
from safefilter.sets import Ball
from solvers.closed_form import P_NORM_EPS
from solvers.exceptions import ProblemError

from ..fast_inference import NumpyBarrier, NumpyDynamics, NumpyPolicy
from .networks import features, fold_constant_transposes, mlp, policy_output

__all__ = ["STATUS", "StepFunction", "check_exportable", "step_function"]

STATUS = {0: "solved", 1: "infeasible", 2: "model non-finite", 3: "x non-finite", 4: "u non-finite"}
"""The step's status codes."""

DOMAIN_LIMIT = float(getattr(filter_module, "DOMAIN_LIMIT", math.inf))
"""|entries| beyond which the numpy filter treats a value as out of its models' domain."""

NO_HINT = -1.0
"""A guard's warm-start fraction where it has none."""


@dataclass(frozen=True, eq=False)
class StepFunction:
    """The CasADi step and what it was built from.

    Attributes
    ----------
    function : casadi.Function
        The step (signature in the module doc).
    dynamics, barrier : casadi.Function
        F_θ(x, u) (n,) and h_θ(x, u) (1,) alone (the C file exports them too).
    n, m : int
        State and input sizes.
    shift_size : int
        k of the ``shift`` input (0: there is none).
    warm_start : bool
        The filter's ``warm_start``: when False, pass ``hints = (−1, −1)`` every step.
    backup : (m,) array
        u_b of the fallbacks and the look-ahead guard.
    """

    function: ca.Function
    dynamics: ca.Function
    barrier: ca.Function
    n: int
    m: int
    shift_size: int
    warm_start: bool
    backup: np.ndarray


def _policy_parts(law: Any) -> tuple[NumpyPolicy, GoalSwitchingPolicy | None]:
    policy = law.policy
    if isinstance(policy, GoalSwitchingPolicy):
        if not policy.shifts_input or not isinstance(policy.base, NumpyPolicy):
            raise ProblemError(
                "filt.law.policy: a GoalSwitchingPolicy must shift the position input of a "
                f"NumpyPolicy (got base {type(policy.base).__name__})"
            )
        return policy.base, policy
    if not isinstance(policy, NumpyPolicy):
        raise ProblemError(
            "filt.law.policy must be a learning.fast_inference.NumpyPolicy, got "
            f"{type(policy).__name__}"
        )
    return policy, None


def check_exportable(filt: Any) -> None:
    """Raise ``ProblemError`` naming the first setting of ``filt`` the symbolic step does
    not cover: an ICBFFilter in ``mode="closed_form"`` on ``NumpyDynamics``, a one-row
    ``NumpyBarrier``, a ``TrackingLaw`` or ``SimpleTrackingLaw`` on a ``NumpyPolicy``
    (optionally in a ``GoalSwitchingPolicy``), a linear or cubic γ, and an input set
    that is a ``Ball`` or none."""
    if not isinstance(filt, ICBFFilter):
        raise ProblemError(f"filt must be an ICBFFilter, got {type(filt).__name__}")
    if filt.mode != "closed_form":
        raise ProblemError(
            f"filt.mode must be 'closed_form' (the QP modes run a back-end), got {filt.mode!r}"
        )
    if type(filt.dynamics) is not NumpyDynamics:
        raise ProblemError(
            f"filt.dynamics must be a NumpyDynamics, got {type(filt.dynamics).__name__}"
        )
    if type(filt.barrier) is not NumpyBarrier:
        raise ProblemError(
            "filt.barrier must be a NumpyBarrier (the one-row neural h_θ), got "
            f"{type(filt.barrier).__name__}"
        )
    if type(filt.law) not in (TrackingLaw, SimpleTrackingLaw):
        raise ProblemError(
            f"filt.law must be a TrackingLaw or SimpleTrackingLaw, got {type(filt.law).__name__}"
        )
    _policy_parts(filt.law)
    if type(filt.gamma) not in (LinearClassK, CubicClassK):
        raise ProblemError(
            f"filt.gamma must be a float, LinearClassK or CubicClassK, got {filt.gamma!r}"
        )
    if getattr(filt, "sampled_data_margin", None) is not None:
        raise ProblemError(
            "filt.sampled_data_margin must be None: the symbolic step has no sampled-data "
            "tightening"
        )
    if filt.input_set is not None and not isinstance(filt.input_set, Ball):
        raise ProblemError(
            "filt's InputSetGuard set must be a safefilter.sets.Ball, got "
            f"{type(filt.input_set).__name__}"
        )
    dyn, bar = filt.dynamics, filt.barrier
    policy, _ = _policy_parts(filt.law)
    n, m = int(dyn.features.n), int(dyn.features.m)
    if (bar.features.n, bar.features.m, policy.features.n) != (n, m, n):
        raise ProblemError(
            f"F_θ, h_θ and π_θ must share the state and input sizes: F_θ ({n}, {m}), "
            f"h_θ ({bar.features.n}, {bar.features.m}), π_θ ({policy.features.n}, ·)"
        )


def _finite(z: Any) -> Any:
    """1 where z is finite (NaN and ±inf fail |z| < inf)."""
    return ca.fabs(z) < math.inf


def _all_finite(z: Any) -> Any:
    return _finite(ca.sum1(z))


def _in_domain(z: Any) -> Any:
    """1 where z is finite with ``‖z‖₂ ≤ DOMAIN_LIMIT``, the numpy filter's test (the sum
    catches NaN; a norm that overflows is inf, beyond the limit, as ``math.hypot``'s
    value is there)."""
    return ca.logic_and(_all_finite(z), ca.norm_2(z) <= DOMAIN_LIMIT)


def _branch(
    name: str, condition: Any, when_true: ca.Function, when_false: ca.Function, args: list[Any]
) -> Any:
    """``when_true(*args)`` where ``condition`` holds, else ``when_false(*args)``; only the
    chosen function runs (a CasADi switch; both take the branch's data as arguments, so
    neither recomputes what the caller has computed)."""
    return ca.Function.if_else(name, when_true, when_false)(condition, *args)


class _Builder:
    """The step's graph, one guard per method (mirrors ``ICBFFilter._step``)."""

    def __init__(self, filt: ICBFFilter) -> None:
        dyn, bar = filt.dynamics, filt.barrier
        policy, switching = _policy_parts(filt.law)
        self.filt = filt
        self.n, self.m = n, m = int(dyn.features.n), int(dyn.features.m)
        x, u = ca.MX.sym("x", n), ca.MX.sym("u", m)
        self.F = ca.Function("F", [x, u], [mlp(dyn.mlp, features(dyn.features, x, u))])
        h_expr = mlp(bar.mlp, features(bar.features, x, u))
        if bar.cap is not None:
            # h = min(ĥ, c) (BarrierNet.cap): ĥ > c gives h = c and a zero gradient, as the
            # numpy barrier does
            h_expr = ca.if_else(h_expr > bar.cap, bar.cap, h_expr)
        self.h = ca.Function("h", [x, u], [h_expr])
        grad = fold_constant_transposes([x, u], ca.gradient(h_expr, ca.vertcat(x, u)))
        self.h_grad = ca.Function("h_grad", [x, u], [h_expr, grad[:n], grad[n:]])
        index: Any = [] if switching is None else np.asarray(switching.position_index)
        self.shift_index = [int(i) for i in np.asarray(index, dtype=int).reshape(-1)]
        shift = ca.MX.sym("shift", len(self.shift_index))
        shifted = x
        if self.shift_index:
            mask = np.zeros((n, len(self.shift_index)))
            mask[self.shift_index, range(len(self.shift_index))] = 1.0
            shifted = x - ca.mtimes(ca.DM(mask), shift)
        pi_expr = policy_output(policy, mlp(policy.mlp, features(policy.features, shifted, None)))
        f_sym = ca.MX.sym("f", n)
        # φ's ∂π/∂x·F as one forward-mode directional derivative
        self.pi = ca.Function("pi", [x, shift, f_sym], [pi_expr, ca.jtimes(pi_expr, x, f_sym)])
        self.dt = float(filt.dt)
        self.gain = float(filt.law.gain)
        self.tracking = type(filt.law) is TrackingLaw
        self.paper = filt.input_update == "paper"
        self.gamma0 = float(filt.gamma.gamma0)
        self.cubic = type(filt.gamma) is CubicClassK
        U = filt.input_set
        self.center = None if U is None else np.asarray(U.center, dtype=float).reshape(-1)
        self.radius = 0.0 if U is None else float(U.radius)
        backup = filt.backup_input
        self.backup = np.zeros(m) if backup is None else np.asarray(backup, dtype=float)
        if self.backup.shape != (m,):
            raise ProblemError(f"the backup input must have shape ({m},), got {self.backup.shape}")
        self.barrier_guard = filt.barrier_guard
        self.lookahead = filt.lookahead_guard
        self.mu = float(filt.lookahead_margin)
        self.b_barrier = int(getattr(filt.guard("barrier"), "bisections", BarrierGuard.bisections))
        self.b_look = int(getattr(filt.guard("lookahead"), "bisections", LookaheadGuard.bisections))

    # ------------------------------------------------------------- helpers
    def _passes(self, x: Any, c: Any, threshold: Any) -> Any:
        """``safefilter.guards.passes``: h(x, c) finite and ≥ threshold."""
        value = self.h(x, c)
        return ca.logic_and(_finite(value), value >= threshold)

    def _bisect(
        self, name: str, ok: ca.Function, good: Any, bad: Any, params: list[Any], hint: Any
    ) -> tuple[Any, Any]:
        """``safefilter.guards.last_passing`` with the warm start ``hint`` (−1: none): the
        point and its fraction. ``ok(candidate, *params)`` is 1 where it passes; b is the
        guard's bisection count."""
        b = self.b_barrier if name == "barrier" else self.b_look
        m = self.m
        good_s, bad_s, hint_s = ca.MX.sym("good", m), ca.MX.sym("bad", m), ca.MX.sym("hint")
        params_s = [ca.MX.sym(f"p{i}", p.shape[0]) for i, p in enumerate(params)]
        step_s = bad_s - good_s
        lo, hi = ca.MX(0.0), ca.MX(1.0)
        for _ in range(b):
            mid = 0.5 * (lo + hi)
            passed = ok(good_s + mid * step_s, *params_s)
            lo, hi = ca.if_else(passed, mid, lo), ca.if_else(passed, hi, mid)
        signature = [hint_s, good_s, bad_s, *params_s]
        plain = ca.Function(f"{name}_bisection", signature, [lo])
        kept = ca.Function(f"{name}_kept", signature, [hint_s])
        step = bad - good
        up = hint + 2.0**-b
        valid = ca.logic_and(hint >= 0.0, hint < 1.0)
        at_hint = ca.logic_or(hint == 0.0, ok(good + hint * step, *params))
        above_fails = ca.logic_or(up >= 1.0, ca.logic_not(ok(good + up * step, *params)))
        keep = ca.logic_and(valid, ca.logic_and(at_hint, above_fails))
        fraction = _branch(f"{name}_warm", keep, kept, plain, [hint, good, bad, *params])
        return good + fraction * step, fraction

    # -------------------------------------------------------------- guards
    def input_set_guard(self, u: Any, u_next: Any) -> tuple[Any, Any]:
        """``InputSetGuard._ball``."""
        assert self.center is not None  # called only with an input set
        c, r = ca.DM(self.center), self.radius
        d = u_next - c
        inside = ca.dot(d, d) <= r * r
        e, step = u - c, u_next - u
        a, b, cc = ca.dot(step, step), 2.0 * ca.dot(e, step), ca.dot(e, e) - r * r
        project = ca.logic_or(cc >= 0.0, a == 0.0)
        radial = c + d * (r / ca.sqrt(ca.dot(d, d)))
        # the discriminant is positive wherever this branch is taken (u strictly inside)
        root = ca.sqrt(ca.fmax(b * b - 4.0 * a * cc, 0.0))
        s = (-b + root) / (2.0 * ca.if_else(a == 0.0, 1.0, a))
        along = u + ca.fmin(ca.fmax(s, 0.0), 1.0) * step
        out = ca.if_else(inside, u_next, ca.if_else(project, radial, along))
        return out, ca.logic_not(inside)

    def barrier_guard_step(
        self, x: Any, u: Any, u_next: Any, h_now: Any, hint: Any
    ) -> tuple[Any, Any, Any]:
        """``BarrierGuard.apply``: (u_next, changed, hint)."""
        n, m = self.n, self.m
        c, xs, t = ca.MX.sym("c", m), ca.MX.sym("x", n), ca.MX.sym("threshold")
        ok = ca.Function("barrier_ok", [c, xs, t], [self._passes(xs, c, t)])
        us, un, hint_s = ca.MX.sym("u", m), ca.MX.sym("u_next", m), ca.MX.sym("hint")
        point, fraction = self._bisect("barrier", ok, us, un, [xs, t], hint_s)
        signature = [xs, us, un, t, hint_s]
        slow = ca.Function("barrier_back_off", signature, [ca.vertcat(point, fraction)])
        fast = ca.Function("barrier_pass", signature, [ca.vertcat(un, hint_s)])
        threshold = ca.fmin(0.0, h_now)
        passed = ok(u_next, x, threshold)
        out = _branch("barrier_guard", passed, fast, slow, [x, u, u_next, threshold, hint])
        return out[:m], ca.logic_not(passed), out[m]

    def lookahead_guard_step(
        self, x: Any, u_next: Any, h_now: Any, hint: Any
    ) -> tuple[Any, Any, Any]:
        """``LookaheadGuard.apply``: (u_next, changed, hint)."""
        n, m, mu, dt = self.n, self.m, self.mu, self.dt
        backup = ca.DM(self.backup)
        xs, c, tau_s, now_s = (
            ca.MX.sym("x", n),
            ca.MX.sym("c", m),
            ca.MX.sym("tau"),
            ca.MX.sym("now"),
        )

        def above(value: Any, tau: Any) -> Any:
            # τ ≤ μ: a value ≥ μ passes, one below passes when ≥ τ
            return ca.logic_and(_finite(value), ca.logic_or(value >= mu, value >= tau))

        x_next = xs + dt * self.F(xs, c)
        h_c, h_b = self.h(x_next, c), self.h(x_next, backup)
        tau_of = ca.Function("lookahead_tau", [xs], [ca.fmin(mu, ca.fmax(0.0, self.h(xs, backup)))])
        at_mu = ca.Function("lookahead_mu", [xs], [ca.MX(mu)])
        # τ is evaluated only when a value falls below μ, as in the numpy guard
        high = ca.logic_and(
            ca.logic_and(_finite(h_c), h_c >= mu), ca.logic_and(_finite(h_b), h_b >= mu)
        )
        lazy_tau = _branch("lookahead_lazy_tau", high, at_mu, tau_of, [xs])
        first = ca.Function(
            "lookahead_check", [c, xs], [ca.logic_and(above(h_c, lazy_tau), above(h_b, lazy_tau))]
        )
        safe = ca.logic_and(above(h_c, tau_s), above(h_b, tau_s))
        if self.barrier_guard:
            safe = ca.logic_and(safe, self._passes(xs, c, now_s))
        ok = ca.Function("lookahead_ok", [c, xs, tau_s, now_s], [safe])
        un, hint_s, h_s = ca.MX.sym("u_next", m), ca.MX.sym("hint"), ca.MX.sym("h_now")
        point, fraction = self._bisect(
            "lookahead", ok, ca.MX(backup), un, [xs, tau_s, now_s], hint_s
        )
        inner = [xs, un, hint_s, tau_s, now_s]
        bisected = ca.Function("lookahead_bisect", inner, [ca.vertcat(point, fraction)])
        to_backup = ca.Function("lookahead_to_backup", inner, [ca.vertcat(backup, hint_s)])
        tau, now = tau_of(xs), ca.fmin(0.0, h_s)
        back_off = _branch(
            "lookahead_backup_ok", ok(backup, xs, tau, now), bisected, to_backup,
            [xs, un, hint_s, tau, now],
        )  # fmt: skip
        signature = [xs, un, h_s, hint_s]
        slow = ca.Function("lookahead_back_off", signature, [back_off])
        fast = ca.Function("lookahead_pass", signature, [ca.vertcat(un, hint_s)])
        passed = first(u_next, x)
        out = _branch("lookahead_guard", passed, fast, slow, [x, u_next, h_now, hint])
        return out[:m], ca.logic_not(passed), out[m]

    # ---------------------------------------------------------------- step
    def build(self) -> StepFunction:
        n, m, dt = self.n, self.m, self.dt
        x, u0 = ca.MX.sym("x", n), ca.MX.sym("u", m)
        hints = ca.MX.sym("hints", 2)
        shift = ca.MX.sym("shift", len(self.shift_index))
        shift_arg = shift if self.shift_index else ca.MX.zeros(0, 1)
        u = u0
        if self.paper:  # the paper's update steps from u = π(x)
            u = self.pi(x, shift_arg, ca.DM.zeros(n))[0]
        h, dh_dx, dh_du = self.h_grad(x, u)
        f = self.F(x, u)
        pi_u, tangent = self.pi(x, shift_arg, f)
        phi = -self.gain * (u - pi_u)
        if self.tracking:
            phi = tangent + phi
        gamma = self.gamma0 * (h + h * h * h) if self.cubic else self.gamma0 * h
        p = dh_du
        q = -(ca.dot(dh_dx, f) + ca.dot(p, phi) + gamma)
        model_ok = _finite(q * q + ca.dot(p, p) + ca.dot(phi, phi))
        phi = ca.if_else(model_ok, phi, ca.if_else(_finite(phi), phi, 0.0))
        v, status = self._closed_form(p, q)
        v = ca.if_else(model_ok, v, ca.DM.zeros(m))
        status = ca.if_else(model_ok, status, 2.0)
        u_next = u + dt * v if self.paper else u + dt * (phi + v)
        # an update that is not finite or leaves the models' domain holds the input
        held = ca.logic_not(_in_domain(u_next))
        u_next = ca.if_else(held, u, u_next)
        guarded: Any = ca.MX(0.0)
        hint_b, hint_l = hints[0], hints[1]
        if self.center is not None:
            u_next, changed = self.input_set_guard(u, u_next)
            guarded = ca.logic_or(guarded, changed)
        if self.barrier_guard:
            u_next, changed, hint_b = self.barrier_guard_step(x, u, u_next, h, hint_b)
            guarded = ca.logic_or(guarded, changed)
        if self.lookahead:
            u_next, changed, hint_l = self.lookahead_guard_step(x, u_next, h, hint_l)
            guarded = ca.logic_or(guarded, changed)
        if self.center is not None or self.barrier_guard or self.lookahead:
            u_next = ca.if_else(ca.logic_or(held, _in_domain(u_next)), u_next, u)
        core = ca.Function(
            "icbf_core",
            [x, u0, hints, shift_arg] if self.shift_index else [x, u0, hints],
            [ca.vertcat(u_next, v, h, p, q, phi, status, guarded, hint_b, hint_l)],
        )
        # non-finite arguments: the numpy filter's fallbacks, no network is evaluated
        args = [x, u0, hints] + ([shift] if self.shift_index else [])
        bad = ca.logic_or(ca.logic_not(_all_finite(x)), ca.logic_not(_all_finite(u0)))
        x_bad = ca.logic_not(_all_finite(x))
        nan = ca.DM([math.nan])
        held = ca.vertcat(
            ca.if_else(x_bad, u0, ca.DM(self.backup)),
            ca.DM.zeros(m), nan, ca.repmat(nan, m, 1), nan, ca.DM.zeros(m),
            ca.if_else(x_bad, 3.0, 4.0), 0.0, hints,
        )  # fmt: skip
        fallback = ca.Function("icbf_fallback", args, [held])
        packed = _branch("icbf_finite", bad, fallback, core, args)
        sizes = [m, m, 1, m, 1, m, 1, 1, 2]
        names = ["u_next", "v", "h", "p", "q", "phi", "status", "guarded", "hints_next"]
        outs, k = [], 0
        for size in sizes:
            outs.append(packed[k : k + size])
            k += size
        inputs = [x, u0, hints] + ([shift] if self.shift_index else [])
        in_names = ["x", "u", "hints"] + (["shift"] if self.shift_index else [])
        fn = ca.Function("icbf_step", inputs, outs, in_names, names)
        xd, ud = ca.MX.sym("x", n), ca.MX.sym("u", m)
        dynamics = ca.Function("icbf_dynamics", [xd, ud], [self.F(xd, ud)], ["x", "u"], ["f"])
        barrier = ca.Function("icbf_barrier", [xd, ud], [self.h(xd, ud)], ["x", "u"], ["h"])
        return StepFunction(
            fn, dynamics, barrier, n, m, len(self.shift_index), self.filt.warm_start, self.backup
        )

    def _closed_form(self, p: Any, q: Any) -> tuple[Any, Any]:
        """``solvers.closed_form`` for one row: v and status (0 solved, 1 infeasible)."""
        pp = ca.dot(p, p)
        # ‖p‖² overflows for a finite p: scale by ‖p‖_∞ first
        s = ca.mmax(ca.fabs(p))
        overflow = pp == math.inf
        ps = ca.if_else(overflow, p / s, p)
        pps = ca.if_else(overflow, ca.dot(ps, ps), pp)
        qs = ca.if_else(overflow, q / s, q)
        scale = qs / ca.if_else(pps > 0, pps, 1.0)
        representable = _finite(scale)
        positive = q > 0.0
        zero_p = pp <= P_NORM_EPS
        solved = ca.logic_and(positive, ca.logic_and(ca.logic_not(zero_p), representable))
        v = ca.if_else(solved, ps * scale, ca.DM.zeros(self.m))
        infeasible = ca.logic_and(positive, ca.logic_not(solved))
        return v, ca.if_else(infeasible, 1.0, 0.0)


def step_function(filt: ICBFFilter) -> StepFunction:
    """The CasADi step of ``filt`` (see the module doc); raises ``ProblemError`` naming the
    setting the symbolic step does not cover (``check_exportable``)."""
    check_exportable(filt)
    return _Builder(filt).build()
