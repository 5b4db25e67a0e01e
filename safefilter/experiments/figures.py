"""Figures: closed-loop trajectories among obstacles (matplotlib, imported lazily)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from solvers.atomic_io import save_figure

__all__ = ["plot_trajectories"]


def plot_trajectories(
    system: Any,
    trajectories: Sequence[Any],
    path: str | Path,
    labels: Sequence[str] | None = None,
    success: Sequence[bool] | None = None,
    title: str = "",
) -> Path:
    """Plot planar positions of ``trajectories`` with the obstacles and the goal; write PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 6))
    for c, r in zip(system.obstacles.centers, system.obstacles.radii):
        ax.add_patch(plt.Circle(c[:2], r, color="tab:red", alpha=0.35, lw=0))
        ax.add_patch(plt.Circle(c[:2], r, color="tab:red", fill=False, lw=1))
    for i, traj in enumerate(trajectories):
        pos = np.asarray(system.position(traj.states))
        ok = True if success is None else bool(success[i])
        ax.plot(
            pos[:, 0],
            pos[:, 1],
            lw=1.2,
            color="tab:blue" if ok else "tab:orange",
            label=None if labels is None else labels[i],
        )
        ax.plot(pos[0, 0], pos[0, 1], "o", ms=3, color="k")
    goal = np.asarray(system.goal)
    ax.plot(goal[0], goal[1], "*", ms=14, color="tab:green", label="goal")
    ax.set_aspect("equal")
    ax.set_xlabel("X (m)")
    ax.set_ylabel("Y (m)")
    ax.grid(alpha=0.3)
    if success is not None:
        ax.plot([], [], color="tab:blue", label="reached goal")
        ax.plot([], [], color="tab:orange", label="did not reach")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(title)
    out = save_figure(fig, path)
    plt.close(fig)
    return out
