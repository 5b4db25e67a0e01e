"""Training of F_θ, π_θ and h_θ (docs/design.md §3): Adam, held-out split, early stopping.

- **F_θ**: one-step RK4 loss ``Σ ‖x_i − Φ_{F_θ}(x_{i−1}, u_{i−1}, Δt)‖²`` over the
  random-input trajectories (``learning.losses.one_step_loss``), in coordinates
  scaled by the spread of the one-step increments so that every state
  coordinate counts alike (RK4 commutes with the scaling, so this is the same
  loss, reweighted); optional multi-step rollout loss over windows.
- **π_θ**: regression on the expert's (x, u) pairs, squared error in units of
  the inputs' standard deviation.
- **h_θ**: ``learning.losses.barrier_loss`` (hinge terms + the corrected ICBF
  term) with F_θ and φ = ∂π_θ/∂x·F_θ − K(u − π_θ) fixed, plus a classification
  margin ``δ``: ``(δ − h)_+`` on safe and ``(h + δ)_+`` on unsafe samples.

Validation splits are drawn from the run's ``"train"`` seed stream; the split
of D_F and D_c is by trajectory. The best validation state is kept; training
stops after ``patience`` epochs without improvement (``learning.fitting.fit``).
Every epoch is logged to ``models/NAME_log.csv`` and ``.json``.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from solvers.exceptions import ProblemError

from .augment import has_rotation_symmetry, rotated_copies
from .checkpoints import load_network, save_network
from .data import angle_indices, load_dataset, rng_for
from .fitting import TrainingLog, fit, seed_everything, select_device, split_indices, to_tensor
from .losses import barrier_loss, one_step_loss, rk4_torch
from .networks import BarrierNet, DynamicsNet, FeatureSpans, PolicyNet
from .phi import LearnedPhi
from .presets import Preset, TrainSettings, get_preset
from .shaping import structured_target

__all__ = [
    "train_dynamics",
    "train_policy",
    "train_barrier",
    "sign_accuracy",
    "feature_spans",
    "train_all",
]


BARRIER_MARGIN = 0.02
"""h_θ's classification margin δ (units of h): the hinge terms push h ≥ δ on safe and
h ≤ −δ on unsafe samples (``train_barrier``)."""


def _saturation_shape(settings: TrainSettings, priority: tuple[int, ...]) -> dict[str, Any]:
    """PolicyNet's saturation keywords: priority form (knee 0) or radial with the knee."""
    if settings.policy_saturation_priority and priority:
        return {
            "saturation_priority": tuple(priority),
            "saturation_priority_fraction": settings.policy_priority_fraction,
        }
    return {"saturation_knee": settings.policy_saturation_knee}


# ----------------------------------------------------------------------------- F_θ
def train_dynamics(
    data: dict[str, np.ndarray],
    dt: float,
    settings: TrainSettings,
    angles: tuple[int, ...] = (),
    seed: int = 0,
    device: torch.device | str | None = None,
    progress: bool = True,
    spans: FeatureSpans | None = None,
) -> tuple[DynamicsNet, TrainingLog]:
    """Fit F_θ to D_F (``states`` (N, K+1, n), ``inputs`` (N, K, m), optional ``valid``);
    ``spans`` floors the standardization (``feature_spans``)."""
    device = select_device(device)
    states, inputs = np.asarray(data["states"]), np.asarray(data["inputs"])
    if states.ndim != 3 or inputs.ndim != 3 or states.shape[1] != inputs.shape[1] + 1:
        raise ProblemError(
            f"D_F must hold states (N, K+1, n) and inputs (N, K, m), got "
            f"{states.shape}, {inputs.shape}"
        )
    valid = np.asarray(data.get("valid", np.ones(inputs.shape[:2], dtype=bool)), dtype=bool)
    n, m = states.shape[2], inputs.shape[2]
    train_tr, val_tr = split_indices(
        len(states), settings.validation_fraction, rng_for(seed, "train", 0)
    )

    def pairs(tr: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        ok = valid[tr]
        return (
            to_tensor(states[tr, :-1][ok], device),
            to_tensor(inputs[tr][ok], device),
            to_tensor(states[tr, 1:][ok], device),
        )

    x, u, xn = pairs(train_tr)
    xv, uv, xnv = pairs(val_tr)
    seed_everything(seed)
    model = DynamicsNet(n, m, angle_indices=angles).to(device)
    model.fit_normalization(x, u, (xn - x) / dt, spans)
    scale = (xn - x).std(0).clamp(min=1e-6)

    def scaled(z: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        return model(z * scale, w) / scale

    H = settings.rollout_steps
    windows = None
    if H > 0:
        K = inputs.shape[1]
        starts = [
            (t, k) for t in train_tr for k in range(0, K - H + 1) if valid[t, k : k + H].all()
        ]
        if starts:
            windows = torch.as_tensor(np.asarray(starts), device=device)
        traj_x, traj_u = to_tensor(states, device), to_tensor(inputs, device)
    gen = torch.Generator(device="cpu").manual_seed(int(seed) + 1)

    def batch_loss(idx: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        loss = one_step_loss(scaled, x[idx] / scale, u[idx], xn[idx] / scale, dt)
        parts = {"one_step": float(loss.detach())}
        if windows is not None:
            pick = windows[
                torch.randint(len(windows), (settings.rollout_batch,), generator=gen).to(device)
            ]
            t, k0 = pick[:, 0], pick[:, 1]
            z = traj_x[t, k0] / scale
            roll = z.new_zeros(())
            for j in range(H):
                z = rk4_torch(scaled, z, traj_u[t, k0 + j], dt)
                roll = roll + ((z - traj_x[t, k0 + j + 1] / scale) ** 2).sum(-1).mean()
            roll = roll / H
            parts["rollout"] = float(roll.detach())
            loss = loss + settings.rollout_weight * roll
        return loss, parts

    def val_loss() -> tuple[float, dict[str, float]]:
        with torch.no_grad():
            out = float(one_step_loss(scaled, xv / scale, uv, xnv / scale, dt))
        return out, {}

    log = fit(
        model,
        "dynamics",
        len(x),
        settings,
        batch_loss,
        val_loss,
        progress,
        device,
    )
    return model.cpu(), log


# ----------------------------------------------------------------------------- π_θ
def train_policy(
    data: dict[str, np.ndarray],
    settings: TrainSettings,
    angles: tuple[int, ...] = (),
    seed: int = 0,
    device: torch.device | str | None = None,
    progress: bool = True,
    input_radius: float | None = None,
    saturation_priority: tuple[int, ...] = (),
    spans: FeatureSpans | None = None,
) -> tuple[PolicyNet, TrainingLog]:
    """Fit π_θ to D_c (``states`` (N, n), ``inputs`` (N, m), ``trajectory`` (N,)).

    The regression is on the raw output; with ``settings.policy_saturation`` and
    ``input_radius`` r_U, the module's output is saturated to ``policy_saturation·r_U``
    (untouched below ``policy_saturation_knee`` of that radius), the
    ``saturation_priority`` inputs first where given and
    ``settings.policy_saturation_priority`` (``learning.networks.priority_saturation``).
    ``spans`` floors the standardization (``feature_spans``).
    """
    device = select_device(device)
    states, inputs = np.asarray(data["states"]), np.asarray(data["inputs"])
    if states.ndim != 2 or inputs.ndim != 2 or len(states) != len(inputs) or len(states) < 2:
        raise ProblemError(
            f"D_c must hold states (N, n) and inputs (N, m) with N >= 2, got "
            f"{states.shape}, {inputs.shape}"
        )
    traj = np.asarray(data.get("trajectory", np.arange(len(states))))
    ids = np.unique(traj)
    train_ids, val_ids = split_indices(
        len(ids), settings.validation_fraction, rng_for(seed, "train", 1)
    )
    is_val = np.isin(traj, ids[val_ids])
    x, u = to_tensor(states[~is_val], device), to_tensor(inputs[~is_val], device)
    xv, uv = to_tensor(states[is_val], device), to_tensor(inputs[is_val], device)
    if len(xv) == 0:
        xv, uv = x, u
    seed_everything(seed + 1)
    sat = (
        None
        if settings.policy_saturation is None or input_radius is None
        else settings.policy_saturation * input_radius
    )
    model = PolicyNet(
        states.shape[1],
        inputs.shape[1],
        angle_indices=angles,
        saturation=sat,
        **_saturation_shape(settings, saturation_priority),
    ).to(device)
    model.fit_normalization(x, u, spans)
    sigma: torch.Tensor = model.out_std

    def batch_loss(idx: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        return (((model.raw(x[idx]) - u[idx]) / sigma) ** 2).sum(-1).mean(), {}

    def val_loss() -> tuple[float, dict[str, float]]:
        with torch.no_grad():
            err = model.raw(xv) - uv
            scaled = float(((err / sigma) ** 2).sum(-1).mean())
            rmse = float((err**2).sum(-1).mean().sqrt())
        return scaled, {"rmse": rmse}

    log = fit(
        model,
        "policy",
        len(x),
        settings,
        batch_loss,
        val_loss,
        progress,
        device,
    )
    return model.cpu(), log


# ----------------------------------------------------------------------------- h_θ
def sign_accuracy(
    barrier: Any, states: np.ndarray, inputs: np.ndarray, safe: np.ndarray, batch: int = 8192
) -> float:
    """Share of samples with ``h > 0`` on safe and ``h ≤ 0`` on unsafe labels."""
    hs = []
    with torch.no_grad():
        for i in range(0, len(states), batch):
            hs.append(
                barrier(
                    to_tensor(states[i : i + batch], torch.device("cpu")),
                    to_tensor(inputs[i : i + batch], torch.device("cpu")),
                ).numpy()
            )
    h = np.concatenate(hs) if hs else np.zeros(0)
    return float(np.mean((h > 0) == np.asarray(safe, dtype=bool))) if len(h) else float("nan")


def train_barrier(
    data: dict[str, np.ndarray],
    dynamics: nn.Module,
    policy: nn.Module,
    settings: TrainSettings,
    gamma: float = 1.0,
    gain: float = 10.0,
    angles: tuple[int, ...] = (),
    seed: int = 0,
    device: torch.device | str | None = None,
    progress: bool = True,
    margin: float = BARRIER_MARGIN,
    shaping: Any = None,
    spans: FeatureSpans | None = None,
) -> tuple[BarrierNet, TrainingLog]:
    """Fit h_θ to D_h (``states``, ``inputs``, ``safe``) with the ICBF loss.

    F_θ and φ are evaluated once per sample (they are fixed while h_θ learns).
    ``margin`` δ is the classification margin in units of h. ``shaping``, a
    ``target(x, u, f) -> (N,)`` (``learning.shaping.structured_target``), adds
    ``settings.barrier_shaping · mean((h_θ − clip(target))²)``; safe pairs with a
    negative target (doomed: moving into an obstacle faster than they can stop) then
    take no hinge term, so the learned zero level set may bend inside the labels' safe
    set as an ICBF's must. ``spans`` floors the standardization (``feature_spans``).
    """
    device = select_device(device)
    states, inputs = np.asarray(data["states"]), np.asarray(data["inputs"])
    safe_np = np.asarray(data["safe"], dtype=bool)
    if states.ndim != 2 or len(states) != len(inputs) or safe_np.shape != (len(states),):
        raise ProblemError(
            f"D_h must hold states (N, n), inputs (N, m), safe (N,), got "
            f"{states.shape}, {inputs.shape}, {safe_np.shape}"
        )
    train_idx, val_idx = split_indices(
        len(states), settings.validation_fraction, rng_for(seed, "train", 2)
    )
    x_all, u_all = to_tensor(states, device), to_tensor(inputs, device)
    safe_all = torch.as_tensor(safe_np, device=device)
    dynamics = dynamics.to(device).eval()
    policy = policy.to(device).eval()
    phi_fn = LearnedPhi(policy, dynamics, gain)
    with torch.no_grad():
        f_all = torch.cat(
            [dynamics(x_all[i : i + 8192], u_all[i : i + 8192]) for i in range(0, len(x_all), 8192)]
        )
    f_phi = []
    for i in range(0, len(x_all), 8192):
        with torch.no_grad():
            f_phi.append(phi_fn(x_all[i : i + 8192], u_all[i : i + 8192]))
    phi_all = torch.cat(f_phi)
    target_all = None
    hinge = torch.ones_like(safe_all)
    if shaping is not None and settings.barrier_shaping > 0:
        with torch.no_grad():
            target_all = shaping(x_all, u_all, f_all)
            # Unsafe pairs must end below zero whatever the target says. Safe pairs
            # whose target is negative (heading into an obstacle too fast to stop:
            # safe now, doomed soon) are left to the target alone: neither hinge.
            target_all = torch.where(safe_all, target_all, torch.clamp(target_all, max=-margin))
            hinge = ~safe_all | (target_all > 0)
            clip = settings.barrier_shaping_clip
            if clip is not None:
                target_all = target_all.clamp(-clip, clip)
    tr = torch.as_tensor(train_idx, device=device)
    va = torch.as_tensor(val_idx, device=device)
    seed_everything(seed + 2)
    model = BarrierNet(
        states.shape[1],
        inputs.shape[1],
        activation=settings.barrier_activation,
        angle_indices=angles,
    ).to(device)
    model.fit_normalization(x_all[tr], u_all[tr], spans=spans)

    def loss_on(idx: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        x_b, u_b = x_all[idx], u_all[idx]
        keep = hinge[idx]
        f_b, phi_b, s_b = f_all[idx][keep], phi_all[idx][keep], safe_all[idx][keep]
        captured: dict[str, torch.Tensor] = {}

        def h_fn(xx: torch.Tensor, uu: torch.Tensor) -> torch.Tensor:
            captured["h"] = model(xx, uu)
            return captured["h"]

        loss, parts = barrier_loss(
            h_fn,
            x_b[keep],
            u_b[keep],
            s_b,
            lambda *_: f_b,
            lambda *_: phi_b,
            gamma=gamma,
            eps=settings.barrier_eps,
            v_max=settings.barrier_v_max,
            weights=settings.barrier_weights,
        )
        h = captured["h"]
        sf = s_b.to(h.dtype)
        margin_term = (torch.relu(margin - h) * sf).sum() / sf.sum().clamp(min=1.0) + (
            torch.relu(h + margin) * (1 - sf)
        ).sum() / (1 - sf).sum().clamp(min=1.0)
        parts["margin"] = float(margin_term.detach())
        total = loss + margin_term
        if target_all is not None:
            h_all = model(x_b, u_b)
            shape_term = ((h_all - target_all[idx]) ** 2).mean()
            parts["shaping"] = float(shape_term.detach())
            total = total + settings.barrier_shaping * shape_term
        else:
            h_all = h
        parts["accuracy"] = float(((h_all > 0) == safe_all[idx]).float().mean())
        return total, parts

    def batch_loss(idx: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        return loss_on(tr[idx])

    def val_loss() -> tuple[float, dict[str, float]]:
        loss, parts = loss_on(va)
        return float(loss.detach()), parts

    select = None
    if settings.barrier_select == "accuracy":  # fewest held-out sign errors, then loss

        def select(row: dict[str, float]) -> float:
            return (1.0 - row["val_accuracy"]) + 1e-6 * row["val_loss"]

    log = fit(
        model,
        "barrier",
        len(tr),
        settings,
        batch_loss,
        val_loss,
        progress,
        device,
        select,
    )
    return model.cpu(), log


# ----------------------------------------------------------------------------- all
def feature_spans(system: Any) -> FeatureSpans:
    """The widths of the system's state box and of its input set's bounding box, the
    ranges the networks' standardization is floored by (``learning.networks``)."""
    xb, ub = system.state_box(), system.input_set.bounding_box()
    return FeatureSpans(
        tuple(float(w) for w in np.asarray(xb.hi) - np.asarray(xb.lo)),
        tuple(float(w) for w in np.asarray(ub.hi) - np.asarray(ub.lo)),
    )


def train_all(
    run_dir: Path | str,
    system: Any,
    preset: Preset | str = "small",
    seed: int = 0,
    device: str | None = None,
    progress: bool = True,
    force: bool = False,
) -> dict[str, Any]:
    """Train the three networks of a run folder; a trained network on disk is reused.

    Reads ``data/{D_F,D_c,D_h,D_h_test}.npz``, writes ``models/NAME.{pt,json}``
    and ``models/NAME_log.{csv,json}``. Returns a summary per network (seconds,
    best epoch, and for h_θ the sign accuracy on D_h_test).
    """
    preset = get_preset(preset)
    run_dir = Path(run_dir)
    data_dir, model_dir = run_dir / "data", run_dir / "models"
    dev = select_device(device)
    angles = angle_indices(system)
    spans = feature_spans(system)
    ev, ts = preset.evaluation, preset.train
    n, m = system.state_dim, system.input_dim
    summary: dict[str, Any] = {"device": str(dev)}
    start = time.perf_counter()

    def cached(name: str) -> nn.Module | None:
        if force or not (model_dir / f"{name}.pt").exists():
            return None
        return load_network(model_dir / name, kind=name, state_dim=n, input_dim=m)

    dynamics = cached("dynamics")
    if dynamics is None:
        dynamics, log = train_dynamics(
            load_dataset(data_dir / "D_F"),
            preset.data.dt,
            ts,
            angles,
            seed,
            dev,
            progress,
            spans=spans,
        )
        log.write(model_dir)
        save_network(dynamics, model_dir / "dynamics", {"training": log.summary()})
        summary["dynamics"] = log.summary()
    policy = cached("policy")
    if policy is None:
        expert = load_dataset(data_dir / "D_c")
        copies = ts.policy_rotation_copies if has_rotation_symmetry(system) else 0
        expert = rotated_copies(expert, system, copies, rng_for(seed, "train", 3))
        policy, log = train_policy(
            expert,
            ts,
            angles,
            seed,
            dev,
            progress,
            float(system.input_set.radius),
            tuple(getattr(system, "saturation_priority", ())),
            spans=spans,
        )
        log.write(model_dir)
        augmentation = {
            "rotation_copies": copies,
            "note": "rotated copies of D_c about the goal"
            if copies
            else (
                "none"
                if not ts.policy_rotation_copies
                else f"none: {system.name} has no rotation symmetry (rotate_about_goal)"
            ),
        }
        save_network(
            policy, model_dir / "policy", {"training": log.summary(), "augmentation": augmentation}
        )
        summary["policy"] = {**log.summary(), "augmentation": augmentation}
    barrier = cached("barrier")
    dynamics.requires_grad_(False)
    policy.requires_grad_(False)
    if barrier is None:
        barrier, log = train_barrier(
            load_dataset(data_dir / "D_h"),
            dynamics,
            policy,
            ts,
            ev.gamma,
            ev.gain,
            angles,
            seed,
            dev,
            progress,
            shaping=structured_target(
                system, alpha=ts.barrier_alpha, beta=ts.barrier_beta, inflate=ts.barrier_inflate
            )
            if ts.barrier_shaping > 0
            else None,
            spans=spans,
        )
        test = load_dataset(data_dir / "D_h_test")
        acc = sign_accuracy(barrier, test["states"], test["inputs"], test["safe"])
        log.write(model_dir)
        info = {"training": log.summary(), "test_sign_accuracy": acc}
        save_network(barrier, model_dir / "barrier", info)
        summary["barrier"] = {**log.summary(), "test_sign_accuracy": acc}
    summary["seconds"] = time.perf_counter() - start
    return summary
