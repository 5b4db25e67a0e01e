"""OSQP used directly: set up once per problem structure, then update and warm-start.

This is the control-loop fast path. Problems of the same ``structure`` (rows,
input dimension, soft pattern, finite-bound pattern) share one OSQP workspace;
each call writes the new ``p`` into the constraint matrix's fixed sparsity
pattern, updates the bounds, and warm-starts from the previous solution. The
warm start makes an answer depend (within OSQP's tolerance) on what was solved
before; ``solvers.reset_solver_state()`` drops every workspace. A ``time_limit``
option (s) becomes OSQP's own ``time_limit`` setting.

OSQP form: ``min ½wᵀPw s.t. l ≤ A w ≤ u`` with
``A = [[p, E_soft], [I]]``, ``l = [q, lower, 0]``, ``u = [+∞, upper, +∞]``.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from typing import Any

import numpy as np
import osqp
import scipy.sparse as sp

from .._finalize import finalize
from ..problem import ICBFProblem
from ..registry import register
from ..solution import ICBFSolution

SETTINGS: dict[str, Any] = dict(
    eps_abs=1e-9,
    eps_rel=1e-9,
    eps_prim_inf=1e-9,
    eps_dual_inf=1e-9,
    polishing=False,
    check_termination=5,
    max_iter=20000,
    warm_starting=True,
    verbose=False,
)
"""Tight defaults: OSQP's own (eps 1e-3) miss the closed form by ~1e-3 and, at
ρ = 1e4, stop at the iteration limit on some instances. Polishing stays off:
osqp 1.x prints an unguarded line on every polish with no active set
(osqp/osqp#785), and eps = 1e-9 already gives ~1e-8 accuracy on these
problems, warm-started in ~40 iterations."""


class OSQPWorkspace:
    """One OSQP solver for problems of a fixed structure, updated in place."""

    def __init__(self, problem: ICBFProblem, settings: dict[str, Any]) -> None:
        k, m, ns = problem.k, problem.m, problem.n_soft
        n = m + ns
        self.structure = problem.structure
        self.slack_weight = problem.slack_weight
        self.settings = dict(settings)
        # Column-major (CSC) layout with every p entry structurally present.
        rows: list[int] = []
        indptr = [0]
        self._p_pos = np.empty((k, m), dtype=np.int64)
        for j in range(m):
            for i in range(k):
                self._p_pos[i, j] = len(rows)
                rows.append(i)
            rows.append(k + j)
            indptr.append(len(rows))
        for j, i in enumerate(problem.soft_index):
            rows.extend([int(i), k + m + j])
            indptr.append(len(rows))
        self._Ax = np.ones(len(rows))
        self._Ax[self._p_pos] = problem.p
        A = sp.csc_matrix((self._Ax.copy(), np.array(rows), np.array(indptr)), shape=(k + n, n))
        P = sp.diags(
            np.concatenate([np.full(m, 2.0), np.full(ns, 2.0 * problem.slack_weight)])
        ).tocsc()
        inf = 1e30  # OSQP_INFTY
        # Both sides clipped into [-OSQP_INFTY, OSQP_INFTY]: a finite bound beyond it (1e150)
        # must not leave l > u, which OSQP rejects. Such a point fails the bound check after.
        self._l = np.clip(np.concatenate([problem.q, problem.lower, np.zeros(ns)]), -inf, inf)
        self._u = np.clip(
            np.concatenate([np.full(k, inf), problem.upper, np.full(ns, inf)]), -inf, inf
        )
        self._k, self._m = k, m
        self.solver = osqp.OSQP()
        self.solver.setup(P, np.zeros(n), A, self._l, self._u, **self.settings)
        self._solved = self.solver.constant("OSQP_SOLVED")
        self._inaccurate = self.solver.constant("OSQP_SOLVED_INACCURATE")
        self._infinity = self.solver.constant("OSQP_INFTY")
        self._max_iter = self.solver.constant("OSQP_MAX_ITER_REACHED")
        self._time_limit_reached = self.solver.constant("OSQP_TIME_LIMIT_REACHED")
        self._time_limit = float(self.settings.get("time_limit", 0.0))
        # osqp>=1.0 wraps a compiled solver whose update / solve calls skip the
        # wrapper's per-call copies (~15 µs); use it where present.
        self._ext = getattr(self.solver, "_solver", None)
        if not all(
            hasattr(self._ext, a) for a in ("update_data_vec", "update_data_mat", "solution")
        ):
            self._ext = None
        self._fresh = True

    def solve(self, problem: ICBFProblem, time_limit: float | None = None) -> ICBFSolution:
        """Update the workspace with ``problem``'s data and solve, warm-started.

        ``time_limit`` (s; None or 0 for none) is OSQP's own run-time limit.
        """
        k, m = self._k, self._m
        start = time.perf_counter()
        limit = 0.0 if time_limit is None or time_limit == float("inf") else float(time_limit)
        # Within 5% is close enough: a fresh limit on every call (the remaining time of the
        # call's deadline) would otherwise cost a settings update per solve.
        if (limit == 0.0) != (self._time_limit == 0.0) or abs(
            limit - self._time_limit
        ) > 0.05 * limit:
            self.solver.update_settings(time_limit=limit)
            self._time_limit = limit
        if not self._fresh:
            self._Ax[self._p_pos] = problem.p
            inf = self._infinity
            self._l[:k] = np.clip(problem.q, -inf, inf)
            if problem.has_bounds:
                self._l[k : k + m] = np.clip(problem.lower, -inf, inf)
                self._u[k : k + m] = np.clip(problem.upper, -inf, inf)
            px = None
            if problem.slack_weight != self.slack_weight:
                px = np.concatenate(
                    [np.full(m, 2.0), np.full(problem.n_soft, 2.0 * problem.slack_weight)]
                )
                self.slack_weight = problem.slack_weight
            if self._ext is not None:
                self._ext.update_data_vec(q=None, l=self._l, u=self._u)
                self._ext.update_data_mat(P_x=px, P_i=None, A_x=self._Ax, A_i=None)
            else:
                self.solver.update(Ax=self._Ax, l=self._l, u=self._u)
                if px is not None:
                    self.solver.update(Px=px)
        self._fresh = False
        if self._ext is not None:
            self._ext.solve()
            info = self._ext.info
            x = self._ext.solution.x
        else:
            result = self.solver.solve(raise_error=False)
            info, x = result.info, result.x
        elapsed = time.perf_counter() - start
        status = info.status_val
        message = ""
        if status in (self._solved, self._inaccurate):
            w = x
        elif status == self._time_limit_reached:
            w = None
            message = f"OSQP reached its time limit ({limit:.3g} s, {info.iter} iterations)"
        elif status == self._max_iter:
            # Not converged: the last iterate may be feasible but is not the optimum, so
            # it must not be reported as solved. The fallback is used instead.
            w = None
            message = (
                f"OSQP reached its iteration limit ({info.iter} iterations) without "
                "converging; fallback v used"
            )
        else:
            w = None
            message = f"OSQP status: {info.status}"
        return finalize(problem, w, "osqp_direct", elapsed, info.iter, message)


class OSQPDirectBackend:
    """Registry entry: keeps a small cache of workspaces keyed by problem structure."""

    name = "osqp_direct"
    native_time_limit = True
    """``time_limit`` (s) becomes OSQP's own ``time_limit`` setting."""

    def __init__(self, settings: dict[str, Any] | None = None, max_workspaces: int = 64) -> None:
        self.settings = dict(SETTINGS if settings is None else settings)
        self.max_workspaces = max_workspaces
        self._settings_key = tuple(sorted(self.settings.items()))
        self._workspaces: OrderedDict[tuple, OSQPWorkspace] = OrderedDict()

    def workspace(
        self, problem: ICBFProblem, settings: dict[str, Any], settings_key: tuple | None = None
    ) -> OSQPWorkspace:
        """The cached workspace for this problem's structure and settings (set up if new)."""
        if settings_key is None:
            settings_key = tuple(sorted(settings.items()))
        key = (problem.structure, settings_key)
        ws = self._workspaces.get(key)
        if ws is None:
            ws = OSQPWorkspace(problem, settings)
            self._workspaces[key] = ws
            if len(self._workspaces) > self.max_workspaces:
                self._workspaces.popitem(last=False)
        else:
            self._workspaces.move_to_end(key)
        return ws

    def reset(self) -> None:
        """Drop every workspace, so the next solve of each structure starts cold."""
        self._workspaces.clear()

    def solve(self, problem: ICBFProblem, **options: Any) -> ICBFSolution:
        """Solve ``problem`` warm-started; ``time_limit`` (s) and OSQP settings may be passed."""
        time_limit = options.pop("time_limit", None) if "time_limit" in options else None
        if options:
            settings, skey = {**self.settings, **options}, None
        else:
            settings, skey = self.settings, self._settings_key
        try:
            return self.workspace(problem, settings, skey).solve(problem, time_limit)
        except Exception as exc:  # a raising back-end is a failed solve, not a crash
            return finalize(
                problem, None, self.name, 0.0, message=f"OSQP raised {type(exc).__name__}: {exc}"
            )


register(OSQPDirectBackend())
