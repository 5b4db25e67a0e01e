"""``safefilter verify RUN_DIR``: the sampling-based ICBF verification report of a learned run.

::

    safefilter verify RUN_DIR [--resolution N | --samples K] [--out DIR] [--refine ROUNDS]
                              [--executor {serial,local,ray} [--address A] [--workers N]]
    safefilter verify RUN_DIR --certify [--budget-s S] [--model-error EPS|auto]
                              [--cap C|auto] [--refine ROUNDS] [--accept]

Loads the run with ``learning.checkpoints.load_run``, checks h_θ with F_θ and the
learned φ over the system's state box and the input set's bounding box, both
padded (by the run's data-generation pads when run.json records them), with the
labels of docs/design.md §3 (safe iff the position is outside every obstacle and
u ∈ U), prints a summary and writes report.json / report.html /
counterexamples.npz to ``--out`` (default ``RUN_DIR/verification``). With
``--refine R`` the counterexample loop fine-tunes a copy of h_θ for at most R
rounds and writes the refined barrier and the final report to ``OUT/refined``;
the run's own checkpoint is not touched. ``--certify`` proves the condition
cell by cell instead (``safefilter.commands.certify_run``).

This module is a composition root (it imports ``learning`` and ``verification``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

__all__ = ["main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    """The command's options."""
    p = argparse.ArgumentParser(
        prog="safefilter verify",
        description="Sampling-based ICBF verification report of a learned run (docs/design.md §7).",
    )
    p.add_argument("run_dir", type=Path, help="run folder with run.json and models/")
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--resolution",
        type=int,
        default=None,
        help="full grid with N cells per dimension of (x, u)",
    )
    g.add_argument("--samples", type=int, default=None, help="K Sobol' points")
    p.add_argument("--out", type=Path, default=None, help="output folder (RUN_DIR/verification)")
    p.add_argument(
        "--refine",
        type=int,
        default=0,
        metavar="ROUNDS",
        help="counterexample-guided fine-tuning rounds (0: none)",
    )
    p.add_argument(
        "--v-max",
        type=float,
        default=None,
        help="bound on ||v|| (default: the run's barrier_v_max, else 1)",
    )
    p.add_argument("--p-tol", type=float, default=1e-6, help="||p|| counted as zero")
    p.add_argument(
        "--state-pad",
        type=float,
        default=None,
        help="padding of the state box (default: the run's state_pad, else 0.1)",
    )
    p.add_argument(
        "--input-pad",
        type=float,
        default=None,
        help="padding of U's bounding box (default: the run's input_pad, else 0.2)",
    )
    p.add_argument("--chunk-size", type=int, default=65536)
    p.add_argument(
        "--eval-batch",
        type=int,
        default=None,
        help="points per autograd pass inside a chunk (default: SamplingSettings.eval_batch)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch intra-op threads while verifying (default 1)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--refine-steps", type=int, default=300, help="Adam steps per round")
    from safefilter.cli import add_executor_options

    add_executor_options(p, "the sampling checks' chunks", default="serial")
    c = p.add_argument_group("certificate (sound bounds and branch-and-bound, docs/design.md §7.2)")
    c.add_argument(
        "--certify",
        action="store_true",
        help="certify the bounded ICBF condition on every cell of X x U instead of sampling",
    )
    c.add_argument("--budget-s", type=float, default=600.0, help="certification budget (s)")
    c.add_argument(
        "--model-error",
        default="0",
        metavar="EPS|auto",
        help="certify for every dynamics within EPS of F (state units/s); 'auto': the 99%% "
        "quantile of F's one-step error on held-out D_F",
    )
    c.add_argument(
        "--cap",
        metavar="C|auto",
        help="certify the capped barrier h = min(h_θ, C) (units of h; same safe set; where "
        "h_θ ≥ C the condition is proven from h_θ's value alone); 'auto': half the margin "
        "h_θ is trained to keep on safe samples; written to OUT/certificate-capped",
    )
    c.add_argument(
        "--accept",
        action="store_true",
        help="with --certify --refine or --cap: replace the run's barrier by the refined or "
        "capped one (the old one is kept as models/barrier_before_refinement.*)",
    )
    c.add_argument("--max-cells", type=int, default=2_000_000, help="cells bounded at most")
    c.add_argument(
        "--back-substitution",
        type=int,
        metavar="LAYERS",
        help="layers each network layer's bounds are back-substituted through (CROWN; 0: "
        "forward linear bounds only, cheaper a cell, looser; default: every layer)",
    )
    c.add_argument(
        "--order",
        choices=("gap", "volume"),
        help="split first the cells closest to a proof (gap) or the largest (volume); "
        "default: volume for a capped barrier, else gap",
    )
    c.add_argument(
        "--split",
        choices=("smear", "widest"),
        help="halve an undecided cell across the direction h changes most along (smear) or "
        "along its widest side (widest); default: smear for a capped barrier, else widest",
    )
    c.add_argument(
        "--cells-per-round",
        type=int,
        metavar="N",
        help="cells bounded together, one round of the branch-and-bound (default: "
        "CertifySettings.batch); "
        "with --order gap each round refines one level deeper, so fewer reach smaller "
        "cells in a budget",
    )
    p.add_argument(
        "--lipschitz-pairs",
        type=int,
        default=20000,
        help="random pairs of the empirical Lipschitz estimate",
    )
    return p


def _three(values: Any) -> tuple[float, float, float]:
    a, b, c = (float(v) for v in values)
    return a, b, c


def _find(config: Any, key: str) -> Any:
    """The first value stored under ``key`` anywhere in a nested dict (None if absent)."""
    if isinstance(config, dict):
        if key in config:
            return config[key]
        for v in config.values():
            found = _find(v, key)
            if found is not None:
                return found
    return None


class _SharedDynamics:
    """F_θ that returns its last value when called again on the same tensors.

    ``icbf_pq_torch`` evaluates F(x, u) and then φ(x, u), and the learned φ evaluates
    F(x, u) again inside; sharing the value saves one dynamics pass per point.
    """

    def __init__(self, module: Any) -> None:
        import threading

        self.module = module
        # One cache per thread; the tensors themselves are kept, so their ids cannot be
        # reused while cached.
        self._local = threading.local()

    def __call__(self, x: Any, u: Any) -> Any:
        a = getattr(self._local, "args", None)
        if a is None or a[0] is not x or a[1] is not u or (a[2], a[3]) != (x._version, u._version):
            self._local.value = self.module(x, u)
            self._local.args = (x, u, x._version, u._version)
        return self._local.value


def verification_box(args: argparse.Namespace, run: Any) -> tuple[Any, Any, float]:
    """The padded state box, the padded bounding box of U, and v_max of a run: the flags
    when given, else the run's data-generation pads and barrier_v_max, else 0.1, 0.2, 1."""

    def pick(flag: Any, key: str, default: float) -> float:
        value = flag if flag is not None else _find(run.config, key)
        return default if value is None else float(value)

    xb = run.system.state_box().padded(pick(args.state_pad, "state_pad", 0.1))
    ub = run.system.input_set.bounding_box().padded(pick(args.input_pad, "input_pad", 0.2))
    return xb, ub, pick(args.v_max, "barrier_v_max", 1.0)


class RunModels:
    """The models of a run folder, rebuilt in each worker
    (``verification.model_source.ModelSource``)."""

    def __init__(self, run_dir: Path, share_dynamics: bool = True) -> None:
        self.run_dir = Path(run_dir).resolve()
        # sharing F_θ's value between q and φ saves a pass at points; bounds need the module
        self.share_dynamics = bool(share_dynamics)
        stamp = [
            (self.run_dir / "models" / f"{k}.pt").stat().st_mtime_ns
            for k in ("barrier", "dynamics", "policy")
        ]
        self.key = f"{self.run_dir}:{stamp}:{self.share_dynamics}"

    def load(self) -> tuple[Any, Any, Any, Any]:
        from learning.checkpoints import load_run
        from learning.phi import LearnedPhi
        from verification import system_labels

        run = load_run(self.run_dir)
        dynamics = _SharedDynamics(run.dynamics) if self.share_dynamics else run.dynamics
        phi = LearnedPhi(
            run.policy, dynamics, run.gain, simple=bool(getattr(run.phi, "simple", False))
        )
        return run.barrier, dynamics, phi, system_labels(run.system)


def main(argv: list[str] | None = None) -> int:
    """Run the command; returns 0 on success, 2 on bad input."""
    args = build_parser().parse_args(argv)

    from dataclasses import replace

    from learning.checkpoints import load_run
    from learning.data import load_dataset
    from learning.phi import LearnedPhi
    from safefilter.cli import executor_options
    from safefilter.systems import axis_labels
    from solvers.atomic_io import atomic_write_text
    from solvers.exceptions import SafeFilterError
    from verification import (
        CheckSettings,
        LipschitzSettings,
        ReportSettings,
        SamplingSettings,
        VerifySettings,
        system_labels,
        verify_icbf,
    )

    try:
        run = load_run(args.run_dir)
    except SafeFilterError as err:
        print(f"safefilter verify: {err}", file=sys.stderr)
        return 2
    executor = None if args.executor == "serial" else executor_options(args)
    if args.certify:
        from .certify_run import certify_run

        return certify_run(args, run)
    if args.accept or args.cap is not None:
        print(
            "safefilter verify: --accept and --cap need --certify "
            "(--accept with --refine or --cap)",
            file=sys.stderr,
        )
        return 2
    system = run.system
    dynamics = _SharedDynamics(run.dynamics)
    phi = LearnedPhi(run.policy, dynamics, run.gain, simple=bool(getattr(run.phi, "simple", False)))
    xb, ub, v_max = verification_box(args, run)
    x_box, u_box = (xb.lo, xb.hi), (ub.lo, ub.hi)
    u_set = system.input_set.bounding_box()
    labels = system_labels(system)
    out = args.out or (args.run_dir / "verification")
    command = ["safefilter", "verify", *(sys.argv[1:] if argv is None else argv)]
    t0 = time.perf_counter()
    try:
        settings = VerifySettings(
            checks=CheckSettings(
                gamma=run.gamma,
                v_max=v_max,
                p_tol=args.p_tol,
                u_lb=u_set.lo,
                u_ub=u_set.hi,
                dt=run.dt,
            ),
            sampling=SamplingSettings(
                resolution=args.resolution,
                samples=args.samples,
                chunk_size=args.chunk_size,
                **({} if args.eval_batch is None else {"eval_batch": args.eval_batch}),
            ),
            lipschitz=LipschitzSettings(pairs=args.lipschitz_pairs),
            report=ReportSettings(axis_labels=axis_labels(system, len(xb.lo), len(ub.lo))),
            seed=args.seed,
            threads=args.threads,
            progress=not args.no_progress,
        )
        report = verify_icbf(
            run.barrier,
            dynamics,
            phi,
            x_box,
            u_box,
            settings=settings,
            safe=labels,
            command=command,
            executor=executor,
            source=None if executor is None else RunModels(args.run_dir),
        )
    except SafeFilterError as err:
        print(f"safefilter verify: {err}", file=sys.stderr)
        return 2
    paths = report.write(out)
    print(f"safefilter verify {args.run_dir} ({system.name}): {time.perf_counter() - t0:.1f} s")
    print(report.summary())
    print(f"wrote {paths['json']}, {paths['html']}")
    if args.refine > 0:
        from learning.checkpoints import save_network
        from learning.counterexamples import counterexample_loop

        data_path = args.run_dir / "data" / "D_h.npz"
        try:
            d = load_dataset(data_path)
            data = (d["states"], d["inputs"], d["safe"].astype(bool))
        except SafeFilterError as err:
            print(f"safefilter verify --refine: {err}", file=sys.stderr)
            return 2
        eps = _find(run.config, "barrier_eps")
        weights = _find(run.config, "barrier_weights")
        # Every refinement round: the same points and checks, no figures, no QP cross-check.
        round_settings = replace(
            settings, report=replace(settings.report, figures=False, qp_crosscheck=0)
        )

        def verifier(h: Any) -> Any:
            return verify_icbf(
                h,
                dynamics,
                phi,
                x_box,
                u_box,
                settings=round_settings,
                safe=labels,
                command=command,
            )

        res = counterexample_loop(
            run.barrier,
            dynamics,
            phi,
            x_box,
            u_box,
            labels,
            data,
            gamma=run.gamma,
            v_max=v_max,
            rounds=args.refine,
            steps=args.refine_steps,
            eps=0.01 if eps is None else float(eps),
            weights=(1.0, 1.0, 1.0) if weights is None else _three(weights),
            seed=args.seed,
            verifier=verifier,
        )
        rdir = Path(out) / "refined"
        final = verify_icbf(
            res.barrier,
            dynamics,
            phi,
            x_box,
            u_box,
            settings=settings,
            safe=labels,
            command=command + ["(refined)"],
        )
        final.write(rdir)
        save_network(
            res.barrier,
            rdir / "barrier",
            info={
                "refined_from": str(args.run_dir),
                "rounds": len(res.history) - 1,
                "best_round": res.best_round,
            },
        )
        history = [
            {k: v for k, v in h.items() if k != "rates"}
            | {
                "rates": {
                    c: (None if r is None or (isinstance(r, float) and math.isnan(r)) else r)
                    for c, r in h["rates"].items()
                }
            }
            for h in res.history
        ]
        atomic_write_text(
            rdir / "refinement.json",
            json.dumps(
                {
                    "converged": res.converged,
                    "best_round": res.best_round,
                    "residual": res.residual(),
                    "history": history,
                },
                indent=2,
                default=float,
            ),
        )
        print(
            f"refinement: {len(res.history) - 1} rounds, best round {res.best_round}, "
            f"converged={res.converged}, "
            f"residual={res.residual()}"
        )
        for h in res.history:
            print(
                f"  round {h['round']}: "
                + ", ".join(
                    f"{c}={h['violations'][c]}"
                    for c in ("icbf_condition", "bounded_icbf_condition", "label_agreement")
                )
            )
        print(final.summary())
        print(f"wrote {rdir}")
    return 0
