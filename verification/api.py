"""``verify_icbf``: check an ICBF on a grid or a low-discrepancy sample of X × U.

>>> from verification import SamplingSettings, VerifySettings, verify_icbf  # doctest: +SKIP
>>> settings = VerifySettings(sampling=SamplingSettings(resolution=16))    # doctest: +SKIP
>>> report = verify_icbf(h, F, phi, (x_lo, x_hi), (u_lo, u_hi), settings=settings)
>>> report.violations["bounded_icbf_condition"], report.rates, report.worst
>>> report.write("out/verification")                          # report.json + report.html

The steps (docs/design.md §7), one function each:

1. sample: ``samplers.make_sampler`` (grid of cell centres, Sobol' or uniform);
2. check: ``sweep.check_points`` (every check at every point, chunk by chunk);
3. bound: ``lipschitz.margin_constants`` (Lipschitz constants of the margins);
4. certify: ``certify.certify_grid`` (cells on which a margin is positive throughout);
5. report: ``diagnostics.crosscheck_qp``, ``diagnostics.figure_data`` and
   ``build_report``.
"""

from __future__ import annotations

import sys
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

import numpy as np
import torch

from solvers.exceptions import ProblemError

from .certify import CellCertificate, certify_grid
from .diagnostics import crosscheck_qp, figure_data
from .lipschitz import LipschitzBound, margin_constants
from .report import VerificationReport
from .samplers import GridSampler, ProductBox, Sampler, VerificationWarning, make_sampler
from .settings import VerifySettings
from .sweep import SweepResult, check_points, model_dtype, probe_centre

__all__ = ["verify_icbf", "build_report", "system_labels"]

Labels = Callable[[torch.Tensor, torch.Tensor], Any]

_DEFAULT_SETTINGS = VerifySettings()
"""``VerifySettings()``: the default of ``verify_icbf`` (frozen, so one instance serves)."""


@contextmanager
def _torch_threads(threads: int | None) -> Iterator[None]:
    """Set torch's intra-op thread count for the duration (None: leave it)."""
    if threads is None:
        yield
        return
    old = torch.get_num_threads()
    torch.set_num_threads(int(threads))
    try:
        yield
    finally:
        torch.set_num_threads(old)


def system_labels(system: Any) -> Labels:
    """Ground-truth labels of a safefilter system: safe iff outside every obstacle and u ∈ U.

    ``safe(x (N, n), u (N, m)) -> bool (N,)`` with ``system.obstacles.outside(
    system.position(x))`` and ``system.input_set.contains(u)`` (docs/design.md §3: a pair is
    safe iff x ∈ S_x and u ∈ U).
    """

    def safe(x: torch.Tensor, u: torch.Tensor) -> np.ndarray:
        xn = x.detach().double().numpy()
        un = u.detach().double().numpy()
        outside = system.obstacles.outside(system.position(xn))
        return np.asarray(outside & system.input_set.contains(un), dtype=bool)

    return safe


def verify_icbf(
    h: Any,
    F: Any,
    phi: Any,
    x_box: Any,
    u_box: Any,
    *,
    settings: VerifySettings = _DEFAULT_SETTINGS,
    safe: Labels | None = None,
    command: Sequence[str] | None = None,
    executor: Any = None,
    source: Any = None,
) -> VerificationReport:
    """Check the ICBF conditions of ``h`` at every point of a grid or sample of X × U.

    At each point ``z = (x, u)`` of the box, with ``p = (∂h/∂u)ᵀ`` (m,) and
    ``q = −(∂h/∂x·F + ∂h/∂u·φ + γ(h))`` (units of h/s), the checks of
    ``verification.checks`` are evaluated: finite values, label agreement (with
    ``safe``), ``p = 0 ⇒ q ≤ 0`` and ``q ≤ v_max‖p‖`` on S, feasibility of the filter
    QP ``pᵀv ≥ q`` under rate and next-input bounds, and the closed-form safe input.

    Parameters
    ----------
    h : callable x (N, n), u (N, m) -> (N,) or (N, 1)
        The barrier, ``h ≥ 0`` safe; a torch module or a function of torch tensors.
    F : callable x, u -> (N, n)
        Dynamics ẋ = F(x, u) (units of x per second).
    phi : callable x, u -> (N, m)
        Integral law ``u̇ = φ(x, u) + v`` (units of u per second).
    x_box, u_box : (lo, hi) pairs of arrays (n,), (m,), or ``safefilter.Box``
        The verified box of X × U (usually padded around X and U), ``lo < hi``.
    settings : VerifySettings
        Every option: the checks' constants and bounds, the points, the Lipschitz
        estimate, what the report keeps, seed, dtype, threads, progress bar.
    safe : callable x (N, n), u (N, m) -> bool (N,), optional
        Ground-truth labels; adds ``label_agreement`` and the ``h_sign`` certificate.
        When None, S = {h ≥ 0}.
    command : sequence of str, optional
        Command line recorded in the report (default ``sys.argv``).
    executor : solvers.executors.Executor or ExecutorOptions, optional
        Where the checking step's chunks run (None: in this process); the report is the
        same on every executor.
    source : verification.model_source.ModelSource, optional
        How a worker rebuilds h, F, phi and safe (default: they are pickled).

    Returns
    -------
    VerificationReport
        ``points_checked``, ``violations``, ``rates``, ``worst``, certificates,
        counterexamples; ``write(out_dir)`` writes report.json and report.html.

    Raises
    ------
    ProblemError
        On malformed boxes, a resolution that does not fit the box, bounds that do not
        have m components, or models that return the wrong shape.
    """
    if not isinstance(settings, VerifySettings):
        raise ProblemError(f"settings must be a VerifySettings, got {type(settings).__name__}")
    with _torch_threads(settings.threads):
        t0 = time.perf_counter()
        box = ProductBox(x_box, u_box)
        settings.checks.bounds(box.m)  # the bound vectors must have m components
        labels = settings.report.axis_labels
        if labels is not None and len(labels) != box.n + box.m:
            raise ProblemError(
                f"ReportSettings.axis_labels must name the {box.n} + {box.m} coordinates of "
                f"(x, u), got {len(labels)}: {labels!r}"
            )
        # 1. sample
        sampler = make_sampler(box, settings.sampling, settings.seed)
        dtype = settings.dtype or model_dtype(h)
        # 2. check
        probe_centre(h, F, phi, box, settings, safe, dtype)
        sweep = check_points(
            h, F, phi, sampler, settings, safe, dtype, executor=executor, source=source
        )
        # 3. bound
        grid = sampler if isinstance(sampler, GridSampler) else None
        lips = margin_constants(
            h,
            F,
            phi,
            box,
            settings.checks,
            settings.lipschitz,
            seed=settings.seed,
            dtype=dtype,
            scale=None if grid is None else 2.0 * grid.cell_radius,
        )
        # 4. certify (grids only)
        certificates: dict[str, CellCertificate] = {}
        if grid is not None:
            certificates = certify_grid(
                sweep.cell_margin,
                sweep.cell_h,
                sweep.cell_in_S,
                sweep.cell_safe if safe is not None else None,
                lips,
                grid.cell_radius,
                settings.lipschitz.safety,
            )
        elif sweep.total:
            warnings.warn(
                "samples (not a grid): no per-cell certificate is computed; use "
                "SamplingSettings(resolution=...)",
                VerificationWarning,
                stacklevel=2,
            )
        # 5. report
        qp_info = crosscheck_qp(h, F, phi, box, sweep, settings, dtype)
        figures = figure_data(h, F, phi, sampler, sweep, certificates, settings, safe, dtype)
        return build_report(
            sampler,
            sweep,
            lips,
            certificates,
            qp_info,
            figures,
            settings,
            labelled=safe is not None,
            dtype=dtype,
            total_seconds=time.perf_counter() - t0,
            command=list(sys.argv if command is None else command),
        )


def build_report(
    sampler: Sampler,
    sweep: SweepResult,
    lipschitz: dict[str, LipschitzBound],
    certificates: dict[str, CellCertificate],
    qp_crosscheck: dict[str, Any],
    figures: dict[str, Any],
    settings: VerifySettings,
    *,
    labelled: bool,
    dtype: torch.dtype,
    total_seconds: float,
    command: list[str],
) -> VerificationReport:
    """Gather the steps' results into a ``VerificationReport``.

    Parameters
    ----------
    sampler : Sampler
        The checked points (its ``settings()`` go into the report).
    sweep : SweepResult
        The checking step's counts and accumulators.
    lipschitz : dict[str, LipschitzBound]
        The bounding step's constants.
    certificates : dict[str, CellCertificate]
        The certification step's result (empty for samples).
    qp_crosscheck, figures : dict
        ``diagnostics.crosscheck_qp`` and ``diagnostics.figure_data``.
    settings : VerifySettings
        The options of the run.
    labelled : bool
        Whether ground-truth labels were given.
    dtype : torch.dtype
        Dtype the points were evaluated in.
    total_seconds : float
        Wall time of the whole run (s).
    command : list of str
        Command line to record.

    Returns
    -------
    VerificationReport
        Per check c: ``violations[c]`` (violating points), ``applicable[c]`` (points the
        check applies to), ``rates[c] = violations[c] / applicable[c]`` (None when no
        point), ``worst[c]`` (smallest margin and its point), ``counterexamples[c]``.
        ``settings`` records the check settings, the sampler (kind, points, box, grid
        spacing), chunk size, dtype, whether labels were given, the seed and the
        empirical estimate's pairs and safety factor.
    """
    acc = sweep.accumulators
    names = list(acc)
    return VerificationReport(
        points_checked=sweep.total,
        violations={c: acc[c].count for c in names},
        rates={c: acc[c].rate for c in names},
        worst={c: acc[c].worst() for c in names},
        applicable={c: acc[c].applicable for c in names},
        points_in_S=sweep.points_in_S,
        max_correction=sweep.max_correction,
        settings={
            **settings.checks.to_json(),
            "sampler": sampler.settings(),
            "chunk_size": int(settings.sampling.chunk_size),
            "dtype": str(dtype).replace("torch.", ""),
            "labels": labelled,
            "seed": int(settings.seed),
            "lipschitz_pairs": int(settings.lipschitz.pairs),
            "lipschitz_safety": float(settings.lipschitz.safety),
            "axis_labels": (
                None if settings.report.axis_labels is None else list(settings.report.axis_labels)
            ),
        },
        lipschitz=lipschitz,
        certificates=certificates,
        counterexamples={c: acc[c].counterexamples() for c in names},
        qp_crosscheck=qp_crosscheck,
        timing={"check_seconds": sweep.seconds, "total_seconds": total_seconds},
        command=command,
        figure_data=figures,
    )
