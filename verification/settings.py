"""Options of ``verify_icbf``: what is checked, at which points, how it is bounded, what is kept.

One frozen dataclass per group, each validated on construction: a bad value
raises ``solvers.exceptions.ProblemError`` naming the field, the value given and
what is expected.

- ``CheckSettings``: the constants of the ICBF conditions (γ, v_max, p_tol), the
  bounds of the filter QP and the set S where the conditions apply
  (docs/design.md §2, §7);
- ``SamplingSettings``: the points of X × U that are checked (a grid of cell
  centres, or a Sobol' or uniform sample) and the chunk size;
- ``LipschitzSettings``: the empirical Lipschitz estimate and the known
  constants of F, φ and γ behind the grid certificates;
- ``ReportSettings``: what the report keeps beyond the counts (counterexamples,
  the QP cross-check, the figure planes);
- ``VerifySettings``: the four groups, the seed, the dtype, the thread count and
  the progress bar.

Units: x and u in the system's units, time in seconds; v and φ in units of u per
second; h in units of h, q in units of h per second.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch

from solvers.exceptions import ProblemError

__all__ = [
    "CheckSettings",
    "SamplingSettings",
    "LipschitzSettings",
    "ReportSettings",
    "VerifySettings",
]


# ------------------------------------------------------------------------ validation


def _error(owner: str, name: str, value: Any, expected: str) -> ProblemError:
    """``ProblemError("Owner.name must be <expected>, got <value>")``."""
    return ProblemError(f"{owner}.{name} must be {expected}, got {value!r}")


def _is_int(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _is_real(value: Any) -> bool:
    return _is_int(value) or isinstance(value, (float, np.floating))


def _int_at_least(owner: str, name: str, value: Any, low: int) -> None:
    if not _is_int(value) or int(value) < low:
        raise _error(owner, name, value, f"an int >= {low}")


def _real(owner: str, name: str, value: Any, low: float, strict: bool, note: str = "") -> None:
    """Require a finite real number above ``low`` (``> low`` if ``strict``, else ``>=``)."""
    ok = _is_real(value) and bool(np.isfinite(value))
    ok = ok and (float(value) > low if strict else float(value) >= low)
    if not ok:
        expected = f"a finite float {'>' if strict else '>='} {low:g}" + (
            f" ({note})" if note else ""
        )
        raise _error(owner, name, value, expected)


def _bound_vector(owner: str, name: str, value: Any) -> tuple[float, ...] | None:
    """A bound given as a float or a 1-D array, stored as a tuple of floats (±inf allowed)."""
    if value is None:
        return None
    expected = "None, a float or a 1-D sequence of floats without NaN (±inf allowed)"
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise _error(owner, name, value, expected) from None
    if arr.ndim > 1 or arr.size == 0 or bool(np.isnan(arr).any()):
        raise _error(owner, name, value, expected)
    return tuple(float(a) for a in arr.reshape(-1))


def _bool(owner: str, name: str, value: Any) -> None:
    if not isinstance(value, (bool, np.bool_)):
        raise _error(owner, name, value, "a bool")


# ---------------------------------------------------------------------------- checks


@dataclass(frozen=True)
class CheckSettings:
    """Constants and bounds of the checks of ``verification.checks`` (docs/design.md §7)."""

    gamma: float | Callable[[torch.Tensor], torch.Tensor] = 1.0
    """Extended class-K∞ function γ of ``q = −(∂h/∂x·F + ∂h/∂u·φ + γ(h))``: a float
    γ₀ > 0 means ``γ(h) = γ₀ h`` (γ₀ in 1/s); a callable maps h (N,) to γ(h) (N,)."""

    v_max: float = 1.0
    """Bound on ‖v‖₂ of ``bounded_icbf_condition`` (``q ≤ v_max‖p‖``), units of u/s, > 0;
    also the default rate bound ``|v_j| ≤ v_max`` of ``qp_feasibility``."""

    p_tol: float = 1e-6
    """‖p‖₂ at or below which p counts as zero in ``icbf_condition`` (units of h per
    unit of u), ≥ 0."""

    v_lb: float | Sequence[float] | np.ndarray | None = None
    """Lower rate bound on v (m,) of ``qp_feasibility``, units of u/s; a float applies to
    every component; None means ``−v_max``. Stored as a tuple of floats."""

    v_ub: float | Sequence[float] | np.ndarray | None = None
    """Upper rate bound on v (m,), as ``v_lb``; None means ``+v_max``."""

    u_lb: float | Sequence[float] | np.ndarray | None = None
    """Lower bound (m,) on the next input ``u + Δt(φ + v)`` (units of u); needs ``dt``.
    None: no bound. Stored as a tuple of floats."""

    u_ub: float | Sequence[float] | np.ndarray | None = None
    """Upper bound (m,) on the next input, as ``u_lb``."""

    dt: float | None = None
    """Step Δt of the next-input bounds (s), > 0; required when ``u_lb`` or ``u_ub`` is set."""

    condition_set: Literal["h", "union", "labels"] = "union"
    """Where the ICBF checks apply when labels are given: ``"h"`` is ``S = {h ≥ 0}``,
    ``"union"`` is ``{h ≥ 0} ∪ {labelled safe}`` (the set where training also enforces
    the condition), ``"labels"`` is the labelled-safe set. Without labels S is always
    ``{h ≥ 0}``."""

    def __post_init__(self) -> None:
        own = "CheckSettings"
        if not callable(self.gamma):
            _real(own, "gamma", self.gamma, 0.0, strict=True, note="γ₀ in 1/s, or a callable")
        _real(own, "v_max", self.v_max, 0.0, strict=True, note="units of u/s")
        _real(own, "p_tol", self.p_tol, 0.0, strict=False)
        for name in ("v_lb", "v_ub", "u_lb", "u_ub"):
            object.__setattr__(self, name, _bound_vector(own, name, getattr(self, name)))
        if self.dt is not None:
            _real(own, "dt", self.dt, 0.0, strict=True, note="seconds")
        if self.has_input_bounds and self.dt is None:
            raise _error(
                own, "dt", self.dt, "a positive step in seconds when u_lb / u_ub are given"
            )
        if self.condition_set not in ("h", "union", "labels"):
            raise _error(own, "condition_set", self.condition_set, "'h', 'union' or 'labels'")

    def bounds(self, m: int) -> dict[str, np.ndarray]:
        """The four bound vectors (m,) with ±inf where absent; v bounds default to ±v_max.

        Raises ``ProblemError`` when a bound does not have m components or a lower
        bound exceeds its upper bound.
        """

        def vec(name: str, value: Any, default: float) -> np.ndarray:
            if value is None:
                return np.full(m, default)
            arr = np.asarray(value, dtype=float).reshape(-1)
            if arr.size == 1:
                arr = np.full(m, float(arr[0]))
            if arr.shape != (m,):
                raise _error("CheckSettings", name, value, f"a float or {m} floats (m = {m})")
            return arr

        out = {
            "v_lb": vec("v_lb", self.v_lb, -self.v_max),
            "v_ub": vec("v_ub", self.v_ub, self.v_max),
            "u_lb": vec("u_lb", self.u_lb, -np.inf),
            "u_ub": vec("u_ub", self.u_ub, np.inf),
        }
        if np.any(out["v_lb"] > out["v_ub"]) or np.any(out["u_lb"] > out["u_ub"]):
            raise ProblemError(
                f"CheckSettings bounds must have lower <= upper, got v_lb={out['v_lb']}, "
                f"v_ub={out['v_ub']}, u_lb={out['u_lb']}, u_ub={out['u_ub']}"
            )
        return out

    @property
    def has_input_bounds(self) -> bool:
        """True when next-input bounds are set (then φ is needed per point)."""
        return self.u_lb is not None or self.u_ub is not None

    def to_json(self) -> dict[str, Any]:
        """The settings as JSON-friendly values (±inf as strings, γ as its repr if callable)."""

        def js(v: Any) -> Any:
            if v is None:
                return None
            arr = np.asarray(v, dtype=float).reshape(-1)
            return [float(a) if np.isfinite(a) else str(a) for a in arr]

        gamma = self.gamma
        return {
            "gamma": repr(gamma) if callable(gamma) else float(gamma),
            "v_max": float(self.v_max),
            "p_tol": float(self.p_tol),
            "v_lb": js(self.v_lb),
            "v_ub": js(self.v_ub),
            "u_lb": js(self.u_lb),
            "u_ub": js(self.u_ub),
            "dt": None if self.dt is None else float(self.dt),
            "condition_set": self.condition_set,
        }


# -------------------------------------------------------------------------- sampling


@dataclass(frozen=True)
class SamplingSettings:
    """Which points of the box X × U are checked, and how many at a time."""

    resolution: int | tuple[int, ...] | None = None
    """Full grid with this many cells per dimension of z = (x, u) (one int for every
    dimension, or one int ≥ 1 per dimension), points at the cell centres. A sequence is
    stored as a tuple. With neither ``resolution`` nor ``samples``: a grid of about
    ``verification.DEFAULT_GRID_POINTS`` points."""

    samples: int | None = None
    """Number of sample points (≥ 1) drawn by ``method`` instead of a grid. Give at most
    one of ``resolution`` and ``samples``."""

    method: Literal["sobol", "uniform"] = "sobol"
    """Sampler of ``samples``: a scrambled Sobol' sequence or i.i.d. uniform points
    (ignored for a grid)."""

    chunk_size: int = 65536
    """Points per chunk (≥ 1): the unit of work of a worker and of the progress bar;
    bounds the memory, not the result."""

    eval_batch: int = 8192
    """Points per autograd pass inside a chunk (≥ 1). Small enough for the networks'
    activations (8,192 × 128 float32 = 4 MiB a layer) to stay in cache: on the vehicle's
    networks a 10⁶-point sweep checks in about 0.62 of the time it takes in passes of
    65,536 points (docs/design.md §7.1, "Speed"). Changes the result only by the rounding of a
    different batch size (float32: about 1e-7 relative)."""

    def __post_init__(self) -> None:
        own = "SamplingSettings"
        res = self.resolution
        if res is not None:
            if _is_int(res):
                _int_at_least(own, "resolution", res, 1)
            else:
                items = tuple(res) if isinstance(res, (Sequence, np.ndarray)) else ()
                if not items or not all(_is_int(r) and int(r) >= 1 for r in items):
                    raise _error(
                        own, "resolution", res, "None, an int >= 1 or a sequence of ints >= 1"
                    )
                object.__setattr__(self, "resolution", tuple(int(r) for r in items))
        if self.samples is not None:
            _int_at_least(own, "samples", self.samples, 1)
        if res is not None and self.samples is not None:
            raise ProblemError(
                f"{own}: give resolution (grid) or samples (Sobol/uniform), not both: got "
                f"resolution={res!r}, samples={self.samples!r}"
            )
        if self.method not in ("sobol", "uniform"):
            raise _error(own, "method", self.method, "'sobol' or 'uniform'")
        _int_at_least(own, "chunk_size", self.chunk_size, 1)
        _int_at_least(own, "eval_batch", self.eval_batch, 1)


# ------------------------------------------------------------------------- Lipschitz


@dataclass(frozen=True)
class LipschitzSettings:
    """Lipschitz constants behind the grid certificates (``verification.lipschitz``)."""

    pairs: int = 20000
    """Random pairs (z, z') of the empirical estimate ``max |g(z) − g(z')| / ‖z − z'‖₂``
    of the margins' Lipschitz constants, ≥ 1."""

    safety: float = 2.0
    """Factor (≥ 1) the empirical estimate is multiplied by for the heuristic
    (``bounded_icbf_margin/empirical``) certificate."""

    F_lipschitz: float | None = None
    """Known Lipschitz constant of F on the box (units of x/s per unit of z), ≥ 0, for the
    weight-norm margin bound; None: from F's weight norms where F is a layered network."""

    phi_lipschitz: float | None = None
    """Known Lipschitz constant of φ on the box (units of u/s per unit of z), ≥ 0; None:
    from φ's weight norms where φ is a layered network."""

    gamma_lipschitz: float | None = None
    """Known Lipschitz constant of γ (1/s), ≥ 0; None: γ₀ for a linear γ, unbounded for a
    callable γ."""

    def __post_init__(self) -> None:
        own = "LipschitzSettings"
        _int_at_least(own, "pairs", self.pairs, 1)
        _real(own, "safety", self.safety, 1.0, strict=False)
        for name in ("F_lipschitz", "phi_lipschitz", "gamma_lipschitz"):
            value = getattr(self, name)
            if value is not None:
                _real(own, name, value, 0.0, strict=False, note="or None")


# ---------------------------------------------------------------------------- report


@dataclass(frozen=True)
class ReportSettings:
    """What the report holds beyond counts and rates."""

    counterexamples: int = 256
    """Worst violating points kept per check (≥ 0)."""

    qp_crosscheck: int = 32
    """Points (≥ 0) at which the exact ``qp_feasibility`` test is compared with
    ``solvers.solve``: up to half the kept QP counterexamples, the rest uniform in the box."""

    qp_solver: str | None = None
    """Back-end of that cross-check (a ``solvers.available_solvers()`` name); None:
    ``solvers.registry.DEFAULT_SOLVER`` where installed."""

    figures: bool = True
    """Evaluate the 121 × 121 planes of h and of the violations shown in report.html."""

    axis_labels: tuple[str, ...] | None = None
    """Labels with units of (x, u)'s n + m coordinates for the figures' axes (a system's
    ``safefilter.systems.axis_labels``); None: x0, …, u0, …."""

    def __post_init__(self) -> None:
        own = "ReportSettings"
        labels = self.axis_labels
        if labels is not None:
            try:
                kept = None if isinstance(labels, str) else tuple(labels)
            except TypeError:
                kept = None
            if kept is None or not all(isinstance(t, str) for t in kept):
                raise _error(own, "axis_labels", labels, "None or a sequence of strings")
            object.__setattr__(self, "axis_labels", kept)
        _int_at_least(own, "counterexamples", self.counterexamples, 0)
        _int_at_least(own, "qp_crosscheck", self.qp_crosscheck, 0)
        if self.qp_solver is not None and not (isinstance(self.qp_solver, str) and self.qp_solver):
            raise _error(own, "qp_solver", self.qp_solver, "None or a solver name")
        _bool(own, "figures", self.figures)


# ---------------------------------------------------------------------------- verify


@dataclass(frozen=True)
class VerifySettings:
    """Every option of ``verify_icbf``, in four groups plus the run's seed and resources."""

    checks: CheckSettings = field(default_factory=CheckSettings)
    """γ, v_max, p_tol, the QP's bounds and the set S of the checks."""

    sampling: SamplingSettings = field(default_factory=SamplingSettings)
    """The checked points: grid resolution or sample count, sampler, chunk size."""

    lipschitz: LipschitzSettings = field(default_factory=LipschitzSettings)
    """Empirical-estimate pairs and safety factor, known constants of F, φ, γ."""

    report: ReportSettings = field(default_factory=ReportSettings)
    """Counterexamples kept, QP cross-check, figure planes."""

    seed: int = 0
    """Seed (≥ 0) of every random draw: the Sobol' scrambling or uniform sample (seed),
    the empirical Lipschitz pairs (seed), the histogram subsample (seed + 1) and the
    QP cross-check points (seed + 2)."""

    dtype: torch.dtype | None = None
    """Floating dtype of the points; None: the dtype of h's first parameter, else float64."""

    threads: int | None = None
    """torch intra-op threads while verifying (``torch.set_num_threads``; the previous
    value is restored on return), ≥ 1; None leaves torch's setting. Chunks run one after
    another: ``torch.func.jvp`` (used by tracking laws φ) keeps global forward-AD state
    and is not thread-safe."""

    progress: bool = True
    """Show a tqdm progress bar on stderr while checking."""

    def __post_init__(self) -> None:
        own = "VerifySettings"
        for name, cls in (
            ("checks", CheckSettings),
            ("sampling", SamplingSettings),
            ("lipschitz", LipschitzSettings),
            ("report", ReportSettings),
        ):
            if not isinstance(getattr(self, name), cls):
                raise _error(own, name, getattr(self, name), f"a {cls.__name__}")
        _int_at_least(own, "seed", self.seed, 0)
        if self.dtype is not None and not (
            isinstance(self.dtype, torch.dtype) and self.dtype.is_floating_point
        ):
            raise _error(own, "dtype", self.dtype, "None or a floating torch.dtype")
        if self.threads is not None:
            _int_at_least(own, "threads", self.threads, 1)
        _bool(own, "progress", self.progress)
