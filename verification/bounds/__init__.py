"""Sound bounds of torch code over boxes: interval values and Jacobians (``Jet``),
tightened by affine bounds carried forward (``affine``) and back-substituted through
the layers of networks (``backsub``, CROWN).

``bound_icbf(h, F, phi, boxes, n, gamma, model_error, back_substitution)`` encloses h,
∂h/∂x, ∂h/∂u, F, φ, γ(h) and q over each box of X × U; ``Jet`` runs any torch code
built from the supported operations (``rules``) on boxes. docs/design.md §7.2 states
the method and its guarantees.
"""

from __future__ import annotations

from .condition import CellBounds, bound_icbf, float64_copies, float64_copy, idot
from .jet import Decision, Jet, UnsupportedOperation
from .rules import register_rules

register_rules()

__all__ = [
    "CellBounds",
    "Decision",
    "Jet",
    "UnsupportedOperation",
    "bound_icbf",
    "float64_copies",
    "float64_copy",
    "idot",
    "register_rules",
]
