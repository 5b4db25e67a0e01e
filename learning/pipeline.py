"""The learning pipeline end to end: data → training → closed loop → metrics → figures.

``run_pipeline(system, preset, out, seed)`` runs the three steps that the CLI
also exposes one by one (``safefilter datagen | train | simulate``), each
reading the previous one's outputs from the run folder (see
``learning.checkpoints`` for the layout). The closed loop starts from
``evaluation.n_starts`` seeded states drawn from the run's ``"eval"`` seed
stream (disjoint from every training draw) among the system's obstacles, and
compares the learned filter (closed form and QP) with the analytic-ICBF oracle
(true model, analytic rows, α = γ₀ = 5) driven by the same π_θ, and, where the
system has one, by its hand-written nominal law.
"""

from __future__ import annotations

import math
import re
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from safefilter.filter import ICBFFilter
from safefilter.navigation.supervisor import DeadlockSupervisor, GoalSwitchingPolicy
from safefilter.oracle import oracle_filter
from safefilter.simulation import simulate, trajectory_metrics
from safefilter.systems.registry import make_system
from safefilter.torch_models import TorchPolicy
from solvers.atomic_io import atomic_write_json
from solvers.exceptions import ProblemError
from solvers.executors import Executor, ExecutorOptions

from .checkpoints import LearnedRun, load_run, read_run_config, write_run_config
from .data import (
    generate_data,
    load_dataset,
    package_version,
    rng_for,
    rng_seed,
    system_from_spec,
    system_spec,
)
from .draws import labelled_samples, nominal_policy
from .figures import figure_barrier, figure_closed_loop, figure_rollouts, model_rollouts
from .learned_filter import filter_from_run, supervised_filter_from_run
from .presets import Preset, get_preset
from .training import sign_accuracy, train_all

__all__ = [
    "datagen_step",
    "train_step",
    "simulate_step",
    "run_pipeline",
    "rollout_errors",
    "evaluate_controllers",
    "format_table",
]


def _init_run(run_dir: Path, system_name: str, preset: Preset, seed: int) -> Any:
    """Create or check run.json; returns the system."""
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / "run.json"
    if path.exists():
        config = read_run_config(run_dir)
        if (
            config["system"]["name"] != system_name
            or config.get("preset") != preset.name
            or int(config["seed"]) != int(seed)
        ):
            raise ProblemError(
                f"{path} belongs to system={config['system']['name']!r}, "
                f"preset={config.get('preset')!r}, seed={config['seed']}; use another --out"
            )
        changed = _changed_settings(Preset.from_dict(config["preset_settings"]), preset)
        if changed:
            raise ProblemError(
                f"{path} was made with other {preset.name!r} preset settings ({', '.join(changed)}:"
                " the preset changed since); use another --out"
            )
        return system_from_spec(config["system"], seed=seed)
    system = make_system(system_name, seed=seed)
    ev = preset.evaluation
    write_run_config(
        run_dir,
        {
            "system": system_spec(system),
            "preset": preset.name,
            "preset_settings": preset.as_dict(),
            "seed": int(seed),
            "dt": preset.data.dt,
            "gamma": ev.gamma,
            "gain": ev.gain,
            "obstacles": system_spec(system)["obstacles"],
            "version": package_version(),
        },
    )
    return system


def _changed_settings(old: Preset, new: Preset) -> list[str]:
    """``group.field old → new`` for every setting that differs between two presets."""
    a, b = old.as_dict(), new.as_dict()
    return [
        f"{group}.{key} {a[group][key]!r} → {b[group][key]!r}"
        for group in ("data", "train", "evaluation")
        for key in b[group]
        if a[group].get(key) != b[group][key]
    ]


def datagen_step(
    system: str,
    preset: Preset | str,
    out: Path,
    seed: int = 0,
    workers: int = 2,
    progress: bool = True,
    executor: Executor | ExecutorOptions | None = None,
) -> dict[str, Path]:
    """Write run.json and data/{D_F,D_c,D_h,D_h_test}.npz (resumable).

    The shards run on ``executor`` (``solvers.executors``; None: ``workers`` local
    processes); the data are the same on every executor.
    """
    preset = get_preset(preset)
    sys_obj = _init_run(Path(out), system, preset, seed)
    return generate_data(
        out, sys_obj, preset, seed, workers=workers, progress=progress, executor=executor
    )


def train_step(
    out: Path, device: str | None = None, progress: bool = True, force: bool = False
) -> dict[str, Any]:
    """Train the three networks of the run folder ``out`` (its preset and seed)."""
    config = read_run_config(out)
    preset = Preset.from_dict(config["preset_settings"])
    system = system_from_spec(config["system"], seed=int(config["seed"]))
    return train_all(out, system, preset, int(config["seed"]), device, progress, force)


def rollout_errors(run: LearnedRun, preset: Preset, seed: int) -> dict[str, Any]:
    """F_θ's position error over held-out random-input trajectories (``model_rollouts``:
    open loop for the vehicle, closed through the exploration law for the quadrotors)."""
    settings = preset.data
    data, pred = model_rollouts(
        run.system,
        run.dynamics,
        preset.evaluation.n_rollouts,
        settings,
        rng_seed(seed, "D_F_test", 0),
    )
    keep = data["valid"].all(axis=1)
    states, pred = data["states"][keep], pred[keep]
    err = np.linalg.norm(run.system.position(pred) - run.system.position(states), axis=-1)
    return {
        "trajectories": int(len(states)),
        "horizon_s": settings.random_horizon,
        "median_final_position_error": float(np.median(err[:, -1])),
        "median_max_position_error": float(np.median(err.max(axis=1))),
        "mean_final_position_error": float(np.mean(err[:, -1])),
        "median_position_error_at_1s": float(np.median(err[:, min(10, err.shape[1] - 1)])),
    }


def _oracle(system: Any, policy: Any, preset: Preset) -> ICBFFilter:
    ev = preset.evaluation
    return oracle_filter(
        system,
        policy,
        dt=preset.data.dt,
        alpha=ev.oracle_alpha,
        gamma=ev.oracle_gamma,
        gain=ev.gain,
    )


def _supervised_oracle(system: Any, nominal: Any, preset: Preset) -> DeadlockSupervisor:
    """The oracle filter around ``nominal`` under the deadlock supervisor."""
    policy = GoalSwitchingPolicy.for_system(nominal, system)
    return DeadlockSupervisor(system, _oracle(system, policy, preset), policy, dt=preset.data.dt)


def _structured_applies(system: Any) -> bool:
    """The structured barrier needs ∂ṗ/∂u ≠ 0 (relative degree 1): the vehicle."""
    return system.name == "vehicle"


def evaluate_controllers(
    run: LearnedRun, preset: Preset, seed: int, progress: bool = True
) -> tuple[dict[str, Any], dict[str, list[Any]]]:
    """Closed-loop metrics per method on the same seeded starts; also the trajectories."""
    from tqdm.auto import tqdm

    system, ev = run.system, preset.evaluation
    starts = system.sample_initial_states(ev.n_starts, rng_for(seed, "eval"))
    makers: dict[str, Any] = {
        f"learned ({mode})": (lambda mode=mode: filter_from_run(run, mode=mode))
        for mode in ev.modes
    }
    if _structured_applies(system):
        makers["learned, structured h on F_θ (closed_form)"] = lambda: filter_from_run(
            run, mode="closed_form", barrier="structured"
        )
    pi = TorchPolicy(run.policy)
    makers["oracle (true F, analytic h, π_θ)"] = lambda: _oracle(system, pi, preset)
    try:
        nominal = nominal_policy(system)
        makers["oracle (true F, analytic h, nominal)"] = lambda: _oracle(system, nominal, preset)
    except Exception:  # a system without a hand-written nominal law
        nominal = None
    # the deadlock supervisor (safefilter.navigation.supervisor) over the learned filter
    # and the oracle
    makers["learned (closed_form) + supervisor"] = lambda: supervised_filter_from_run(run)
    if nominal is not None:
        makers["oracle (true F, analytic h, nominal) + supervisor"] = lambda: _supervised_oracle(
            system, nominal, preset
        )
    results: dict[str, Any] = {}
    trajectories: dict[str, list[Any]] = {}
    for name, make in makers.items():
        rows, trajs = [], []
        for x0 in tqdm(starts, desc=f"simulate {name}", disable=not progress, leave=False):
            ctrl = make()
            traj = simulate(
                system,
                ctrl,
                x0,
                horizon=ev.horizon,
                dt=preset.data.dt,
                goal_tolerance=ev.goal_tolerance,
            )
            met = trajectory_metrics(system, traj)
            rows.append((met, met.input_violations, bool(np.isfinite(traj.states).all())))
            trajs.append(traj)
        mets = [r[0] for r in rows]
        success = [m.success for m in mets]
        costs = [m.cost for m in mets if m.success]
        results[name] = {
            "starts": len(mets),
            "success": int(sum(success)),
            "success_rate": float(np.mean(success)),
            "collision_steps": int(sum(m.collisions for m in mets)),
            "collision_trajectories": int(sum(m.collisions > 0 for m in mets)),
            "input_violation_steps": int(sum(r[1] for r in rows)),
            "max_input_norm": float(
                max(
                    np.linalg.norm(t.inputs, axis=-1).max() if len(t.inputs) else 0.0 for t in trajs
                )
            ),
            "min_clearance": float(min(m.min_clearance for m in mets)),
            "controller_time_per_trajectory_s": float(np.mean([m.controller_time for m in mets])),
            "controller_time_per_step_ms": 1e3
            * float(
                sum(m.controller_time for m in mets) / max(1, sum(len(t.inputs) for t in trajs))
            ),
            "mean_cost_successful": float(np.mean(costs)) if costs else math.nan,
            "fallback_steps": int(sum(m.fallbacks for m in mets)),
            "non_finite_trajectories": int(sum(not r[2] for r in rows)),
        }
        trajectories[name] = trajs
    return results, trajectories


def simulate_step(out: Path, progress: bool = True, figures: bool = True) -> dict[str, Any]:
    """Closed loop, model checks, metrics.json and figures for a trained run folder."""
    out = Path(out)
    run = load_run(out)
    config = run.config
    preset = Preset.from_dict(config["preset_settings"])
    seed = int(config["seed"])
    start = time.perf_counter()
    test = load_dataset(out / "data" / "D_h_test")
    near = labelled_samples(
        run.system, preset.data.n_labelled_test, preset.data, rng_for(seed, "D_h_test", 10**6)
    )
    torch_threads = torch.get_num_threads()
    metrics: dict[str, Any] = {
        "system": run.system.name,
        "preset": preset.name,
        "seed": seed,
        "dynamics_rollout": rollout_errors(run, preset, seed),
        "barrier": {
            "test_samples": int(len(test["safe"])),
            "sign_accuracy_test": sign_accuracy(
                run.barrier, test["states"], test["inputs"], test["safe"]
            ),
            "near_boundary_samples": int(len(near["safe"])),
            "sign_accuracy_near_boundary_mix": sign_accuracy(
                run.barrier, near["states"], near["inputs"], near["safe"]
            ),
        },
        "torch_threads": torch_threads,
        "version": package_version(),
    }
    policy_log = out / "models" / "policy_log.json"
    if policy_log.exists():
        import json

        metrics["policy_validation"] = json.loads(policy_log.read_text())["summary"]
    # one-sample torch calls are latency-bound: extra threads only add overhead
    torch.set_num_threads(1)
    try:
        closed, trajectories = evaluate_controllers(run, preset, seed, progress)
    finally:
        torch.set_num_threads(torch_threads)
    metrics["closed_loop"] = closed
    if figures:
        fig_dir = out / "figures"
        paths = [
            figure_rollouts(
                run.system,
                run.dynamics,
                preset.data,
                fig_dir / "fig2_neural_ode_rollouts.png",
                seed,
            ),
            figure_barrier(run.system, run.barrier, fig_dir / "fig3_barrier_planes.png"),
        ]
        for name, trajs in trajectories.items():
            slug = re.sub(r"[^a-z0-9]+", "_", name.replace("θ", "theta").lower()).strip("_")
            paths.append(
                figure_closed_loop(run.system, trajs, fig_dir / f"closed_loop_{slug}.png", name)
            )
        metrics["figures"] = [str(p.relative_to(out)) for p in paths]
    metrics["simulate_seconds"] = time.perf_counter() - start
    atomic_write_json(out / "metrics.json", metrics)
    return metrics


def format_table(metrics: dict[str, Any]) -> str:
    """A plain-text table of the closed-loop and model metrics."""
    lines = []
    head = (
        f"{'method':<50} {'success':>8} {'coll.':>6} {'‖u‖>r':>6} {'min clear':>10} "
        f"{'ctrl s/traj':>11} {'ms/step':>8} {'cost':>8}"
    )
    lines += [head, "-" * len(head)]
    for name, r in metrics["closed_loop"].items():
        lines.append(
            f"{name:<50} {r['success']:>4}/{r['starts']:<3} {r['collision_steps']:>6} "
            f"{r['input_violation_steps']:>6} {r['min_clearance']:>10.4f} "
            f"{r['controller_time_per_trajectory_s']:>11.4f} "
            f"{r['controller_time_per_step_ms']:>8.3f} {r['mean_cost_successful']:>8.3f}"
        )
    d, b = metrics["dynamics_rollout"], metrics["barrier"]
    lines += [
        "",
        f"F_θ: median {d['horizon_s']:.0f} s rollout position error "
        f"{d['median_final_position_error']:.4f} (final), "
        f"{d['median_max_position_error']:.4f} (max) over {d['trajectories']} trajectories",
        f"h_θ: sign accuracy {100 * b['sign_accuracy_test']:.2f}% on {b['test_samples']} "
        f"held-out samples (uniform box), {100 * b['sign_accuracy_near_boundary_mix']:.2f}% "
        f"on {b['near_boundary_samples']} near-boundary-mix samples",
    ]
    return "\n".join(lines)


def run_pipeline(
    system: str = "vehicle",
    preset: Preset | str = "small",
    out: Path | str | None = None,
    seed: int = 0,
    workers: int = 2,
    device: str | None = None,
    progress: bool = True,
    verbose: bool = True,
    executor: Executor | ExecutorOptions | None = None,
) -> dict[str, Any]:
    """datagen → train → closed loop → metrics → figures; returns the metrics dict.

    ``out`` defaults to ``runs/SYSTEM-PRESET``. Each step resumes from what is on
    disk. With ``verbose`` the metrics table is printed. The data-generation shards
    run on ``executor`` (None: ``workers`` local processes).
    """
    preset = get_preset(preset)
    out = Path(out) if out is not None else Path("runs") / f"{system}-{preset.name}"
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    datagen_step(system, preset, out, seed, workers, progress, executor)
    timings["datagen_s"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    train_summary = train_step(out, device, progress)
    timings["train_s"] = time.perf_counter() - t1
    t2 = time.perf_counter()
    metrics = simulate_step(out, progress)
    timings["simulate_s"] = time.perf_counter() - t2
    timings["total_s"] = time.perf_counter() - t0
    metrics["timings"] = timings
    metrics["training"] = train_summary
    atomic_write_json(out / "metrics.json", metrics)
    if verbose:
        print(format_table(metrics))
        print(
            f"\nrun folder {out}: datagen {timings['datagen_s']:.1f} s, train "
            f"{timings['train_s']:.1f} s, simulate {timings['simulate_s']:.1f} s, total "
            f"{timings['total_s']:.1f} s"
        )
    return metrics
