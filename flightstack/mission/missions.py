"""Missions: take off, one or more trajectory segments, hover, land (CLI or TOML file).

```toml
altitude = 1.5      # m above the take-off point
takeoff_s = 3.0
hover_s = 2.0
land_s = 3.0
[[segments]]
trajectory = "circle"   # circle | figure8 | hover | minsnap | agile | plan:MAP
laps = 2
speed = 1.0
radius = 1.5
```
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flightstack.mission.trajectories import (
    TRAJECTORIES,
    Braking,
    Concatenation,
    Hover,
    MinimumSnap,
    Shifted,
    Superposition,
    Trajectory,
    named,
)
from flightstack.model.config import ConfigError, read_toml

PLAN_PREFIX = "plan:"  # a segment flown along a plan through an obstacle map


@dataclass(frozen=True)
class Segment:
    trajectory: str = "circle"
    laps: float = 1.0
    speed_mps: float = 1.0
    radius_m: float = 1.5
    duration_s: float | None = None


@dataclass(frozen=True)
class MissionSpec:
    segments: tuple[Segment, ...] = field(default_factory=lambda: (Segment(laps=2.0),))
    altitude_m: float = 1.5
    takeoff_s: float = 3.0
    hover_s: float = 2.0
    land_s: float = 3.0


@dataclass(frozen=True)
class Mission:
    trajectory: Trajectory
    phases: tuple[tuple[str, float, float], ...]  # (name, start, end) in mission time

    def tracking_window(self) -> tuple[float, float]:
        """From the first segment's start to the last segment's end (where errors count)."""
        seg = [p for p in self.phases if p[0].startswith("segment")]
        return (seg[0][1], seg[-1][2]) if seg else (0.0, self.trajectory.duration_s)

    def phase_at(self, t: float) -> str:
        for name, a, b in self.phases:
            if a <= t < b:
                return name
        return "done"


def build_mission(spec: MissionSpec, ground_position: np.ndarray, yaw: float = 0.0,
                  plans: Mapping[str, Trajectory] | None = None) -> Mission:
    """The mission's trajectory, starting from where the assembly stands. ``plans`` holds the
    trajectory of each ``plan:MAP`` segment, made from above the map's origin (see
    `flightstack.planning`): it is flown moved to where its segment starts."""
    g = np.asarray(ground_position, dtype=float)
    up = g + np.array([0.0, 0.0, -spec.altitude_m])
    parts: list[Trajectory] = [MinimumSnap([g, up], durations_s=[spec.takeoff_s], yaw=yaw)]
    names = ["takeoff"]
    here = up
    for k, seg in enumerate(spec.segments):
        if seg.trajectory.startswith(PLAN_PREFIX):
            if plans is None or seg.trajectory not in plans:
                raise ValueError(f"segments[{k}]: {seg.trajectory} was not planned")
            planned = plans[seg.trajectory]
            traj = Shifted(planned, here - planned.start)
        else:
            traj = named(seg.trajectory, here, seg.laps, seg.speed_mps, seg.radius_m,
                         seg.duration_s)
        parts.append(traj)
        names.append(f"segment{k}:{seg.trajectory}")
        here = traj.end
    parts.append(Hover(here, spec.hover_s, yaw))
    names.append("hover")
    touchdown = np.array([here[0], here[1], g[2] + 0.03])  # a little below the gear: contact
    parts.append(MinimumSnap([here, touchdown], durations_s=[spec.land_s], yaw=yaw))
    names.append("land")
    traj = Concatenation(parts)
    starts = [*list(traj.starts), traj.duration_s]
    phases = tuple((n, float(starts[k]), float(starts[k + 1])) for k, n in enumerate(names))
    return Mission(traj, phases)


def load_mission(path: str | Path) -> MissionSpec:
    """Read a mission TOML; errors name the file and the field (ConfigError)."""
    src = str(path)
    data = read_toml(path)
    allowed = {"altitude", "takeoff_s", "hover_s", "land_s", "segments"}
    for key in data:
        if key not in allowed:
            raise ConfigError(src, key, f"unknown field (allowed: {', '.join(sorted(allowed))})")

    def num(value, name: str, positive: bool = True) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(src, name, f"must be a number, got {value!r}")
        if positive and value <= 0:
            raise ConfigError(src, name, f"must be positive, got {value!r}")
        return float(value)

    segs = []
    raw = data.get("segments", [{"trajectory": "circle", "laps": 2}])
    if not isinstance(raw, list) or not raw:
        raise ConfigError(src, "segments", "must be a non-empty array of tables")
    seg_fields = {"trajectory", "laps", "speed", "radius", "duration"}
    for i, s in enumerate(raw):
        if not isinstance(s, dict):
            raise ConfigError(src, f"segments[{i}]", "must be a table")
        for key in s:
            if key not in seg_fields:
                raise ConfigError(src, f"segments[{i}].{key}", "unknown field")
        name = s.get("trajectory", "circle")
        if name not in TRAJECTORIES and not (isinstance(name, str) and name.startswith(
                PLAN_PREFIX) and len(name) > len(PLAN_PREFIX)):
            raise ConfigError(src, f"segments[{i}].trajectory",
                              f"must be one of {', '.join(TRAJECTORIES)} or plan:MAP, got "
                              f"{name!r}")
        segs.append(Segment(
            name, num(s.get("laps", 1.0), f"segments[{i}].laps"),
            num(s.get("speed", 1.0), f"segments[{i}].speed"),
            num(s.get("radius", 1.5), f"segments[{i}].radius"),
            num(s["duration"], f"segments[{i}].duration") if "duration" in s else None))
    return MissionSpec(tuple(segs), num(data.get("altitude", 1.5), "altitude"),
                       num(data.get("takeoff_s", 3.0), "takeoff_s"),
                       num(data.get("hover_s", 2.0), "hover_s"),
                       num(data.get("land_s", 3.0), "land_s"))


PEAK_OVER_MEAN_SPEED = 35.0 / 16.0  # a rest-to-rest minimum-snap segment's peak over mean speed


def descent(position: np.ndarray, ground_z_m: float, yaw: float, speed_mps: float = 0.5,
            velocity: np.ndarray | None = None, brake_s: float = 2.5,
            over_xy: np.ndarray | None = None) -> Trajectory:
    """From ``position`` (at time 0) down to the ground (NED z ``ground_z_m``), sinking at most
    ``speed_mps``; then held there. A horizontal ``velocity`` is
    braked to rest over ``brake_s`` first. The reference ends a little below the ground
    (contact) so that the controller lets the assembly settle. ``over_xy``: braked, then back
    over that point (at most twice ``speed_mps`` across), sinking meanwhile as without it (a
    lost unit's PX4 lands where it lost offboard, and sinks at once)."""
    here = np.asarray(position, dtype=float)
    touchdown = np.array([here[0], here[1], ground_z_m + 0.03])
    if touchdown[2] - here[2] < 0.05:  # (about) on the ground already
        touchdown[2] = here[2] + 0.05
    height = touchdown[2] - here[2]
    duration = PEAK_OVER_MEAN_SPEED * height / speed_mps
    v = np.zeros(3) if velocity is None else np.array([velocity[0], velocity[1], 0.0])
    hold_s = 2.0  # beyond its end a trajectory holds its last point anyway
    down: Trajectory = Concatenation([MinimumSnap([here, touchdown], durations_s=[duration],
                                                  yaw=yaw), Hover(touchdown, hold_s, yaw)])
    # the horizontal motion: braked to rest, then (over_xy) back over that point
    across: list[Trajectory] = []
    end = here
    if np.any(v):
        stop = Braking(here, v, brake_s, yaw)
        across.append(stop)
        end = stop.flat(brake_s).p
    if over_xy is not None:
        above = np.array([over_xy[0], over_xy[1], end[2]])
        gap = float(np.linalg.norm(above - end))
        if gap > 0.01:
            across.append(MinimumSnap([end, above], durations_s=[
                PEAK_OVER_MEAN_SPEED * gap / (2.0 * speed_mps)], yaw=yaw))
        end = above
    if not across and over_xy is None:
        return down
    return Superposition(Concatenation([*across, Hover(end, hold_s, yaw)]), down)
