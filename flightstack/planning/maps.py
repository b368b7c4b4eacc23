"""Obstacle maps: boxes and vertical cylinders between a floor and a ceiling (NED, m).

A map is a TOML file; the built-in ones live beside this module (`mars plan --list`). The map's
frame is the world frame of the flight (the motion-capture frame in a lab): the floor at
``z = 0``, ``z`` down, the take-off point at the origin.

```toml
name = "pillars"
margin_m = 0.15           # the clearance every plan keeps from every obstacle
ceiling_m = 3.0           # the ceiling's height above the floor
bounds_x_m = [-1.0, 8.0]  # where the assembly's centre may go
bounds_y_m = [-3.0, 3.0]
goal = [7.0, 0.0]         # [x, y] at the flight's altitude, or [x, y, z]
goal_yaw_deg = 0.0
[[cylinder]]              # a pillar standing on the floor
center = [2.0, 0.0]
radius = 0.15
height = 3.0
[[box]]
center = [3.0, 0.0, -1.5] # its centre, NED
size = [0.2, 2.0, 3.0]
yaw_deg = 0.0
```
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from flightstack.model.config import ConfigError, read_toml

BUILTIN_DIR = Path(__file__).with_name("maps")


@dataclass(frozen=True)
class Box:
    """A box: its centre (NED), its sides along its own axes, turned by ``yaw_rad`` about z."""

    name: str
    center_m: tuple[float, float, float]
    size_m: tuple[float, float, float]
    yaw_rad: float = 0.0


@dataclass(frozen=True)
class Cylinder:
    """A vertical cylinder standing on the floor, ``height_m`` tall."""

    name: str
    center_xy_m: tuple[float, float]
    radius: float
    height_m: float

    @property
    def center_m(self) -> tuple[float, float, float]:
        return (self.center_xy_m[0], self.center_xy_m[1], -self.height_m / 2)


@dataclass(frozen=True)
class ObstacleMap:
    """The obstacles, the room and the goal of one navigation task."""

    name: str
    boxes: tuple[Box, ...]
    cylinders: tuple[Cylinder, ...]
    margin_m: float
    ceiling_m: float
    bounds_x_m: tuple[float, float]
    bounds_y_m: tuple[float, float]
    goal_xy_m: tuple[float, float]
    goal_z_m: float | None = None  # None: the flight's altitude
    goal_yaw_rad: float = 0.0
    description: str = ""
    source: str = "<memory>"

    @property
    def obstacles(self) -> tuple[Box | Cylinder, ...]:
        return (*self.boxes, *self.cylinders)


def builtin_names() -> list[str]:
    """The built-in maps' names, sorted."""
    return sorted(p.stem for p in BUILTIN_DIR.glob("*.toml"))


def resolve_map(text: str) -> ObstacleMap:
    """A built-in map by name or a TOML file by path; ConfigError names what is wrong."""
    if text in builtin_names():
        return load_map(BUILTIN_DIR / f"{text}.toml")
    if text.endswith(".toml") or Path(text).exists():
        return load_map(text)
    raise ConfigError(text, "map", f"no such built-in map (one of {', '.join(builtin_names())})"
                      " and no such file")


def load_map(path: str | Path) -> ObstacleMap:
    """Read and check a map TOML; errors name the file and the field (ConfigError)."""
    src = str(path)
    data = read_toml(path)
    allowed = {"name", "description", "margin_m", "ceiling_m", "bounds_x_m", "bounds_y_m",
               "goal", "goal_yaw_deg", "box", "cylinder"}
    for key in data:
        if key not in allowed:
            raise ConfigError(src, key, f"unknown field (allowed: {', '.join(sorted(allowed))})")

    def num(value: object, name: str, positive: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float) or \
                not math.isfinite(value):
            raise ConfigError(src, name, f"must be a finite number, got {value!r}")
        if positive and value <= 0:
            raise ConfigError(src, name, f"must be positive, got {value!r}")
        return float(value)

    def vec(value: object, name: str, sizes: tuple[int, ...], positive: bool = False
            ) -> tuple[float, ...]:
        if not isinstance(value, list) or len(value) not in sizes:
            raise ConfigError(src, name, f"must be a list of {' or '.join(map(str, sizes))} "
                              f"numbers, got {value!r}")
        return tuple(num(v, f"{name}[{i}]", positive) for i, v in enumerate(value))

    def span(name: str) -> tuple[float, float]:
        if name not in data:
            raise ConfigError(src, name, "missing ([low, high], m)")
        lo, hi = vec(data[name], name, (2,))
        if not lo < hi:
            raise ConfigError(src, name, f"low must be below high, got {[lo, hi]}")
        return lo, hi

    def tables(key: str, fields: set[str]) -> list[dict]:
        raw = data.get(key, [])
        if not isinstance(raw, list) or not all(isinstance(t, dict) for t in raw):
            raise ConfigError(src, key, "must be an array of tables ([[" + key + "]])")
        for i, t in enumerate(raw):
            for f in t:
                if f not in fields:
                    raise ConfigError(src, f"{key}[{i}].{f}", "unknown field (allowed: "
                                      f"{', '.join(sorted(fields))})")
            for f in fields - {"name", "yaw_deg"}:
                if f not in t:
                    raise ConfigError(src, f"{key}[{i}].{f}", "missing")
        return raw

    name = data.get("name", Path(path).stem)
    if not isinstance(name, str) or not name:
        raise ConfigError(src, "name", f"must be a non-empty string, got {name!r}")
    ceiling = num(data.get("ceiling_m", 3.0), "ceiling_m", positive=True)
    margin = num(data.get("margin_m", 0.15), "margin_m")
    if margin < 0:
        raise ConfigError(src, "margin_m", f"must be >= 0, got {margin!r}")
    bx, by = span("bounds_x_m"), span("bounds_y_m")
    if "goal" not in data:
        raise ConfigError(src, "goal", "missing ([x, y] or [x, y, z], m)")
    goal = vec(data["goal"], "goal", (2, 3))
    if not (bx[0] <= goal[0] <= bx[1] and by[0] <= goal[1] <= by[1]):
        raise ConfigError(src, "goal", f"{list(goal)} lies outside bounds_x_m / bounds_y_m")
    if len(goal) == 3 and not -ceiling < goal[2] < 0:
        raise ConfigError(src, "goal", f"z = {goal[2]} must lie between the floor (0) and the "
                          f"ceiling ({-ceiling:g})")
    boxes = []
    for i, t in enumerate(tables("box", {"name", "center", "size", "yaw_deg"})):
        boxes.append(Box(str(t.get("name", f"box {i}")), vec(t["center"], f"box[{i}].center", (3,)),
                         vec(t["size"], f"box[{i}].size", (3,), positive=True),
                         math.radians(num(t.get("yaw_deg", 0.0), f"box[{i}].yaw_deg"))))
    cylinders = []
    for i, t in enumerate(tables("cylinder", {"name", "center", "radius", "height"})):
        cylinders.append(Cylinder(str(t.get("name", f"cylinder {i}")),
                                  vec(t["center"], f"cylinder[{i}].center", (2,)),
                                  num(t["radius"], f"cylinder[{i}].radius", positive=True),
                                  num(t["height"], f"cylinder[{i}].height", positive=True)))
    description = data.get("description", "")
    if not isinstance(description, str):
        raise ConfigError(src, "description", "must be a string")
    return ObstacleMap(name, tuple(boxes), tuple(cylinders), margin, ceiling, bx, by,
                       (goal[0], goal[1]), goal[2] if len(goal) == 3 else None,
                       math.radians(num(data.get("goal_yaw_deg", 0.0), "goal_yaw_deg")),
                       description, src)


def obstacle_rows(obstacle_map: ObstacleMap) -> tuple[list[list[float]], list[list[float]]]:
    """The map's obstacles as plain rows (a recording's, across processes): boxes
    ``[cx, cy, cz, yaw, hx, hy, hz]`` (half sides) and cylinders ``[x, y, radius, height]``."""
    boxes = [[*b.center_m, b.yaw_rad, *(v / 2 for v in b.size_m)] for b in obstacle_map.boxes]
    cylinders = [[*c.center_xy_m, c.radius, c.height_m] for c in obstacle_map.cylinders]
    return boxes, cylinders
