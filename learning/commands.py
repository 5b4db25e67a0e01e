"""``safefilter datagen | train | simulate SYSTEM``: the learning pipeline's CLI steps.

``main(argv)`` takes ``argv[0]`` in ``datagen | train | simulate``, then
``SYSTEM [--preset small|paper|paper-input] [--out DIR] [--seed S]``. Each step reads the
previous one's outputs from the run folder (default ``runs/SYSTEM-PRESET``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from solvers.exceptions import SafeFilterError

from .presets import PRESETS

__all__ = ["main", "STEPS"]

STEPS = ("datagen", "train", "simulate")


def _parser(step: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=f"safefilter {step}", description=f"learning pipeline step: {step}"
    )
    p.add_argument("system", help="vehicle, quadrotor, quadrotor_pendulum, double_integrator")
    p.add_argument("--preset", default="small", choices=sorted(PRESETS))
    p.add_argument("--out", type=Path, default=None, help="run folder (runs/SYSTEM-PRESET)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2, help="data-generation processes (<= 2)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--device", default=None, help="torch device (default: cuda if present)")
    p.add_argument("--force", action="store_true", help="train: retrain networks on disk")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run one pipeline step; returns the exit status (0 ok, 1 error, 2 usage)."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] not in STEPS:
        print(
            f"usage: safefilter {{{'|'.join(STEPS)}}} SYSTEM [--preset small|paper|paper-input] "
            "[--out DIR] [--seed S]",
            file=sys.stderr,
        )
        return 2
    step = args[0]
    opts = _parser(step).parse_args(args[1:])
    out = opts.out if opts.out is not None else Path("runs") / f"{opts.system}-{opts.preset}"
    import torch

    if opts.threads is not None:
        torch.set_num_threads(max(1, opts.threads))
    from . import pipeline
    from .checkpoints import read_run_config

    progress = not opts.no_progress
    start = time.perf_counter()
    try:
        if step == "datagen":
            paths = pipeline.datagen_step(
                opts.system, opts.preset, out, opts.seed, min(max(opts.workers, 1), 2), progress
            )
            for name, path in paths.items():
                print(f"{name}: {path}")
        else:
            config = read_run_config(out)
            if config["system"]["name"] != opts.system:
                print(
                    f"safefilter {step}: {out} holds system {config['system']['name']!r}, "
                    f"not {opts.system!r}",
                    file=sys.stderr,
                )
                return 2
            if step == "train":
                summary = pipeline.train_step(out, opts.device, progress, opts.force)
                print(json.dumps(summary, indent=2, default=str))
            else:
                metrics = pipeline.simulate_step(out, progress)
                print(pipeline.format_table(metrics))
    except SafeFilterError as err:
        print(f"safefilter {step}: {err}", file=sys.stderr)
        return 1
    print(f"{step} done in {time.perf_counter() - start:.1f} s ({out})")
    return 0
