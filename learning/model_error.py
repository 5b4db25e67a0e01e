"""F_θ's model error on held-out data: the ε a certificate with model error is stated for.

On the validation trajectories of D_F (the same split ``train_dynamics`` held
out: ``split_indices`` with the run's seed and stream ("train", 0)), each valid
pair (x_k, u_k, x_{k+1}) gives the mean derivative error over the step::

    e_k = ‖x_{k+1} − Φ_F(x_k, u_k, Δt)‖₂ / Δt        (state units / s)

with Φ_F one RK4 step of F_θ (angles compared on the circle). ε is a quantile
of e_k (default 0.99); the report names the quantile, the split and the count.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from solvers.exceptions import ProblemError

from .checkpoints import LearnedRun
from .data import angle_indices, load_dataset, rng_for
from .fitting import split_indices
from .losses import rk4_torch

__all__ = ["ModelError", "held_out_model_error"]


@dataclass(frozen=True)
class ModelError:
    """ε (state units / s), the quantile it is, and the held-out pairs it comes from."""

    epsilon: float
    quantile: float
    pairs: int
    source: str


def held_out_model_error(run: LearnedRun, quantile: float = 0.99) -> ModelError:
    """The ``quantile`` of F_θ's one-step derivative error on D_F's validation trajectories."""
    if not 0.0 < float(quantile) <= 1.0:
        raise ProblemError(f"quantile must lie in (0, 1], got {quantile!r}")
    path = run.run_dir / "data" / "D_F.npz"
    data = load_dataset(path)
    states, inputs = np.asarray(data["states"]), np.asarray(data["inputs"])
    valid = np.asarray(data.get("valid", np.ones(inputs.shape[:2], dtype=bool)), dtype=bool)
    train = run.config.get("preset_settings", {}).get("train", {})
    fraction = float(train.get("validation_fraction", 0.1))
    seed = int(run.config.get("seed", 0))
    _, val = split_indices(len(states), fraction, rng_for(seed, "train", 0))
    ok = valid[val]
    x = torch.as_tensor(states[val, :-1][ok], dtype=torch.float64)
    u = torch.as_tensor(inputs[val][ok], dtype=torch.float64)
    x_next = torch.as_tensor(states[val, 1:][ok], dtype=torch.float64)
    if len(x) == 0:
        raise ProblemError(f"{path}: no valid held-out pair to measure the model error on")
    F = _float64(run.dynamics)
    dt = float(run.dt)
    with torch.no_grad():
        pred = torch.cat(
            [rk4_torch(F, x[i : i + 8192], u[i : i + 8192], dt) for i in range(0, len(x), 8192)]
        )
    diff = (x_next - pred).numpy()
    for i in angle_indices(run.system):
        diff[:, i] = (diff[:, i] + np.pi) % (2 * np.pi) - np.pi
    err = np.linalg.norm(diff, axis=1) / dt
    eps = float(np.quantile(err, float(quantile)))
    source = (
        f"{100 * quantile:g}% quantile of ||x_next - RK4_F(x, u, dt)|| / dt over {len(err)} "
        f"held-out pairs of D_F (validation trajectories, seed {seed})"
    )
    return ModelError(epsilon=eps, quantile=float(quantile), pairs=len(err), source=source)


def _float64(module: Any) -> Any:
    import copy

    return copy.deepcopy(module).double().eval()
