"""``safefilter datagen | train | simulate SYSTEM``: the learning pipeline's CLI steps.

``main(argv)`` takes ``argv[0]`` in ``datagen | train | simulate``, then that step's
options (``safefilter STEP --help``; ``build_parser(step)``). Each step reads the
previous one's outputs from the run folder (default ``runs/SYSTEM-PRESET``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from safefilter.cli import (
    add_executor_options,
    add_out_option,
    add_progress_option,
    add_seed_option,
    command_parser,
    executor_options,
)
from solvers.exceptions import SafeFilterError

from .presets import PRESETS

__all__ = ["main", "STEPS", "build_parser"]

STEPS = ("datagen", "train", "simulate")

_DESCRIPTIONS = {
    "datagen": "Write a run folder's run.json and the data sets D_F, D_c, D_h and D_h_test\n"
    "(resumable: the shards already on disk are kept).",
    "train": "Train F_θ, π_θ and h_θ on a run folder's data (networks already trained\n"
    "are kept unless --force).",
    "simulate": "Closed loops of the learned filter and the oracle from a trained run\n"
    "folder; writes metrics.json and the figures.",
}


def _add_run_options(p: argparse.ArgumentParser, preset_help: str) -> None:
    """SYSTEM, --preset and --out: which run folder a step works on."""
    p.add_argument("system", help="vehicle, quadrotor, quadrotor_pendulum, double_integrator")
    p.add_argument("--preset", default="small", choices=sorted(PRESETS), help=preset_help)
    add_out_option(p, None, "run folder (default: runs/SYSTEM-PRESET)")


def _add_threads_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch CPU threads (default: the cores available to this process)",
    )


def build_parser(step: str) -> argparse.ArgumentParser:
    """The parser of one step, with only that step's options."""
    if step not in STEPS:
        raise ValueError(f"unknown step {step!r}; expected one of {STEPS}")
    p = command_parser(step, _DESCRIPTIONS[step])
    if step == "datagen":
        _add_run_options(p, "data, training and evaluation settings")
        add_seed_option(p, "seed of every random draw of the run")
        add_executor_options(p, "the data-generation shards")
    else:
        _add_run_options(p, "names the default run folder; the settings come from its run.json")
        _add_threads_option(p)
        if step == "train":
            p.add_argument(
                "--device", default=None, help="torch device (default: cuda if present, else cpu)"
            )
            p.add_argument("--force", action="store_true", help="retrain networks on disk")
    add_progress_option(p)
    return p


def main(argv: list[str] | None = None) -> int:
    """Run one pipeline step; returns the exit status (0 ok, 1 error, 2 usage)."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] not in STEPS:
        print(
            f"usage: safefilter {{{'|'.join(STEPS)}}} SYSTEM [options]; "
            "'safefilter STEP --help' lists a step's options",
            file=sys.stderr,
        )
        return 2
    step = args[0]
    opts = build_parser(step).parse_args(args[1:])
    out = opts.out if opts.out is not None else Path("runs") / f"{opts.system}-{opts.preset}"
    if step != "datagen":
        from solvers.executors import available_cores, limit_threads

        # One worker on the cores this process may use (torch's own default counts
        # the machine's cores, whatever the affinity mask allows).
        threads = opts.threads if opts.threads is not None else available_cores()
        limit_threads(max(1, threads))
        import torch

        torch.set_num_threads(max(1, threads))
    from . import pipeline
    from .checkpoints import read_run_config

    progress = not opts.no_progress
    start = time.perf_counter()
    try:
        if step == "datagen":
            paths = pipeline.datagen_step(
                opts.system,
                opts.preset,
                out,
                opts.seed,
                progress=progress,
                executor=executor_options(opts),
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
