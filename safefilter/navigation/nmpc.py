"""Nonlinear MPC with CasADi: the expert (goal cost only) and the constrained baseline.

At each step, from the measured state x̂, the controller solves (docs/design.md §3, §5)::

    minimize    Σ_{k=0}^{N-1} (x_k − x_g)ᵀQ(x_k − x_g) + u_kᵀRu_k  +  w_N (x_N − x_g)ᵀQ(x_N − x_g)
    over        x_0..x_N, u_0..u_{N-1}
    subject to  x_0 = x̂,   x_{k+1} = Φ_RK4(x_k, u_k, Δt)                      (both)
                ‖p(x_k) − c_i‖² ≥ (r_i + margin)²   k = 1..N, i = 1..M       (baseline)
                ‖u_k‖² ≤ (r_U − input_margin)²       k = 0..N−1      (baseline, input)

with x_g the goal state (the goal position, every other state zero: hover for the
quadrotors), Q = I (but no weight on the vehicle's free heading, see
``default_state_weights``), R = 0.1·I and w_N = 10 by default, and applies
u_0. The *expert* (``constraints="expert"``) is the paper's NMPC that ignores obstacles and
the input set (they are the ICBF's job); the *baseline* (``constraints="baseline"``) is the
comparison method of Tables 1–2; ``constraints="input"`` keeps the input set and ignores
the obstacles (an expert whose inputs π_θ can imitate without saturating them). The NLP
is built once (multiple shooting, variables ordered stage by stage as Fatrop's structure
detection wants), with x̂ a parameter, and every solve is warm-started from the previous
plan shifted by one step.

Every returned plan is checked: the solver must report success and the plan must satisfy
every constraint to ``feasibility_tol``, with finite values. Otherwise the controller
returns the safe stop (zero input by default: hover for the quadrotors, standstill for
the vehicle) with ``info.status = "failed-safe-stop"`` (or ``"infeasible-safe-stop"`` when
the solver claimed success on a plan that violates a constraint). A finite failed iterate
is kept as the next warm start (never applied), so a hard solve continues where it stopped.

CasADi is imported when an NMPC is built, never by ``import safefilter``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from solvers.exceptions import ProblemError, SolverNotFoundError

__all__ = [
    "NMPC",
    "NMPCInfo",
    "casadi_dynamics_of",
    "default_state_weights",
    "CONSTRAINTS",
    "STATUSES",
]

CONSTRAINTS = ("expert", "input", "baseline")
STATUSES = ("solved", "failed-safe-stop", "infeasible-safe-stop")
"""``info.status`` values: a usable plan, a failed solve, a plan that failed the check."""


@dataclass(frozen=True, eq=False)
class NMPCInfo:
    """What one NMPC step did.

    ``status`` one of STATUSES; ``fallback`` True when the safe stop was returned;
    ``solve_time`` wall-clock seconds of the NLP solve; ``solver_status`` the back-end's
    own return status; ``iterations``; ``cost`` the plan's objective (NaN on failure);
    ``max_violation`` the plan's largest constraint violation (units of the constraint);
    ``plan_states`` (N+1, n) and ``plan_inputs`` (N, m): the optimized plan (the last
    iterate on failure, for inspection).
    """

    status: str
    fallback: bool
    solve_time: float
    solver_status: str
    iterations: int
    cost: float
    max_violation: float
    plan_states: np.ndarray
    plan_inputs: np.ndarray

    @property
    def success(self) -> bool:
        """True when the applied input is the plan's (not the safe stop)."""
        return not self.fallback


def casadi_dynamics_of(system: Any) -> Callable[[Any, Any], Any]:
    """A CasADi-symbolic ``F(x, u)`` for a system: its own ``casadi_dynamics`` when it has one,
    else a transcription for the vehicle and the double integrator.

    Raises
    ------
    ProblemError
        When the system has no symbolic dynamics and is not one of those.
    """
    own = getattr(system, "casadi_dynamics", None)
    if callable(own):
        return own
    name = getattr(system, "name", "")
    if name == "vehicle" and hasattr(system, "wheelbase"):
        wheelbase = float(system.wheelbase)

        def vehicle(x: Any, u: Any) -> Any:
            import casadi as ca

            return ca.vertcat(
                u[0] * ca.cos(x[2]), u[0] * ca.sin(x[2]), u[0] * ca.tan(u[1]) / wheelbase
            )

        return vehicle
    if name == "double_integrator" and hasattr(system, "dim"):
        d = int(system.dim)

        def double_integrator(x: Any, u: Any) -> Any:
            import casadi as ca

            return ca.vertcat(x[d:], u)

        return double_integrator
    raise ProblemError(
        f"system {name!r} has no casadi_dynamics(x, u) method; give it one that works on "
        "CasADi SX/MX column vectors"
    )


def default_state_weights(system: Any) -> np.ndarray:
    """The default stage weight Q (n, n): ``system.nmpc_state_weights`` if the system defines
    it, else I, except for the vehicle, whose heading docs/design.md §4 leaves free: diag(1, 1, 0).

    With Q = I the vehicle's NMPC stalls beside the goal (e.g. 0.12 m to the side, heading
    0): it cannot slide sideways, and a horizon of 2 s sees no cheaper manoeuvre.
    """
    n = int(system.state_dim)
    own = getattr(system, "nmpc_state_weights", None)
    if own is not None:
        return np.asarray(own, dtype=float)
    if getattr(system, "name", "") == "vehicle" and n == 3:
        return np.diag([1.0, 1.0, 0.0])
    return np.eye(n)


def _weight(name: str, value: Any, size: int) -> np.ndarray:
    w = np.asarray(value, dtype=float)
    if w.ndim == 0:
        w = float(w) * np.eye(size)
    elif w.shape == (size,):
        w = np.diag(w)
    if w.shape != (size, size) or not np.all(np.isfinite(w)):
        raise ProblemError(
            f"{name} must be a float, a ({size},) diagonal or a ({size}, {size}) matrix, "
            f"got shape {np.shape(value)}"
        )
    if np.any(np.linalg.eigvalsh(0.5 * (w + w.T)) < -1e-12):
        raise ProblemError(f"{name} must be positive semidefinite")
    return 0.5 * (w + w.T)


class NMPC:
    """Multiple-shooting NMPC on a position-goal system (see the module docstring).

    Parameters
    ----------
    system : a PositionGoalSystem whose position is its first d states; symbolic
        dynamics from ``casadi_dynamics_of``
    dt : float
        Shooting interval and control period Δt (s).
    horizon : int
        N intervals.
    constraints : {"expert", "input", "baseline"}
    solver : {"ipopt", "fatrop"} or another CasADi nlpsol plugin
    terminal_weight : float
        w_N ≥ 0.
    Q, R : float, (n,) / (m,) diagonal, or matrix
        Stage weights; default ``default_state_weights(system)`` (I, but no weight on the
        vehicle's heading, which docs/design.md §4 leaves free) and 0.1·I (docs/design.md §5).
    obstacle_margin : float
        Added to each obstacle radius in the baseline's constraints (m), so that the
        solver's own tolerance cannot leave a plan touching an obstacle; default 1e-4.
    input_margin : float
        The baseline constrains ‖u_k‖ ≤ r_U − input_margin (dimensionless, default 1e-6),
        so that the solver's bound relaxation cannot leave u_k outside U.
    substeps : int
        RK4 steps per shooting interval.
    feasibility_tol : float
        Largest constraint violation a plan may have and still be applied.
    safe_stop : (m,) array or None
        The input returned when a solve fails; default zeros.
    solver_options : dict or None
        Options of the solver plugin itself (e.g. ``{"max_iter": 50}`` for IPOPT); they
        override the quiet defaults.
    casadi_options : dict or None
        Top-level nlpsol options (e.g. ``{"expand": False}``).
    """

    def __init__(
        self,
        system: Any,
        dt: float = 0.1,
        horizon: int = 20,
        constraints: str = "expert",
        solver: str = "ipopt",
        terminal_weight: float = 10.0,
        *,
        Q: Any = None,
        R: Any = 0.1,
        obstacle_margin: float = 1e-4,
        input_margin: float = 1e-6,
        substeps: int = 1,
        feasibility_tol: float = 1e-6,
        safe_stop: Any = None,
        solver_options: dict[str, Any] | None = None,
        casadi_options: dict[str, Any] | None = None,
    ) -> None:
        if constraints not in CONSTRAINTS:
            raise ProblemError(f"constraints must be one of {CONSTRAINTS}, got {constraints!r}")
        dt = float(dt)
        if not (math.isfinite(dt) and dt > 0):
            raise ProblemError(f"dt must be a finite positive float (s), got {dt}")
        if int(horizon) != horizon or horizon < 1:
            raise ProblemError(f"horizon must be a positive int, got {horizon!r}")
        if int(substeps) != substeps or substeps < 1:
            raise ProblemError(f"substeps must be a positive int, got {substeps!r}")
        if not (math.isfinite(terminal_weight) and terminal_weight >= 0):
            raise ProblemError(
                f"terminal_weight must be a finite float >= 0, got {terminal_weight}"
            )
        if not (math.isfinite(obstacle_margin) and obstacle_margin >= 0):
            raise ProblemError(
                f"obstacle_margin must be a finite float >= 0 (m), got {obstacle_margin}"
            )
        dynamics = casadi_dynamics_of(system)
        if not (math.isfinite(input_margin) and 0 <= input_margin < system.input_set.radius):
            raise ProblemError(
                f"input_margin must be a finite float in [0, input radius), got {input_margin}"
            )
        if not (math.isfinite(feasibility_tol) and feasibility_tol > 0):
            raise ProblemError(
                f"feasibility_tol must be a finite positive float, got {feasibility_tol}"
            )
        import casadi as ca

        if not isinstance(solver, str) or not ca.has_nlpsol(solver):
            raise SolverNotFoundError(
                f"solver {solver!r} is not an available CasADi nlpsol plugin; "
                "use 'ipopt' (bundled with casadi) or 'fatrop' (casadi >= 3.6)"
            )
        n, m = int(system.state_dim), int(system.input_dim)
        self.system = system
        self.dt = dt
        self.horizon = int(horizon)
        self.constraints = constraints
        self.solver = solver
        self.terminal_weight = float(terminal_weight)
        self.Q = _weight("Q", default_state_weights(system) if Q is None else Q, n)
        self.R = _weight("R", R, m)
        self.obstacle_margin = float(obstacle_margin)
        self.input_margin = float(input_margin)
        self.substeps = int(substeps)
        self.feasibility_tol = float(feasibility_tol)
        stop = np.zeros(m) if safe_stop is None else np.asarray(safe_stop, dtype=float)
        if stop.shape != (m,) or not np.all(np.isfinite(stop)):
            raise ProblemError(f"safe_stop must be a finite ({m},) array, got {stop.shape}")
        self.safe_stop = stop
        self._n, self._m = n, m
        self._f = dynamics
        self._build(ca, dict(solver_options or {}), dict(casadi_options or {}))
        self.reset()

    # ------------------------------------------------------------------ build
    def _build(self, ca: Any, solver_options: dict[str, Any], casadi_options: dict) -> None:
        n, m, N = self._n, self._m, self.horizon
        sysm = self.system
        goal_position = np.asarray(sysm.goal, dtype=float).reshape(-1)
        d = goal_position.size
        x_goal = np.zeros(n)
        x_goal[:d] = goal_position
        self._x_goal = x_goal

        xs, us = ca.SX.sym("x", n), ca.SX.sym("u", m)
        h = self.dt / self.substeps
        xe = xs
        for _ in range(self.substeps):
            k1 = self._f(xe, us)
            k2 = self._f(xe + 0.5 * h * k1, us)
            k3 = self._f(xe + 0.5 * h * k2, us)
            k4 = self._f(xe + h * k3, us)
            xe = xe + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        step = ca.Function("rk4", [xs, us], [xe])
        # check the symbolic model against the numeric one once, at a sample point
        rng = np.random.default_rng(0)
        x_test, u_test = 0.1 * rng.standard_normal(n), 0.1 * rng.standard_normal(m)
        f_sym = np.asarray(ca.Function("f", [xs, us], [self._f(xs, us)])(x_test, u_test))
        f_num = np.asarray(sysm.dynamics(x_test, u_test), dtype=float)
        if not np.allclose(f_sym.reshape(-1), f_num, rtol=1e-8, atol=1e-10):
            raise ProblemError(
                "the system's casadi_dynamics disagrees with its dynamics at a sample point: "
                f"{f_sym.reshape(-1)} vs {f_num}"
            )

        x0 = ca.SX.sym("x0", n)
        X = [ca.SX.sym(f"x_{k}", n) for k in range(N + 1)]
        U = [ca.SX.sym(f"u_{k}", m) for k in range(N)]
        Qd, Rd = ca.DM(self.Q), ca.DM(self.R)
        cost = 0
        g: list[Any] = []
        lbg: list[Any] = []
        ubg: list[Any] = []
        obs = sysm.obstacles
        constrained = self.constraints == "baseline"
        input_bounded = self.constraints in ("input", "baseline")
        r_u2 = (float(sysm.input_set.radius) - self.input_margin) ** 2
        # stage by stage: the initial condition, the gap x_{k+1} − Φ(x_k, u_k), then the
        # path constraints on (x_k, u_k); Fatrop's structure detection needs this order
        for k in range(N + 1):
            e = X[k] - ca.DM(x_goal)
            weight = self.terminal_weight if k == N else 1.0
            cost = cost + weight * ca.mtimes([e.T, Qd, e])
            if k == 0:
                g.append(X[0] - x0)
                lbg.append(np.zeros(n))
                ubg.append(np.zeros(n))
            if k < N:
                cost = cost + ca.mtimes([U[k].T, Rd, U[k]])
                g.append(X[k + 1] - step(X[k], U[k]))
                lbg.append(np.zeros(n))
                ubg.append(np.zeros(n))
            if constrained and k >= 1:
                p = X[k][0:d]
                for i in range(obs.count):
                    diff = p - ca.DM(obs.centers[i])
                    g.append(ca.dot(diff, diff))
                    lbg.append([(obs.radii[i] + self.obstacle_margin) ** 2])
                    ubg.append([np.inf])
            if input_bounded and k < N:
                g.append(ca.dot(U[k], U[k]))
                lbg.append([-np.inf])
                ubg.append([r_u2])
        w = []
        for k in range(N):
            w += [X[k], U[k]]
        w.append(X[N])
        nlp = {"x": ca.vertcat(*w), "p": x0, "f": cost, "g": ca.vertcat(*g)}
        opts: dict[str, Any] = {"print_time": False, "expand": True}
        plugin: dict[str, Any] = {}
        if self.solver == "ipopt":
            plugin = {"print_level": 0, "sb": "yes", "max_iter": 200}
        elif self.solver == "fatrop":
            opts["structure_detection"] = "auto"
            opts["debug"] = False
            plugin = {"print_level": 0, "max_iter": 200, "tol": 1e-6}
        plugin.update(solver_options)
        self._lbg = np.concatenate([np.ravel(a) for a in lbg]).astype(float)
        self._ubg = np.concatenate([np.ravel(a) for a in ubg]).astype(float)
        if self.solver == "fatrop":
            opts["equality"] = [bool(v) for v in self._lbg == self._ubg]
        opts.update(casadi_options)
        opts[self.solver] = plugin
        self._nlp_solver = ca.nlpsol("nmpc", self.solver, nlp, opts)
        self._nw = (N + 1) * n + N * m

    # ------------------------------------------------------------- warm start
    def reset(self) -> None:
        """Forget the warm start: the next solve starts from x_k = x̂, u_k = 0."""
        self._w_prev: np.ndarray | None = None
        self.last_info: NMPCInfo | None = None

    def _split(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n, m, N = self._n, self._m, self.horizon
        stages = w[: N * (n + m)].reshape(N, n + m)
        states = np.vstack([stages[:, :n], w[N * (n + m) :].reshape(1, n)])
        return states, stages[:, n:]

    @staticmethod
    def _join(states: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        return np.concatenate([np.hstack([states[:-1], inputs]).ravel(), states[-1]])

    def _initial_guess(self, x: np.ndarray) -> np.ndarray:
        if self._w_prev is None:
            states = np.tile(x, (self.horizon + 1, 1))
            inputs = np.zeros((self.horizon, self._m))
        else:
            prev_x, prev_u = self._split(self._w_prev)
            states = np.vstack([prev_x[1:], prev_x[-1:]])
            inputs = np.vstack([prev_u[1:], prev_u[-1:]])
            states[0] = x
        return self._join(states, inputs)

    # ------------------------------------------------------------------ solve
    def solve(self, x: Any) -> tuple[np.ndarray, NMPCInfo]:
        """The input to apply at state x (n,) and the step's record.

        Returns the plan's first input u_0 (m,), or the safe stop if the solve failed or
        the plan failed the feasibility check (``info.status`` says which).
        """
        x = np.asarray(x, dtype=float)
        if x.shape != (self._n,):
            raise ProblemError(f"x must have shape ({self._n},), got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ProblemError(f"x must be finite, got {x}")
        w0 = self._initial_guess(x)
        t0 = time.perf_counter()
        try:
            sol = self._nlp_solver(x0=w0, p=x, lbg=self._lbg, ubg=self._ubg)
            error = ""
        except RuntimeError as exc:  # CasADi raises on evaluation errors (e.g. NaN)
            sol, error = None, str(exc)
        solve_time = time.perf_counter() - t0
        stats = self._nlp_solver.stats()
        solver_status = str(stats.get("return_status", error or "unknown"))
        iterations = int(stats.get("iter_count", -1))
        if sol is None:
            w, g_val, cost = w0, np.full(self._lbg.size, np.nan), math.nan
        else:
            w = np.asarray(sol["x"]).reshape(-1)
            g_val = np.asarray(sol["g"]).reshape(-1)
            cost = float(sol["f"])
        with np.errstate(invalid="ignore"):
            viol = np.maximum(self._lbg - g_val, g_val - self._ubg)
        violation = float(np.max(viol)) if np.all(np.isfinite(viol)) else math.inf
        finite = bool(np.all(np.isfinite(w)) and math.isfinite(cost))
        states, inputs = self._split(w)
        if sol is None or not bool(stats.get("success", False)) or not finite:
            status = "failed-safe-stop"
        elif violation > self.feasibility_tol:
            status = "infeasible-safe-stop"
        else:
            status = "solved"
        fallback = status != "solved"
        if fallback:
            u = self.safe_stop.copy()
            # a finite last iterate is a better start for the next solve than a cold one;
            # it is shifted like a plan, though it is never applied
            self._w_prev = w if finite and sol is not None else None
        else:
            u = inputs[0].copy()
            self._w_prev = w
        info = NMPCInfo(
            status=status,
            fallback=fallback,
            solve_time=solve_time,
            solver_status=solver_status,
            iterations=iterations,
            cost=cost,
            max_violation=violation,
            plan_states=states,
            plan_inputs=inputs,
        )
        self.last_info = info
        return u, info

    def policy(self, x: Any) -> np.ndarray:
        """The first input of the plan from x (n,): (m,) (the safe stop on failure)."""
        return self.solve(x)[0]

    def __call__(self, x: Any, u: Any = None) -> tuple[np.ndarray, NMPCInfo]:
        """The ``simulate`` controller signature; the previous input ``u`` is not used."""
        return self.solve(x)
