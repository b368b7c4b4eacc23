"""A fleet of units as free and docked rigid bodies: the simulator's side of reconfiguration.

Every connected body (one unit, or units locked together) is an `AssemblyPhysics` of its own
configuration (`flightstack.model.topology.body_config`), built from the units' own true parameters
(`sim_bridge.plant.UnitDraws`: a unit keeps its mass, centre of mass and rotors when it docks).
Between bodies act the docking interfaces (`sim_bridge.interface.InterfacePair`), as external
wrenches held over each step, and contact: when two bodies come within reach of each other, the
fleet steps every body in one MuJoCo world (`sim_bridge.world`) whose shapes are each unit's
frame and gear and its interfaces' (a male's cone and face, a female's face around the funnel's
mouth), so that a unit flown into another's side meets it, and a cone that misses the funnel
meets the female's face and rim; a male's shapes pass through while its funnel holds it (the
funnel's guidance is the interface's model). Apart, each body steps alone (`AssemblyPhysics`).
When a latch closes the two bodies become one: the new body's
velocity and rates are those that keep the pair's linear and angular momentum (about the joint
centre of mass); its attitude is the anchor body's (the lowest unit's), its centre of mass where
the two were. When a latch opens, the body splits, each part moving as it moved in the whole.
Motion capture sees one rigid body per unit (`unit_pose`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from flightstack.docking.interface import misalignment
from flightstack.docking.missions import DockStep, SeparateStep, Step
from flightstack.model.config import MarsConfig, UnitSpec
from flightstack.model.rotations import cross3, rotation_matrix
from flightstack.model.topology import Dock, Ports, Topology, body_config, side_normal
from sim_bridge.interface import AxialMagnets, InterfaceModel, InterfacePair, PortKinematics
from sim_bridge.physics import AssemblyPhysics, P, PhysicsParams, Q, V, W, Wind
from sim_bridge.plant import PlantProfile, UnitDraws, draw_plant, draw_units, profile
from sim_bridge.world import PORT, RigidBody, RigidWorld, Shape


@dataclass(frozen=True)
class FleetStart:
    """Where each unit starts: (north, east) standing on its landing gear, or (north, east,
    down) of its centre in the air (m); and the fleet's common heading."""

    positions_m: tuple[tuple[float, ...], ...]
    yaw_rad: float = 0.0


@dataclass
class Body:
    units: tuple[int, ...]
    config: MarsConfig
    physics: AssemblyPhysics
    offsets_m: dict[int, np.ndarray] = field(default_factory=dict)  # unit centre, assembly frame
    shape: RigidBody | None = None  # as MuJoCo sees it in the fleet's world, interfaces included
    reach_m: float = 0.0  # how far its shapes reach from its centre of mass


@dataclass
class SharedWorld:
    """One MuJoCo world for a set of bodies (one row each) and its buffers; ``ports``: each male
    interface's shapes (unit, side) -> geom ids, and whether they touch now."""

    world: RigidWorld
    states: np.ndarray
    loads: np.ndarray
    held: list[bool]
    ports: dict[tuple[int, str], list[int]]
    touching: dict[tuple[int, str], bool]


class FleetPhysics:
    """Free and docked bodies of one fleet, stepped together at ``params.dt_s``."""

    def __init__(self, unit: UnitSpec, ports: Ports, start: FleetStart,
                 params: PhysicsParams | None = None, plant: PlantProfile | None = None,
                 wind: Wind | None = None, interface: InterfaceModel | None = None,
                 magnets: AxialMagnets | None = None) -> None:
        self.unit = unit
        self.ports = ports
        self.n_units = len(ports.kinds)
        if len(start.positions_m) != self.n_units:
            raise ValueError(f"start: {len(start.positions_m)} positions for "
                             f"{self.n_units} units")
        self.params = params or PhysicsParams()
        self.plant = plant or profile("realistic")
        self.wind = wind or Wind()
        self.interface = interface or InterfaceModel()
        self.magnets = magnets or AxialMagnets(scale=self.interface.magnet_scale)
        self.draws: UnitDraws = draw_units(self.n_units, self.plant.mismatch, self.plant.seed)
        self.topology = Topology(self.n_units)
        self.t_s = 0.0
        self._cache: dict[tuple[tuple[int, ...], tuple[Dock, ...]], Body] = {}
        self.bodies: list[Body] = []
        self._body_of: dict[int, Body] = {}  # unit -> the body it belongs to (a cache)
        # what is derived from the bodies' states, computed once per state of the fleet: the
        # version moves on at every step and every change of the bodies
        self._version = 0
        self._cached_at = -1
        self._ports: dict[int, tuple[PortKinematics, PortKinematics]] = {}
        # unit centres farther apart than this: their ports are beyond the magnets' range
        # (the force map's last gap), the funnel's mouth and its rim, with a margin
        self._reach_m = self.unit.size_m + 0.3
        self._worlds: dict[tuple[tuple[int, ...], ...], SharedWorld] = {}
        for u in range(self.n_units):
            body = self._body((u,))
            pos = tuple(float(v) for v in start.positions_m[u])
            if len(pos) == 3:
                body.physics.reset(pos, start.yaw_rad, t_s=0.0)
            elif len(pos) == 2:
                body.physics.reset(None, start.yaw_rad, t_s=0.0)
                body.physics.set_state(slice(0, 2), body.physics.state[0:2] + pos)
            else:
                raise ValueError(f"start: unit {u}: position must be (n, e) or (n, e, d)")
            self.bodies.append(body)
        self.pairs = [InterfacePair(Dock(m, side, f), self.interface, self.magnets, 0.0, 0.0)
                      for m in range(self.n_units) for side, kind in ports.kinds[m].items()
                      if kind == "male"
                      for f in range(self.n_units)
                      if f != m and ports.kinds[f].get(Dock(m, side, f).female_side) == "female"]
        for pair in self.pairs:
            self._set_reduced(pair)
        self.commands = np.zeros((self.n_units, 4))
        self._changed: set[int] = set(range(self.n_units))  # units whose commands changed
        self.events: list[dict[str, object]] = []

    # -- bodies --------------------------------------------------------------------------------

    def prepare(self, steps: Sequence[Step]) -> int:
        """Build, before the flight, every body a mission's docks and separations will make
        (``steps``: a `DockingMission`'s): a body's physics is a CasADi build and a compiled
        library's load, a few hundred milliseconds, which in real time at the moment of a dock
        would leave the simulated world that far behind; and the MuJoCo world of each set of
        bodies. Returns the bodies built."""
        topo, built = self.topology, 0
        self._shared(self.bodies)
        for step in steps:
            if isinstance(step, DockStep) and step.dock not in topo.docks:
                topo = topo.with_dock(step.dock, self.ports, self.unit.size_m)
            elif isinstance(step, SeparateStep):
                topo = topo.without_dock(step.male, step.female)
            else:
                continue
            bodies = []
            for units in topo.bodies():
                before = len(self._cache)
                bodies.append(self._body(units, topo))
                built += len(self._cache) - before
            if len(bodies) > 1:
                self._shared(sorted(bodies, key=lambda b: b.units[0]))
        return built

    def _body(self, units: tuple[int, ...], topology: Topology | None = None) -> Body:
        """The physics of a body (built once per set of units; CasADi builds take a while), in
        ``topology`` (default: the fleet's now)."""
        topo = (topology or self.topology) if len(units) > 1 else Topology(self.n_units)
        key = (units, tuple(d for d in topo.docks if d.male in units))
        if key not in self._cache:
            cfg = body_config(self.unit, topo, units)
            truth = draw_plant(cfg, draws=self.draws.select(units))
            ph = AssemblyPhysics(cfg, self.params, self.wind, (), self.plant, truth=truth)
            offsets = {u: np.array([*pl.position_m, 0.0]) for u, pl in zip(units, cfg.units,
                                                                             strict=True)}
            body = Body(units, cfg, ph, offsets)
            own = ph.rigid_bodies("b" + "-".join(map(str, units)))[0]
            shapes = own.shapes + self._port_shapes(body)
            body.shape = RigidBody(own.name, own.mass_kg, own.inertia_kgm2, shapes)
            body.reach_m = max(float(np.linalg.norm(sh.to_m if sh.to_m is not None
                                                    else sh.position_m))
                               + float(np.linalg.norm(sh.size_m)) for sh in shapes)
            self._cache[key] = body
        return self._cache[key]

    def _port_shapes(self, body: Body) -> tuple[Shape, ...]:
        """Every interface of the body's units as shapes (from its centre of mass): a male's
        cone and face, a female's face around the funnel's mouth (four plates)."""
        m, com = self.interface, body.physics.truth.centroid_m
        half, th = 0.5 * self.unit.size_m, m.face_thickness_m
        out = []
        for u in body.units:
            centre = body.offsets_m[u] - com
            for side, kind in self.ports.kinds[u].items():
                n = side_normal(side)
                t = np.array([-n[1], n[0], 0.0])  # across the face, horizontal
                z = np.array([0.0, 0.0, 1.0])
                face = centre + (half - th) * n  # plates' centres: their outer side at the face

                def plate(at: np.ndarray, across_m: float, up_m: float, name: str,
                          n: np.ndarray = n, t: np.ndarray = t, z: np.ndarray = z) -> Shape:
                    size = np.abs(n) * th + np.abs(t) * across_m + z * up_m
                    return Shape("box", tuple(float(v) for v in size),
                                 tuple(float(v) for v in at), self.params.frame_friction,
                                 group=PORT, name=name)

                tag = f"u{u}-{side}"
                if kind == "male":
                    r = m.cone_radius_m
                    out.append(Shape("capsule", (r,), tuple(float(v) for v in centre + half * n),
                                     self.params.frame_friction,
                                     to_m=tuple(float(v) for v in
                                                centre + (half + m.cone_length_m - r) * n),
                                     group=PORT, name=f"{tag}-cone"))
                    out.append(plate(face, m.face_radius_m, m.face_radius_m, f"{tag}-face"))
                else:  # the face with a square hole of half side mouth_half_m
                    f, h = m.face_radius_m, m.mouth_half_m
                    mid = 0.5 * (f + h)
                    out += [plate(face + z * mid, f, 0.5 * (f - h), f"{tag}-rim0"),
                            plate(face - z * mid, f, 0.5 * (f - h), f"{tag}-rim1"),
                            plate(face + t * mid, 0.5 * (f - h), h, f"{tag}-rim2"),
                            plate(face - t * mid, 0.5 * (f - h), h, f"{tag}-rim3")]
        return tuple(out)

    def _shared(self, bodies: list[Body]) -> SharedWorld:
        """The MuJoCo world of ``bodies`` (in the fleet's order; built once per set)."""
        key = tuple(b.units for b in bodies)
        got = self._worlds.get(key)
        if got is None:
            shapes = [b.shape for b in bodies]
            assert all(s is not None for s in shapes) and not any(b.physics.cable
                                                                 for b in bodies)
            world = RigidWorld(shapes, self.params.contact, self.params.dt_s,
                               self.params.gravity_mps2, between_bodies=True)
            n = len(bodies)
            ports = {(u, side): [world.geom(f"u{u}-{side}-cone"), world.geom(f"u{u}-{side}-face")]
                     for b in bodies for u in b.units
                     for side, kind in self.ports.kinds[u].items() if kind == "male"}
            got = self._worlds[key] = SharedWorld(world, np.zeros((n, 13)), np.zeros((n, 6)),
                                                  [False] * n, ports, dict.fromkeys(ports, True))
        return got

    def _near_each_other(self) -> bool:
        """Two bodies within reach of each other's shapes (with a margin): contact possible."""
        bodies, margin = self.bodies, self.params.contact.clearance_m
        for i, a in enumerate(bodies):
            pa = a.physics.state[P]
            for b in bodies[i + 1:]:
                d = pa - b.physics.state[P]
                reach = a.reach_m + b.reach_m + margin
                if d[0] * d[0] + d[1] * d[1] + d[2] * d[2] < reach * reach:
                    return True
        return False

    def body_of(self, unit: int) -> Body:
        if not self._body_of:  # emptied whenever the bodies change
            self._body_of = {u: b for b in self.bodies for u in b.units}
        return self._body_of[unit]

    def _set_reduced(self, pair: InterfacePair) -> None:
        a, b = self.body_of(pair.dock.male), self.body_of(pair.dock.female)
        ma, mb = a.physics.truth.mass_kg, b.physics.truth.mass_kg
        ia = float(np.min(np.diag(a.physics.truth.inertia_kgm2)))
        ib = float(np.min(np.diag(b.physics.truth.inertia_kgm2)))
        pair.set_reduced(ma * mb / (ma + mb), ia * ib / (ia + ib))

    # -- what motion capture and the ESCs see -----------------------------------------------------

    def unit_state(self, unit: int) -> np.ndarray:
        """``[p, q, v, w]`` of a unit's centre (world NED; body rates): one rigid body per unit."""
        body = self.body_of(unit)
        return body.physics.unit_states[body.units.index(unit)].copy()

    def unit_pose(self, unit: int) -> tuple[np.ndarray, np.ndarray]:
        x = self.unit_state(unit)
        return x[0:3], x[3:7]

    def rotor_speeds_rps(self, unit: int) -> np.ndarray | None:
        body = self.body_of(unit)
        speeds = body.physics.rotor_speeds_rps
        if speeds is None:
            return None
        k = body.units.index(unit)
        return speeds[4 * k:4 * k + 4]

    def momentum(self) -> tuple[np.ndarray, np.ndarray]:
        """Total linear and angular momentum (about the world origin) of the fleet."""
        lin, ang = np.zeros(3), np.zeros(3)
        for b in self.bodies:
            a, c = b.physics.momentum()
            lin += a
            ang += c
        return lin, ang

    # -- commands ----------------------------------------------------------------------------------

    def set_unit_commands(self, unit: int, u: np.ndarray) -> None:
        """Normalised commands of one unit's motors 1..4 (held until changed)."""
        u = np.asarray(u, dtype=float)
        if u.shape != (4,) or not np.all(np.isfinite(u)):
            raise ValueError(f"unit {unit}: four finite motor commands expected, got {u}")
        u = u.clip(0.0, 1.0)
        if not np.array_equal(u, self.commands[unit]):
            self.commands[unit] = u
            self._changed.add(unit)

    def set_servo(self, unit: int, servo: int, pwm_us: float) -> None:
        """Servo output ``servo`` of unit ``unit`` (``MAV_CMD_DO_SET_SERVO``: instance, PWM): the
        ring of one male interface (`Ports.servo_of`); 1500 us or more turns it to separation,
        less back to locking."""
        if not np.isfinite(pwm_us) or not 800 <= pwm_us <= 2200:
            raise ValueError(f"servo PWM {pwm_us} us outside 800..2200")
        side = self.ports.side_of_servo(unit, servo)
        for p in self.pairs:
            if p.dock.male == unit and p.dock.side == side:
                p.command_servo(self.t_s, pwm_us >= 1500)

    # -- stepping ----------------------------------------------------------------------------------

    def _kinematics(self, pair: InterfacePair) -> tuple[PortKinematics, PortKinematics]:
        """Both ports' kinematics now (computed once per state of the fleet)."""
        if self._cached_at != self._version:
            self._ports.clear()
            self._cached_at = self._version
        got = self._ports.get(id(pair))
        if got is None:
            got = self._ports[id(pair)] = self._port_kinematics(pair)
        return got

    def _port_kinematics(self, pair: InterfacePair) -> tuple[PortKinematics, PortKinematics]:
        d = pair.dock
        half = 0.5 * self.unit.size_m * side_normal(d.side)
        out = []
        for unit, offset in ((d.male, half), (d.female, -half)):
            body = self.body_of(unit)
            ph = body.physics
            rot = ph.rotation
            pos, vel = ph.body_point_world(body.offsets_m[unit] + offset)
            out.append(PortKinematics(pos, vel, ph.state[Q].copy(), rot @ ph.state[W],
                                      rot @ side_normal(d.side)))
        return out[0], out[1]

    def _far_apart(self, pair: InterfacePair) -> bool:
        """The pair's units too far apart for their interface to act (no magnet, funnel or
        rim within reach) and the interface at rest: nothing to compute for it this step."""
        if pair.state != "apart":
            return False
        a, b = self.body_of(pair.dock.male), self.body_of(pair.dock.female)
        pa = a.physics.unit_states[a.units.index(pair.dock.male)]
        pb = b.physics.unit_states[b.units.index(pair.dock.female)]
        dx, dy, dz = pa[0] - pb[0], pa[1] - pb[1], pa[2] - pb[2]
        return dx * dx + dy * dy + dz * dz > self._reach_m ** 2

    def misalignment(self, pair: InterfacePair):
        d = pair.dock
        male, female = self._kinematics(pair)
        xm, xf = self.unit_state(d.male), self.unit_state(d.female)
        return misalignment(d, self.unit.size_m, xm[0:3], xm[3:7], xf[0:3], xf[3:7],
                            male.velocity, female.velocity)

    def step(self) -> None:
        """One fixed step: interface wrenches, every body's step (together in MuJoCo's world when
        two are near each other), latches."""
        dt = self.params.dt_s
        ext = {id(b): [np.zeros(3), np.zeros(3)] for b in self.bodies}
        for pair in self.pairs:
            pair.advance_servo(dt)
            a, b = self.body_of(pair.dock.male), self.body_of(pair.dock.female)
            if a is b or self._far_apart(pair):
                continue
            male, female = self._kinematics(pair)
            force, couple, mid = pair.wrench_on_female(male, female)
            for body, sign in ((b, 1.0), (a, -1.0)):
                c = body.physics.state[P]
                ext[id(body)][0] += sign * force
                ext[id(body)][1] += sign * (cross3(mid - c, force) + couple)
        for body in self.bodies:
            ph = body.physics
            ph.set_external_wrench(*ext[id(body)])
            if self._changed.intersection(body.units):
                ph.set_commands(self.commands[list(body.units)].ravel())
        if len(self.bodies) > 1 and self._near_each_other():
            self._step_together(dt)
        else:
            for body in self.bodies:
                body.physics.step()
        self._changed.clear()
        self.t_s += dt
        self._version += 1
        for pair in self.pairs:
            a, b = self.body_of(pair.dock.male), self.body_of(pair.dock.female)
            joined = a is b
            if joined and pair.state != "locked":
                continue  # docked through other interfaces: this one is inside one body
            if not joined and self._far_apart(pair):
                continue
            change = pair.update(self.t_s, self.misalignment(pair))
            if change == "lock":
                self._merge(pair.dock)
            elif change == "release":
                self._split(pair.dock)
        for pair in self.pairs:
            if pair.events:
                for e in pair.events:
                    self.events.append({"t_s": e.t_s, "kind": e.kind,
                                        "units": list(pair.dock.units), **e.detail})
                pair.events.clear()

    def _step_together(self, dt_s: float) -> None:
        """Every body one step in the fleet's MuJoCo world: its interfaces' shapes switched off
        where a funnel holds them, each collision's contact impulse counted."""
        shared = self._shared(self.bodies)
        world = shared.world
        for port, geoms in shared.ports.items():
            on = not any(p.holds for p in self.pairs if (p.dock.male, p.dock.side) == port)
            if shared.touching[port] != on:
                world.switch(geoms, on)
                shared.touching[port] = on
        for row, body in enumerate(self.bodies):
            body.physics.forces()
            body.physics.put(shared.states, shared.loads, shared.held, row, False)
        world.step(shared.states, shared.loads, shared.held)
        for row, body in enumerate(self.bodies):
            body.physics.take(world, shared.states, row)
        for pair in self.pairs:
            if pair.state == "collided" and world.touching:
                port = shared.ports.get((pair.dock.male, pair.dock.side))
                if port is not None:
                    pair.contact_impulse_ns += world.normal_force_n(port) * dt_s

    def advance(self, duration_s: float) -> None:
        for _ in range(round(duration_s / self.params.dt_s)):
            self.step()

    # -- topology changes ------------------------------------------------------------------------

    def _merge(self, dock: Dock) -> None:
        a, b = self.body_of(dock.male), self.body_of(dock.female)
        self.topology = self.topology.with_dock(dock, self.ports, self.unit.size_m)
        units = tuple(sorted(a.units + b.units))
        merged = self._body(units)
        anchor = a if units[0] in a.units else b
        mass = a.physics.truth.mass_kg + b.physics.truth.mass_kg
        lin_a, ang_a = a.physics.momentum()
        lin_b, ang_b = b.physics.momentum()
        com = (a.physics.truth.mass_kg * a.physics.state[P]
               + b.physics.truth.mass_kg * b.physics.state[P]) / mass
        v = (lin_a + lin_b) / mass
        q = anchor.physics.state[Q].copy()
        rot = rotation_matrix(q)
        tp = merged.physics.truth
        angular_about_com = ang_a + ang_b - cross3(com, mass * v)
        w_body = np.linalg.solve(tp.inertia_kgm2, rot.T @ angular_about_com)
        self._place(merged, com, q, v, w_body, [a, b])
        self.bodies = [x for x in self.bodies if x is not a and x is not b] + [merged]
        self.bodies.sort(key=lambda x: x.units[0])
        self._body_of = {}
        self._version += 1
        for pair in self.pairs:
            self._set_reduced(pair)
        self.events.append({"t_s": self.t_s, "kind": "merged", "units": list(units),
                            "topology": self.topology.describe()})

    def _split(self, dock: Dock) -> None:
        whole = self.body_of(dock.male)
        self.topology = self.topology.without_dock(dock.male, dock.female)
        ph = whole.physics
        parts = []
        for units in self.topology.bodies():
            if set(units) <= set(whole.units):
                part = self._body(units)
                # the part's centre of mass in the whole's assembly frame
                anchor_offset = whole.offsets_m[units[0]]
                com_in_whole = anchor_offset + part.physics.truth.centroid_m
                pos, vel = ph.body_point_world(com_in_whole)
                self._place(part, pos, ph.state[Q].copy(), vel, ph.state[W].copy(), [whole])
                parts.append(part)
        self.bodies = [x for x in self.bodies if x is not whole] + parts
        self.bodies.sort(key=lambda x: x.units[0])
        self._body_of = {}
        self._version += 1
        for pair in self.pairs:
            self._set_reduced(pair)
        self.events.append({"t_s": self.t_s, "kind": "split",
                            "bodies": [list(p.units) for p in parts],
                            "topology": self.topology.describe()})

    def _place(self, body: Body, com: np.ndarray, q: np.ndarray, v: np.ndarray, w_body: np.ndarray,
               sources: list[Body]) -> None:
        """Set a body's rigid state and take each unit's rotor states from the bodies it was."""
        ph = body.physics
        s = np.zeros(ph.nx)
        s[P], s[Q], s[V], s[W] = com, q / np.linalg.norm(q), v, w_body
        for k, u in enumerate(body.units):
            src = next(x for x in sources if u in x.units)
            j = src.units.index(u)
            s[13 + 4 * k:17 + 4 * k] = src.physics.state[13 + 4 * j:17 + 4 * j]
        ph.state = s
        ph.t_s = self.t_s
        ph.specific_force_body = sources[0].physics.specific_force_body.copy()
        ph.rotor_thrusts_n = ph.rotor_forces
        self._changed.update(body.units)  # a new body: its commands set at the next step
