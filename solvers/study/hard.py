"""Deliberately hard filter QPs, seeded, in five labelled classes.

Each class stresses one thing a real filter meets at its edges:

``near_zero_p``
    ‖p‖ between 1e-7 and 1e-5 (‖p‖² straddles ``P_NORM_EPS`` = 1e-12): the
    barrier barely depends on u, so v* = q p/‖p‖² is huge or the row is
    (numerically) infeasible. Half the instances add a box bound on v.
``infeasible``
    Hard rows that contradict each other (``aᵀv ≥ 1`` and ``−aᵀv ≥ 1``), a
    hard row outside the box bounds, or an empty box (next-input bounds that
    the rate bound cannot reach). The right answer is the infeasible status.
``huge_slack``
    Soft rows with slack weight ρ = 1e6..1e8 (penalty mode) that conflict with
    a hard row or a bound, so the slack is needed and P is badly conditioned.
``bad_scaling``
    Feasible multi-row problems whose rows are each scaled by 10^U(−6, 6)
    (same feasible set, condition number up to 1e12), sometimes with bounds.
``near_degenerate``
    Nearly parallel rows (p₂ = p₁ + 1e-9·noise), duplicated rows, and rows
    through one vertex together with an active bound (degenerate multipliers).
"""

from __future__ import annotations

import numpy as np

from ..exceptions import ProblemError
from ..problem import ICBFProblem
from .instances import InstanceSet

__all__ = ["HARD_CLASSES", "hard_instances"]

HARD_CLASSES = ("near_zero_p", "infeasible", "huge_slack", "bad_scaling", "near_degenerate")


def _unit(rng: np.random.Generator, m: int) -> np.ndarray:
    a = rng.normal(size=m)
    return a / np.linalg.norm(a)


def _near_zero_p(rng: np.random.Generator, i: int) -> ICBFProblem:
    m = int(rng.integers(1, 4))
    p = _unit(rng, m) * 10.0 ** rng.uniform(-7, -5)
    q = rng.uniform(0.0, 1.0) if rng.random() < 0.8 else -rng.uniform(0.0, 1.0)
    if i % 2 == 0:
        return ICBFProblem(p=p, q=q)
    bound = 10.0 ** rng.uniform(0, 3)
    return ICBFProblem(p=p, q=q, v_lb=-bound, v_ub=bound)


def _infeasible(rng: np.random.Generator, i: int) -> ICBFProblem:
    m = int(rng.integers(2, 5))
    kind = i % 3
    if kind == 0:  # contradictory hard rows: aᵀv ≥ c and −aᵀv ≥ c with c > 0
        a = _unit(rng, m) * 10.0 ** rng.uniform(-2, 2)
        c = rng.uniform(0.1, 2.0)
        extra = rng.normal(size=(int(rng.integers(0, 3)), m))
        p = np.vstack([a, -a, extra])
        q = np.concatenate([[c, c], -np.abs(rng.normal(size=extra.shape[0]))])
        return ICBFProblem(p=p, q=q)
    if kind == 1:  # a hard row the box cannot satisfy
        a = _unit(rng, m)
        bound = rng.uniform(0.1, 1.0)
        q_out = float(np.abs(a).sum() * bound * rng.uniform(1.5, 10.0))
        return ICBFProblem(p=a, q=q_out, v_lb=-bound, v_ub=bound)
    # the next-input bound is out of reach within the rate bound: empty box
    u = rng.uniform(-1.0, 1.0, size=m)
    u[0] = 3.0
    rate = rng.uniform(0.5, 2.0)
    return ICBFProblem(
        p=_unit(rng, m),
        q=rng.normal(),
        v_lb=-rate,
        v_ub=rate,
        u=u,
        phi=np.zeros(m),
        dt=0.05,
        u_lb=-1.0,
        u_ub=1.0,
    )


def _huge_slack(rng: np.random.Generator, i: int) -> ICBFProblem:
    m = int(rng.integers(2, 4))
    rho = 10.0 ** rng.uniform(6, 8)
    a = _unit(rng, m)
    k_soft = int(rng.integers(1, 3))
    soft_p = np.vstack([-a + 0.1 * rng.normal(size=m) for _ in range(k_soft)])
    soft_q = rng.uniform(0.5, 2.0, size=k_soft)
    if i % 2 == 0:  # conflicts with a hard row pointing the other way
        p = np.vstack([a, soft_p])
        q = np.concatenate([[rng.uniform(0.5, 2.0)], soft_q])
        soft = np.array([False] + [True] * k_soft)
        return ICBFProblem(p=p, q=q, soft=soft, slack_weight=rho, slack_mode="penalty")
    bound = rng.uniform(0.05, 0.5)  # the box keeps v too small for the soft rows
    return ICBFProblem(
        p=soft_p * 10.0,
        q=soft_q * 10.0,
        soft=True,
        v_lb=-bound,
        v_ub=bound,
        slack_weight=rho,
        slack_mode="penalty",
    )


def _bad_scaling(rng: np.random.Generator, i: int) -> ICBFProblem:
    m = int(rng.integers(2, 5))
    k = int(rng.integers(2, 6))
    v0 = rng.normal(size=m)  # a strictly feasible point: every row holds at v0 by margin
    p = rng.normal(size=(k, m))
    q = p @ v0 - rng.uniform(0.01, 1.0, size=k)
    scale = 10.0 ** rng.uniform(-6, 6, size=k)
    p, q = p * scale[:, None], q * scale
    if i % 2 == 0:
        return ICBFProblem(p=p, q=q)
    bound = np.abs(v0) + rng.uniform(0.1, 2.0, size=m)
    return ICBFProblem(p=p, q=q, v_lb=-bound, v_ub=bound)


def _near_degenerate(rng: np.random.Generator, i: int) -> ICBFProblem:
    m = int(rng.integers(2, 4))
    kind = i % 3
    a = _unit(rng, m)
    c = rng.uniform(0.1, 2.0)
    if kind == 0:  # nearly parallel rows
        p = np.vstack([a, a + 1e-9 * rng.normal(size=m), rng.normal(size=m)])
        q = np.array([c, c + 1e-10 * rng.normal(), -abs(rng.normal())])
        return ICBFProblem(p=p, q=q)
    if kind == 1:  # exact duplicates (linearly dependent active rows)
        p = np.vstack([a, a, a])
        q = np.array([c, c, c])
        return ICBFProblem(p=p, q=q)
    # the minimum-norm point of a row sits exactly on a bound, with a second row through it
    v_star = a * c
    j = int(np.argmax(np.abs(v_star)))
    lo, hi = np.full(m, -np.inf), np.full(m, np.inf)
    if v_star[j] > 0:
        hi[j] = v_star[j]
    else:
        lo[j] = v_star[j]
    b = _unit(rng, m)
    return ICBFProblem(p=np.vstack([a, b]), q=np.array([c, b @ v_star]), v_lb=lo, v_ub=hi)


_MAKERS = {
    "near_zero_p": _near_zero_p,
    "infeasible": _infeasible,
    "huge_slack": _huge_slack,
    "bad_scaling": _bad_scaling,
    "near_degenerate": _near_degenerate,
}


def hard_instances(per_class: int = 100, seed: int = 0) -> InstanceSet:
    """``per_class`` seeded instances of each class in ``HARD_CLASSES``, interleaved.

    Parameters
    ----------
    per_class : int
        Instances per class (≥ 1).
    seed : int
        Seed of ``numpy.random.default_rng``; the same seed gives the same set.
    """
    if per_class < 1:
        raise ProblemError(f"per_class must be a positive int, got {per_class}")
    rng = np.random.default_rng(seed)
    problems, labels, sources = [], [], []
    for i in range(per_class):
        for name in HARD_CLASSES:
            problems.append(_MAKERS[name](rng, i))
            labels.append(name)
            sources.append(f"hard/{name}/{i}")
    meta = {
        "generator": "solvers.study.hard.hard_instances",
        "per_class": per_class,
        "seed": seed,
        "classes": list(HARD_CLASSES),
    }
    return InstanceSet("hard", problems, labels, sources, meta)
