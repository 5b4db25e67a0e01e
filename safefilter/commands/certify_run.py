"""``safefilter verify RUN --certify``: the certificate of a learned run's ICBF.

::

    safefilter verify RUN_DIR --certify [--budget-s S] [--model-error EPS|auto]
                              [--cap C|auto] [--refine ROUNDS] [--accept] [--out DIR]

Certifies h_θ with F_θ and the learned φ over the same padded box as the
sampling report (``verification.certify_icbf``, docs/design.md §7.2) and writes
``OUT/certificate/{certificate.json, report.html, counterexamples.npz}`` (OUT
defaults to ``RUN_DIR/verification``). With ``--cap C`` the barrier certified is
min(h_θ, C) (``learning.networks.capped_barrier``; ``auto``: ``CAP_AUTO``), written to
``OUT/certificate-capped/`` with the capped barrier. With ``--refine R`` the
counterexamples and undecided cells train a copy of the barrier for R rounds
(``learning.certified_refinement``); the best certified round whose held-out sign
accuracy is at least the run's is written to ``OUT/certificate-refined/`` with its
certificate. ``--accept`` then installs the refined (or, without ``--refine``, the
capped) barrier as the run's and keeps the old files as
``models/barrier_before_refinement.{json,pt}``.

A composition root: it imports ``learning`` and ``verification``.
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import sys
import time
from typing import Any

from ..systems.base import axis_labels

__all__ = ["certify_run", "CAP_AUTO"]

CAP_AUTO = 0.5
"""``--cap auto``: the cap as this fraction of the margin h_θ is trained to keep on safe
samples (``learning.training.BARRIER_MARGIN``, 0.02, so c = 0.01): above the neural
look-ahead guard's margin (a quarter of it), and half of it left for the enclosures of
ĥ on cells inside S."""


def _cap(args: argparse.Namespace) -> float | None:
    """The cap of ``--cap C|auto`` (units of h), None without it; a bad value raises."""
    from learning.networks import check_cap
    from learning.training import BARRIER_MARGIN

    if args.cap is None:
        return None
    if str(args.cap).lower() == "auto":
        return CAP_AUTO * BARRIER_MARGIN
    return check_cap(args.cap)


def _model_error(args: argparse.Namespace, run: Any) -> tuple[float, str | None]:
    if str(args.model_error).lower() == "auto":
        from learning.model_error import held_out_model_error

        me = held_out_model_error(run)
        return me.epsilon, me.source
    eps = float(args.model_error)
    return eps, (None if eps == 0 else "given with --model-error")


def certify_run(args: argparse.Namespace, run: Any) -> int:
    """Certify (and optionally refine) the run's barrier; 0 on success, 2 on bad input."""
    from learning.data import load_dataset
    from learning.phi import LearnedPhi
    from safefilter.cli import executor_options
    from solvers.atomic_io import atomic_write_json
    from solvers.exceptions import SafeFilterError
    from verification import CertifySettings, certify_icbf, system_labels

    from .verify import RunModels, _find, _three, verification_box

    system = run.system
    phi = LearnedPhi(
        run.policy, run.dynamics, run.gain, simple=bool(getattr(run.phi, "simple", False))
    )
    xb, ub, v_max = verification_box(args, run)
    out = args.out or (args.run_dir / "verification")
    try:
        cap = _cap(args)
        eps, source = _model_error(args, run)
        # the branch-and-bound's options given on the command line; CertifySettings
        # holds their defaults
        given = {
            "back_substitution": args.back_substitution,
            "order": args.order,
            "batch": args.cells_per_round,
            "split": args.split,
        }
        settings = CertifySettings(
            **{k: v for k, v in given.items() if v is not None},
            max_cells=args.max_cells,
            seed=args.seed,
            progress=not args.no_progress,
            names=axis_labels(system, len(xb.lo), len(ub.lo)),
        )
    except (SafeFilterError, ValueError) as err:
        print(f"safefilter verify --certify: {err}", file=sys.stderr)
        return 2
    if args.accept and args.refine <= 0 and cap is None:
        print("safefilter verify: --accept needs --refine or --cap", file=sys.stderr)
        return 2
    labels = system_labels(system)
    executor = None if args.executor == "serial" else executor_options(args)

    def certify(h: Any) -> Any:
        return certify_icbf(
            h,
            run.dynamics,
            phi,
            (xb.lo, xb.hi),
            (ub.lo, ub.hi),
            gamma=run.gamma,
            v_max=v_max,
            safe=labels,
            model_error=eps,
            budget_s=args.budget_s,
            settings=settings,
            model_error_source=source,
            executor=executor,
            # the run's barrier is rebuilt from its folder; a refined one is shipped as it is
            source=RunModels(args.run_dir, share_dynamics=False) if h is run.barrier else None,
        )

    from learning.checkpoints import save_network
    from learning.networks import capped_barrier

    barrier = run.barrier
    if cap is not None:
        try:
            barrier = capped_barrier(run.barrier, cap)
        except SafeFilterError as err:
            print(f"safefilter verify --cap: {err}", file=sys.stderr)
            return 2
    t0 = time.perf_counter()
    try:
        cert = certify(barrier)
    except SafeFilterError as err:
        print(f"safefilter verify --certify: {err}", file=sys.stderr)
        return 2
    cdir = out / ("certificate" if cap is None else "certificate-capped")
    if cap is not None:
        cert = dataclasses.replace(
            cert, extra={**cert.extra, "barrier": {"cap": cap, "capped_from": str(args.run_dir)}}
        )
    paths = cert.write(cdir)
    if cap is not None:
        save_network(barrier, cdir / "barrier", info={"capped_from": str(args.run_dir), "cap": cap})
    seconds = time.perf_counter() - t0
    capped = "" if cap is None else f", h = min(h_θ, {cap:g})"
    print(f"safefilter verify {args.run_dir} --certify ({system.name}{capped}): {seconds:.1f} s")
    print(cert.summary())
    print(f"wrote {paths['json']}, {paths['html']}")
    if args.refine <= 0:
        if args.accept:
            _install(args.run_dir / "models", cdir / "barrier")
        return 0
    from learning.certified_refinement import certified_refinement

    try:
        d = load_dataset(args.run_dir / "data" / "D_h.npz")
        t = load_dataset(args.run_dir / "data" / "D_h_test.npz")
    except SafeFilterError as err:
        print(f"safefilter verify --refine: {err}", file=sys.stderr)
        return 2
    data = (d["states"], d["inputs"], d["safe"].astype(bool))
    test = (t["states"], t["inputs"], t["safe"].astype(bool))
    barrier_eps = _find(run.config, "barrier_eps")
    weights = _find(run.config, "barrier_weights")
    res = certified_refinement(
        barrier,
        run.dynamics,
        phi,
        certify,
        labels,
        data,
        test,
        rounds=args.refine,
        steps=args.refine_steps,
        gamma=run.gamma,
        v_max=v_max,
        eps=0.01 if barrier_eps is None else float(barrier_eps),
        weights=(1.0, 1.0, 1.0) if weights is None else _three(weights),
        seed=args.seed,
        log=print,
        initial=cert,
    )
    rdir = out / "certificate-refined"
    res.certificate.write(rdir)
    save_network(
        res.barrier,
        rdir / "barrier",
        info={"refined_from": str(args.run_dir), "best_round": res.best_round},
    )
    atomic_write_json(
        rdir / "refinement.json", {"best_round": res.best_round, "history": res.history}
    )
    print(f"kept round {res.best_round}: {res.certificate.verdict()}; wrote {rdir}")
    if args.accept:
        if res.best_round == 0 and cap is None:
            print("--accept: no round improved on the run's barrier; the run is unchanged")
            return 0
        _install(args.run_dir / "models", rdir / "barrier")
    return 0


def _install(models: Any, stem: Any) -> None:
    """Copy the checkpoint ``stem.{json,pt}`` over ``models/barrier.*``, the old files kept
    as ``models/barrier_before_refinement.*``."""
    for suffix in (".json", ".pt"):
        shutil.copy2(models / f"barrier{suffix}", models / f"barrier_before_refinement{suffix}")
        shutil.copy2(stem.with_suffix(suffix), models / f"barrier{suffix}")
    print(f"--accept: installed {stem.name} in {models} (the old one: barrier_before_refinement.*)")
