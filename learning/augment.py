"""Symmetry copies of the expert data D_c for π_θ (``TrainSettings.policy_rotation_copies``).

For a system whose dynamics and expert cost are invariant under rotations of the
world about the goal (``system.rotate_about_goal(x, angle)``, the vehicle), a
trajectory rotated by any angle is another expert trajectory with the same
inputs::

    (x_k, u_k)_k  ↦  (R_θ x_k, u_k)_k,   θ ~ U[−π, π) per trajectory

Each copy keeps its trajectory's id, so the held-out split stays trajectory-wise.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["has_rotation_symmetry", "rotated_copies"]


def has_rotation_symmetry(system: Any) -> bool:
    """True when ``system`` declares ``rotate_about_goal`` (see the module doc)."""
    return callable(getattr(system, "rotate_about_goal", None))


def rotated_copies(
    data: dict[str, np.ndarray], system: Any, copies: int, rng: np.random.Generator
) -> dict[str, np.ndarray]:
    """D_c (``states`` (N, n), ``inputs`` (N, m), ``trajectory`` (N,)) plus ``copies``
    rotated copies of every trajectory (one angle per trajectory and copy)."""
    states, inputs = np.asarray(data["states"]), np.asarray(data["inputs"])
    traj = np.asarray(data.get("trajectory", np.arange(len(states))))
    if copies <= 0:
        return {"states": states, "inputs": inputs, "trajectory": traj}
    ids, index = np.unique(traj, return_inverse=True)
    xs, us, ts = [states], [inputs], [traj]
    for _ in range(copies):
        angle = rng.uniform(-np.pi, np.pi, size=len(ids))[index]
        xs.append(system.rotate_about_goal(states, angle))
        us.append(inputs)
        ts.append(traj)
    return {
        "states": np.concatenate(xs),
        "inputs": np.concatenate(us),
        "trajectory": np.concatenate(ts),
    }
