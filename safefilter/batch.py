"""N filter steps in one call: ``step_batch(filt, X, U)`` (docs/design.md §1, §2.2).

Each row i gives what ``filt.step(X[i], U[i])`` gives, guards included, with one rule
for the per-filter state a single step carries — the guards' warm-start fractions
(``ICBFFilter(warm_start=True)``, docs/design.md §2.2):

    every row starts from the filter's current fractions, and the batch leaves them
    as they were.

So after ``filt.reset()`` every row is the step of a freshly reset filter, and a batch
never depends on the order of its rows. (Where a guard's test is monotone along the
step, the fraction changes the number of evaluations only, not the answer.)

Two ways to run it:

- any ``ICBFFilter``: the rows are stepped one after the other by ``filt.step`` (the
  fractions restored before each row), so every model, guard and fallback is the
  filter's own;
- an object with ``step_many(X, U)`` — ``learning.export.compile_filter(filt)``, the
  learned closed-form step generated as C — runs the rows in compiled chunks on every
  core.

X and U may be numpy arrays or torch tensors; the next inputs come back in the type,
dtype (and device) of U. Computation is in float64.

``filter_batch(filt, X, U_nominal, U_held)`` is the same for ``ICBFFilter.filter``: N
environments, each with its own held input, tracking its own nominal input with
``φ = −K(u − u_nominal)``; a row whose held input is NaN starts an episode (it starts
from its nominal input moved into the input set, as ``filter`` after ``reset()``).
It is what ``safefilter.gym.SafeVectorActionWrapper`` calls for a vector env.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import numpy as np

from solvers.exceptions import ProblemError

__all__ = ["BatchResult", "COMPILED_STATUS", "filter_batch", "step_batch"]

COMPILED_STATUS = {
    0: "solved",
    1: "infeasible",
    2: "solver-failed",
    3: "solver-failed",
    4: "solver-failed",
}
"""``step_many``'s status codes as ``solvers.Status`` values (2: a model value was
NaN/inf; 3, 4: x or u was not finite)."""


@dataclass(frozen=True, eq=False)
class BatchResult:
    """N steps.

    Attributes
    ----------
    u_next : (N, m) array or tensor
        The next inputs, in the type and dtype of ``U``.
    status : (N,) array of str
        Each row's ``FilterResult.status`` value (``solvers.Status``: "solved",
        "infeasible", "solver-failed", ...).
    guarded : (N,) bool array
        True where a guard changed the row's step.
    """

    u_next: Any
    status: np.ndarray
    guarded: np.ndarray


def _as_numpy(name: str, value: Any) -> np.ndarray:
    if type(value).__module__.startswith("torch"):
        value = value.detach().cpu().numpy()
    array = np.asarray(value, dtype=float)
    if array.ndim != 2:
        raise ProblemError(f"{name} must have shape (N, ·), got {array.shape}")
    return array


def _like(u_next: np.ndarray, U: Any) -> Any:
    if type(U).__module__.startswith("torch"):
        import torch

        return torch.as_tensor(u_next, dtype=U.dtype, device=U.device)
    dtype = np.asarray(U).dtype
    return u_next.astype(dtype if np.issubdtype(dtype, np.floating) else float, copy=False)


def step_batch(filt: Any, X: Any, U: Any) -> BatchResult:
    """The steps of ``filt`` at the rows of X (N, n) and U (N, m) (see the module doc).

    Parameters
    ----------
    filt : ICBFFilter, or an object with ``step_many`` (a compiled filter)
        The filter; its ``law`` gives φ, as in ``ICBFFilter.step``.
    X : (N, n) array or tensor
        States.
    U : (N, m) array or tensor
        Current inputs.

    Returns
    -------
    BatchResult
        Next inputs (N, m), statuses (N,) and guard flags (N,).
    """
    x, u = _as_numpy("X", X), _as_numpy("U", U)
    if x.shape[0] != u.shape[0]:
        raise ProblemError(f"X and U must have the same number of rows, got {x.shape}, {u.shape}")
    many = getattr(filt, "step_many", None)
    if callable(many):
        u_next, codes, guarded = many(x, u)
        status = np.array([COMPILED_STATUS[int(c)] for c in codes], dtype=object)
        if x.shape[0] and np.any(codes >= 2):  # the fallbacks' results come from filt.step
            for row in np.flatnonzero(codes >= 2).tolist():
                u_next[row], status[row], guarded[row] = _one(filt, x[row], u[row])
        return BatchResult(_like(u_next, U), status.astype(str), guarded.astype(bool))
    step = getattr(filt, "step", None)
    if not callable(step):
        raise ProblemError(f"filt must be an ICBFFilter or a compiled filter, got {filt!r}")
    N = x.shape[0]
    m = u.shape[1]
    u_next = np.empty((N, m))
    status = np.empty(N, dtype=object)
    guarded = np.zeros(N, dtype=bool)
    for i in range(N):
        u_next[i], status[i], guarded[i] = _one(filt, x[i], u[i])
    return BatchResult(_like(u_next, U), status.astype(str), guarded)


def filter_batch(filt: Any, X: Any, U_nominal: Any, U_held: Any) -> BatchResult:
    """N ``filt.filter`` steps, one per environment, each with its own held input.

    Row i gives what ``filt.filter(X[i], U_nominal[i])`` gives when the filter holds
    ``U_held[i]``: one step of ``u̇ = −K(u − u_nominal) + v*`` from u = U_held[i]
    (K = ``filt.tracking_gain``), guards included, from the filter's current
    warm-start fractions. A row of ``U_held`` that is all NaN is a new episode: the
    step starts from ``U_nominal[i]`` moved into the input set (``filter`` after
    ``reset()``). The filter's own held input and fractions are left as they were.

    Parameters
    ----------
    filt : ICBFFilter
        The filter (its ``filter`` method).
    X : (N, n) array or tensor
        States.
    U_nominal : (N, m) array or tensor
        Nominal inputs (an agent's actions).
    U_held : (N, m) array or tensor
        The inputs each environment holds (applied at the previous step); NaN rows
        start an episode.

    Returns
    -------
    BatchResult
        ``u_next`` (N, m): the new held inputs, to apply for the next Δt (in the type
        and dtype of ``U_nominal``); statuses (N,); guard flags (N,).

    Raises
    ------
    ProblemError
        On shapes that do not match, a row of ``U_held`` partly NaN, or what
        ``filt.filter`` raises for a row (its index named).
    """
    x, nominal = _as_numpy("X", X), _as_numpy("U_nominal", U_nominal)
    held = _as_numpy("U_held", U_held)
    if not (x.shape[0] == nominal.shape[0] == held.shape[0]):
        raise ProblemError(
            f"X, U_nominal and U_held must have the same number of rows, got {x.shape}, "
            f"{nominal.shape}, {held.shape}"
        )
    if held.shape != nominal.shape:
        raise ProblemError(
            f"U_held must have the shape of U_nominal {nominal.shape}, got {held.shape}"
        )
    fresh = np.isnan(held)
    partly = fresh.any(axis=1) & ~fresh.all(axis=1)
    if np.any(partly):
        raise ProblemError(
            f"each row of U_held must be finite or all NaN (a new episode); rows "
            f"{np.flatnonzero(partly)[:5].tolist()} are partly NaN"
        )
    one = getattr(filt, "filter", None)
    if not callable(one) or not hasattr(filt, "_applied"):
        raise ProblemError(f"filt must be an ICBFFilter (with filter()), got {filt!r}")
    N = x.shape[0]
    u_next = np.empty(nominal.shape)
    status = np.empty(N, dtype=object)
    guarded = np.zeros(N, dtype=bool)
    saved = (filt._applied, copy.copy(filt._hints))
    try:
        for i in range(N):
            filt._applied = None if fresh[i].all() else held[i].copy()
            filt._hints = copy.copy(saved[1])
            try:
                u_next[i], result = one(x[i], nominal[i])
            except ProblemError as err:
                raise ProblemError(f"row {i}: {err}") from err
            status[i] = str(getattr(result.status, "value", result.status))
            guarded[i] = bool(result.guarded)
    finally:
        filt._applied, filt._hints = saved
    return BatchResult(_like(u_next, U_nominal), status.astype(str), guarded)


def _one(filt: Any, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, str, bool]:
    """One row by ``filt.step`` from the filter's current fractions, which are restored
    (a compiled filter's and those of the numpy filter it answers fallbacks with)."""
    holders: list[Any] = [
        h for h in (filt, getattr(filt, "reference", None)) if hasattr(h, "_hints")
    ]
    saved = [(h, copy.copy(h._hints)) for h in holders]
    try:
        u_next, result = filt.step(x, u)
    finally:
        for holder, hints in saved:
            holder._hints = hints
    status = result.status
    return u_next, str(getattr(status, "value", status)), bool(result.guarded)
