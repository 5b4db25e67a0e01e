"""``Jet``: a batch of boxes pushed through torch code, value and Jacobian bounded together.

A ``Jet`` holds, for each of N boxes ``B_k ⊂ R^d`` (the cells of X × U, d = n + m),
an interval enclosure of a quantity ``y(z)`` over the box and, when tracked, an
interval enclosure of its Jacobian ``∂y/∂z`` (shape ``y.shape + (d,)``)::

    y(z) ∈ [lo, hi],   ∂y/∂z (z) ∈ [jlo, jhi]     for every z ∈ B_k.

It implements torch's ``__torch_function__`` protocol, so unmodified torch code
(``nn.Linear``, ``ReLU``, ``Tanh``, ``Softplus``, ``torch.cos``, ``cat``, indexing,
arithmetic, a user's own ``nn.Module``) runs on it: each operation's rule (in
``verification.bounds.rules``) maps enclosures of its arguments to an enclosure of
its result — interval arithmetic for the value (IBP), and the chain rule on
intervals for the Jacobian (forward-mode derivative bound propagation). ReLU's
derivative on a box is 0, 1 or the interval [0, 1] (the Clarke generalized
gradient at the kink), so the Jacobian bound of a piecewise-linear network
holds at every point, kinks included, and the mean-value form
``y(B) ⊂ y(c) + [J](B)·(B − c)`` is valid for it (Clarke's mean-value theorem).

A Jet over boxes with centres and radii also carries affine lower and upper bounds in
the base variables (``forms``, ``verification.bounds.affine``) and, for the result of a
Linear layer or an activation, how it came from its argument (``link``, for the
back-substitution of ``verification.bounds.backsub``); ``apply_rule`` intersects each
result's interval with its mean-value form and with its affine bounds.

Every rule rounds outward (``verification.bounds.intervals``). An operation
without a rule raises ``UnsupportedOperation`` naming it: nothing is bounded by
guesswork. Constants (a module's weights and buffers) are converted to float64,
exactly.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from solvers.exceptions import ProblemError

from . import affine, backsub
from . import intervals as iv
from .affine import Affine

__all__ = ["Decision", "Jet", "UnsupportedOperation", "RULES"]


class UnsupportedOperation(ProblemError):
    """Torch code called an operation that bound propagation has no sound rule for."""


RULES: dict[Any, Callable[..., Any]] = {}
"""torch function (or Tensor method) -> rule; filled by ``verification.bounds.rules``."""


class Decision:
    """A comparison of a ``Jet`` with a constant over each box: certainly true, certainly false,
    or undecided (both outcomes occur in the box). ``torch.where`` on a Decision takes the
    branch where it is decided and the hull of both branches where it is not."""

    def __init__(self, true: torch.Tensor, false: torch.Tensor) -> None:
        self.true = true
        self.false = false

    def __bool__(self) -> bool:
        raise UnsupportedOperation(
            "a comparison of bounded values was used as a Python bool; write it with "
            "torch.where so both branches can be bounded"
        )

    def __invert__(self) -> Decision:
        return Decision(self.false, self.true)


class Jet:
    """Interval enclosures of a value ``(lo, hi)`` and optionally of its Jacobian ``(jlo, jhi)``.

    Parameters
    ----------
    lo, hi : float64 tensors, shape (N, ...)
    jlo, jhi : float64 tensors, shape (N, ..., d), or None (the Jacobian is not tracked)
    """

    __slots__ = ("_lo", "_hi", "jlo", "jhi", "centre", "rad", "forms", "link", "pending")

    def __init__(
        self,
        lo: torch.Tensor,
        hi: torch.Tensor,
        jlo: torch.Tensor | None = None,
        jhi: torch.Tensor | None = None,
    ) -> None:
        self.pending: Any = None
        self._lo, self._hi, self.jlo, self.jhi = lo, hi, jlo, jhi
        # The same quantity at the boxes' centres (a value-only Jet) and the boxes' radii
        # (N, d): with them every operation's result is also bounded by the mean-value form.
        self.centre: Jet | None = None
        self.rad: torch.Tensor | None = None
        # Affine lower and upper bounds in the base variables (verification.bounds.affine)
        self.forms: Affine | None = None
        # How the value came from one other (verification.bounds.backsub), or None
        self.link: Any = None

    # -- the interval: read outside a rule, a Linear layer's result is settled first
    # (its back-substitution done, verification.bounds.backsub.settle); rules read it
    # as it stands, after apply_rule settled what the rule needs
    lo = property(lambda self: self._settled()._lo, lambda self, v: setattr(self, "_lo", v))
    hi = property(lambda self: self._settled()._hi, lambda self, v: setattr(self, "_hi", v))

    def _settled(self) -> Jet:
        if self.pending is not None and not _IN_RULES[0]:
            _settle_all(self)
        return self

    def settle(self) -> Jet:
        """Do a pending back-substitution now (``backsub.settle``); returns self."""
        if self.pending is not None:
            _settle_all(self)
        return self

    # -- construction -------------------------------------------------------------
    @staticmethod
    def variables(
        lo: torch.Tensor, hi: torch.Tensor, offset: int, d: int, jacobian: bool = True
    ) -> Jet:
        """Independent variables ``z[offset:offset+k]`` over boxes: value [lo, hi] (N, k),
        Jacobian the exact rows ``offset … offset+k−1`` of the (d, d) identity."""
        lo = lo.to(torch.float64)
        hi = hi.to(torch.float64)
        if not jacobian:
            return Jet(lo, hi)
        n, k = lo.shape
        eye = torch.zeros(k, d, dtype=torch.float64, device=lo.device)
        eye[torch.arange(k), offset + torch.arange(k)] = 1.0
        jac = eye.expand(n, k, d)
        out = Jet(lo, hi, jac, jac)
        c = (lo + hi) / 2
        out.centre = Jet(c, c)
        out.forms = affine.variables(c, offset, d)
        rad = torch.zeros(n, d, dtype=torch.float64, device=lo.device)
        rad[:, offset : offset + k] = torch.maximum(hi - c, c - lo)
        out.rad = rad
        return out

    @staticmethod
    def with_radius(jets: list[Jet], d: int) -> None:
        """Give variables made separately (x and u) one shared radius (N, d)."""
        rad = sum(j.rad for j in jets if j.rad is not None)
        for j in jets:
            j.rad = rad  # type: ignore[assignment]

    # -- tensor-like attributes ----------------------------------------------------
    @property
    def shape(self) -> torch.Size:
        return self.lo.shape

    @property
    def dtype(self) -> torch.dtype:
        return self.lo.dtype

    @property
    def device(self) -> torch.device:
        return self.lo.device

    @property
    def ndim(self) -> int:
        return self.lo.dim()

    @property
    def tracks_jacobian(self) -> bool:
        return self.jlo is not None

    def dim(self) -> int:
        return self.lo.dim()

    def size(self, dim: int | None = None) -> Any:
        return self.lo.size() if dim is None else self.lo.size(dim)

    def __len__(self) -> int:
        return int(self.lo.shape[0])

    def __repr__(self) -> str:
        kind = "value and Jacobian" if self.tracks_jacobian else "value"
        return f"Jet({kind}, shape={tuple(self.shape)})"

    def width(self) -> torch.Tensor:
        """hi − lo."""
        return self.hi - self.lo

    def value_only(self) -> Jet:
        """The same value bound without the Jacobian."""
        return Jet(self.lo, self.hi)

    # -- the protocol --------------------------------------------------------------
    @classmethod
    def __torch_function__(
        cls, func: Any, types: Any, args: tuple = (), kwargs: dict | None = None
    ) -> Any:
        rule = RULES.get(func)
        if rule is None:
            # a library function made overridable with torch.overrides.handle_torch_function
            # is found by its qualified name (no import of the library it lives in)
            rule = RULES.get(
                f"{getattr(func, '__module__', '')}.{getattr(func, '__qualname__', '')}"
            )
        if rule is None:
            name = getattr(func, "__qualname__", None) or getattr(func, "__name__", repr(func))
            raise UnsupportedOperation(
                f"bound propagation has no rule for torch operation {name!r}; supported: "
                "Linear, ReLU, Tanh, Softplus, Sigmoid, arithmetic, powers, sqrt, exp, log, "
                "cos, sin, tan, clamp, abs, min/max, logsumexp, cat, stack, indexing, sum"
            )
        return apply_rule(rule, args, kwargs or {})

    def _call(self, name: str, *args: Any, **kwargs: Any) -> Any:
        return apply_rule(RULES[name], (self, *args), kwargs)

    # -- operators and methods (torch code calls these on its tensors) ------------
    def __add__(self, other: Any) -> Jet:
        return self._call("add", other)

    def __radd__(self, other: Any) -> Jet:
        return self._call("add", other)

    def __sub__(self, other: Any) -> Jet:
        return self._call("sub", other)

    def __rsub__(self, other: Any) -> Jet:
        return apply_rule(RULES["sub"], (other, self), {})

    def __mul__(self, other: Any) -> Jet:
        return self._call("mul", other)

    def __rmul__(self, other: Any) -> Jet:
        return self._call("mul", other)

    def __truediv__(self, other: Any) -> Jet:
        return self._call("div", other)

    def __rtruediv__(self, other: Any) -> Jet:
        return apply_rule(RULES["div"], (other, self), {})

    def __neg__(self) -> Jet:
        return self._call("neg")

    def __pow__(self, exponent: Any) -> Jet:
        return self._call("pow", exponent)

    def __matmul__(self, other: Any) -> Jet:
        return self._call("matmul", other)

    def __getitem__(self, key: Any) -> Jet:
        return self._call("getitem", key)

    def __gt__(self, other: Any) -> Decision:
        return self._call("gt", other)

    def __ge__(self, other: Any) -> Decision:
        return self._call("ge", other)

    def __lt__(self, other: Any) -> Decision:
        return self._call("lt", other)

    def __le__(self, other: Any) -> Decision:
        return self._call("le", other)

    def __abs__(self) -> Jet:
        return self._call("abs")

    def __getattr__(self, name: str) -> Any:
        rule = RULES.get(name)
        if rule is None:
            raise AttributeError(
                f"Jet (a bounded tensor) has no method {name!r}: bound propagation has no rule "
                "for it"
            )

        def method(*args: Any, **kwargs: Any) -> Any:
            return apply_rule(rule, (self, *args), kwargs)

        return method

    # -- the one operation torch.func cannot run on a Jet --------------------------
    def jvp(self, fn: Callable[[Any], Any], tangent: Any) -> tuple[Jet, Jet]:
        """``(fn(self), (∂fn/∂y)(y)·t)`` for y in self's boxes and t in ``tangent``'s.

        ``fn`` maps rows (N, k) to rows (N, m). Its Jacobian with respect to its own
        argument is bounded by running it on fresh variables over self's value
        enclosure; the product with the tangent is an interval matrix-vector product
        (value only). The first output keeps the chain rule to the base variables
        when self tracks a Jacobian.
        """
        self.settle()
        n, k = self.lo.shape
        own = Jet.variables(self.lo, self.hi, 0, k)
        y = fn(own)
        if not isinstance(y, Jet) or y.jlo is None or y.jhi is None:
            raise UnsupportedOperation("jvp: fn must return a bounded value with its Jacobian")
        y.settle()
        if isinstance(tangent, Jet):
            tangent.settle()
        t = tangent if isinstance(tangent, Jet) else Jet(tangent, tangent)
        plo, phi = iv.imul(y.jlo, y.jhi, t.lo[:, None, :], t.hi[:, None, :])
        k_terms = k
        dlo, dhi = plo.sum(-1), phi.sum(-1)
        slack = 2 * iv.gamma_k(k_terms + 2) * torch.maximum(plo.abs(), phi.abs()).sum(-1)
        dlo, dhi = iv.widen_by(dlo, dhi, slack)
        if self.jlo is None or self.jhi is None:
            return y.value_only(), Jet(dlo, dhi)
        # chain rule to the base variables: (∂fn/∂y)[J_y] · [J_self]
        clo, chi = RULES["_interval_matmul"](y.jlo, y.jhi, self.jlo, self.jhi)
        return Jet(y.lo, y.hi, clo, chi), Jet(dlo, dhi)


def _jets_in(args: Any) -> list[Jet]:
    found: list[Jet] = []
    for a in args:
        if isinstance(a, Jet):
            found.append(a)
        elif isinstance(a, list | tuple):
            found.extend(_jets_in(a))
    return found


def _centres(args: Any) -> Any:
    out: list[Any] = []
    for a in args:
        if isinstance(a, Jet):
            out.append(a.centre)
        elif isinstance(a, list | tuple):
            out.append(type(a)(_centres(a)))
        else:
            out.append(a)
    return out


_IN_RULES = [0]
"""How many ``apply_rule`` calls are running (bounds run in one thread per process)."""


def _settle_all(y: Jet) -> None:
    _IN_RULES[0] += 1
    try:
        backsub.settle(y)
    finally:
        _IN_RULES[0] -= 1


def apply_rule(rule: Callable[..., Any], args: tuple, kwargs: dict) -> Any:
    """Run one rule and, where its bounded arguments carry their centre values and the
    boxes' radii, also on the centres, intersecting the result with the mean-value form
    ``[y(c)] + [J]·[−r, r]`` (sound for the Lipschitz functions the rules cover; a rule
    marked ``jump`` widens it by that bound of its discontinuity) and with the
    concretization of its affine bounds (``verification.bounds.affine``). Arguments with a
    pending back-substitution are settled first: all their outputs, or those the rule's
    ``settle_where`` names."""
    _IN_RULES[0] += 1
    try:
        return _apply_rule(rule, args, kwargs)
    finally:
        _IN_RULES[0] -= 1


def _apply_rule(rule: Callable[..., Any], args: tuple, kwargs: dict) -> Any:
    jets = _jets_in(args)
    where = getattr(rule, "settle_where", None)
    for j in jets:
        if j.pending is not None:
            backsub.settle(j, None if where is None else where(j))
    out = rule(*args, **kwargs)
    if not isinstance(out, Jet) or out.jlo is None or out.jhi is None:
        return out
    if not jets or any(j.centre is None for j in jets):
        return out
    rad = next((j.rad for j in jets if j.rad is not None), None)
    if rad is None:
        return out
    centre = rule(*_centres(args), **kwargs)
    if not isinstance(centre, Jet):
        return out
    mag = torch.maximum(out.jlo.abs(), out.jhi.abs())
    r = rad.reshape(rad.shape[:1] + (1,) * (mag.dim() - 2) + rad.shape[1:])
    spread = (mag * r).sum(-1)
    spread = spread * (1 + 2 * iv.gamma_k(int(rad.shape[-1]) + 2)) + iv.TINY
    jump = getattr(rule, "jump", None)
    extra = 2 * float(jump(*args, **kwargs)) if jump is not None else 0.0
    mlo, mhi = iv.widen(centre.lo - spread - extra, centre.hi + spread + extra)
    tight = Jet(torch.maximum(out.lo, mlo), torch.minimum(out.hi, mhi), out.jlo, out.jhi)
    tight.centre = centre
    tight.rad = rad
    forms = None
    form_rule = affine.FORM_RULES.get(rule)
    if form_rule is not None:
        forms = form_rule(tight, *args, **kwargs)
    if forms is None:
        forms = affine.from_mean_value(out.jlo, out.jhi, centre.lo, centre.hi, rad, extra)
    flo, fhi = affine.concretize(forms, rad)
    best = Jet(torch.maximum(tight.lo, flo), torch.minimum(tight.hi, fhi), out.jlo, out.jhi)
    best.centre, best.rad, best.forms, best.link = centre, rad, forms, tight.link
    best.pending = tight.pending
    return best
