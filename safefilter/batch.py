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
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import numpy as np

from solvers.exceptions import ProblemError

__all__ = ["BatchResult", "COMPILED_STATUS", "step_batch"]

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
