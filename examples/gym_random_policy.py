"""Filter a uniformly random policy with an ICBF on two gymnasium envs.

1. ``safefilter/Vehicle-v0``: the kinematic vehicle among two obstacles, filtered with
   its analytic ICBF (``Vehicle.analytic_barrier()``) and the vehicle's own dynamics.
2. gymnasium's ``Pendulum-v1``, started near upright, with an angle limit |θ| ≤ θ_max
   written by hand as an ICBF through ``sf.FunctionBarrier`` (see ``pendulum_barrier``).

Each policy runs with and without ``safefilter.gym.SafeActionWrapper`` on the same
seeds (starts and random actions); the script prints episodes, steps, collisions or
limit violations and the filter's status counts. Run::

    python examples/gym_random_policy.py
"""

from __future__ import annotations

import math
from collections import Counter

import gymnasium as gym
import numpy as np

import safefilter as sf
from safefilter.gym import SafeActionWrapper

# Pendulum-v1's model (gymnasium/envs/classic_control/pendulum.py): θ = 0 is upright,
# θ̈ = 3g/(2l) sin θ + 3/(m l²) u with g = 10 m/s², m = 1 kg, l = 1 m, |u| ≤ 2 N·m,
# stepped by semi-implicit Euler with Δt = 0.05 s. The state (θ, θ̇) is not wrapped.
PENDULUM_G, PENDULUM_M, PENDULUM_L = 10.0, 1.0, 1.0
PENDULUM_DT = 0.05
PENDULUM_MAX_TORQUE = 2.0
THETA_MAX = 0.3
"""The angle limit θ_max (rad). Gravity's torque at θ_max, m g l sin(θ_max)/2 ≈ 1.48 N·m,
is below the 2 N·m the motor has: the limit can be held with room to brake."""
ALPHA_1, ALPHA_2 = 5.0, 5.0
"""α₁, α₂ (1/s) of the angle ICBF's chain (see ``pendulum_barrier``)."""
PENDULUM_GAMMA = 5.0
"""γ (1/s) of the pendulum filter's condition ḣ ≥ −γ h."""


def pendulum_dynamics(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Pendulum-v1's F(x, u) = (θ̇, θ̈) (rad/s, rad/s²) for x = (θ, θ̇) (2,), u (1,) (N·m)."""
    g, m, l = PENDULUM_G, PENDULUM_M, PENDULUM_L
    return np.array([x[1], 3.0 * g / (2.0 * l) * math.sin(x[0]) + 3.0 / (m * l * l) * u[0]])


def pendulum_barrier(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The angle ICBF h(x, u) (1,) (rad²/s²), h ≥ 0 safe.

    ``b(x) = θ_max² − θ²`` has relative degree 2 in the torque, so it is extended
    twice: ``ψ(x) = ḃ + α₁ b`` and ``h(x, u) = ψ̇(x, u) + α₂ ψ(x)``, with
    ``ḃ = −2θθ̇`` and ``ψ̇ = −2θ̇² − 2θθ̈(x, u) + α₁ḃ``. h depends on u through θ̈;
    h ≥ 0 keeps ψ ≥ 0, which keeps b ≥ 0: |θ| ≤ θ_max.
    """
    theta, omega = float(x[0]), float(x[1])
    b = THETA_MAX**2 - theta**2
    b_dot = -2.0 * theta * omega
    psi = b_dot + ALPHA_1 * b
    theta_ddot = pendulum_dynamics(x, u)[1]
    psi_dot = -2.0 * omega**2 - 2.0 * theta * theta_ddot + ALPHA_1 * b_dot
    return np.array([psi_dot + ALPHA_2 * psi])


def vehicle_filter(vehicle: sf.Vehicle) -> sf.ICBFFilter:
    """The vehicle's analytic ICBF filter, with its input ball U as a guard."""
    return sf.ICBFFilter(
        vehicle.dynamics,
        vehicle.analytic_barrier(),
        dt=0.1,
        gamma=5.0,
        guards=[sf.InputSetGuard(vehicle.input_set)],
    )


def pendulum_filter() -> sf.ICBFFilter:
    """The angle-limit filter for Pendulum-v1, with the torque box as a guard."""
    torque = sf.Box([-PENDULUM_MAX_TORQUE], [PENDULUM_MAX_TORQUE])
    return sf.ICBFFilter(
        pendulum_dynamics,
        sf.FunctionBarrier(pendulum_barrier),
        dt=PENDULUM_DT,
        gamma=PENDULUM_GAMMA,
        guards=[sf.InputSetGuard(torque)],
    )


def run_episodes(env: gym.Env, episodes: int, seed: int, reset_options: dict | None = None):
    """Run a uniformly random policy for ``episodes`` seeded episodes.

    Returns a dict: ``steps``, ``statuses`` (Counter of the filter's statuses, empty
    unfiltered), ``guarded`` and ``fallback`` (step counts), ``states`` (one (T+1, n)
    array per episode), ``infos`` (the last info of each episode), ``min_h`` (the
    lowest barrier row seen, nan unfiltered).
    """
    statuses: Counter = Counter()
    out = {"steps": 0, "guarded": 0, "fallback": 0, "states": [], "infos": []}
    min_h = math.inf
    for episode in range(episodes):
        rng = np.random.default_rng(seed + episode)
        env.reset(seed=seed + episode, options=reset_options)
        states = [np.array(env.unwrapped.state, dtype=float)]
        space = env.action_space
        while True:
            action = rng.uniform(space.low, space.high).astype(space.dtype)
            _, _, terminated, truncated, info = env.step(action)
            states.append(np.array(env.unwrapped.state, dtype=float))
            out["steps"] += 1
            result = info.get("safefilter")
            if result is not None:
                statuses[str(result.status)] += 1
                out["guarded"] += bool(result.guarded)
                out["fallback"] += bool(result.fallback)
                min_h = min(min_h, float(np.min(result.h)))
            if terminated or truncated:
                break
        out["states"].append(np.array(states))
        out["infos"].append(info)
    out["statuses"] = statuses
    out["min_h"] = min_h if statuses else math.nan
    return out


def vehicle_study(episodes: int = 60, seed: int = 0) -> dict:
    """Random policy on ``safefilter/Vehicle-v0``, unfiltered and filtered."""
    vehicle = sf.Vehicle()
    found = {}
    for name in ("random", "filtered"):
        env = gym.make("safefilter/Vehicle-v0")
        if name == "filtered":
            env = SafeActionWrapper(env, vehicle_filter(vehicle))
        run = run_episodes(env, episodes, seed)
        clearance = min(float(vehicle.obstacles.clearance(s[:, :2]).min()) for s in run["states"])
        run["collisions"] = sum(bool(i["collision"]) for i in run["infos"])
        run["min_clearance"] = clearance
        found[name] = run
        env.close()
    return found


def pendulum_study(episodes: int = 10, seed: int = 0, start: float = 0.1) -> dict:
    """Random torques on ``Pendulum-v1`` from |θ|, |θ̇| ≤ ``start``, unfiltered and filtered."""
    options = {"x_init": start, "y_init": start}  # θ, θ̇ uniform in [−start, start]
    found = {}
    for name in ("random", "filtered"):
        env = gym.make("Pendulum-v1")
        if name == "filtered":
            env = SafeActionWrapper(env, pendulum_filter())
        run = run_episodes(env, episodes, seed, options)
        theta = np.concatenate([np.abs(s[:, 0]) for s in run["states"]])
        run["violations"] = int(np.sum(theta > THETA_MAX))
        run["episodes_violating"] = sum(bool(np.any(np.abs(s[:, 0]) > THETA_MAX))
                                        for s in run["states"])  # fmt: skip
        run["max_abs_theta"] = float(theta.max())
        found[name] = run
        env.close()
    return found


def _statuses(run: dict) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(run["statuses"].items())) or "-"


def main() -> None:
    vehicle = vehicle_study()
    print("safefilter/Vehicle-v0, uniformly random policy (analytic ICBF, gamma = 5)")
    for name, run in vehicle.items():
        print(
            f"  {name:8s}: episodes {len(run['states'])}, steps {run['steps']}, "
            f"collisions {run['collisions']}, min clearance {run['min_clearance']:.4f} m"
        )
    f = vehicle["filtered"]
    print(
        f"  filter: statuses {_statuses(f)}; guarded {f['guarded']}, fallback "
        f"{f['fallback']}, min h {f['min_h']:.3g}"
    )

    pendulum = pendulum_study()
    print(f"Pendulum-v1, uniformly random torque, limit |theta| <= {THETA_MAX} rad")
    for name, run in pendulum.items():
        print(
            f"  {name:8s}: episodes {len(run['states'])}, steps {run['steps']}, "
            f"limit violations {run['violations']} steps in {run['episodes_violating']} "
            f"episodes, max |theta| {run['max_abs_theta']:.4f} rad"
        )
    f = pendulum["filtered"]
    print(
        f"  filter: statuses {_statuses(f)}; guarded {f['guarded']}, fallback "
        f"{f['fallback']}, min h {f['min_h']:.3g}"
    )


if __name__ == "__main__":
    main()
