"""Docking missions: units take off apart, dock, fly as assemblies, separate and land apart.

A mission names its fleet (each unit's docking interfaces and where it stands), then steps run
one after the other:

* ``dock``: the male's body holds its place; the female's body flies to a standby point
  ``standby_m`` out along the male's docking axis, then approaches the docked pose at
  ``speed_mps`` (BEATLE's pattern: back to standby and again if the approach drifts beyond
  ``abort_lateral_m`` before the funnel catches it or stays ``mouth_s`` at the funnel's mouth
  without going in, at most ``attempts`` times); the step ends
  ``hold_s`` after the leader has switched to the new assembly's controller.
* ``fly``: the body of ``unit`` flies a trajectory (``circle`` of ``radius_m`` at ``speed_mps``
  for ``laps``) from where it is.
* ``separate``: the male's ring servo turns; once the latch opens each part gets its controller
  and the female's part backs off to the standby point; the step lasts ``hold_s``.

```toml
name = "dock-separate"
altitude = 1.5
[[units]]                 # one entry per unit
position = [0.0, 0.0]     # where it stands (north, east), m
ports = { right = "male" }
[[units]]
position = [0.0, 1.4]
ports = { left = "female" }
[[steps]]
kind = "dock"
male = 0
side = "right"
female = 1
[[steps]]
kind = "fly"
unit = 0
laps = 1.0
[[steps]]
kind = "separate"
male = 0
female = 1
```
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flightstack.model.config import ConfigError, MarsConfig, UnitSpec, load_config
from flightstack.model.presets import PRESETS
from flightstack.model.topology import SIDES, Dock, Ports, Topology, body_config


@dataclass(frozen=True)
class DockStep:
    male: int
    side: str
    female: int
    speed_mps: float = 0.10  # final approach
    standby_m: float = 0.20  # standby point this far out of the docked pose
    push_m: float = 0.01  # the final approach aims this far past full insertion
    abort_lateral_m: float = 0.03  # back to standby if the approach drifts this far off axis
    mouth_s: float = 0.6  # ... or stays this long at the funnel's mouth without going in
    attempts: int = 3
    hold_s: float = 2.0  # after the switch to the assembly's controller
    kind: str = "dock"

    @property
    def dock(self) -> Dock:
        return Dock(self.male, self.side, self.female)


@dataclass(frozen=True)
class FlyStep:
    unit: int
    trajectory: str = "circle"
    laps: float = 1.0
    speed_mps: float = 0.5
    radius_m: float = 1.0
    hold_s: float = 1.0  # hover after the trajectory
    kind: str = "fly"


@dataclass(frozen=True)
class SeparateStep:
    male: int
    female: int
    backoff_m: float = 0.20  # the female's part backs off this far along the axis
    backoff_s: float = 2.0
    brake_s: float = 1.0  # with repulsion: the parts brake to rest over this time
    hold_s: float = 4.0
    kind: str = "separate"


Step = DockStep | FlyStep | SeparateStep


@dataclass(frozen=True)
class DockingMission:
    name: str
    ports: Ports
    positions_m: tuple[tuple[float, float], ...]  # where each unit stands (north, east)
    steps: tuple[Step, ...]
    altitude_m: float = 1.5
    takeoff_s: float = 3.0
    settle_s: float = 2.0  # hover after take-off before the first step
    land_s: float = 3.0
    description: str = ""
    unit_preset: str = "hardware"

    @property
    def n_units(self) -> int:
        return len(self.positions_m)

    def check(self) -> None:
        """Every step's units and interfaces exist (the docks' order is checked in flight)."""
        n = self.n_units
        if len(self.ports.kinds) != n:
            raise ValueError(f"mission {self.name}: {len(self.ports.kinds)} port sets for "
                             f"{n} units")
        for i, s in enumerate(self.steps):
            if isinstance(s, DockStep):
                try:
                    self.ports.check(s.dock)
                except ValueError as e:
                    raise ValueError(f"mission {self.name}: steps[{i}]: {e}") from None
                if s.speed_mps <= 0 or s.standby_m <= 0.05 or s.attempts < 1:
                    raise ValueError(f"mission {self.name}: steps[{i}]: speed must be positive, "
                                     "standby above 0.05 m and attempts at least 1")
            units = [s.unit] if isinstance(s, FlyStep) else [s.male, s.female]
            for u in units:
                if not 0 <= u < n:
                    raise ValueError(f"mission {self.name}: steps[{i}]: unit {u} is not in "
                                     f"0..{n - 1}")


def mission_unit(mission: DockingMission) -> UnitSpec:
    """The unit every unit of the mission is (the mission's unit preset on the stock unit)."""
    base = load_config("1")
    return base.with_preset(mission.unit_preset).unit if mission.unit_preset in PRESETS \
        else base.unit


def fleet_config(mission: DockingMission) -> MarsConfig:
    """The mission's units as one configuration, the body every dock of the mission makes
    (system id = unit + 1): what the followers and the simulator's endpoints number units by."""
    unit = mission_unit(mission)
    topology = Topology(mission.n_units)
    for i, step in enumerate(mission.steps):
        if isinstance(step, DockStep) and step.dock not in topology.docks:
            try:
                topology = topology.with_dock(step.dock, mission.ports, unit.size_m)
            except ValueError as e:
                raise ValueError(f"mission {mission.name}: steps[{i}]: {e}") from None
    if len(topology.bodies()) != 1:
        raise ValueError(f"mission {mission.name}: its docks do not join every unit into one "
                         f"body ({topology.describe()}): the units cannot be numbered as one "
                         "fleet")
    return body_config(unit, topology, tuple(range(mission.n_units)))


def _dock_separate() -> DockingMission:
    return DockingMission(
        "dock-separate", Ports(({"right": "male"}, {"left": "female"})),
        ((0.0, 0.0), (0.0, 1.4)),
        (DockStep(0, "right", 1), FlyStep(0, "circle", laps=1.0, speed_mps=0.5, radius_m=1.0),
         SeparateStep(0, 1)),
        description="two units take off apart, dock in the air, fly a circle docked, "
                    "separate and land apart")


def _assemble_l3() -> DockingMission:
    return DockingMission(
        "assemble-L3",
        Ports(({"right": "male", "front": "male"}, {"left": "female"}, {"back": "female"})),
        ((0.0, 0.0), (0.0, 1.4), (1.4, 0.0)),
        (DockStep(0, "right", 1), DockStep(0, "front", 2),
         FlyStep(0, "circle", laps=0.5, speed_mps=0.4, radius_m=1.0),
         SeparateStep(0, 2), SeparateStep(0, 1)),
        description="three units assemble an L (the L3 configuration), fly, and separate")


BUILTIN = {"dock-separate": _dock_separate, "assemble-L3": _assemble_l3}


def load_docking_mission(name_or_path: str) -> DockingMission:
    """A built-in docking mission by name or one from a TOML file (schema in the module doc)."""
    if name_or_path in BUILTIN:
        return BUILTIN[name_or_path]()
    path = Path(name_or_path)
    if not path.is_file():
        raise ValueError(f"unknown docking mission {name_or_path!r}: not a file nor one of "
                         f"{', '.join(BUILTIN)}")
    with path.open("rb") as f:
        data = tomllib.load(f)
    return parse_docking_mission(data, str(path))


_STEP_TYPES: dict[str, type] = {"dock": DockStep, "fly": FlyStep, "separate": SeparateStep}
_STEP_FIELDS = {
    "dock": {"male", "side", "female", "speed", "standby", "push", "abort_lateral", "mouth_time",
             "attempts", "hold"},
    "fly": {"unit", "trajectory", "laps", "speed", "radius", "hold"},
    "separate": {"male", "female", "backoff", "backoff_time", "brake_time", "hold"},
}
_RENAME = {"speed": "speed_mps", "standby": "standby_m", "push": "push_m",
           "abort_lateral": "abort_lateral_m", "mouth_time": "mouth_s", "hold": "hold_s",
           "radius": "radius_m",
           "backoff": "backoff_m", "backoff_time": "backoff_s", "brake_time": "brake_s"}


def parse_docking_mission(data: dict[str, Any], source: str = "<memory>") -> DockingMission:
    def fail(name: str, problem: str) -> ConfigError:
        return ConfigError(source, name, problem)

    unknown = set(data) - {"name", "description", "altitude", "takeoff", "settle", "land",
                           "units", "steps"}
    if unknown:
        raise fail(sorted(unknown)[0], "unknown field")
    units = data.get("units")
    if not isinstance(units, list) or not units:
        raise fail("units", "must be a non-empty array of tables")
    positions, kinds = [], []
    for i, u in enumerate(units):
        if not isinstance(u, dict) or "position" not in u:
            raise fail(f"units[{i}].position", "missing")
        pos = u["position"]
        if not (isinstance(pos, list) and len(pos) == 2
                and all(isinstance(v, int | float) for v in pos)):
            raise fail(f"units[{i}].position", f"must be [north, east] in metres, got {pos!r}")
        ports = u.get("ports", {})
        if not isinstance(ports, dict) or any(k not in SIDES for k in ports):
            raise fail(f"units[{i}].ports", f"sides must be among {', '.join(SIDES)}")
        positions.append((float(pos[0]), float(pos[1])))
        kinds.append(dict(ports))
    steps: list[Step] = []
    raw_steps = data.get("steps")
    if not isinstance(raw_steps, list) or not raw_steps:
        raise fail("steps", "must be a non-empty array of tables")
    for i, st in enumerate(raw_steps):
        kind = st.get("kind") if isinstance(st, dict) else None
        if kind not in _STEP_TYPES:
            raise fail(f"steps[{i}].kind", f"must be one of {', '.join(_STEP_TYPES)}, "
                                           f"got {kind!r}")
        extra = set(st) - _STEP_FIELDS[kind] - {"kind"}
        if extra:
            raise fail(f"steps[{i}].{sorted(extra)[0]}", f"unknown field of a {kind} step")
        args = {_RENAME.get(k, k): v for k, v in st.items() if k != "kind"}
        try:
            steps.append(_STEP_TYPES[kind](**args))
        except TypeError as e:
            raise fail(f"steps[{i}]", str(e)) from None
    try:
        mission = DockingMission(
            str(data.get("name", Path(source).stem)), Ports(tuple(kinds)), tuple(positions),
            tuple(steps), float(data.get("altitude", 1.5)), float(data.get("takeoff", 3.0)),
            float(data.get("settle", 2.0)), float(data.get("land", 3.0)),
            str(data.get("description", "")))
        mission.check()
    except ValueError as e:
        raise fail("steps", str(e)) from None
    return mission
