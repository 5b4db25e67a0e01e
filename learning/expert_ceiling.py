"""How well can an imitation of the expert do at all? ``python -m learning.expert_ceiling RUN``.

The paper's expert NMPC ignores the input set U (docs/design.md §3), and π_θ's output is
saturated into U (``TrainSettings.policy_saturation``). This module drives the
true system from the run's evaluation starts, *without obstacles*, with

- the expert itself (inputs as it plans them: unbounded, unless the run's
  ``expert_input_set``),
- the expert with its inputs saturated exactly as π_θ's are
  (``learning.networks.soft_knee_saturation`` with π_θ's radius and knee, or
  ``priority_saturation`` where π_θ keeps some inputs first),
- π_θ itself,

and reports each one's success (position within the goal tolerance before T)
and median final distance. The saturated expert bounds what an imitation of it
can reach, and so what any filter fed with π_θ can reach. Results go to
``RUN/expert_ceiling.json`` (written atomically).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from safefilter.integrators import rk4_step
from solvers.atomic_io import atomic_write_json

from .checkpoints import load_run
from .data import rng_for
from .presets import Preset

__all__ = ["saturate", "goal_reaching", "expert_ceiling", "main"]


def saturate(
    u: np.ndarray,
    radius: float,
    knee: float = 0.0,
    priority: tuple[int, ...] = (),
    fraction: float = 0.8,
) -> np.ndarray:
    """π_θ's saturation of one input u (m,): radial (``soft_knee_saturation``: untouched
    up to ‖u‖ = knee·r, then bent smoothly toward r; knee 0 is r·tanh(‖u‖/r)), or with
    ``priority`` inputs kept first (``priority_saturation``, within fraction·r)."""
    import torch

    from .networks import priority_saturation, soft_knee_saturation

    if not math.isfinite(radius):
        return u
    z = torch.as_tensor(np.asarray(u, dtype=float)[None])
    if priority:
        return priority_saturation(z, radius, tuple(priority), fraction)[0].numpy()
    return soft_knee_saturation(z, radius, knee)[0].numpy()


def goal_reaching(
    system: Any,
    controller: Callable[[np.ndarray, np.ndarray], np.ndarray],
    starts: np.ndarray,
    horizon: float,
    dt: float,
    tolerance: float,
    reset: Callable[[], None] | None = None,
    progress: bool = True,
    desc: str = "",
) -> dict[str, Any]:
    """Success count and median final goal distance of ``u = controller(x, u_prev)``."""
    from tqdm.auto import tqdm

    goal = np.asarray(system.goal, dtype=float)
    steps = int(round(horizon / dt))
    reached, final = 0, []
    for x0 in tqdm(starts, desc=desc, disable=not progress, leave=False):
        if reset is not None:
            reset()
        x, u = np.asarray(x0, dtype=float), np.zeros(system.input_dim)
        dist = float(np.linalg.norm(system.position(x) - goal))
        for _ in range(steps):
            u = np.asarray(controller(x, u), dtype=float)
            x = rk4_step(system.dynamics, x, u, dt)
            dist = float(np.linalg.norm(system.position(x) - goal))
            if dist <= tolerance:
                reached += 1
                break
        final.append(dist)
    return {
        "success": reached,
        "starts": int(len(starts)),
        "median_final_distance": float(np.median(final)) if final else math.nan,
    }


def expert_ceiling(run_dir: Path | str, starts: int | None = None, progress: bool = True) -> dict:
    """The three goal-reaching rows for a trained run folder (see the module docstring)."""
    import torch

    from safefilter.navigation.nmpc import NMPC

    run = load_run(run_dir)
    preset = Preset.from_dict(run.config["preset_settings"])
    ev, data = preset.evaluation, preset.data
    count = ev.n_starts if starts is None else int(starts)
    x0s = run.system.sample_initial_states(count, rng_for(int(run.config["seed"]), "eval"))
    # π_θ's own saturation (its checkpoint), so older runs are scored as they were trained
    pi_net: Any = run.policy
    radius = math.inf if pi_net.saturation is None else float(pi_net.saturation)
    knee = float(pi_net.saturation_knee)
    priority = tuple(getattr(pi_net, "saturation_priority", ()))
    fraction = float(getattr(pi_net, "saturation_priority_fraction", 0.8))
    expert = NMPC(
        run.system,
        dt=data.dt,
        horizon=data.nmpc_horizon,
        constraints="input" if data.expert_input_set else "expert",
        solver=data.nmpc_solver,
        terminal_weight=10.0,
    )

    def plan(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.asarray(expert(x, u)[0], dtype=float)

    def policy(x: np.ndarray, _u: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            z = torch.as_tensor(x[None], dtype=torch.float32)
            return run.policy(z)[0].double().numpy()

    common = dict(
        system=run.system,
        starts=x0s,
        horizon=ev.horizon,
        dt=data.dt,
        tolerance=ev.goal_tolerance,
        progress=progress,
    )
    rows = {
        "expert": goal_reaching(controller=plan, reset=expert.reset, desc="expert", **common),
        "expert, saturated like π_θ": goal_reaching(
            controller=lambda x, u: saturate(plan(x, u), radius, knee, priority, fraction),
            reset=expert.reset,
            desc="expert saturated",
            **common,
        ),
        "π_θ": goal_reaching(controller=policy, desc="π_θ", **common),
    }
    result = {
        "run": str(run_dir),
        "system": run.system.name,
        "saturation_radius": radius,
        "saturation_knee": knee,
        "saturation_priority": list(priority),
        "saturation_priority_fraction": fraction,
        "obstacles": "ignored (free space)",
        "rows": rows,
    }
    atomic_write_json(Path(run_dir) / "expert_ceiling.json", result)
    return result


def main(argv: list[str] | None = None) -> int:
    """CLI: ``python -m learning.expert_ceiling RUN [--starts N]``."""
    p = argparse.ArgumentParser(prog="python -m learning.expert_ceiling", description=__doc__)
    p.add_argument("run", type=Path, help="trained run folder")
    p.add_argument("--starts", type=int, default=None, help="default: the preset's n_starts")
    p.add_argument("--no-progress", action="store_true")
    opts = p.parse_args(sys.argv[1:] if argv is None else argv)
    result = expert_ceiling(opts.run, opts.starts, progress=not opts.no_progress)
    for name, row in result["rows"].items():
        print(
            f"{name:30s} {row['success']:3d}/{row['starts']}  "
            f"median final distance {row['median_final_distance']:.3f}"
        )
    print(json.dumps({"written": str(Path(opts.run) / "expert_ceiling.json")}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
