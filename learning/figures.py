"""The paper's figures for a trained run, as PNGs (matplotlib, Agg backend).

- ``figure_rollouts`` (Fig. 2): 10 s neural-ODE predictions against the true
  system from seeded starts under random inputs (position paths and the
  position error over time);
- ``figure_barrier`` (Fig. 3): h_θ on an x-plane (two position coordinates at a
  fixed heading / rest of the state and a fixed u) and on the u-plane (the first
  two inputs at a fixed x), with the obstacles, the input ball and h = 0 drawn;
- ``figure_closed_loop``: closed-loop paths of a controller among the obstacles.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from solvers.atomic_io import save_figure

from .data import position_indices, rng_seed
from .draws import random_input_trajectories
from .losses import rk4_torch
from .presets import DataSettings

__all__ = [
    "rollout_dynamics",
    "model_rollouts",
    "figure_rollouts",
    "figure_barrier",
    "figure_closed_loop",
]


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def rollout_dynamics(dynamics: Any, x0: np.ndarray, inputs: np.ndarray, dt: float) -> np.ndarray:
    """Open-loop RK4 rollout of a torch F_θ: x0 (N, n), inputs (N, K, m) -> (N, K+1, n)."""
    with torch.no_grad():
        x = torch.as_tensor(x0, dtype=torch.float32)
        u = torch.as_tensor(inputs, dtype=torch.float32)
        out = [x]
        for k in range(u.shape[1]):
            x = rk4_torch(dynamics, x, u[:, k], dt)
            out.append(x)
    return torch.stack(out, dim=1).double().numpy()


def model_rollouts(
    system: Any, dynamics: Any, count: int, settings: DataSettings, rng_seed: Any
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Held-out random-input trajectories of the true system and F_θ's prediction of them.

    Both are generated from ``np.random.default_rng(rng_seed)``: the same starts, noise
    and (where the exploration has feedback) waypoints; F_θ's trajectory closes the
    exploration's feedback on its own state, so for the quadrotors, which cannot be
    replayed open loop, the error is the closed-loop prediction error. Returns the true
    data (``states``, ``inputs``, ``valid``) and the predicted states (N, K+1, n).
    """
    true = random_input_trajectories(system, count, settings, np.random.default_rng(rng_seed))

    def step(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            xt = torch.as_tensor(x, dtype=torch.float32)
            ut = torch.as_tensor(u, dtype=torch.float32)
            return rk4_torch(dynamics, xt, ut, settings.dt).double().numpy()

    pred = random_input_trajectories(
        system, count, settings, np.random.default_rng(rng_seed), step=step
    )
    return true, pred["states"]


def figure_rollouts(
    system: Any, dynamics: Any, settings: DataSettings, path: Path, seed: int = 0, count: int = 4
) -> Path:
    """Fig. 2: true vs F_θ rollouts of ``settings.random_horizon`` s from seeded starts."""
    plt = _plt()
    data, pred = model_rollouts(system, dynamics, count, settings, rng_seed(seed, "D_F_test", 99))
    true_p = system.position(data["states"])
    pred_p = system.position(pred)
    t = settings.dt * np.arange(true_p.shape[1])
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(10, 4.2))
    for i in range(count):
        (line,) = ax0.plot(true_p[i, :, 0], true_p[i, :, 1], lw=1.5)
        ax0.plot(pred_p[i, :, 0], pred_p[i, :, 1], "--", color=line.get_color(), lw=1.5)
        ax0.plot(*true_p[i, 0, :2], "o", color=line.get_color())
        ax1.plot(t, np.linalg.norm(pred_p[i] - true_p[i], axis=-1), color=line.get_color())
    ax0.set(xlabel="position 1", ylabel="position 2", title="true (solid) vs F_θ (dashed)")
    ax0.set_aspect("equal", adjustable="datalim")
    ax1.set(
        xlabel="t (s)", ylabel="position error", yscale="log", title="neural-ODE position error"
    )
    fig.tight_layout()
    save_figure(fig, path, dpi=120, bbox_inches=None)
    plt.close(fig)
    return path


def _barrier_grid(barrier: Any, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        h = barrier(
            torch.as_tensor(x, dtype=torch.float32), torch.as_tensor(u, dtype=torch.float32)
        )
    return h.double().numpy()


def figure_barrier(
    system: Any,
    barrier: Any,
    path: Path,
    x_fixed: np.ndarray | None = None,
    u_fixed: np.ndarray | None = None,
    resolution: int = 121,
) -> Path:
    """Fig. 3: h_θ on the (position 1, position 2) plane and on the (u₁, u₂) plane.

    ``x_fixed`` (n,) fixes the other state coordinates (default: the box center,
    position at the middle of the obstacles) and ``u_fixed`` (m,) the input on the
    x-plane (default 0).
    """
    plt = _plt()
    n, m = system.state_dim, system.input_dim
    pos = position_indices(system)
    box = system.state_box()
    obs = system.obstacles
    x0 = np.zeros(n) if x_fixed is None else np.asarray(x_fixed, dtype=float)
    if x_fixed is None and obs.count:
        x0[list(pos)] = obs.centers.mean(0) + np.r_[obs.radii.max() * 1.5, np.zeros(len(pos) - 1)]
    u0 = np.zeros(m) if u_fixed is None else np.asarray(u_fixed, dtype=float)
    a = np.linspace(box.lo[pos[0]], box.hi[pos[0]], resolution)
    b = np.linspace(box.lo[pos[1]], box.hi[pos[1]], resolution)
    A, B = np.meshgrid(a, b)
    xs = np.tile(x0, (A.size, 1))
    xs[:, pos[0]], xs[:, pos[1]] = A.ravel(), B.ravel()
    h_x = _barrier_grid(barrier, xs, np.tile(u0, (A.size, 1))).reshape(A.shape)
    ball = system.input_set
    r = ball.radius * 1.4
    va = np.linspace(ball.center[0] - r, ball.center[0] + r, resolution)
    vb = np.linspace(ball.center[1] - r, ball.center[1] + r, resolution)
    V, D = np.meshgrid(va, vb)
    us = np.tile(u0, (V.size, 1))
    us[:, 0], us[:, 1] = V.ravel(), D.ravel()
    h_u = _barrier_grid(barrier, np.tile(x0, (V.size, 1)), us).reshape(V.shape)
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 4.6))
    for ax, G1, G2, H in ((ax0, A, B, h_x), (ax1, V, D, h_u)):
        lim = float(np.nanmax(np.abs(H))) or 1.0
        cs = ax.contourf(G1, G2, H, levels=30, cmap="RdBu", vmin=-lim, vmax=lim)
        ax.contour(G1, G2, H, levels=[0.0], colors="k", linewidths=2)
        fig.colorbar(cs, ax=ax, label="h_θ")
        ax.set_aspect("equal")
    theta = np.linspace(0, 2 * np.pi, 200)
    for c, rad in zip(obs.centers, obs.radii):
        ax0.plot(c[0] + rad * np.cos(theta), c[1] + rad * np.sin(theta), "m-", lw=2)
    ax0.plot(x0[pos[0]], x0[pos[1]], "k*", ms=10)
    ax1.plot(
        ball.center[0] + ball.radius * np.cos(theta),
        ball.center[1] + ball.radius * np.sin(theta),
        "m-",
        lw=2,
    )
    ax0.set(
        xlabel="position 1",
        ylabel="position 2",
        title=f"h_θ(x, u) on an x-plane, u = {np.round(u0, 2).tolist()}",
    )
    ax1.set(xlabel="u₁", ylabel="u₂", title=f"h_θ on the u-plane at x = {np.round(x0, 2).tolist()}")
    fig.tight_layout()
    save_figure(fig, path, dpi=120, bbox_inches=None)
    plt.close(fig)
    return path


def figure_closed_loop(system: Any, trajectories: list[Any], path: Path, title: str) -> Path:
    """Closed-loop position paths (a list of ``safefilter.Trajectory``) among the obstacles."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    theta = np.linspace(0, 2 * np.pi, 200)
    for c, rad in zip(system.obstacles.centers, system.obstacles.radii):
        ax.fill(c[0] + rad * np.cos(theta), c[1] + rad * np.sin(theta), color="0.6")
    for traj in trajectories:
        p = system.position(traj.states)
        color = "tab:green" if traj.reached_step is not None else "tab:red"
        ax.plot(p[:, 0], p[:, 1], color=color, lw=0.8)
        ax.plot(p[0, 0], p[0, 1], ".", color=color)
    ax.plot(*np.asarray(system.goal)[:2], "k*", ms=12)
    ax.set(xlabel="position 1", ylabel="position 2", title=title)
    ax.set_aspect("equal")
    fig.tight_layout()
    save_figure(fig, path, dpi=120, bbox_inches=None)
    plt.close(fig)
    return path
