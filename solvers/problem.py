"""The filter's quadratic program, stated once and built as explicit matrices.

Decision ``w = (v, s)`` with ``v ∈ R^m`` and one slack per *soft* barrier row::

    minimize    ‖v‖² + ρ ‖s‖²
    subject to  p_iᵀ v + s_i ≥ q_i                 i = 1..k  (s_i ≡ 0 on hard rows)
                v_lb ≤ v ≤ v_ub                           (rate bounds on u̇)
                u_lb ≤ u + Δt (φ + v) ≤ u_ub              (input bounds, next step)
                s ≥ 0

(docs/design.md §2; the paper's filter QP is the case k = 1, hard, no bounds.) Both
kinds of bound are boxes on ``v``; they are intersected into ``lower ≤ v ≤
upper``. The slack is one-signed, so it only ever loosens a row.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from ._validate import as_bound_array, as_float_array, as_positive_float
from .exceptions import ProblemError

__all__ = ["ICBFProblem", "QPMatrices"]


@dataclass(frozen=True)
class QPMatrices:
    """``min ½ wᵀPw + cᵀw  s.t.  G w ≤ h,  lb ≤ w ≤ ub`` (qpsolvers' convention).

    Shapes: P (n, n), c (n,), G (k, n), h (k,), lb / ub (n,) with ±inf where
    unbounded; ``n = m + n_soft``.
    """

    P: np.ndarray
    c: np.ndarray
    G: np.ndarray
    h: np.ndarray
    lb: np.ndarray
    ub: np.ndarray


@dataclass(frozen=True, eq=False)
class ICBFProblem:
    """k barrier rows ``p_iᵀv + s_i ≥ q_i`` with box bounds on v and on the next input.

    Parameters
    ----------
    p : array (k, m) or (m,)
        Row gradients ``(∂h_i/∂u)ᵀ``. A 1-D ``p`` is one row.
    q : array (k,) or scalar
        Right-hand sides ``−(∂h_i/∂x·F + ∂h_i/∂u·φ + γ(h_i))``.
    soft : bool array (k,) or None
        Rows that may be relaxed by a slack; None means every row is hard.
    v_lb, v_ub : array (m,) or None
        Bounds on the auxiliary input v (rate bounds on u̇, units of u per second).
    u, phi, dt : arrays (m,), (m,) and float
        Current input, integral law φ(x,u) and step (s), needed by ``u_lb`` / ``u_ub``.
    u_lb, u_ub : array (m,) or None
        Bounds on the next input ``u + Δt(φ + v)``.
    slack_weight : float
        ρ > 0, the penalty on ‖s‖².
    slack_mode : {"exact", "penalty"}
        ``"exact"`` (default): soft rows are first solved as hard rows, and the
        penalised QP is solved only when that hard problem is infeasible, so a
        slack is nonzero only when it has to be. ``"penalty"``: the single QP
        above (docs/design.md §2), where a finite ρ always trades a little slack for a
        smaller ‖v‖.
    """

    p: Any
    q: Any
    soft: Any = None
    v_lb: Any = None
    v_ub: Any = None
    u: Any = None
    phi: Any = None
    dt: float | None = None
    u_lb: Any = None
    u_ub: Any = None
    slack_weight: float = 1e4
    slack_mode: str = "exact"
    lower: np.ndarray = field(init=False, repr=False)
    upper: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        p = as_float_array("p", self.p)
        if p.ndim == 1:
            p = p[None, :]
        if p.ndim != 2 or p.shape[1] == 0:
            raise ProblemError(f"p must have shape (k, m) or (m,), got {np.shape(self.p)}")
        k, m = p.shape
        q = as_float_array("q", self.q)
        q = q.reshape(1) if q.ndim == 0 else q
        if q.shape != (k,):
            raise ProblemError(f"q must have shape ({k},) to match p {p.shape}, got {q.shape}")
        if self.soft is None:
            soft = np.zeros(k, dtype=bool)
        else:
            soft = np.asarray(self.soft)
            soft = np.full(k, bool(soft)) if soft.ndim == 0 else soft
            if soft.shape != (k,) or soft.dtype.kind not in "bi":
                raise ProblemError(f"soft must be a bool array of shape ({k},), got {soft!r}")
            soft = soft.astype(bool)
        rho = as_positive_float("slack_weight", self.slack_weight)
        if self.slack_mode not in ("exact", "penalty"):
            raise ProblemError(f"slack_mode must be 'exact' or 'penalty', got {self.slack_mode!r}")
        v_lb = as_bound_array("v_lb", self.v_lb, m, -np.inf)
        v_ub = as_bound_array("v_ub", self.v_ub, m, np.inf)
        if np.any(v_lb > v_ub):
            raise ProblemError(f"empty bounds: v_lb must be <= v_ub, got v_lb={v_lb}, v_ub={v_ub}")
        lower, upper = v_lb.copy(), v_ub.copy()
        u = phi = None
        dt = None
        if self.u_lb is not None or self.u_ub is not None:
            if self.u is None or self.dt is None:
                raise ProblemError("u_lb / u_ub need the current input u and the step dt")
            u = as_float_array("u", self.u, (m,))
            phi = np.zeros(m) if self.phi is None else as_float_array("phi", self.phi, (m,))
            dt = as_positive_float("dt", self.dt, "seconds")
            u_lb = as_bound_array("u_lb", self.u_lb, m, -np.inf)
            u_ub = as_bound_array("u_ub", self.u_ub, m, np.inf)
            if np.any(u_lb > u_ub):
                raise ProblemError(
                    f"empty bounds: u_lb must be <= u_ub, got u_lb={u_lb}, u_ub={u_ub}"
                )
            with np.errstate(invalid="ignore"):
                lower = np.maximum(lower, (u_lb - u) / dt - phi)
                upper = np.minimum(upper, (u_ub - u) / dt - phi)
            object.__setattr__(self, "u_lb", u_lb)
            object.__setattr__(self, "u_ub", u_ub)
        elif self.u is not None:
            u = as_float_array("u", self.u, (m,))
            if self.phi is not None:
                phi = as_float_array("phi", self.phi, (m,))
        object.__setattr__(self, "p", p)
        object.__setattr__(self, "q", q)
        object.__setattr__(self, "soft", soft)
        object.__setattr__(self, "slack_weight", rho)
        object.__setattr__(self, "v_lb", v_lb)
        object.__setattr__(self, "v_ub", v_ub)
        object.__setattr__(self, "u", u)
        object.__setattr__(self, "phi", phi)
        object.__setattr__(self, "dt", dt)
        object.__setattr__(self, "lower", lower)
        object.__setattr__(self, "upper", upper)
        # Derived data are computed here, once: a solve (the hot path) only reads them.
        self._precompute()

    def _precompute(self) -> None:
        # Evaluate the cached derived data now, so a solve (the hot path) only reads them.
        for name in ("soft_index", "has_bounds", "bounds_empty", "structure"):
            getattr(self, name)

    # ------------------------------------------------------------------ sizes
    @property
    def k(self) -> int:
        """Number of barrier rows."""
        return int(self.p.shape[0])

    @property
    def m(self) -> int:
        """Dimension of v (the input dimension)."""
        return int(self.p.shape[1])

    @cached_property
    def soft_index(self) -> np.ndarray:
        """Indices of the soft rows, in order; slack j belongs to row soft_index[j]."""
        return np.flatnonzero(self.soft)

    @property
    def n_soft(self) -> int:
        """Number of slack variables."""
        return int(self.soft_index.size)

    @property
    def n_vars(self) -> int:
        """Length of the decision vector w = (v, s)."""
        return self.m + self.n_soft

    @cached_property
    def has_bounds(self) -> bool:
        """True when some bound on v is finite."""
        return bool(np.any(np.isfinite(self.lower)) or np.any(np.isfinite(self.upper)))

    @cached_property
    def bounds_empty(self) -> bool:
        """True when rate and input bounds together leave no v (then the problem is infeasible)."""
        return bool(np.any(self.lower > self.upper))

    @cached_property
    def row_norms_sq(self) -> np.ndarray:
        """``‖p_i‖²`` (k,), computed once: the null-row reading and back-ends' row
        scaling both read it on every solve."""
        return np.einsum("ij,ij->i", self.p, self.p)

    @property
    def closed_form_applies(self) -> bool:
        """One row and no finite bound: the closed form is exact."""
        return self.k == 1 and not self.has_bounds

    @cached_property
    def structure(self) -> tuple:
        """What fixes the sparsity pattern: (k, m, soft rows, finite-bound pattern)."""
        return (
            self.k,
            self.m,
            tuple(self.soft.tolist()),
            tuple(np.isfinite(self.lower).tolist()),
            tuple(np.isfinite(self.upper).tolist()),
        )

    @classmethod
    def trusted(
        cls,
        p: np.ndarray,
        q: np.ndarray,
        soft: np.ndarray,
        lower: np.ndarray,
        upper: np.ndarray,
        slack_weight: float = 1e4,
        slack_mode: str = "exact",
        *,
        soft_index: np.ndarray | None = None,
        bounded: bool | None = None,
        structure: tuple | None = None,
    ) -> ICBFProblem:
        """Build without validation, from arrays the caller has already checked.

        For the filter's hot path: ``p`` (k, m) and ``q`` (k,) finite float64,
        ``soft`` bool (k,), and the combined box ``lower ≤ v ≤ upper`` (m,), with
        ``lower`` free of NaN and +inf and ``upper`` free of NaN and -inf (±inf only
        on its own side, as the constructor requires; nothing here checks it). The
        filter meets this: its rate and input bounds are validated when it is built,
        and it combines them with a finite u and φ. A caller that knows them may pass
        ``soft_index`` (``flatnonzero(soft)``), ``bounded=False`` (no finite bound) and
        ``structure`` to skip recomputing them.
        """
        self = object.__new__(cls)
        d = self.__dict__
        d.update(
            p=p,
            q=q,
            soft=soft,
            v_lb=lower,
            v_ub=upper,
            u=None,
            phi=None,
            dt=None,
            u_lb=None,
            u_ub=None,
            slack_weight=slack_weight,
            slack_mode=slack_mode,
            lower=lower,
            upper=upper,
        )
        if soft_index is not None:
            d["soft_index"] = soft_index
        if bounded is False:
            d["has_bounds"] = False
            d["bounds_empty"] = False
        if structure is not None:
            d["structure"] = structure
        return self

    # --------------------------------------------------------------- matrices
    def matrices(self) -> QPMatrices:
        """The explicit QP data, ``½wᵀPw`` equal to ``‖v‖² + ρ‖s‖²``."""
        m, ns = self.m, self.n_soft
        n = m + ns
        P = np.zeros((n, n))
        P[np.arange(m), np.arange(m)] = 2.0
        P[np.arange(m, n), np.arange(m, n)] = 2.0 * self.slack_weight
        G = np.zeros((self.k, n))
        G[:, :m] = -self.p
        G[self.soft_index, m + np.arange(ns)] = -1.0
        lb = np.concatenate([self.lower, np.zeros(ns)])
        ub = np.concatenate([self.upper, np.full(ns, np.inf)])
        return QPMatrices(P=P, c=np.zeros(n), G=G, h=-self.q.copy(), lb=lb, ub=ub)

    def split(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Map a decision vector to ``(v (m,), s (k,))``; hard rows get s = 0."""
        w = np.asarray(w, dtype=float).reshape(-1)
        if w.shape != (self.n_vars,):
            raise ProblemError(f"w must have shape ({self.n_vars},), got {w.shape}")
        s = np.zeros(self.k)
        s[self.soft_index] = w[self.m :]
        return w[: self.m].copy(), s

    # ----------------------------------------------------------- evaluation
    def row_residual(self, v: np.ndarray) -> np.ndarray:
        """``p_iᵀv − q_i`` for every row (≥ 0 means the row holds without slack)."""
        return self.p @ v - self.q

    def minimal_slack(self, v: np.ndarray) -> np.ndarray:
        """The smallest one-signed slack that makes v feasible on soft rows (0 on hard rows)."""
        s = np.maximum(-self.row_residual(v), 0.0)
        s[~self.soft] = 0.0
        return s

    def objective(self, v: np.ndarray, s: np.ndarray) -> float:
        """``‖v‖² + ρ‖s‖²``."""
        return float(v @ v + self.slack_weight * (s @ s))

    def violation(self, v: np.ndarray, s: np.ndarray | None = None) -> float:
        """Largest violation of any row or bound by ``(v, s)``; 0 when feasible."""
        s = self.minimal_slack(v) if s is None else s
        rows = np.maximum(self.q - self.p @ v - s, 0.0)
        box = np.maximum(np.maximum(self.lower - v, v - self.upper), 0.0)
        neg = np.maximum(-s, 0.0)
        return float(max(rows.max(initial=0.0), box.max(initial=0.0), neg.max(initial=0.0)))

    @cached_property
    def hardened(self) -> ICBFProblem:
        """The same problem with every row hard (phase one of the exact slack mode)."""
        if self.n_soft == 0:
            return self
        return self.with_data(soft=None)

    def with_data(self, **changes: Any) -> ICBFProblem:
        """A copy with some fields replaced (validated again)."""
        fields = dict(
            p=self.p,
            q=self.q,
            soft=self.soft,
            v_lb=self.v_lb,
            v_ub=self.v_ub,
            u=self.u,
            phi=self.phi,
            dt=self.dt,
            u_lb=self.u_lb,
            u_ub=self.u_ub,
            slack_weight=self.slack_weight,
            slack_mode=self.slack_mode,
        )
        fields.update(changes)
        return ICBFProblem(**fields)
