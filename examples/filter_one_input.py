"""Filter one input of the vehicle with its analytic ICBF, and show what the filter did."""

from __future__ import annotations

import numpy as np

import safefilter as sf


def main() -> None:
    vehicle = sf.Vehicle()  # kinematic vehicle, 2 obstacles, U = {‖u‖ ≤ 0.5}
    law = sf.TrackingLaw(sf.VehicleGoToGoal(), vehicle.dynamics)  # u̇ = φ(x,u) + v
    filt = sf.ICBFFilter(vehicle.dynamics, vehicle.analytic_barrier(), law, dt=0.1, gamma=5.0)
    x = np.array([0.42, 0.55, np.pi])  # heading straight at the obstacle at (0.25, 0.55)
    u = np.array([0.2, 0.0])  # driving towards it
    u_next, result = filt.step(x, u)
    print(f"u = {u} -> u_next = {np.round(u_next, 4)}  (status: {result.status})")
    print(f"barrier rows h = {np.round(result.h, 4)}  (h >= 0 is safe)")
    print(
        f"correction v = {np.round(result.v, 4)}, active rows {result.solution.active}, "
        f"solver {result.solution.solver}, {1e6 * result.compute_time:.0f} µs"
    )


if __name__ == "__main__":
    main()
