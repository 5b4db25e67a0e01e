"""Randomised reliability checks of every back-end against the reference (docs/reliability.md).

Each trial draws one filter QP (seeded), solves it with a back-end through
``solvers.solve`` and checks the answer against the reference
(``solvers.study.reference.reference_solution``: the closed form, or the best
of tight active-set solves verified by an independent KKT residual). Five
things are counted, all of which should be zero:

``nan``
    a non-finite v or slack;
``dishonest``
    an optimal status for a point that violates a hard row or bound by more
    than ``FEASIBILITY_TOL`` (scaled), or that is more than ``DISHONEST_ERROR``
    from a trusted reference and fails the independent KKT check on the full
    QP (``kkt_residual``, multipliers by NNLS) at ``FUZZ_KKT_TOL``;
``disagree``
    any other optimal status whose v differs from a trusted reference by more
    than ``agreement_tol(name)``: ``‖v − v_ref‖∞ / max(1, ‖v_ref‖∞)``, unless
    its objective is no worse than the reference's (then it is counted, not
    failed, as ``within_tolerance``: a point feasible to the tolerance that
    beats the exact optimum, as where a row with ‖p‖² ≤ ``P_NORM_EPS`` counts
    as ``p = 0``);
``wrong_infeasible``
    an optimal status where the reference finds the problem infeasible, for a
    point that misses a hard row or bound by more than ``FEASIBILITY_TOL`` (a
    point within it, on a problem infeasible by less, is what the status
    promises and counts as ``within_tolerance``);
``raised``
    an exception other than a documented ``ProblemError`` (bad data, or
    ``closed_form`` asked for more than one row);
``over_time_limit``
    a ``solve`` call that returned more than ``TIME_LIMIT_GRACE`` after its
    ``time_limit`` (the wall time of every call is measured; the largest per
    back-end is kept as ``max_call_s``).

Bad-input trials put NaN, ±inf, huge (1e300) and tiny (1e-300) values into one
argument of ``ICBFProblem`` or ``solve``; the only allowed outcome besides a
well-formed solution is ``ProblemError``.

``fuzz_chunk`` runs trials ``start … start + size − 1`` of a seeded plan from
their own generator (``default_rng([seed, chunk])``), so a long fuzz can be
split into chunks that run in any order, on any worker, and be resumed.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..exceptions import ProblemError
from ..fallback import null_rows_as_zero
from ..problem import ICBFProblem
from ..registry import available_solvers, solve
from ..tolerances import FEASIBILITY_TOL, RESIDUAL_ROUNDING
from .exact import exact_optimum
from .reference import kkt_residual, reference_solution

__all__ = [
    "EXACT_SOLVERS",
    "DISHONEST_ERROR",
    "FUZZ_KKT_TOL",
    "FuzzCounts",
    "TIME_LIMIT_GRACE",
    "agreement_tol",
    "bad_input_case",
    "bad_input_trial",
    "check_solution",
    "fuzz_chunk",
    "random_problem",
    "run_fuzz",
    "trial",
]

EXACT_SOLVERS = ("daqp_direct", "quadprog", "closed_form")
"""Back-ends exact up to round-off: held to 1e-8 agreement with the reference."""

FUZZ_KKT_TOL = 1e-5
"""KKT residual (``kkt_residual(...).worst`` on the full QP) above which an optimal claim
is dishonest. Looser than ``OPTIMALITY_TOL``: a different scaling of the same test."""

DISHONEST_ERROR = 1e-5
"""Error (as in ``agreement_tol``) beyond which a claim that also fails the KKT check
counts as dishonest rather than as a disagreement (the solver study's accuracy bar)."""

TIME_LIMIT_GRACE = 0.25
"""Seconds past its ``time_limit`` after which a ``solve`` call counts as over the limit: a
native limit is checked once per iteration, a failed solve is labelled by one small LP
(``hard_feasible``) after it, and a worker process killed on time-out is restarted by the
next call (docs/reliability.md, "Time limits"); on a shared machine a call may also wait
for a core."""

FAILURES = ("nan", "dishonest", "disagree", "wrong_infeasible", "raised", "over_time_limit")
"""The counts that should all be zero."""

COUNTS = ("trials", "optimal", "within_tolerance", "exact_reference", *FAILURES)
"""Every count; ``exact_reference`` counts the claims judged against the exact rational
optimum (``solvers.study.exact``) because they missed the float64 reference by more than
the agreement bar (informational: such a claim then counts as nothing else when it
meets the bar against the exact optimum)."""


def agreement_tol(name: str) -> float:
    """Largest allowed ``‖v − v_ref‖∞ / max(1, ‖v_ref‖∞)`` for an optimal answer of ``name``."""
    return 1e-8 if name in EXACT_SOLVERS else 1e-6


@dataclass
class FuzzCounts:
    """Counts per back-end (see the module docstring), and up to ``keep`` examples of each
    failure kind as ``(kind, backend, repr(problem), message)``."""

    counts: dict[str, dict[str, int]] = field(default_factory=dict)
    examples: list[tuple[str, str, str, str]] = field(default_factory=list)
    keep: int = 20
    max_call_s: dict[str, float] = field(default_factory=dict)

    def add(self, name: str, kind: str, problem: Any = None, message: str = "") -> None:
        row = self.counts.setdefault(name, dict.fromkeys(COUNTS, 0))
        row[kind] += 1
        informational = ("trials", "optimal", "exact_reference")
        if kind not in informational and len(self.examples) < self.keep:
            self.examples.append((kind, name, _describe(problem), message[:300]))

    def timed(self, name: str, seconds: float) -> None:
        """Record the wall time (s) of one ``solve`` call of back-end ``name``."""
        self.max_call_s[name] = max(self.max_call_s.get(name, 0.0), float(seconds))

    def total(self, kind: str) -> int:
        """Sum of one count over every back-end."""
        return sum(row.get(kind, 0) for row in self.counts.values())

    def failures(self) -> int:
        """Every count that should be zero (``FAILURES``), summed."""
        return sum(self.total(k) for k in FAILURES)

    def merge(self, other: FuzzCounts) -> None:
        """Add ``other``'s counts, examples (up to ``keep``) and largest call times to these."""
        for name, row in other.counts.items():
            mine = self.counts.setdefault(name, dict.fromkeys(COUNTS, 0))
            for kind, value in row.items():
                mine[kind] = mine.get(kind, 0) + int(value)
        room = max(self.keep - len(self.examples), 0)
        self.examples.extend(other.examples[:room])
        for name, seconds in other.max_call_s.items():
            self.timed(name, seconds)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready: ``{"counts", "totals", "max_call_s", "examples"}``."""
        return {
            "counts": self.counts,
            "totals": {k: self.total(k) for k in COUNTS},
            "max_call_s": {k: round(v, 4) for k, v in sorted(self.max_call_s.items())},
            "examples": [list(e) for e in self.examples],
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any], keep: int = 20) -> FuzzCounts:
        """The counts ``as_dict`` wrote (e.g. read back from a JSON file to resume).

        Raises
        ------
        ProblemError
            If ``data`` lacks ``counts`` or a row is not a mapping of ints.
        """
        try:
            counts = {
                str(name): {str(k): int(v) for k, v in row.items()}
                for name, row in data["counts"].items()
            }
            examples = [tuple(str(x) for x in e) for e in data.get("examples", [])]
            times = {str(k): float(v) for k, v in data.get("max_call_s", {}).items()}
        except (KeyError, AttributeError, TypeError, ValueError) as exc:
            raise ProblemError(f"data is not a FuzzCounts.as_dict() mapping: {exc}") from exc
        return cls(counts, examples[:keep], keep, times)  # type: ignore[arg-type]


def _describe(problem: Any) -> str:
    if not isinstance(problem, ICBFProblem):
        return repr(problem)[:400]
    return (
        f"ICBFProblem(p={problem.p.tolist()!r}, q={problem.q.tolist()!r}, "
        f"soft={problem.soft.tolist()!r}, v_lb={problem.lower.tolist()!r}, "
        f"v_ub={problem.upper.tolist()!r}, slack_weight={problem.slack_weight!r}, "
        f"slack_mode={problem.slack_mode!r})"
    )


def _scale(rng: np.random.Generator) -> float:
    """A magnitude: mostly O(1), sometimes tiny or huge."""
    u = rng.random()
    if u < 0.6:
        return 1.0
    if u < 0.8:
        return float(10.0 ** rng.uniform(-8, 8))
    return float(10.0 ** rng.choice([-150.0, -30.0, -12.0, 12.0, 30.0, 150.0]))


def random_problem(rng: np.random.Generator, max_k: int = 4, max_m: int = 4) -> ICBFProblem:
    """One valid filter QP: k ≤ max_k rows, m ≤ max_m inputs, mixed soft rows and bounds.

    Scales are mostly O(1), sometimes 1e±8 or 1e±150 (per row and per argument),
    with occasional exact zeros, duplicated or opposite rows and infinite bounds.
    """
    k, m = int(rng.integers(1, max_k + 1)), int(rng.integers(1, max_m + 1))
    p = rng.normal(size=(k, m)) * np.array([_scale(rng) for _ in range(k)])[:, None]
    if rng.random() < 0.1:
        p[rng.integers(k), rng.integers(m)] = 0.0
    if k > 1 and rng.random() < 0.15:
        p[1] = -p[0] if rng.random() < 0.5 else p[0]
    q = rng.normal(size=k) * _scale(rng)
    soft = rng.random(k) < 0.3 if rng.random() < 0.5 else None
    kwargs: dict[str, Any] = {}
    if rng.random() < 0.5:
        # mostly wide enough for the rows (v* ~ q/‖p‖), sometimes tight
        reach = float(np.max(np.abs(q) / np.maximum(np.abs(p).max(axis=1), 1e-300)))
        reach = reach if math.isfinite(reach) and rng.random() < 0.7 else _scale(rng)
        width = reach * rng.uniform(0.5, 4.0, m)
        lo = -width * rng.uniform(0.0, 1.0, m)
        hi = width * rng.uniform(0.0, 1.0, m)
        lo[rng.random(m) < 0.2] = -np.inf
        hi[rng.random(m) < 0.2] = np.inf
        kwargs.update(v_lb=lo, v_ub=hi)
    if rng.random() < 0.1:
        u = rng.normal(size=m)
        kwargs.update(u=u, dt=0.05, u_lb=u - 1.0 - rng.random(m), u_ub=u + 1.0 + rng.random(m))
    return ICBFProblem(
        p,
        q,
        soft=soft,
        slack_weight=float(10.0 ** rng.uniform(0, 6)),
        slack_mode="penalty" if rng.random() < 0.3 else "exact",
        **kwargs,
    )


_BAD_VALUES = (math.nan, math.inf, -math.inf, 1e300, -1e300, 1e-300, 0.0)
_ARGUMENTS = ("p", "q", "v_lb", "v_ub", "u", "phi", "dt", "u_lb", "u_ub", "slack_weight")


def bad_input_case(rng: np.random.Generator) -> dict[str, Any]:
    """Keyword arguments for ``ICBFProblem`` with one argument holding NaN, ±inf, huge or tiny."""
    k, m = int(rng.integers(1, 4)), int(rng.integers(1, 4))
    kwargs: dict[str, Any] = dict(
        p=rng.normal(size=(k, m)),
        q=rng.normal(size=k),
        v_lb=-np.ones(m),
        v_ub=np.ones(m),
        u=np.zeros(m),
        phi=np.zeros(m),
        dt=0.1,
        u_lb=-2.0 * np.ones(m),
        u_ub=2.0 * np.ones(m),
        slack_weight=1e4,
        soft=rng.random(k) < 0.5,
    )
    name = _ARGUMENTS[int(rng.integers(len(_ARGUMENTS)))]
    value = _BAD_VALUES[int(rng.integers(len(_BAD_VALUES)))]
    if np.ndim(kwargs[name]) == 0:
        kwargs[name] = value
    else:
        arr = np.array(kwargs[name], dtype=float)
        arr.flat[int(rng.integers(arr.size))] = value
        kwargs[name] = arr
    return kwargs


def check_solution(name: str, problem: ICBFProblem, sol: Any, ref: Any, counts: FuzzCounts) -> None:
    """Count what is wrong with ``sol`` (from back-end ``name``) against reference ``ref``."""
    v, s = np.asarray(sol.v, dtype=float), np.asarray(sol.slack, dtype=float)
    if not (np.all(np.isfinite(v)) and np.all(np.isfinite(s))):
        counts.add(name, "nan", problem, sol.message)
        return
    if not sol.optimal:
        return
    counts.add(name, "optimal")
    # the rows as the library reads them: a hard row with ‖p_i‖² ≤ P_NORM_EPS and q_i within
    # tolerance holds for every v (as for the reference)
    read = null_rows_as_zero(problem)
    hard = ~read.soft
    with np.errstate(over="ignore", invalid="ignore"):
        short = (read.q - read.p @ v)[hard]  # the honesty rule's measure (solvers.certify)
        rounding = RESIDUAL_ROUNDING * (np.abs(read.p[hard]) @ np.abs(v))
        rounding = np.where(np.isfinite(rounding), rounding, 0.0)
    short = np.where(short > 0.0, np.maximum(short - rounding, 0.0), short)
    row_gap = short / (1.0 + np.abs(read.q[hard]))
    box = np.maximum(problem.lower - v, v - problem.upper)
    bad = max(float(np.max(row_gap, initial=0.0)), float(np.max(box, initial=0.0)))
    if not ref.feasible:
        if bad <= FEASIBILITY_TOL and np.all(s >= 0):
            # infeasible by less than the point tolerance: the claimed point holds every row
            # to FEASIBILITY_TOL, which is what an optimal status promises (docs/reliability.md)
            counts.add(
                name, "within_tolerance", problem, f"infeasible problem, point off by {bad:.3g}"
            )
        else:
            counts.add(name, "wrong_infeasible", problem, f"{sol.status}: {sol.message}")
        return
    if bad > FEASIBILITY_TOL or np.any(s < 0):
        counts.add(name, "dishonest", problem, f"infeasible by {bad:.3g}")
        return
    if ref.trusted and np.all(np.isfinite(ref.v)):
        err = float(np.abs(v - ref.v).max()) / max(1.0, float(np.abs(ref.v).max()))
        if err > agreement_tol(name):
            # the reference solved the exact mode's effective problem; judge the claim on it
            from .reference import effective_problem

            eff = effective_problem(problem)
            w = np.concatenate([v, eff.minimal_slack(v)[eff.soft]])
            ref_obj = ref.objective
            exact = exact_optimum(
                null_rows_as_zero(eff), [w, np.concatenate([ref.v, ref.slack[eff.soft]])]
            )
            if exact is not None:
                # the float64 reference may be the one that is off: judge on the exact optimum
                counts.add(name, "exact_reference")
                v_exact = exact[: eff.m]
                err = float(np.abs(v - v_exact).max()) / max(1.0, float(np.abs(v_exact).max()))
                if err <= agreement_tol(name):
                    return
                ref_obj = eff.objective(v_exact, eff.minimal_slack(v_exact))
            kkt = kkt_residual(eff.matrices(), w).worst
            obj = eff.objective(v, eff.minimal_slack(v))
            if obj <= ref_obj * (1.0 + 1e-9) + 1e-12:
                kind = "within_tolerance"  # feasible to tolerance and no worse than the optimum
            elif err > DISHONEST_ERROR and kkt > FUZZ_KKT_TOL:
                kind = "dishonest"
            else:
                kind = "disagree"
            counts.add(name, kind, problem, f"error {err:.3g}, KKT {kkt:.3g} ({sol.status})")


def run_fuzz(
    n_problems: int,
    seed: int = 0,
    solvers: Iterable[str] | None = None,
    bad_input_every: int = 10,
    time_limit: float = 1.0,
    progress: Callable[[int], None] | None = None,
    grace: float = TIME_LIMIT_GRACE,
) -> tuple[FuzzCounts, float]:
    """Draw ``n_problems`` problems (seeded) and check every back-end on each.

    Every ``bad_input_every``-th trial is a bad-input trial instead. Returns
    the counts and the wall time (s). ``progress`` is called with 1 per trial;
    ``grace`` (s) is how late a call may return before it counts as over its limit.
    """
    names = list(available_solvers() if solvers is None else solvers)
    rng = np.random.default_rng(seed)
    counts = FuzzCounts()
    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for i in range(n_problems):
            if bad_input_every and i % bad_input_every == bad_input_every - 1:
                bad_input_trial(rng, names, counts, time_limit, grace)
            else:
                trial(random_problem(rng), names, counts, time_limit, grace)
            if progress is not None:
                progress(1)
    return counts, time.perf_counter() - start


def fuzz_chunk(spec: dict[str, Any]) -> dict[str, Any]:
    """Run one chunk of a seeded fuzz plan; a module-level task for ``solvers.executors``.

    Parameters
    ----------
    spec : dict
        ``seed`` and ``chunk`` (the generator is ``default_rng([seed, chunk])``),
        ``start`` and ``size`` (the trials' global indices: trial ``i`` is a
        bad-input trial when ``i % bad_input_every == bad_input_every − 1``),
        ``solvers`` (names), ``bad_input_every`` (0: none), ``time_limit`` (s)
        and optionally ``grace`` (s, default ``TIME_LIMIT_GRACE``).

    Returns
    -------
    dict
        ``FuzzCounts.as_dict()`` of the chunk, with its ``size`` and ``wall_s``.

    Notes
    -----
    ``reset_solver_state()`` runs first, so a chunk's answers do not depend on
    what its worker solved before (osqp_direct's warm start).
    """
    from ..registry import reset_solver_state
    from .measure import silenced_c_stdout

    for key in ("seed", "chunk", "start", "size", "solvers", "bad_input_every", "time_limit"):
        if key not in spec:
            raise ProblemError(f"spec must have a {key!r} entry, got keys {sorted(spec)}")
    size, start, every = int(spec["size"]), int(spec["start"]), int(spec["bad_input_every"])
    if size < 1 or start < 0 or every < 0:
        raise ProblemError(
            f"spec needs size >= 1, start >= 0, bad_input_every >= 0, got {size}, {start}, {every}"
        )
    names = list(spec["solvers"])
    time_limit = spec["time_limit"]
    grace = float(spec.get("grace", TIME_LIMIT_GRACE))
    rng = np.random.default_rng([int(spec["seed"]), int(spec["chunk"])])
    counts = FuzzCounts()
    reset_solver_state()
    begin = time.perf_counter()
    with silenced_c_stdout(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for i in range(start, start + size):
            if every and i % every == every - 1:
                bad_input_trial(rng, names, counts, time_limit, grace)
            else:
                trial(random_problem(rng), names, counts, time_limit, grace)
    out = counts.as_dict()
    out.update(size=size, wall_s=round(time.perf_counter() - begin, 3))
    return out


def trial(
    problem: ICBFProblem,
    names: list[str],
    counts: FuzzCounts,
    time_limit: float | None,
    grace: float = TIME_LIMIT_GRACE,
) -> None:
    """Solve ``problem`` with every back-end in ``names`` and count against the reference.

    Each call's wall time is recorded (``FuzzCounts.timed``); one that returns
    more than ``grace`` seconds after ``time_limit`` counts as ``over_time_limit``.
    """
    try:
        ref = reference_solution(problem)
    except Exception as exc:  # the reference itself failed: a finding, not a crash
        counts.add("reference", "raised", problem, f"{type(exc).__name__}: {exc}")
        return
    for name in names:
        counts.add(name, "trials")
        start, cpu = time.perf_counter(), time.thread_time()
        try:
            try:
                sol = solve(problem, name, time_limit=time_limit)
            finally:
                seconds = time.perf_counter() - start
                counts.timed(name, seconds)
                if time_limit is not None and seconds > time_limit + grace:
                    # the CPU time of this thread tells a slow call from one that waited
                    # for a core (a worker process's CPU time is not in it)
                    note = (
                        f"{seconds:.3f} s wall, {time.thread_time() - cpu:.3f} s CPU in the "
                        f"calling thread, limit {time_limit} s"
                    )
                    counts.add(name, "over_time_limit", problem, note)
        except ProblemError as exc:
            if not (name == "closed_form" and not problem.closed_form_applies):
                counts.add(name, "raised", problem, f"ProblemError: {exc}")
            continue
        except Exception as exc:
            counts.add(name, "raised", problem, f"{type(exc).__name__}: {exc}")
            continue
        check_solution(name, problem, sol, ref, counts)


def bad_input_trial(
    rng: np.random.Generator,
    names: list[str],
    counts: FuzzCounts,
    time_limit: float | None,
    grace: float = TIME_LIMIT_GRACE,
) -> None:
    """Build a problem from ``bad_input_case``: a ProblemError, or an accepted problem
    that is then solved and checked like any other trial."""
    kwargs = bad_input_case(rng)
    try:
        problem = ICBFProblem(**kwargs)
    except ProblemError:
        counts.add("ICBFProblem", "trials")
        return
    except Exception as exc:
        counts.add("ICBFProblem", "raised", kwargs, f"{type(exc).__name__}: {exc}")
        return
    counts.add("ICBFProblem", "trials")
    trial(problem, names, counts, time_limit, grace)
