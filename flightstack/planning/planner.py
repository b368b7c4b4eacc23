"""Plans through a map: OMPL's search in the plane, the yaw by dynamic programming, then a
minimum-snap trajectory in position and yaw, checked as it will be flown.

1. The search: RRT-Connect (OMPL) over ``(x, y)``, a point clear when some yaw of a
   `YAW_STEPS` grid keeps the level footprint the map's margin plus `SEARCH_PAD_M` from every
   obstacle (every 5 cm along an edge); OMPL's shortcutting; `SEARCHES` runs, shortest first.
   (Searching position and yaw together, RRT-Connect, RRT* and informed RRT* on SE(2) found a
   window the assembly must yaw through in one run of three at best.)
2. The yaw: along the path every `DENSE_M`, the least-turning sequence of clear grid yaws from
   the start's yaw to the goal's (`_with_yaw`).
3. The trajectory: minimum snap through waypoints of that path (`_waypoints`), at rest at both
   ends, each segment timed by its length at the mean speed and its turn at `YAW_RATE_RPS`.
4. The checks, every 10 ms at the reference attitude (tilt included): closer than the margin plus
   `TRACKING_ALLOWANCE_M`, the offending segments get the path's point between their waypoints
   and step 3 runs again; tilt above `MAX_TILT_DEG`, a yaw acceleration above
   `YAW_ACCEL_SHARE` of the virtual rotors' or a wrench they cannot produce (`check_feasible`)
   slows every segment by a fifth. A path that cannot be smoothed gives way to the next one.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass

import numpy as np

from flightstack.mission.missions import PLAN_PREFIX, MissionSpec
from flightstack.mission.trajectories import (
    MinimumSnap,
    TrajectoryInfeasible,
    check_feasible,
    references,
)
from flightstack.model.abstraction import virtual_quadrotor
from flightstack.model.config import GRAVITY_MPS2, MarsConfig
from flightstack.model.rotations import rotation_matrices
from flightstack.planning.collision import Footprint, Scene, level_rotation, min_clearance
from flightstack.planning.maps import ObstacleMap, resolve_map

SEARCH_PAD_M = 0.06  # the search keeps this much more than the margin: room for the smoothing
# the reference keeps this much more than the margin: room for the flight's own errors (a few mm
# of position, a degree or two of attitude on a body 1-2 m across)
TRACKING_ALLOWANCE_M = 0.03
YAW_RATE_RPS = 0.5  # mean yaw rate a segment's turn is timed with
MAX_TILT_DEG = 25.0
# the plan's yaw acceleration at most this share of what the virtual rotors give at hover (the
# rest is the controller's, to hold the yaw against the plant)
YAW_ACCEL_SHARE = 0.3
MIN_ALTITUDE_M = 0.5  # the search's floor: the centre this far above the floor
CHECK_DT_S = 0.01
SEED = 1  # OMPL's sampling: the same plan for the same map, assembly and start
SEARCHES = 4  # RRT-Connect runs; the shortest path after shortcutting is kept
YAW_STEPS = 24  # the yaws the search and the turn consider: every 15 deg
DENSE_M = 0.05  # the path's spacing when its yaw is chosen
TURN_STEPS = 3  # the most yaw steps between neighbouring points (45 deg per 5 cm)
WAYPOINT_SPACING_M = 0.8  # the trajectory's waypoints at most this far apart
WAYPOINT_MIN_SPACING_M = 0.25  # and at least this far (shorter segments make snap stiff)


class PlanError(ValueError):
    """No plan: the message says why (a blocked start or goal, no path, no smooth path)."""


@dataclass(frozen=True)
class Plan:
    """A map's plan for one assembly: the search's path and the trajectory to fly."""

    map: ObstacleMap
    waypoints: np.ndarray  # (k, 4): x, y, z (NED, m), yaw (rad, unwrapped)
    trajectory: MinimumSnap
    min_clearance_m: float  # along the trajectory, at its reference attitude
    max_tilt_deg: float
    search_s: float

    def summary(self) -> dict[str, object]:
        yaw = np.degrees(self.waypoints[:, 3])
        return {"map": self.map.name, "margin_m": self.map.margin_m,
                "plan_min_clearance_m": round(self.min_clearance_m, 4),
                "duration_s": round(self.trajectory.duration_s, 3),
                "length_m": round(float(np.sum(np.linalg.norm(
                    np.diff(self.waypoints[:, 0:3], axis=0), axis=1))), 3),
                "waypoints": len(self.waypoints),
                "yaw_range_deg": [round(float(yaw.min()), 1), round(float(yaw.max()), 1)],
                "max_tilt_deg": round(self.max_tilt_deg, 2)}


_seeded = False


def _ompl():
    """OMPL's modules, seeded once per process (OMPL refuses a seed after its first draw)."""
    global _seeded
    from ompl import base, geometric, util

    if not _seeded:
        util.setLogLevel(util.LOG_ERROR)
        util.RNG.setSeed(SEED)
        _seeded = True
    return base, geometric


def _yaw_grid(start_yaw: float) -> np.ndarray:
    """The yaws a pose may take: `YAW_STEPS` around the circle, the start's among them."""
    return start_yaw + np.arange(YAW_STEPS) * (2 * math.pi / YAW_STEPS)


def _search(scene: Scene, start: np.ndarray, goal: np.ndarray, search_s: float
            ) -> list[np.ndarray]:
    """Clear paths' vertices in the plane, ``(k, 2)`` each, shortest first: `SEARCHES` runs of
    RRT-Connect over ``(x, y)`` where a point is clear when some yaw of the grid clears it
    (checked nearest the start's yaw first), each shortcut."""
    ob, og = _ompl()
    m = scene.map
    need = m.margin_m + SEARCH_PAD_M
    yaws = _yaw_grid(start[3])
    turned = np.stack([level_rotation(yaw) for yaw in yaws])  # (k, 3, 3), once
    space = ob.RealVectorStateSpace(2)
    bounds = ob.RealVectorBounds(2)
    for i, (lo, hi) in enumerate((m.bounds_x_m, m.bounds_y_m)):
        bounds.setLow(i, lo)
        bounds.setHigh(i, hi)
    space.setBounds(bounds)
    setup = og.SimpleSetup(space)
    height = _height(start, goal)

    def clear(state) -> bool:
        x, y = state[0], state[1]
        at = np.tile([x, y, height(x, y)], (len(yaws), 1))
        return bool(np.any(scene.clearances(at, turned, within_m=need) >= need))

    setup.setStateValidityChecker(clear)
    info = setup.getSpaceInformation()
    # OMPL's resolution is a fraction of the space's extent: 5 cm steps between points
    info.setStateValidityCheckingResolution(min(0.5, 0.05 / space.getMaximumExtent()))
    ends = []
    for x in (start, goal):
        s = space.allocState()
        s[0], s[1] = float(x[0]), float(x[1])
        ends.append(s)
    setup.setStartAndGoalStates(ends[0], ends[1])
    setup.setPlanner(og.RRTConnect(info))
    found = []
    for _ in range(SEARCHES):
        setup.clear()
        if setup.solve(search_s / SEARCHES) and setup.haveExactSolutionPath():
            setup.simplifySolution()
            path = setup.getSolutionPath()
            found.append((path.length(), np.array([[path.getState(i)[0], path.getState(i)[1]]
                                                   for i in range(path.getStateCount())])))
            del path
    # OMPL's bindings report objects still alive at exit as leaks: release them here
    del setup, info, ends, space, bounds
    if not found:
        raise PlanError(f"no clear path from {np.round(start[0:3], 2).tolist()} to "
                        f"{np.round(goal[0:3], 2).tolist()} found in {search_s:g} s for this "
                        f"assembly with a margin of {m.margin_m:g} m")
    found.sort(key=lambda f: f[0])
    return [points for _, points in found]


def _height(start: np.ndarray, goal: np.ndarray):
    """The search's height at a point: from the start's to the goal's, in proportion to the
    straight line's share covered."""
    flat = float(np.hypot(*(goal[0:2] - start[0:2])))
    z0, dz = float(start[2]), float(goal[2] - start[2])

    def height(x: float, y: float) -> float:
        if flat <= 0.0 or dz == 0.0:
            return z0
        along = (x - start[0]) * (goal[0] - start[0]) + (y - start[1]) * (goal[1] - start[1])
        return z0 + dz * min(1.0, max(0.0, along / flat**2))

    return height


def _with_yaw(scene: Scene, vertices: np.ndarray, start: np.ndarray, goal: np.ndarray
              ) -> np.ndarray:
    """The path every `DENSE_M` with the yaw that turns least: ``(n, 4)`` poses.

    Each point's clear yaws of the grid, then the sequence (dynamic programming) from the
    start's yaw to the goal's nearest grid yaw that changes by at most `TURN_STEPS` grid steps
    between neighbours and turns least in all (the timing then gives a turn its time)."""
    m = scene.map
    need = m.margin_m + SEARCH_PAD_M
    pts = [vertices[0]]
    for a, b in itertools.pairwise(vertices):
        n = max(1, math.ceil(float(np.linalg.norm(b - a)) / DENSE_M))
        pts.extend(a + (b - a) * (k / n) for k in range(1, n + 1))
    xy = np.array(pts)
    height = _height(start, goal)
    z = np.array([height(x, y) for x, y in xy])
    yaws = _yaw_grid(start[3])
    n, k = len(xy), len(yaws)
    turned = np.stack([level_rotation(yaw) for yaw in yaws])
    at = np.repeat(np.column_stack([xy, z]), k, axis=0)
    ok = (scene.clearances(at, np.tile(turned, (n, 1, 1)), within_m=need) >= need).reshape(n, k)
    cost = np.full((n, k), math.inf)
    came = np.zeros((n, k), dtype=int)
    cost[0, 0] = 0.0  # the grid's first yaw is the start's
    for i in range(1, n):
        for j in np.flatnonzero(ok[i]):
            for d in range(-TURN_STEPS, TURN_STEPS + 1):
                c = cost[i - 1, (j - d) % k] + abs(d)
                if c < cost[i, j]:
                    cost[i, j], came[i, j] = c, (j - d) % k
    end = int(np.argmin(np.abs(np.remainder(yaws - goal[3] + math.pi, 2 * math.pi) - math.pi)))
    if not math.isfinite(cost[-1, end]):
        raise PlanError(f"map {m.name}: the path found needs a turn faster than "
                        f"{TURN_STEPS * 360 / YAW_STEPS:g} deg per {DENSE_M * 100:g} cm "
                        "somewhere")
    steps = [end]
    for i in range(n - 1, 0, -1):
        steps.append(came[i, steps[-1]])
    steps.reverse()
    turn = np.concatenate([[0], np.cumsum([((b - a + k // 2) % k) - k // 2 for a, b in
                                           itertools.pairwise(steps)])])
    yaw = start[3] + turn * (2 * math.pi / YAW_STEPS)
    yaw[-1] = yaw[-1] + math.remainder(goal[3] - yaw[-1], 2 * math.pi)
    return np.column_stack([xy, z, yaw])


def _waypoints(poses: np.ndarray) -> list[int]:
    """Indices of the dense poses a trajectory passes: the ends, where a turn begins or ends,
    where the path bends, and at most every `WAYPOINT_SPACING_M`."""
    keep = {0, len(poses) - 1}
    turning = np.abs(np.diff(poses[:, 3])) > 1e-9
    for i in range(1, len(poses) - 1):
        if turning[i - 1] != turning[i]:
            keep.add(i)
        d0, d1 = poses[i, 0:2] - poses[i - 1, 0:2], poses[i + 1, 0:2] - poses[i, 0:2]
        if abs(d0[0] * d1[1] - d0[1] * d1[0]) > 1e-9:
            keep.add(i)
    every = max(1, round(WAYPOINT_SPACING_M / DENSE_M))
    closest = max(1, round(WAYPOINT_MIN_SPACING_M / DENSE_M))
    picked = [0]
    for i in sorted(keep)[1:]:
        while i - picked[-1] > every:
            picked.append(picked[-1] + every)
        if i - picked[-1] >= closest or i == len(poses) - 1:
            picked.append(i)
    if len(picked) > 2 and picked[-1] - picked[-2] < closest:
        del picked[-2]
    return picked


def yaw_acceleration_limit(vq) -> float:
    """The yaw acceleration (rad/s^2) the virtual rotors give at hover before one of them
    reaches its bound: ``G_V``'s inverse maps a yaw torque onto the four virtual rotors."""
    g_inv = np.linalg.inv(vq.G_V)
    hover = g_inv @ np.array([vq.mass_kg * GRAVITY_MPS2, 0.0, 0.0, 0.0])
    per_nm = g_inv[:, 3]
    room = np.where(per_nm > 0, (vq.f_rotor_max_n - hover) / np.where(per_nm > 0, per_nm, 1.0),
                    (vq.f_rotor_min_n - hover) / np.where(per_nm < 0, per_nm, -1.0))
    return float(np.min(np.abs(room[np.abs(per_nm) > 1e-12]))) / float(
        vq.inertia_virtual_kgm2[2, 2])


def _timed(points: np.ndarray, speed_mps: float, stretch: float) -> np.ndarray:
    """Each segment's duration: its length at the mean speed or its turn at `YAW_RATE_RPS`,
    whichever is longer, times ``stretch``. (Timing a turning segment for the yaw acceleration
    on its own makes neighbouring durations uneven, and minimum snap then swings harder.)"""
    length = np.linalg.norm(np.diff(points[:, 0:3], axis=0), axis=1)
    turn = np.abs(np.diff(points[:, 3]))
    return stretch * np.maximum(np.maximum(length / speed_mps, turn / YAW_RATE_RPS), 0.2)


def plan(cfg: MarsConfig, obstacle_map: ObstacleMap, start: np.ndarray, start_yaw_rad: float = 0.0,
         speed_mps: float = 1.0, search_s: float = 2.0, model: str = "equal") -> Plan:
    """A checked plan from ``start`` (NED) to the map's goal for this assembly.

    The goal's height is the map's or the start's. Raises PlanError: a blocked start or goal,
    no path, or no smooth timing the assembly can fly that keeps the margin."""
    if not speed_mps > 0:
        raise PlanError(f"the mean speed must be positive, got {speed_mps!r}")
    m = obstacle_map
    scene = Scene(m, Footprint.of(cfg))
    half = scene.footprint.box_m[2] / 2
    z_range = (-(m.ceiling_m - m.margin_m - half), -MIN_ALTITUDE_M)
    p0 = np.asarray(start, dtype=float)
    goal_z = m.goal_z_m if m.goal_z_m is not None else float(p0[2])
    a = np.array([*p0, start_yaw_rad])
    b = np.array([*m.goal_xy_m, goal_z, m.goal_yaw_rad])
    for what, x in (("start", a), ("goal", b)):
        if not (m.bounds_x_m[0] <= x[0] <= m.bounds_x_m[1]
                and m.bounds_y_m[0] <= x[1] <= m.bounds_y_m[1]
                and z_range[0] <= x[2] <= z_range[1]):
            raise PlanError(f"the {what} {np.round(x[0:3], 2).tolist()} lies outside map "
                            f"{m.name}'s bounds (z {z_range[0]:.2f}..{z_range[1]:.2f} for this "
                            "assembly)")
        c = scene.clearance_level(x[0:3], x[3])
        if c < m.margin_m + SEARCH_PAD_M:
            raise PlanError(f"the {what} {np.round(x[0:3], 2).tolist()} is {c:.2f} m from an "
                            f"obstacle of map {m.name} (the plan keeps "
                            f"{m.margin_m + SEARCH_PAD_M:g} m)")
    t0 = time.perf_counter()
    problem: PlanError | None = None
    vq = virtual_quadrotor(cfg, model)
    for vertices in _search(scene, a, b, search_s):  # the shortest path that smooths well
        try:
            poses = _with_yaw(scene, vertices, a, b)
            return _smooth(scene, poses, cfg, vq, speed_mps, time.perf_counter() - t0)
        except PlanError as exc:
            problem = exc
    assert problem is not None
    raise problem


def _smooth(scene: Scene, poses: np.ndarray, cfg: MarsConfig, vq, speed_mps: float,
            searched: float) -> Plan:
    """The minimum-snap trajectory through the dense poses' waypoints, checked (module doc)."""
    m = scene.map
    picked = _waypoints(poses)
    yaw_limit = yaw_acceleration_limit(vq)
    stretch = 1.0
    for _ in range(40):
        points = poses[picked]
        durations = _timed(points, speed_mps, stretch)
        traj = MinimumSnap(points[:, 0:3], durations_s=durations, yaws=points[:, 3])
        passed = traj.flat_at(np.concatenate([[0.0], np.cumsum(durations)]))
        miss = float(np.max(np.linalg.norm(passed.p - points[:, 0:3], axis=1)))
        if miss > 1e-3:  # the polynomial's solve lost precision: not a plan to fly
            raise PlanError(f"map {m.name}: the trajectory misses its waypoints by {miss:.3f} m")
        times = np.arange(0.0, traj.duration_s + CHECK_DT_S / 2, CHECK_DT_S)
        flat = traj.flat_at(times)
        states, _ = references(flat, cfg.total_mass_kg)
        rot = rotation_matrices(states[:, 3:7])
        tilt = np.degrees(np.arccos(np.clip(rot[:, 2, 2], -1.0, 1.0)))
        keep = m.margin_m + TRACKING_ALLOWANCE_M
        low = scene.clearances(states[:, 0:3], rot, within_m=keep) < keep
        if np.any(low):
            seg = np.unique(np.clip(np.searchsorted(traj.t_start, times[low], side="right") - 1,
                                    0, len(durations) - 1))
            mids = [(picked[i] + picked[i + 1]) // 2 for i in seg
                    if picked[i + 1] - picked[i] > 1]
            if not mids:
                break
            picked = sorted({*picked, *mids})
            continue
        # too fast somewhere: every segment slowed by a fifth (slowing only the segments there
        # couples into their neighbours through the polynomial and ends far slower in all)
        yaw_accel = np.abs(np.gradient(flat.yaw_rate, CHECK_DT_S))
        if tilt.max() > MAX_TILT_DEG or yaw_accel.max() > YAW_ACCEL_SHARE * yaw_limit \
                or not _feasible(traj, vq):
            stretch *= 1.2
            continue
        clearance, _ = min_clearance(scene, states)
        return Plan(m, points, traj, clearance, float(tilt.max()), searched)
    raise PlanError(f"map {m.name}: no smooth trajectory along the path kept the margin "
                    f"{m.margin_m:g} m within the assembly's limits")


def _feasible(traj: MinimumSnap, vq) -> bool:
    """The virtual rotors can produce the wrench the trajectory asks for (`check_feasible`)."""
    try:
        check_feasible(traj, vq.mass_kg, vq.inertia_virtual_kgm2, vq.G_V, vq.f_rotor_min_n,
                       vq.f_rotor_max_n, vq.theta_z_rad)
    except TrajectoryInfeasible:
        return False
    return True


def plan_named(cfg: MarsConfig, trajectory: str, start: np.ndarray, speed_mps: float = 1.0,
               model: str = "equal") -> Plan:
    """The plan a ``plan:MAP`` trajectory names, from ``start``. Raises ConfigError (a map that
    does not load) or PlanError."""
    obstacle_map = resolve_map(trajectory.removeprefix(PLAN_PREFIX))
    return plan(cfg, obstacle_map, np.asarray(start, dtype=float), speed_mps=speed_mps,
                model=model)


def plan_mission(cfg: MarsConfig, spec: MissionSpec, model: str = "equal") -> dict[str, Plan]:
    """A plan for every ``plan:MAP`` segment of a mission, each from above the map's origin at
    the mission's altitude (`build_mission` flies it from where its segment starts). Raises
    ConfigError (a map that does not load) or PlanError."""
    plans: dict[str, Plan] = {}
    for seg in spec.segments:
        if seg.trajectory.startswith(PLAN_PREFIX) and seg.trajectory not in plans:
            plans[seg.trajectory] = plan_named(cfg, seg.trajectory, (0.0, 0.0, -spec.altitude_m),
                                               seg.speed_mps, model)
    return plans
