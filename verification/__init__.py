"""Verification of ICBFs: sampling checks with reports, and certificates from sound bounds.

``certify_icbf(h, F, phi, x_box, u_box, gamma=, v_max=, model_error=, budget_s=)`` proves
the bounded ICBF condition cell by cell over X × U, by interval and derivative bound
propagation through the torch code (``verification.bounds``) and branch-and-bound, or
finds counterexamples (docs/design.md §7.2).

``verify_icbf(h, F, phi, x_box, u_box, settings=VerifySettings(...), safe=labels)``
checks, at every point of a grid or a Sobol' sample of a box of X × U (batched in
torch, chunked so memory stays bounded):
label agreement, the ICBF condition ``p = 0 ⇒ q ≤ 0`` on S, its bounded form
``q ≤ v_max‖p‖``, QP feasibility under rate and input bounds, and the paper's
admissible-input statement; it bounds the margin's Lipschitz constant (weight
norms and an empirical estimate), certifies grid cells, keeps counterexamples and
writes ``report.json`` / ``report.html`` (docs/design.md §7). Importing this package loads
torch (it is the verifier's array library); ``import safefilter`` does not.
"""

from __future__ import annotations

from .api import system_labels, verify_icbf
from .branch_and_bound import CertifySettings, certify_icbf, point_margin
from .certificate import STATUS_NAMES, Certificate
from .certify import CellCertificate, certify_cells
from .checks import CHECK_DESCRIPTIONS, CHECK_NAMES, run_checks
from .lipschitz import (
    LipschitzBound,
    empirical_lipschitz,
    margin_lipschitz_bound,
    network_gradient_lipschitz,
    network_lipschitz,
)
from .report import VerificationReport, read_report
from .samplers import (
    DEFAULT_GRID_POINTS,
    GridSampler,
    ProductBox,
    SobolSampler,
    UniformSampler,
    VerificationWarning,
)
from .settings import (
    CheckSettings,
    LipschitzSettings,
    ReportSettings,
    SamplingSettings,
    VerifySettings,
)

__all__ = [
    "CHECK_DESCRIPTIONS",
    "Certificate",
    "CertifySettings",
    "STATUS_NAMES",
    "certify_icbf",
    "point_margin",
    "CHECK_NAMES",
    "CellCertificate",
    "CheckSettings",
    "DEFAULT_GRID_POINTS",
    "GridSampler",
    "LipschitzBound",
    "LipschitzSettings",
    "ProductBox",
    "ReportSettings",
    "SamplingSettings",
    "SobolSampler",
    "UniformSampler",
    "VerificationReport",
    "VerificationWarning",
    "VerifySettings",
    "certify_cells",
    "empirical_lipschitz",
    "margin_lipschitz_bound",
    "network_gradient_lipschitz",
    "network_lipschitz",
    "read_report",
    "run_checks",
    "system_labels",
    "verify_icbf",
]
