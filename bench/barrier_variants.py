"""Which neural h_θ makes the learned vehicle filter safe? Variants of the barrier's
training, each scored on sign accuracy and on the closed loop.

For every variant: h_θ is retrained on a run folder's F_θ and π_θ (kept fixed),
with the run's D_h or a fresh labelled set of ``--labelled`` samples; then its
sign accuracy on the run's D_h_test and the learned closed-form filter from the
run's 100 evaluation starts (collisions, success) are measured. This is the
experiment behind README "Where our measurements disagree with the paper".

Usage::

    python bench/barrier_variants.py runs/vehicle-paper --variants paper long \\
        --out out/barrier_variants

Each variant's closed loop is run at every ``--gammas`` γ₀, without and with the
look-ahead guard (``γ₀`` and ``γ₀+lookahead`` in ``closed_loop_by_gamma``);
``--train-gamma`` sets the γ₀ of the ICBF loss term (default: the run's), and the
trained h_θ is saved beside the result (``OUT/<tag>_barrier.pt``).

Variants (``VARIANTS``, changes to the run's own training settings): ``paper``
(none), ``long`` (1,500 epochs, no early stopping), ``epochs300`` (300 epochs,
patience 60: the paper preset's schedule), ``shaped`` (+ the structured target, α = 10,
β = 50, clipped to ±0.5, 1,500 epochs), ``softplus-shaped`` (Softplus h_θ, shaped,
300 epochs). A result per variant is written
to ``OUT/<variant>.json`` atomically, so a rerun skips the variants done.
Hours on 2 cores for the 100,000-sample variants.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import torch

from learning.checkpoints import load_run, save_network
from learning.data import angle_indices, load_dataset, rng_for
from learning.draws import labelled_samples
from learning.learned_filter import filter_from_run, guard_options
from learning.presets import Preset
from learning.shaping import structured_target
from learning.training import sign_accuracy, train_barrier
from safefilter.simulation import simulate, trajectory_metrics
from solvers.atomic_io import atomic_write_json

SHAPED = {
    "barrier_shaping": 1.0,
    "barrier_alpha": 10.0,
    "barrier_beta": 50.0,
    "barrier_inflate": 0.0,
    "barrier_shaping_clip": 0.5,
}
VARIANTS: dict[str, dict[str, Any]] = {
    "paper": {},
    "long": {"barrier_epochs": 1500, "patience": 1500},
    "shaped": {**SHAPED, "barrier_epochs": 1500, "patience": 1500},
    "epochs300": {"barrier_epochs": 300, "patience": 60},
    "softplus-shaped": {
        **SHAPED,
        "barrier_activation": "softplus",
        "barrier_epochs": 300,
        "patience": 60,
    },
}


def evaluate_variant(
    run_dir: Path,
    name: str,
    labelled: int | None,
    gammas: tuple[float, ...],
    train_gamma: float | None = None,
    checkpoint: Path | None = None,
) -> dict[str, Any]:
    """Train the variant's h_θ (ICBF term with γ₀ = ``train_gamma``, default the run's)
    and score it (see the module docstring); the network is saved to ``checkpoint``."""
    torch.set_num_threads(1)
    run = load_run(run_dir)
    preset = Preset.from_dict(run.config["preset_settings"])
    settings = dataclasses.replace(preset.train, **VARIANTS[name])
    data = (
        labelled_samples(run.system, labelled, preset.data, rng_for(0, "D_h", 777))
        if labelled
        else load_dataset(Path(run_dir) / "data" / "D_h")
    )
    test = load_dataset(Path(run_dir) / "data" / "D_h_test")
    shaping = (
        structured_target(
            run.system,
            alpha=settings.barrier_alpha,
            beta=settings.barrier_beta,
            inflate=settings.barrier_inflate,
        )
        if settings.barrier_shaping > 0
        else None
    )
    train_gamma = run.gamma if train_gamma is None else float(train_gamma)
    start = time.perf_counter()
    barrier, log = train_barrier(
        data,
        run.dynamics.requires_grad_(False),
        run.policy.requires_grad_(False),
        settings,
        train_gamma,
        run.gain,
        angle_indices(run.system),
        0,
        "cpu",
        True,
        shaping=shaping,
    )
    seconds = time.perf_counter() - start
    if checkpoint is not None:
        save_network(barrier, checkpoint, {"variant": name, "train_gamma": train_gamma})
    trained = dataclasses.replace(run, barrier=barrier.requires_grad_(False))
    starts = run.system.sample_initial_states(
        preset.evaluation.n_starts, rng_for(int(run.config["seed"]), "eval")
    )
    loops = {}
    for gamma in gammas:
        for lookahead in (False, True):
            success = collisions = colliding = 0
            for x0 in starts:
                guards = guard_options(run.system)["guards"]
                filt = filter_from_run(
                    trained,
                    mode="closed_form",
                    gamma=gamma,
                    guards=guards if lookahead else guards[:-1],  # the look-ahead is last
                )
                traj = simulate(
                    run.system,
                    filt,
                    x0,
                    horizon=preset.evaluation.horizon,
                    dt=run.dt,
                    goal_tolerance=preset.evaluation.goal_tolerance,
                )
                met = trajectory_metrics(run.system, traj)
                success += met.success
                collisions += met.collisions
                colliding += met.collisions > 0
            loops[f"{gamma}{'+lookahead' if lookahead else ''}"] = {
                "success": int(success),
                "collision_steps": int(collisions),
                "collision_trajectories": int(colliding),
            }
    return {
        "variant": name,
        "settings": VARIANTS[name],
        "train_gamma": train_gamma,
        "labelled_samples": int(len(data["safe"])),
        "train_seconds": seconds,
        "epochs": len(log.rows),
        "best_epoch": log.best_epoch,
        "sign_accuracy_test": sign_accuracy(barrier, test["states"], test["inputs"], test["safe"]),
        "closed_loop_by_gamma": loops,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", type=Path)
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=sorted(VARIANTS))
    p.add_argument("--labelled", type=int, default=None, help="fresh D_h of this size")
    p.add_argument("--gammas", type=float, nargs="+", default=[1.0], help="filter γ₀ values")
    p.add_argument(
        "--train-gamma", type=float, default=None, help="γ₀ of the ICBF loss term (the run's)"
    )
    p.add_argument("--out", type=Path, default=Path("out/barrier_variants"))
    opts = p.parse_args()
    for name in opts.variants:
        tag = f"{name}-{opts.labelled}" if opts.labelled else name
        if opts.train_gamma is not None:
            tag += f"-g{opts.train_gamma:g}"
        path = opts.out / f"{tag}.json"
        if path.exists():
            print(f"{tag}: done ({path})")
            continue
        result = evaluate_variant(
            opts.run,
            name,
            opts.labelled,
            tuple(opts.gammas),
            opts.train_gamma,
            opts.out / f"{tag}_barrier",
        )
        opts.out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(path, result)
        print(json.dumps(result))


if __name__ == "__main__":
    main()
