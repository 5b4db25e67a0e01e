"""Plug-ins: a user's plain functions as the filter's protocols, and their checks.

- ``FunctionBarrier(h)``: a callable ``h(x (n,), u (m,)) -> (k,)`` as a ``Barrier``.
  Numpy functions get their gradients by central differences,
  ``∂h/∂z_j ≈ (h(z + ε e_j) − h(z − ε e_j)) / (2ε)`` with ``ε = eps·max(1, |z_j|)``
  (default eps = 1e-6: truncation error O(ε²·h‴), rounding O(δ/ε) with δ ≈ 1e-16·|h|,
  so about 1e-10 relative for smooth h of unit scale); functions of torch tensors
  (``differentiation="autograd"``) get exact ones by autograd.
- ``check_gradients(barrier, x, u)``: a barrier's own gradients against central
  differences of its values (the largest absolute difference).
- ``check_barrier`` / ``check_dynamics`` / ``check_law``: evaluate a plug-in once at
  a probe point and raise ``ProblemError`` naming the protocol method and the shape
  that was expected, when the object, its return type or its shape is wrong.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from solvers.exceptions import ProblemError

from .protocols import BarrierRows

__all__ = [
    "DIFFERENTIATION",
    "FunctionBarrier",
    "check_barrier",
    "check_dynamics",
    "check_gradients",
    "check_law",
    "central_jacobian",
]

DIFFERENTIATION = ("central", "autograd")


def central_jacobian(fn: Any, z: np.ndarray, eps: float) -> np.ndarray:
    """Central-difference Jacobian (k, d) of ``fn(z (d,)) -> (k,)`` at z, with the
    relative step ``ε_j = eps·max(1, |z_j|)``."""
    z = np.asarray(z, dtype=float)
    columns = []
    for j in range(z.size):
        step = eps * max(1.0, abs(float(z[j])))
        dz = np.zeros_like(z)
        dz[j] = step
        plus = np.asarray(fn(z + dz), dtype=float).reshape(-1)
        minus = np.asarray(fn(z - dz), dtype=float).reshape(-1)
        columns.append((plus - minus) / (2.0 * step))
    return np.stack(columns, axis=-1)


class FunctionBarrier:
    """A plain callable ``h(x, u) -> (k,)`` (h_i ≥ 0 safe) as a ``Barrier``.

    Parameters
    ----------
    h : callable
        ``h(x (n,), u (m,)) -> (k,)`` (a scalar counts as k = 1). With
        ``differentiation="autograd"``, h takes and returns torch tensors of the
        same shapes and must be differentiable by autograd.
    differentiation : {"central", "autograd"}
        How ∂h/∂x (k, n) and ∂h/∂u (k, m) are computed: central differences of the
        numpy function (2(n + m) extra evaluations per step) or torch autograd
        (one backward pass per row).
    eps : float
        Relative step of the central differences (see the module docstring).

    Examples
    --------
    >>> import numpy as np, safefilter as sf
    >>> barrier = sf.FunctionBarrier(lambda x, u: np.array([1.0 - x @ x - 0.1 * u @ u]))
    >>> barrier.rows(np.zeros(2), np.ones(2)).dh_du
    array([[-0.2, -0.2]])
    """

    def __init__(self, h: Any, *, differentiation: str = "central", eps: float = 1e-6) -> None:
        if not callable(h):
            raise ProblemError(f"FunctionBarrier h must be a callable h(x, u), got {h!r}")
        if differentiation not in DIFFERENTIATION:
            raise ProblemError(
                f"differentiation must be one of {DIFFERENTIATION}, got {differentiation!r}"
            )
        eps = float(eps)
        if not (np.isfinite(eps) and 0.0 < eps < 1.0):
            raise ProblemError(f"eps must be a finite float in (0, 1), got {eps!r}")
        self.h = h
        self.differentiation = differentiation
        self.eps = eps

    def values(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """h (k,) at one (x, u), no gradients."""
        if self.differentiation == "autograd":
            import torch

            with torch.no_grad():
                xt = torch.as_tensor(x, dtype=torch.float64)
                out = self.h(xt, torch.as_tensor(u, dtype=torch.float64))
            return _as_rows(out.detach().numpy())
        return _as_rows(self.h(x, u))

    def rows(self, x: np.ndarray, u: np.ndarray) -> BarrierRows:
        """h (k,), dh_dx (k, n), dh_du (k, m) at one (x, u)."""
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        if self.differentiation == "autograd":
            return self._autograd_rows(x, u)
        h = self.values(x, u)
        dh_dx = central_jacobian(lambda z: self.values(z, u), x, self.eps).reshape(h.size, x.size)
        dh_du = central_jacobian(lambda z: self.values(x, z), u, self.eps).reshape(h.size, u.size)
        return BarrierRows(h, dh_dx, dh_du)

    def _autograd_rows(self, x: np.ndarray, u: np.ndarray) -> BarrierRows:
        import torch

        xt = torch.as_tensor(x, dtype=torch.float64).requires_grad_(True)
        ut = torch.as_tensor(u, dtype=torch.float64).requires_grad_(True)
        out = self.h(xt, ut)
        if not isinstance(out, torch.Tensor):
            raise ProblemError(
                "FunctionBarrier(differentiation='autograd') needs h(x, u) to return a torch "
                f"tensor, got {type(out).__name__}"
            )
        if out.dim() > 1:
            raise ProblemError(
                f"FunctionBarrier h(x, u) must return a scalar or (k,), got {tuple(out.shape)}"
            )
        h = out.reshape(-1)
        grads_x, grads_u = [], []
        for i in range(h.numel()):
            gx, gu = torch.autograd.grad(
                h[i], (xt, ut), retain_graph=True, allow_unused=True, materialize_grads=True
            )
            grads_x.append(gx.detach().numpy())
            grads_u.append(gu.detach().numpy())
        return BarrierRows(
            h.detach().numpy().astype(float),
            np.stack(grads_x).astype(float),
            np.stack(grads_u).astype(float),
        )

    def __repr__(self) -> str:
        return f"FunctionBarrier({self.h!r}, differentiation={self.differentiation!r})"


def _as_rows(value: Any) -> np.ndarray:
    """A scalar or (k,) value of h(x, u) as a float (k,) array."""
    h = np.asarray(value, dtype=float)
    if h.ndim > 1:
        raise ProblemError(f"FunctionBarrier h(x, u) must return a scalar or (k,), got {h.shape}")
    return h.reshape(-1)


def _shape_error(what: str, expected: str, got: Any) -> ProblemError:
    return ProblemError(f"{what} must return {expected}, got {got}")


def check_barrier(barrier: Any, x: np.ndarray, u: np.ndarray) -> BarrierRows:
    """Evaluate ``barrier.rows(x, u)`` once and check it against the ``Barrier`` protocol.

    Returns the rows; raises ``ProblemError`` when ``barrier`` has no ``rows``
    method, ``rows`` returns something other than a ``BarrierRows``, or its shapes
    are not h (k,), dh_dx (k, n), dh_du (k, m).
    """
    if not callable(getattr(barrier, "rows", None)):
        hint = (
            "; wrap a plain function h(x, u) -> (k,) in sf.FunctionBarrier(h)"
            if callable(barrier)
            else ""
        )
        raise ProblemError(
            f"barrier must follow the Barrier protocol (a method rows(x, u) -> BarrierRows), "
            f"got {type(barrier).__name__}{hint}"
        )
    rows = barrier.rows(x, u)
    if not isinstance(rows, BarrierRows):
        raise _shape_error("barrier.rows(x, u)", "a safefilter.BarrierRows", type(rows).__name__)
    n, m = x.size, u.size
    h = np.asarray(rows.h)
    k = h.shape[0] if h.ndim == 1 else -1
    dx, du = np.asarray(rows.dh_dx).shape, np.asarray(rows.dh_du).shape
    if k <= 0 or dx != (k, n) or du != (k, m):
        raise _shape_error(
            "barrier.rows(x, u)",
            f"h (k,), dh_dx (k, {n}), dh_du (k, {m})",
            f"h {h.shape}, dh_dx {dx}, dh_du {du}",
        )
    return rows


def check_dynamics(dynamics: Any, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Evaluate ``dynamics(x, u)`` once; it must be callable and return (n,)."""
    if not callable(dynamics):
        raise ProblemError(
            f"dynamics must follow the Dynamics protocol (a callable F(x, u) -> (n,)), got "
            f"{type(dynamics).__name__}"
        )
    f = np.asarray(dynamics(x, u))
    if f.shape != (x.size,):
        raise _shape_error("dynamics(x, u)", f"shape ({x.size},)", f.shape)
    return f


def check_law(law: Any, x: np.ndarray, u: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Evaluate ``law(x, u, f)`` once; it must be callable and return (m,)."""
    if not callable(law):
        raise ProblemError(
            f"law must follow the IntegralLaw protocol (a callable φ(x, u, f) -> (m,)), got "
            f"{type(law).__name__}"
        )
    phi = np.asarray(law(x, u, f))
    if phi.shape != (u.size,):
        raise _shape_error("law(x, u, f)", f"shape ({u.size},)", phi.shape)
    return phi


def check_gradients(barrier: Any, x: Any, u: Any, *, eps: float = 1e-6) -> dict[str, float]:
    """Compare ``barrier.rows(x, u)``'s gradients with central differences of its values.

    Parameters
    ----------
    barrier : Barrier
        Its values come from ``barrier.values(x, u)`` where it has one, else from
        ``barrier.rows(x, u).h``.
    x : (n,) array
    u : (m,) array
    eps : float
        Relative step of the differences (see the module docstring).

    Returns
    -------
    dict
        ``{"dh_dx": e_x, "dh_du": e_u, "max": max(e_x, e_u)}``: the largest absolute
        difference of each gradient, in units of h per unit of x or u. For a smooth
        barrier of unit scale expect about 1e-8 or less.
    """
    x = np.asarray(x, dtype=float).reshape(-1)
    u = np.asarray(u, dtype=float).reshape(-1)
    rows = check_barrier(barrier, x, u)
    values = getattr(barrier, "values", None) or (lambda a, b: barrier.rows(a, b).h)
    k = np.asarray(rows.h).size
    fd_x = central_jacobian(lambda z: values(z, u), x, eps).reshape(k, x.size)
    fd_u = central_jacobian(lambda z: values(x, z), u, eps).reshape(k, u.size)
    e_x = float(np.max(np.abs(fd_x - rows.dh_dx))) if fd_x.size else 0.0
    e_u = float(np.max(np.abs(fd_u - rows.dh_du))) if fd_u.size else 0.0
    return {"dh_dx": e_x, "dh_du": e_u, "max": max(e_x, e_u)}
