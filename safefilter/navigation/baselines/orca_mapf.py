"""ORCA-MAPF baseline: a global shortest path tracked by ORCA, then mapped onto the inputs.

The paper (Zinage et al., L4DC 2024, Tables 1–2) compares against ORCA-MAPF; here it is
built from real packages (docs/design.md §6):

1. **Global path**, planned once per trajectory (and again when the state jumps, i.e. a
   new episode starts). 2-D: a visibility-graph shortest path (``extremitypathfinder``)
   around every circle inflated by ``planning_margin`` and replaced by a circumscribing
   polygon (so the polygon contains the inflated circle). 3-D: A* (``pathfinding3d``) on
   an occupancy grid of the inflated spheres, shortened by string pulling against the
   exact spheres.
2. **ORCA** (van den Berg et al. 2011) turns a preferred velocity — towards the farthest
   visible waypoint, at ``max_speed``, braking as ``goal_gain · ‖p − goal‖`` on the last
   leg — into a collision-free velocity. 2-D: ``pyrvo`` (RVO2) with each circle as a
   **counter-clockwise** circumscribing polygon (RVO2 reads a clockwise polygon as an
   inverted obstacle). 3-D: ``rvo23d`` (jt-pyrvo23d) with each sphere as a static agent.
3. A **tracking law** (:mod:`safefilter.navigation.baselines.tracking`) maps that velocity onto the
   system's inputs, inside U.

Differences from the paper's setting: ORCA assumes a holonomic disc agent; here the
velocity is tracked by a kinematic car (speed = projection on the heading) or a
quadrotor's attitude/thrust loop, so ORCA's collision-avoidance guarantee does not carry
over to the plant. RVO2-3D is reciprocal: against a static agent the host takes only half
of each avoidance manoeuvre per step, which the sphere inflation (``orca_margin``) absorbs.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from solvers.exceptions import ProblemError, SolverError

from .tracking import (
    BaselineInfo,
    import_optional,
    make_tracker,
    planar_velocity,
)

__all__ = ["ORCAMAPF", "ORCAMAPFSettings", "circle_polygon", "signed_area"]


def circle_polygon(center: Any, radius: float, vertices: int = 24) -> np.ndarray:
    """Counter-clockwise regular polygon that contains the circle ``‖p − center‖ ≤ radius``.

    The vertices lie at radius ``radius / cos(π/N)``, so every edge is tangent to the
    circle (the polygon circumscribes it).

    Parameters
    ----------
    center : (2,) (m)
    radius : circle radius (m), > 0
    vertices : N ≥ 3

    Returns
    -------
    (N, 2) array of vertices (m), counter-clockwise (positive signed area).
    """
    if vertices < 3:
        raise ProblemError(f"vertices must be >= 3, got {vertices}")
    if not (math.isfinite(radius) and radius > 0):
        raise ProblemError(f"radius must be a finite positive float (m), got {radius}")
    c = np.asarray(center, dtype=float).reshape(2)
    theta = 2.0 * math.pi * np.arange(vertices) / vertices
    rho = radius / math.cos(math.pi / vertices)
    return c + rho * np.stack([np.cos(theta), np.sin(theta)], axis=-1)


def signed_area(polygon: np.ndarray) -> float:
    """Shoelace signed area (m²) of a polygon (N, 2): positive when counter-clockwise."""
    p = np.asarray(polygon, dtype=float)
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


@dataclass(frozen=True)
class ORCAMAPFSettings:
    """Settings of the ORCA-MAPF baseline.

    Attributes
    ----------
    dt : float
        ORCA time step (s); set it to the control period.
    planning_margin : float
        Inflation (m) of every obstacle for the global path. Reduced automatically when
        the start lies inside an inflated obstacle or inflated obstacles would overlap.
    agent_radius : float
        ORCA's radius of the agent (m): the clearance ORCA keeps to the exact obstacles.
    orca_margin : float
        3-D only: extra radius (m) of the static sphere agents (see the module note).
    polygon_vertices : int
        Vertices of each circumscribing polygon (2-D).
    time_horizon_obst : float
        ORCA's obstacle time horizon (s).
    time_horizon : float
        ORCA's agent time horizon (s) (3-D: the static sphere agents are agents).
    neighbor_dist : float
        ORCA's neighbour distance (m).
    max_speed : float or None
        Preferred and ORCA maximum speed (m/s); None takes the tracking law's.
    goal_gain : float
        Braking gain (1/s) on the last leg: speed = min(max_speed, goal_gain·distance).
    waypoint_tolerance : float
        Distance (m) at which an intermediate waypoint counts as reached.
    grid_resolution : float
        3-D only: A* grid cell size (m).
    backoff_fraction : float
        Vehicle only: when ORCA's half-planes block the speed along the heading, the
        vehicle backs off the other way at this fraction of the commanded speed.
    """

    dt: float = 0.1
    planning_margin: float = 0.05
    agent_radius: float = 0.02
    orca_margin: float = 0.03
    polygon_vertices: int = 24
    time_horizon_obst: float = 1.0
    time_horizon: float = 1.0
    neighbor_dist: float = 1.0
    max_speed: float | None = None
    goal_gain: float = 1.0
    waypoint_tolerance: float = 0.05
    grid_resolution: float = 0.05
    backoff_fraction: float = 0.5

    def __post_init__(self) -> None:
        for name in (
            "dt",
            "agent_radius",
            "time_horizon_obst",
            "time_horizon",
            "neighbor_dist",
            "goal_gain",
            "waypoint_tolerance",
            "grid_resolution",
        ):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ProblemError(f"{name} must be a finite positive float, got {value!r}")
        if not (math.isfinite(self.planning_margin) and self.planning_margin >= 0):
            raise ProblemError(f"planning_margin must be >= 0 (m), got {self.planning_margin}")
        if not (math.isfinite(self.orca_margin) and self.orca_margin >= 0):
            raise ProblemError(f"orca_margin must be >= 0 (m), got {self.orca_margin}")
        if self.polygon_vertices < 3:
            raise ProblemError(f"polygon_vertices must be >= 3, got {self.polygon_vertices}")
        if self.max_speed is not None and not self.max_speed > 0:
            raise ProblemError(f"max_speed must be None or > 0 (m/s), got {self.max_speed}")


def _segment_clearance(
    a: np.ndarray, b: np.ndarray, centers: np.ndarray, radii: np.ndarray
) -> float:
    """Smallest distance (m) from segment ab to the surface of any ball (negative: crosses)."""
    if radii.size == 0:
        return math.inf
    d = b - a
    dd = float(d @ d)
    t = np.zeros(len(radii)) if dd == 0 else np.clip((centers - a) @ d / dd, 0.0, 1.0)
    closest = a + t[:, None] * d
    return float(np.min(np.linalg.norm(centers - closest, axis=1) - radii))


class ORCAMAPF:
    """ORCA-MAPF controller ``(x, u_prev) -> (u_next, BaselineInfo)`` (module docstring).

    Parameters
    ----------
    system : the vehicle (2-D), quadrotor or quadrotor_pendulum (3-D)
    settings : ORCAMAPFSettings or None (defaults)

    Attributes
    ----------
    path : (P, d) array or None
        The current global path (m), start first and goal last.
    name : str
        ``"ORCA-MAPF"``, the label of the benchmark table.

    Raises
    ------
    MissingDependencyError
        When ``pyrvo``/``extremitypathfinder`` (2-D) or ``rvo23d``/``pathfinding3d``
        (3-D) is not installed.
    ProblemError
        For a system without a tracking law or with obstacles of another dimension.
    """

    name = "ORCA-MAPF"

    def __init__(self, system: Any, settings: ORCAMAPFSettings | None = None) -> None:
        self.system = system
        self.settings = settings or ORCAMAPFSettings()
        self.tracker = make_tracker(system)
        obs = system.obstacles
        self.dim = int(np.asarray(system.goal).size)
        if obs.count and obs.dim != self.dim:
            raise ProblemError(
                f"obstacles have dimension {obs.dim} but the goal has {self.dim} coordinates"
            )
        self.centers = np.asarray(obs.centers, dtype=float).reshape(-1, self.dim)
        self.radii = np.asarray(obs.radii, dtype=float).reshape(-1)
        self.goal = np.asarray(system.goal, dtype=float).reshape(self.dim)
        s = self.settings
        self.max_speed = float(s.max_speed if s.max_speed is not None else self.tracker.max_speed)
        if self.dim == 2:
            self._rvo = import_optional("pyrvo", "ORCA-MAPF (2-D)")
            self._epf = import_optional("extremitypathfinder", "ORCA-MAPF (2-D)")
        elif self.dim == 3:
            self._rvo = import_optional("rvo23d", "ORCA-MAPF (3-D; package jt-pyrvo23d)")
            self._grid = import_optional("pathfinding3d.core.grid", "ORCA-MAPF (3-D)")
            self._dm = import_optional("pathfinding3d.core.diagonal_movement", "ORCA-MAPF (3-D)")
            self._astar = import_optional("pathfinding3d.finder.a_star", "ORCA-MAPF (3-D)")
        else:
            raise ProblemError(f"ORCA-MAPF supports 2-D and 3-D positions, got d={self.dim}")
        self._sim = self._build_sim()
        self.path: np.ndarray | None = None
        self._path_ok = False
        self._index = 0
        self._last_position: np.ndarray | None = None

    # ------------------------------------------------------------------ ORCA
    def _build_sim(self) -> Any:
        s = self.settings
        if self.dim == 2:
            sim = self._rvo.RVOSimulator(
                s.dt, s.neighbor_dist, 10, s.time_horizon, s.time_horizon_obst,
                s.agent_radius, self.max_speed,
            )  # fmt: skip
            sim.add_agent(tuple(self.goal))
            for c, r in zip(self.centers, self.radii):
                poly = circle_polygon(c, float(r), s.polygon_vertices)
                sim.add_obstacle([tuple(map(float, v)) for v in poly])
            sim.process_obstacles()
            return sim
        sim = self._rvo.PyRVOSimulator(
            s.dt, s.neighbor_dist + float(self.radii.max(initial=0.0)), 10, s.time_horizon,
            s.agent_radius, self.max_speed,
        )  # fmt: skip
        sim.addAgent(tuple(map(float, self.goal)))
        for c, r in zip(self.centers, self.radii):
            k = sim.addAgent(
                tuple(map(float, c)), radius=float(r) + s.orca_margin, maxSpeed=0.0,
                velocity=(0.0, 0.0, 0.0),
            )  # fmt: skip
            sim.setAgentPrefVelocity(k, (0.0, 0.0, 0.0))
        return sim

    def _orca_velocity(self, p: np.ndarray, v: np.ndarray, pref: np.ndarray) -> np.ndarray:
        sim = self._sim
        if self.dim == 2:
            sim.set_agent_position(0, (float(p[0]), float(p[1])))
            sim.set_agent_velocity(0, (float(v[0]), float(v[1])))
            sim.set_agent_pref_velocity(0, (float(pref[0]), float(pref[1])))
            sim.do_step()
            out = sim.get_agent_velocity(0)
            return np.array([out.x, out.y], dtype=float)
        sim.setAgentPosition(0, tuple(map(float, p)))
        sim.setAgentVelocity(0, tuple(map(float, v)))
        sim.setAgentPrefVelocity(0, tuple(map(float, pref)))
        for k, c in enumerate(self.centers, start=1):  # static agents stay put
            sim.setAgentPosition(k, tuple(map(float, c)))
            sim.setAgentVelocity(k, (0.0, 0.0, 0.0))
        sim.doStep()
        return np.asarray(sim.getAgentVelocity(0), dtype=float)

    def _speed_within_orca(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Clamp the vehicle's speed so that its realised velocity ``v (cos ψ, sin ψ)``
        satisfies ORCA's half-planes of this step.

        RVO2 accepts a velocity ``V`` for the line (point P, direction D) when
        ``det(D, P − V) ≤ 0``; along the heading h this reads ``−det(D, h) v ≤ −det(D, P)``,
        a 1-D interval for v. The speed is moved into the intersection of those intervals
        (if it is empty, the speed is left as is); it never grows beyond the law's limit.
        """
        sim = self._sim
        h = (math.cos(float(x[2])), math.sin(float(x[2])))
        lo, hi = -math.inf, math.inf
        for i in range(sim.get_agent_num_orca_lines(0)):
            (dx, dy), (px, py) = sim.get_agent_orca_line(0, i)
            a = -(dx * h[1] - dy * h[0])
            b = -(dx * py - dy * px)
            if abs(a) < 1e-12:
                continue
            if a > 0:
                hi = min(hi, b / a)
            else:
                lo = max(lo, b / a)
        if lo > hi:
            return u
        v, delta = float(u[0]), float(u[1])
        v_new = min(max(v, lo), hi)
        if abs(v_new) > abs(v):  # an interval away from zero: do not speed up
            return u
        blocked = abs(v_new) < 0.2 * abs(v) and ((v > 0 and lo < -1e-3) or (v < 0 and hi > 1e-3))
        if blocked:
            # Blocked along the heading: back off the other way with the steering
            # mirrored, so the axis of motion still turns towards the command (a
            # three-point turn; a point agent would simply slide sideways).
            back = -math.copysign(self.settings.backoff_fraction * abs(v), v)
            v_new = min(max(back, lo), hi)
            delta = -delta
        return np.array([v_new, delta])

    def _visible(self, a: np.ndarray, b: np.ndarray) -> bool:
        if self.dim == 2:
            return bool(
                self._sim.query_visibility(
                    (float(a[0]), float(a[1])),
                    (float(b[0]), float(b[1])),
                    self.settings.agent_radius,
                )
            )
        return _segment_clearance(a, b, self.centers, self.radii) >= self.settings.agent_radius

    # --------------------------------------------------------------- planning
    def _margins(self) -> list[float]:
        m = self.settings.planning_margin
        if self.radii.size > 1:  # keep the inflated obstacles disjoint
            d = np.linalg.norm(self.centers[:, None] - self.centers[None], axis=-1)
            gap = d - self.radii[:, None] - self.radii[None]
            np.fill_diagonal(gap, np.inf)
            m = min(m, max(0.45 * float(gap.min()) - 0.01 * float(self.radii.max()), 0.0))
        return [m, 0.5 * m, 0.25 * m, 0.0]

    def _plan_2d(self, start: np.ndarray) -> np.ndarray | None:
        s = self.settings
        pts = np.vstack([start, self.goal, self.centers - self.radii[:, None] - 1.0,
                         self.centers + self.radii[:, None] + 1.0])  # fmt: skip
        lo, hi = pts.min(axis=0) - 0.5, pts.max(axis=0) + 0.5
        boundary = [(lo[0], lo[1]), (hi[0], lo[1]), (hi[0], hi[1]), (lo[0], hi[1])]  # CCW
        for m in self._margins():
            # extremitypathfinder wants holes clockwise: reverse the CCW polygon.
            holes = [
                [
                    tuple(map(float, v))
                    for v in circle_polygon(c, float(r) + m, s.polygon_vertices)[::-1]
                ]
                for c, r in zip(self.centers, self.radii)
            ]
            env = self._epf.PolygonEnvironment()
            env.store(boundary, holes, validate=False)
            if not (env.within_map(np.asarray(start)) and env.within_map(self.goal)):
                continue
            path, length = env.find_shortest_path(tuple(map(float, start)), tuple(self.goal))
            if path and length is not None:
                return np.asarray(path, dtype=float).reshape(-1, 2)
        return None

    def _plan_3d(self, start: np.ndarray) -> np.ndarray | None:
        res = self.settings.grid_resolution
        pts = np.vstack([start, self.goal, self.centers - self.radii[:, None],
                         self.centers + self.radii[:, None]])  # fmt: skip
        lo = pts.min(axis=0) - 0.2
        shape = np.ceil((pts.max(axis=0) + 0.2 - lo) / res).astype(int) + 1
        axes = [lo[i] + res * np.arange(shape[i]) for i in range(3)]
        cells = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)  # (nx, ny, nz, 3)
        for m in self._margins():
            free = np.ones(tuple(shape), dtype=bool)
            for c, r in zip(self.centers, self.radii):
                free &= np.linalg.norm(cells - c, axis=-1) > r + m
            if not free.any():
                continue
            ends = []
            for q in (start, self.goal):
                dist = np.linalg.norm(cells - q, axis=-1)
                dist[~free] = np.inf
                ends.append(np.unravel_index(int(np.argmin(dist)), dist.shape))
            grid = self._grid.Grid(matrix=free.astype(int))
            finder = self._astar.AStarFinder(
                diagonal_movement=self._dm.DiagonalMovement.only_when_no_obstacle
            )
            nodes, _ = finder.find_path(grid.node(*ends[0]), grid.node(*ends[1]), grid)
            if not nodes:
                continue
            raw = [start] + [cells[n.x, n.y, n.z] for n in nodes] + [self.goal]
            return self._shortcut(np.asarray(raw, dtype=float), 0.5 * m)
        return None

    def _shortcut(self, path: np.ndarray, clearance: float) -> np.ndarray:
        """Greedy string pulling: keep the farthest point reachable by a clear segment."""
        out = [path[0]]
        i = 0
        while i < len(path) - 1:
            j = len(path) - 1
            while (
                j > i + 1
                and _segment_clearance(path[i], path[j], self.centers, self.radii) < clearance
            ):
                j -= 1
            out.append(path[j])
            i = j
        return np.asarray(out)

    def plan(self, start: Any) -> bool:
        """(Re)plan the global path from ``start`` (d,) (m); True when a path was found.

        Without a path, ``path`` is the straight segment to the goal and the steps'
        status is ``'no-path'``.
        """
        p = np.asarray(start, dtype=float).reshape(self.dim)
        planned = self._plan_2d(p) if self.dim == 2 else self._plan_3d(p)
        self._path_ok = planned is not None
        self.path = planned if planned is not None else np.vstack([p, self.goal])
        self._index = 1
        return self._path_ok

    def reset(self) -> None:
        """Forget the path: the next call plans again (call between trajectories)."""
        self.path = None
        self._last_position = None

    # ------------------------------------------------------------------- step
    def preferred_velocity(self, p: np.ndarray) -> np.ndarray:
        """Velocity (d,) (m/s) towards the farthest visible waypoint; advances the index."""
        if self.path is None:
            self.plan(p)
        path = self.path
        if path is None:  # plan() always sets a path; this keeps the type checker honest
            raise SolverError("ORCA-MAPF has no path to follow")
        last = len(path) - 1
        for j in range(last, self._index, -1):  # shortcut to a farther visible waypoint
            if self._visible(p, path[j]):
                self._index = j
                break
        while (
            self._index < last
            and np.linalg.norm(path[self._index] - p) < self.settings.waypoint_tolerance
        ):
            self._index += 1
        e = path[self._index] - p
        dist = float(np.linalg.norm(e))
        if dist < 1e-12:
            return np.zeros(self.dim)
        speed = self.max_speed
        if self._index == last:
            speed = min(speed, self.settings.goal_gain * dist)
        return e * (speed / dist)

    def __call__(self, x: np.ndarray, u_prev: np.ndarray) -> tuple[np.ndarray, BaselineInfo]:
        """u_next (m,) and the step's ``BaselineInfo`` for state x (n,), last input u_prev (m,)."""
        t0 = time.perf_counter()
        x = np.asarray(x, dtype=float)
        u_prev = np.asarray(u_prev, dtype=float)
        p = np.asarray(self.system.position(x), dtype=float).reshape(self.dim)
        jump = 2.0 * self.max_speed * self.settings.dt + 0.05
        if (
            self.path is None
            or self._last_position is None
            or float(np.linalg.norm(p - self._last_position)) > jump
        ):
            self.plan(p)
        self._last_position = p.copy()
        pref = self.preferred_velocity(p)
        v_now = planar_velocity(self.system, x, u_prev)
        w = self._orca_velocity(p, v_now, pref)
        u = self.tracker(x, w)
        if self.dim == 2 and hasattr(self.system, "wheelbase"):
            u = self._speed_within_orca(x, u)
        info = BaselineInfo(
            status="ok" if self._path_ok else "no-path",
            solve_time=time.perf_counter() - t0,
            velocity_command=w,
            preferred_velocity=pref,
            waypoint=self._index,
        )
        return u, info
