"""Docking topology: which units are docked to which, at which sides, and the assemblies it makes.

Units dock side to side with the same heading: a male interface on one unit's side enters the
female interface on the facing side of the other. Sides are named in the unit's FRD frame:
``front`` (+x), ``back`` (-x), ``right`` (+y), ``left`` (-y). A `Topology` is a set of `Dock`s over
a fleet of ``n_units``; its connected components are the *bodies* that fly, and
`body_config` turns one of them into a validated `MarsConfig` on the fly, so an assembly that no
file describes still gets its virtual quadrotor.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flightstack.model.config import MarsConfig, UnitPlacement, UnitSpec, assemble_config

SIDES: dict[str, tuple[float, float]] = {
    "front": (1.0, 0.0), "back": (-1.0, 0.0), "right": (0.0, 1.0), "left": (0.0, -1.0)}
OPPOSITE = {"front": "back", "back": "front", "right": "left", "left": "right"}
PORT_KINDS = ("male", "female")


def side_normal(side: str) -> np.ndarray:
    """Outward unit normal of a side in the unit's frame (3-vector, z = 0)."""
    if side not in SIDES:
        raise ValueError(f"unknown side {side!r} (one of {', '.join(SIDES)})")
    x, y = SIDES[side]
    return np.array([x, y, 0.0])


@dataclass(frozen=True)
class Dock:
    """Unit ``male``'s interface on ``side`` is locked in the female interface of unit
    ``female`` (on the opposite side of that unit)."""

    male: int
    side: str
    female: int

    @property
    def female_side(self) -> str:
        return OPPOSITE[self.side]

    @property
    def units(self) -> tuple[int, int]:
        return (self.male, self.female)


@dataclass(frozen=True)
class Ports:
    """The docking interfaces of each unit of a fleet: ``kinds[u]`` maps a side to male/female."""

    kinds: tuple[dict[str, str], ...]

    def __post_init__(self) -> None:
        for u, sides in enumerate(self.kinds):
            for side, kind in sides.items():
                if side not in SIDES:
                    raise ValueError(f"ports[{u}]: unknown side {side!r} "
                                     f"(one of {', '.join(SIDES)})")
                if kind not in PORT_KINDS:
                    raise ValueError(f"ports[{u}].{side}: {kind!r} is neither male nor female")

    def servo_of(self, unit: int, side: str) -> int:
        """The servo output (1-based, as ``MAV_CMD_DO_SET_SERVO`` numbers it) that turns the
        ring of unit ``unit``'s male interface on ``side``: male sides in the order of `SIDES`."""
        males = [s for s in SIDES if self.kinds[unit].get(s) == "male"]
        if side not in males:
            raise ValueError(f"unit {unit} has no male interface on its {side} side")
        return males.index(side) + 1

    def side_of_servo(self, unit: int, servo: int) -> str:
        males = [s for s in SIDES if self.kinds[unit].get(s) == "male"]
        if not 1 <= servo <= len(males):
            raise ValueError(f"unit {unit}: servo {servo} drives no ring (it has "
                             f"{len(males)} male interface(s))")
        return males[servo - 1]

    def check(self, dock: Dock) -> None:
        """A dock needs a male interface on the male's side and a female on the facing side."""
        n = len(self.kinds)
        for name, unit in (("male", dock.male), ("female", dock.female)):
            if not 0 <= unit < n:
                raise ValueError(f"dock {dock}: {name} unit {unit} is not in 0..{n - 1}")
        if dock.male == dock.female:
            raise ValueError(f"dock {dock}: a unit cannot dock to itself")
        if self.kinds[dock.male].get(dock.side) != "male":
            raise ValueError(f"dock {dock}: unit {dock.male} has no male interface on its "
                             f"{dock.side} side")
        if self.kinds[dock.female].get(dock.female_side) != "female":
            raise ValueError(f"dock {dock}: unit {dock.female} has no female interface on its "
                             f"{dock.female_side} side")


@dataclass(frozen=True)
class Topology:
    """Docks over a fleet of ``n_units``; bodies are its connected components."""

    n_units: int
    docks: tuple[Dock, ...] = ()

    def bodies(self) -> list[tuple[int, ...]]:
        """Connected components, each sorted, ordered by their lowest unit."""
        parent = list(range(self.n_units))

        def root(i: int) -> int:
            while parent[i] != i:
                parent[i] = parent[parent[i]]
                i = parent[i]
            return i

        for d in self.docks:
            a, b = root(d.male), root(d.female)
            if a != b:
                parent[max(a, b)] = min(a, b)
        groups: dict[int, list[int]] = {}
        for u in range(self.n_units):
            groups.setdefault(root(u), []).append(u)
        return sorted((tuple(g) for g in groups.values()), key=lambda g: g[0])

    def body_of(self, unit: int) -> tuple[int, ...]:
        return next(b for b in self.bodies() if unit in b)

    def offsets_m(self, body: tuple[int, ...], size_m: float) -> dict[int, tuple[float, float]]:
        """Where each unit of ``body`` sits relative to its lowest unit (assembly frame, m)."""
        pos: dict[int, np.ndarray] = {body[0]: np.zeros(2)}
        pending = [d for d in self.docks if d.male in body]
        while pending:
            progressed = False
            for d in list(pending):
                step = size_m * np.asarray(SIDES[d.side])
                if d.male in pos and d.female not in pos:
                    pos[d.female] = pos[d.male] + step
                elif d.female in pos and d.male not in pos:
                    pos[d.male] = pos[d.female] - step
                elif d.male not in pos:
                    continue
                pending.remove(d)
                progressed = True
            if not progressed:
                raise ValueError(f"docks {pending} do not connect to unit {body[0]}")
        return {u: (float(round(p[0], 9)), float(round(p[1], 9))) for u, p in sorted(pos.items())}

    def with_dock(self, dock: Dock, ports: Ports, size_m: float) -> Topology:
        """This topology and one more dock; refused if a port is taken or units would overlap."""
        ports.check(dock)
        for d in self.docks:
            if (d.male, d.side) == (dock.male, dock.side) or \
                    (d.female, d.female_side) == (dock.female, dock.female_side):
                raise ValueError(f"dock {dock}: that interface already holds {d}")
        if self.body_of(dock.male) == self.body_of(dock.female):
            raise ValueError(f"dock {dock}: units {dock.male} and {dock.female} are already "
                             "one body")
        out = Topology(self.n_units, (*self.docks, dock))
        body = out.body_of(dock.male)
        spots = list(out.offsets_m(body, size_m).values())
        if len(set(spots)) < len(spots):
            raise ValueError(f"dock {dock}: two units would occupy the same place")
        return out

    def without_dock(self, male: int, female: int) -> Topology:
        kept = tuple(d for d in self.docks if (d.male, d.female) != (male, female))
        if len(kept) == len(self.docks):
            raise ValueError(f"no dock between male unit {male} and female unit {female}")
        return Topology(self.n_units, kept)

    def describe(self) -> str:
        """One line per body, e.g. ``[0 1] 0.right-1`` (the Rerun recording's text)."""
        lines = []
        for b in self.bodies():
            docks = [f"{d.male}.{d.side}-{d.female}" for d in self.docks if d.male in b]
            lines.append(f"[{' '.join(map(str, b))}]" + (" " + ", ".join(docks) if docks else ""))
        return "\n".join(lines)


def body_config(unit: UnitSpec, topology: Topology, body: tuple[int, ...]) -> MarsConfig:
    """The validated configuration of one body (units in fleet order, system id = unit + 1)."""
    offsets = topology.offsets_m(body, unit.size_m)
    placements = tuple(UnitPlacement(offsets[u], u + 1) for u in body)
    name = "body-" + "-".join(str(u) for u in body)
    return assemble_config(name, unit, placements, None,
                           f"units {list(body)} as docked", f"<topology {name}>")
