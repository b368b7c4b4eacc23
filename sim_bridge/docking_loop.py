"""In-process docking flights: a fleet of free and docked bodies (`sim_bridge.fleet`), one
controller per body (`flightstack.reconfiguration`), a docking mission's steps
(`flightstack.docking_mission`), measured on the simulator's truth.

The loop is the leader's: motion capture of every unit (one rigid body each) feeds the estimator
of the body the leader believes the unit belongs to; every body's controller runs each period
and its rotor commands cross the link model to the units. The leader learns of a dock from its
own detector (the docked pose held for 0.2 s in motion capture) or from the simulator's locked
flag, whichever comes first (both logged), and of a separation from the latch's release flag or
the units' poses parting. The next topology's controllers are built in a worker thread when a
step starts (the leader knows what it commanded) and switched in at the detection.

Measured per dock: the largest height deviation of the docking units from their references and
the peak horizontal acceleration (each unit's centre, 20 ms moving average of the truth) from
the final approach to the end of the hold, and the time from capture to lock. Per separation:
the largest tilt of the parting units and the time from the servo command until every one of
them stays level (tilt below `STABLE_TILT_DEG`) to the end of the step (at least
`STABLE_HOLD_S`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Generator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace

import numpy as np

from flightstack.config import UnitSpec, load_config
from flightstack.control import ControlSpec, tilt_deg
from flightstack.docking import DockDetector, Misalignment, misalignment
from flightstack.docking_mission import DockingMission, DockStep, FlyStep, SeparateStep
from flightstack.estimation import EstimatorSettings
from flightstack.link import InMemoryLink, LinkModel
from flightstack.presets import PRESETS
from flightstack.reconfiguration import BodyFlight, Reconfigurator
from flightstack.rotations import quat_from_yaw, rotation_matrix
from flightstack.thrust_curve import force_to_command
from flightstack.topology import Dock, Topology, side_normal
from flightstack.trajectory import Braking, Circle, Hover, Line, MinimumSnap, Trajectory
from sim_bridge.fleet import FleetPhysics, FleetStart
from sim_bridge.interface import InterfaceModel
from sim_bridge.physics import PhysicsParams, Wind
from sim_bridge.plant import Gyros, MotionCapture, PlantProfile, profile

STABLE_TILT_DEG = 3.0
STABLE_HOLD_S = 0.5
ACCEL_WINDOW_S = 0.02


@dataclass(frozen=True)
class DockingRunSpec:
    """Everything one docking flight depends on."""

    mission: DockingMission
    plant: PlantProfile = field(default_factory=lambda: profile("realistic"))
    interface: InterfaceModel = field(default_factory=InterfaceModel)
    physics: PhysicsParams = field(default_factory=PhysicsParams)
    wind: Wind = field(default_factory=Wind)
    link: LinkModel = field(default_factory=LinkModel)
    rate_hz: float = 500.0
    model: str = "equal"
    approach_lateral_m: float = 0.0  # an error put into every final approach (experiments)
    approach_yaw_deg: float = 0.0
    crash_position_error_m: float = 2.0
    max_duration_s: float = 300.0

    @property
    def unit(self) -> UnitSpec:
        base = load_config("1")
        return base.with_preset(self.mission.unit_preset).unit \
            if self.mission.unit_preset in PRESETS else base.unit

    @property
    def control(self) -> ControlSpec:
        m = self.plant.mocap
        if m is None:
            return ControlSpec("apc", "balanced", self.model, self.rate_hz, self.link.delay_s,
                               state="truth")
        est = EstimatorSettings(latency_s=m.latency_s, position_noise_m=m.position_noise_m,
                                attitude_noise_rad=m.attitude_noise_rad)
        return ControlSpec("apc", "balanced", self.model, self.rate_hz, self.link.delay_s,
                           state="estimate", estimator=est)


class MissionFailed(RuntimeError):
    """A step could not be completed (the fleet lands where it is)."""


@dataclass
class Switch:
    t_s: float
    bodies: list[tuple[int, ...]]
    cause: str
    build_ms: float
    waited_ms: float  # how long the loop waited for the worker at the switch (0: ready)


class DockingFlight:
    """One docking mission flown in process; `run` returns the summary."""

    def __init__(self, spec: DockingRunSpec) -> None:
        spec.mission.check()
        self.spec = spec
        mission = spec.mission
        self.unit = spec.unit
        self.n = mission.n_units
        self._f_min4 = np.full(4, self.unit.f_min_n)  # one unit's command curve bounds
        self._f_max4 = np.full(4, self.unit.f_max_n)
        self.fleet = FleetPhysics(self.unit, mission.ports,
                                  FleetStart(tuple((x, y) for x, y in mission.positions_m)),
                                  spec.physics, spec.plant, spec.wind, spec.interface)
        self.substeps = max(1, round(1.0 / (spec.rate_hz * spec.physics.dt_s)))
        self.period_s = self.substeps * spec.physics.dt_s
        self.topology = Topology(self.n)
        self.reconf = Reconfigurator(self.unit, spec.control, pool_size=self.n + 1)
        self.worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="reconfigure")
        self.bodies: list[BodyFlight] = []
        for u in range(self.n):
            body = self.reconf.build(self.topology, (u,))
            x = self.fleet.unit_state(u)
            body.fc.reset(np.zeros(4))  # standing on the ground, rotors stopped
            if body.fc.estimator is not None:
                body.fc.estimator.initialise(0.0, body.unit_to_reference(u, x[0:3], x[3:7]),
                                             x[3:7])
            body.plan(Hover(body.unit_to_reference(u, x[0:3], x[3:7]), 0.0), 0.0)
            self.bodies.append(body)
        self.ground_z = {u: float(self.fleet.unit_state(u)[2]) for u in range(self.n)}
        self.mocap = [MotionCapture(spec.plant.mocap, spec.plant.seed + 31 * u)
                      if spec.plant.mocap is not None else None for u in range(self.n)]
        imu = spec.plant.imu if spec.plant.mocap is not None else None
        self.gyros = Gyros(imu, self.n, spec.plant.seed) if imu is not None else None
        self.last_pose: dict[int, tuple[float, np.ndarray, np.ndarray]] = {}
        self.links = [InMemoryLink[np.ndarray](replace(spec.link, seed=spec.link.seed + u))
                      for u in range(self.n)]
        self.applied = np.zeros((self.n, 4))
        self.sim_events_seen = 0
        self.locked_flags: set[tuple[int, int]] = set()
        self.released_flags: set[tuple[int, int]] = set()
        self.switches: list[Switch] = []
        self.docks: list[dict[str, object]] = []
        self.separations: list[dict[str, object]] = []
        self.log_events: list[dict[str, object]] = []
        self.motors_off = False
        self.t_s = 0.0
        # per period: truth per unit, reference per unit, compute time of the loop
        self.rows_t: list[float] = []
        self.rows_x: list[np.ndarray] = []
        self.rows_ref: list[np.ndarray] = []
        self.rows_loop_ms: list[float] = []
        self.rows_bodies: list[tuple[int, ...]] = []  # each unit's body (index) per period

    # -- helpers ---------------------------------------------------------------------------------

    def body_of(self, unit: int) -> BodyFlight:
        return next(b for b in self.bodies if unit in b.units)

    def reference_now(self, body: BodyFlight) -> np.ndarray:
        return body.traj.flat(self.t_s - body.t0_s).p

    def hold_here(self, body: BodyFlight) -> None:
        body.plan(Hover(self.reference_now(body), 0.0), self.t_s)

    def event(self, kind: str, **detail: object) -> None:
        self.log_events.append({"t_s": round(self.t_s, 4), "kind": kind, **detail})

    def mocap_misalignment(self, dock_step: DockStep | SeparateStep, side: str
                           ) -> Misalignment | None:
        """The dock's misalignment from the latest motion-capture poses of the two units."""
        m, f = dock_step.male, dock_step.female
        if m not in self.last_pose or f not in self.last_pose:
            return None
        _, pm, qm = self.last_pose[m]
        _, pf, qf = self.last_pose[f]
        return misalignment(Dock(m, side, f), self.unit.size_m, pm, qm, pf, qf)

    # -- the loop --------------------------------------------------------------------------------

    def run(self) -> dict[str, object]:
        wall0 = time.perf_counter()
        crashed, reason, completed = False, "", False
        mission = self._mission()
        steps = round(self.spec.max_duration_s / self.period_s)
        try:
            for _ in range(steps):
                t0 = time.perf_counter()
                self._sense()
                try:
                    next(mission)
                except StopIteration:
                    completed = True
                    break
                except MissionFailed as e:
                    self.event("mission failed", why=str(e))
                    mission = self._land_all(failed=True)
                    next(mission)
                self._control()
                self.rows_loop_ms.append((time.perf_counter() - t0) * 1e3)
                crash = self._judge()
                if crash:
                    crashed, reason = True, crash
                    break
                for _ in range(self.substeps):
                    self.fleet.step()
                    if self.spec.plant.mocap is not None:
                        for u in range(self.n):
                            mc = self.mocap[u]
                            assert mc is not None
                            p, q = self.fleet.unit_pose(u)
                            mc.observe(self.fleet.t_s, p, q)
                self.t_s += self.period_s
                self._sim_flags()
            else:
                reason = f"mission did not end within {self.spec.max_duration_s} s"
        finally:
            self.worker.shutdown(wait=True)
        failed = any(e["kind"] == "mission failed" for e in self.log_events)
        return self._summary(completed and not crashed and not failed, crashed, reason,
                             time.perf_counter() - wall0)

    def _sense(self) -> None:
        """Motion capture of each unit, and its gyros, into the estimator of the body it
        belongs to (a body's gyros averaged)."""
        t = self.t_s
        if self.gyros is not None:
            rates = np.array([self.fleet.unit_state(u)[10:13] for u in range(self.n)])
            got = self.gyros.sample_units(t, rates, np.zeros((self.n, 3)))
            if got is not None:
                for body in self.bodies:
                    if body.fc.estimator is not None:
                        k = len(body.units)
                        body.fc.estimator.correct_gyro(got[0][list(body.units)].mean(axis=0),
                                                       self.gyros.noise_rps / math.sqrt(k))
        for u in range(self.n):
            body = self.body_of(u)
            est = body.fc.estimator
            mc = self.mocap[u]
            if mc is None:
                x = self.fleet.unit_state(u)
                self.last_pose[u] = (t, x[0:3], x[3:7])
                continue
            for s in mc.deliver(t):
                self.last_pose[u] = (s.t_s, s.position_m, s.quaternion)
                if est is not None:
                    est.correct_pose(s.t_s, body.unit_to_reference(u, s.position_m, s.quaternion),
                                     s.quaternion)

    def state_of(self, body: BodyFlight) -> np.ndarray:
        """What the body's controller acts on: its estimate, or the truth without one."""
        return body.estimate() if body.fc.estimator is not None else self._truth_of(body)

    def _truth_of(self, body: BodyFlight) -> np.ndarray:
        """The body's reference point from the simulator (perfect-state path)."""
        u = body.units[0]
        x = self.fleet.unit_state(u)
        out = x.copy()
        out[0:3] = body.unit_to_reference(u, x[0:3], x[3:7])
        rot = rotation_matrix(x[3:7])
        out[7:10] = x[7:10] + rot @ np.cross(x[10:13], body.reference_m - body.offsets_m[u])
        return out

    def _control(self) -> None:
        t = self.t_s
        for body in self.bodies:
            x = None if body.fc.estimator is not None else self._truth_of(body)
            step = body.fc.step(t - body.t0_s, body.traj, x)
            f = step.allocation.f
            for k, u in enumerate(body.units):
                cmd = force_to_command(f[4 * k:4 * k + 4], self._f_min4, self._f_max4,
                                       self.unit.thr_mdl_fac)
                if self.motors_off:
                    cmd = np.zeros(4)
                self.links[u].send(t, cmd)
        for u in range(self.n):
            for cmd in self.links[u].receive(t):
                self.applied[u] = cmd
            self.fleet.set_unit_commands(u, self.applied[u])
        x_units = np.array([self.fleet.unit_state(u) for u in range(self.n)])
        refs = np.zeros((self.n, 3))
        for body in self.bodies:
            p_ref = self.reference_now(body)
            q_ref = quat_from_yaw(body.traj.flat(t - body.t0_s).yaw)
            for u in body.units:
                refs[u] = body.reference_to_unit(u, p_ref, q_ref)
        self.rows_t.append(t)
        self.rows_x.append(x_units)
        self.rows_ref.append(refs)
        self.rows_bodies.append(tuple(next(i for i, b in enumerate(self.bodies) if u in b.units)
                                      for u in range(self.n)))

    def _judge(self) -> str:
        x, ref = self.rows_x[-1], self.rows_ref[-1]
        for u in range(self.n):
            if not np.all(np.isfinite(x[u])):
                return f"unit {u}: state not finite at t = {self.t_s:.2f} s"
            if tilt_deg(x[u, 3:7]) > 90.0:
                return f"unit {u}: flipped over at t = {self.t_s:.2f} s"
            err = float(np.linalg.norm(x[u, 0:3] - ref[u]))
            if err > self.spec.crash_position_error_m:
                return (f"unit {u}: {err:.2f} m from its reference at t = {self.t_s:.2f} s "
                        f"(limit {self.spec.crash_position_error_m} m)")
        return ""

    def _sim_flags(self) -> None:
        new = self.fleet.events[self.sim_events_seen:]
        self.sim_events_seen = len(self.fleet.events)
        for e in new:
            units = tuple(e.get("units", ()))
            if e["kind"] == "locked":
                self.locked_flags.add(units)  # type: ignore[arg-type]
            elif e["kind"] == "released":
                self.released_flags.add(units)  # type: ignore[arg-type]
            self.log_events.append({"source": "sim", **{k: v for k, v in e.items()}})

    # -- the mission -----------------------------------------------------------------------------

    def _mission(self) -> Generator[None, None, None]:
        m = self.spec.mission
        yield from self._takeoff()
        try:
            for i, step in enumerate(m.steps):
                self.event("step", index=i, step=step.kind)
                if isinstance(step, DockStep):
                    yield from self._dock(step)
                elif isinstance(step, FlyStep):
                    yield from self._fly(step)
                else:
                    yield from self._separate(step)
        except MissionFailed as e:
            self.event("mission failed", why=str(e))
        yield from self._land_all(failed=False)

    def _wait(self, duration_s: float) -> Generator[None, None, None]:
        end = self.t_s + duration_s
        while self.t_s < end - 1e-9:
            yield

    def _takeoff(self) -> Generator[None, None, None]:
        m = self.spec.mission
        for body in self.bodies:
            p0 = self.reference_now(body)
            up = np.array([p0[0], p0[1], -m.altitude_m])
            body.plan(MinimumSnap([p0, up], durations_s=[m.takeoff_s]), self.t_s)
        yield from self._wait(m.takeoff_s + m.settle_s)

    def _land_all(self, failed: bool) -> Generator[None, None, None]:
        m = self.spec.mission
        for body in self.bodies:
            p0 = self.reference_now(body)
            u = body.units[0]
            q = quat_from_yaw(0.0)
            ground = body.unit_to_reference(u, np.array([0.0, 0.0, self.ground_z[u]]), q)
            down = np.array([p0[0], p0[1], ground[2]])
            body.plan(MinimumSnap([p0, down], durations_s=[m.land_s]), self.t_s)
        self.event("land", failed=failed)
        yield from self._wait(m.land_s + 0.5)
        self.motors_off = True
        yield from self._wait(0.5)

    def _fly(self, step: FlyStep) -> Generator[None, None, None]:
        body = self.body_of(step.unit)
        p0 = self.reference_now(body)
        if step.trajectory != "circle":
            raise MissionFailed(f"fly step: trajectory {step.trajectory!r} (circle only)")
        traj: Trajectory = Circle(p0, step.radius_m, step.speed_mps, step.laps)
        body.plan(traj, self.t_s)
        yield from self._wait(traj.duration_s + step.hold_s)

    def _switch(self, future: Future[list[BodyFlight]], parts: list[BodyFlight], cause: str,
                t_detect: float) -> None:
        t0 = time.perf_counter()
        new = future.result()
        waited = (time.perf_counter() - t0) * 1e3
        states = [self.state_of(p) for p in parts]
        for b in new:
            Reconfigurator.activate(b, parts, states, self.t_s)
            b.plan(Hover(self.state_of(b)[0:3], 0.0), self.t_s)
        for p in parts:
            self.bodies.remove(p)
            self.reconf.release(p)
        self.bodies.extend(new)
        self.bodies.sort(key=lambda b: b.units[0])
        self.switches.append(Switch(self.t_s, [b.units for b in new], cause,
                                    max(b.build_ms for b in new), waited))
        self.event("switch", bodies=[list(b.units) for b in new], cause=cause,
                   detected_s=round(t_detect, 4), build_ms=round(max(b.build_ms for b in new), 3),
                   waited_ms=round(waited, 3), topology=self.topology.describe())

    def _dock(self, step: DockStep) -> Generator[None, None, None]:
        spec = self.spec
        male, female = self.body_of(step.male), self.body_of(step.female)
        if male is female:
            raise MissionFailed(f"dock {step.dock}: the units are already one body")
        try:
            new_topology = self.topology.with_dock(step.dock, spec.mission.ports,
                                                   self.unit.size_m)
        except ValueError as e:
            raise MissionFailed(str(e)) from None
        merged_units = new_topology.body_of(step.male)
        future = self.worker.submit(self.reconf.build_all, new_topology, [merged_units])
        self.hold_here(male)
        n = side_normal(step.dock.side)
        size = self.unit.size_m
        record: dict[str, object] = {"units": [step.male, step.female], "success": False,
                                     "attempts": 0}
        detector = DockDetector()
        q_level = quat_from_yaw(0.0)
        window_start = None
        for attempt in range(1, step.attempts + 1):
            record["attempts"] = attempt
            p_male_unit = male.reference_to_unit(step.male, self.reference_now(male), q_level)
            axis = rotation_matrix(q_level) @ n
            male_port = p_male_unit + 0.5 * size * axis
            # the injected errors are the female port's: offset across the axis, turned about
            # the port (the unit's centre then sits off the port by its own turned half size)
            yaw_err = math.radians(spec.approach_yaw_deg)
            q_app = quat_from_yaw(yaw_err)
            lat = spec.approach_lateral_m * np.cross([0.0, 0.0, 1.0], axis)
            half = rotation_matrix(q_app) @ (0.5 * size * n)
            # the female body's reference point with its port at the standby point, and where
            # the final approach aims (past full insertion)
            standby_ref, end_ref = (
                female.unit_to_reference(step.female, male_port + out * axis + lat + half, q_app)
                for out in (step.standby_m, -step.push_m))
            here = self.reference_now(female)
            dist = float(np.linalg.norm(standby_ref - here))
            if dist > 1e-3:
                female.plan(MinimumSnap([here, standby_ref], durations_s=[max(2.0, dist / 0.3)],
                                        yaw=yaw_err), self.t_s)
                yield from self._wait(max(2.0, dist / 0.3) + 1.0)
            approach = Line(standby_ref, end_ref, step.speed_mps, yaw=yaw_err)
            female.plan(approach, self.t_s)
            window_start = self.t_s if window_start is None else window_start
            self.event("final approach", units=[step.male, step.female], attempt=attempt)
            aborted = False
            deadline = self.t_s + approach.duration_s + 3.0
            at_mouth_since: float | None = None
            while self.t_s < deadline:
                mis = self.mocap_misalignment(step, step.side)
                flag = (step.male, step.female) in self.locked_flags
                seen = mis is not None and detector.update(self.t_s, mis)
                if flag or seen:
                    self.topology = new_topology
                    self._switch(future, [male, female], "locked flag" if flag else "detector",
                                 self.t_s)
                    record["success"] = True
                    record["detected_by"] = "locked flag" if flag else "detector"
                    break
                if mis is not None and mis.gap_m > spec.interface.cone_length_m:
                    xf = self.state_of(female)
                    ref = self.reference_now(female)
                    off = xf[0:3] - ref
                    off_lat = float(np.linalg.norm(off - (off @ axis) * axis))
                    if off_lat > step.abort_lateral_m:
                        aborted = True
                        self.event("approach aborted", units=[step.male, step.female],
                                   attempt=attempt, off_axis_m=round(off_lat, 4))
                        break
                # held at the funnel's mouth without going in (it bounced off the rim): back off
                # rather than push on against it
                mouth = mis is not None and \
                    0.005 < mis.gap_m <= spec.interface.cone_length_m + 0.005
                at_mouth_since = (at_mouth_since if at_mouth_since is not None else self.t_s) \
                    if mouth else None
                if at_mouth_since is not None and self.t_s - at_mouth_since > step.mouth_s:
                    aborted = True
                    self.event("approach aborted", units=[step.male, step.female],
                               attempt=attempt, why="held at the funnel's mouth",
                               gap_m=round(mis.gap_m, 4) if mis is not None else None)
                    break
                yield
            if record["success"]:
                break
            if not aborted:
                self.event("approach timed out", units=[step.male, step.female],
                           attempt=attempt)
            back = self.reference_now(female)
            dist = float(np.linalg.norm(standby_ref - back))
            if dist > 1e-3:
                female.plan(Line(back, standby_ref, 0.2), self.t_s)
            yield from self._wait(dist / 0.2 + 1.5)
        if not record["success"]:
            self.docks.append(record)
            raise MissionFailed(f"dock {step.dock} failed after {step.attempts} attempts")
        t_switch = self.t_s
        yield from self._wait(step.hold_s)
        # wait for the latch if the detector was first, so the time to lock is measured
        while (step.male, step.female) not in self.locked_flags and self.t_s < t_switch + 3.0:
            yield
        record.update(self._dock_figures(step, window_start or t_switch))
        record["switched_s"] = round(t_switch, 4)
        self.docks.append(record)

    def _dock_figures(self, step: DockStep, t_from: float) -> dict[str, object]:
        t = np.asarray(self.rows_t)
        k0 = int(np.searchsorted(t, t_from))
        units = [step.male, step.female]
        x = np.asarray(self.rows_x)[k0:, units]
        ref = np.asarray(self.rows_ref)[k0:, units]
        height = float(np.max(np.abs(x[:, :, 2] - ref[:, :, 2])))
        w = max(1, round(ACCEL_WINDOW_S / self.period_s))
        v = x[:, :, 7:9]
        acc = (v[w:] - v[:-w]) / (w * self.period_s)
        peak = float(np.max(np.linalg.norm(acc, axis=2))) if len(acc) else 0.0
        lock = next((e for e in self.fleet.events if e["kind"] == "locked"
                     and tuple(e["units"]) == (step.male, step.female)), None)
        collisions = sum(1 for e in self.fleet.events if e["kind"] == "collision"
                         and tuple(e["units"]) == (step.male, step.female))
        return {"height_error_m": height, "peak_xy_accel_mps2": peak,
                "time_to_lock_s": None if lock is None else float(lock["time_to_lock_s"]),
                "collisions": collisions}

    def _separate(self, step: SeparateStep) -> Generator[None, None, None]:
        whole = self.body_of(step.male)
        if step.female not in whole.units:
            raise MissionFailed(f"separate {step.male}/{step.female}: not one body")
        dock = next((d for d in self.topology.docks if (d.male, d.female) ==
                     (step.male, step.female)), None)
        if dock is None:
            raise MissionFailed(f"separate: no dock between male {step.male} and female "
                                f"{step.female}")
        new_topology = self.topology.without_dock(step.male, step.female)
        parts_units = [b for b in new_topology.bodies() if set(b) <= set(whole.units)]
        future = self.worker.submit(self.reconf.build_all, new_topology, parts_units)
        self.hold_here(whole)
        t_cmd = self.t_s
        servo = self.spec.mission.ports.servo_of(step.male, dock.side)
        self.fleet.set_servo(step.male, servo, 2000.0)  # MAV_CMD_DO_SET_SERVO to the male
        self.event("servo", unit=step.male, servo=servo, pwm_us=2000)
        record: dict[str, object] = {"units": [step.male, step.female], "success": False,
                                     "repulsion": self.spec.interface.repulsion}
        cause = ""
        while self.t_s < t_cmd + step.hold_s:
            flag = (step.male, step.female) in self.released_flags
            mis = self.mocap_misalignment(step, dock.side)
            apart = mis is not None and mis.gap_m > 0.005
            if flag or apart:
                cause = "released flag" if flag else "poses parted"
                break
            yield
        if not cause:
            self.separations.append({**record, "why": "the latch did not open"})
            raise MissionFailed(f"separation {step.male}/{step.female}: latch did not open")
        self.topology = new_topology
        self._switch(future, [whole], cause, self.t_s)
        parts = [self.body_of(u) for u in (step.male, step.female)]
        female = parts[1]
        axis = rotation_matrix(quat_from_yaw(0.0)) @ side_normal(dock.side)
        if self.spec.interface.repulsion:
            # let the magnets push: each part's reference starts from its own motion and comes
            # to rest smoothly; planned again once the parts are out of the magnets' reach
            self._brake(parts, step.brake_s)
            replanned = False
            while self.t_s < t_cmd + step.hold_s:
                mis = self.mocap_misalignment(step, dock.side)
                if not replanned and mis is not None and \
                        mis.gap_m > self.fleet.magnets.range_m:
                    # the push is over: what the estimators took for a steady external force
                    # was the repulsion
                    for part in parts:
                        if part.fc.estimator is not None:
                            part.fc.estimator.forget_horizontal_disturbance()
                    self._brake(parts, step.brake_s)
                    replanned = True
                yield
        else:  # nothing pushes: the female's part is flown out of the funnel
            here = self.reference_now(female)
            female.plan(MinimumSnap([here, here + step.backoff_m * axis],
                                    durations_s=[step.backoff_s]), self.t_s)
        while self.t_s < t_cmd + step.hold_s:
            yield
        record.update(self._separation_figures(step, t_cmd))
        mis = self.mocap_misalignment(step, dock.side)
        record["success"] = bool(mis is not None and mis.gap_m > self.spec.interface.cone_length_m
                                 and record["time_to_stable_s"] is not None)
        record["gap_at_end_m"] = None if mis is None else round(mis.gap_m, 4)
        record["switched_s"] = round(self.switches[-1].t_s, 4)
        self.separations.append(record)

    def _brake(self, parts: list[BodyFlight], duration_s: float) -> None:
        for part in parts:
            x = self.state_of(part)
            part.plan(Braking(x[0:3], x[7:10], duration_s), self.t_s)

    def _separation_figures(self, step: SeparateStep, t_cmd: float) -> dict[str, object]:
        t = np.asarray(self.rows_t)
        k0 = int(np.searchsorted(t, t_cmd))
        units = [step.male, step.female]
        x = np.asarray(self.rows_x)[k0:, units]
        tilts = np.array([[tilt_deg(q) for q in row] for row in x[:, :, 3:7]])
        level = np.all(tilts < STABLE_TILT_DEG, axis=1)
        # stable from the sample after the last one that was not, if that leaves at least
        # STABLE_HOLD_S of the step
        unsteady = np.nonzero(~level)[0]
        stable_at = 0 if len(unsteady) == 0 else int(unsteady[-1]) + 1
        if len(level) - stable_at < round(STABLE_HOLD_S / self.period_s):
            stable_at = None
        detach = next((e for e in self.fleet.events if e["kind"] == "detached"
                       and tuple(e["units"]) == (step.male, step.female)
                       and e["t_s"] >= t_cmd), None)
        release = next((e for e in self.fleet.events if e["kind"] == "released"
                        and tuple(e["units"]) == (step.male, step.female)
                        and e["t_s"] >= t_cmd), None)
        return {"max_tilt_deg": float(tilts.max()) if len(tilts) else 0.0,
                "time_to_stable_s": None if stable_at is None else stable_at * self.period_s,
                "release_s": None if release is None else float(release["t_s"]) - t_cmd,
                "detach_after_release_s": None if detach is None or release is None
                else float(detach["t_s"]) - float(release["t_s"])}

    # -- summary ---------------------------------------------------------------------------------

    def _summary(self, completed: bool, crashed: bool, reason: str, wall_s: float
                 ) -> dict[str, object]:
        x = np.asarray(self.rows_x)
        ref = np.asarray(self.rows_ref)
        err = np.linalg.norm(x[:, :, 0:3] - ref, axis=2) if len(x) else np.zeros((0, self.n))
        loop = np.asarray(self.rows_loop_ms)
        period_ms = self.period_s * 1e3
        return {
            "mission": self.spec.mission.name,
            "profile": self.spec.plant.name,
            "seed": self.spec.plant.seed,
            "repulsion": self.spec.interface.repulsion,
            "completed": completed,
            "crashed": crashed,
            "crash_reason": reason,
            "sim_s": round(self.t_s, 3),
            "wall_s": round(wall_s, 2),
            "docks": self.docks,
            "separations": self.separations,
            "switches": [s.__dict__ | {"bodies": [list(b) for b in s.bodies]}
                         for s in self.switches],
            "mean_position_error_m": float(err.mean()) if err.size else 0.0,
            "loop_ms_median": float(np.median(loop)) if len(loop) else 0.0,
            "loop_over_period": int((loop > period_ms).sum()),
            "topology_at_end": self.topology.describe(),
            "events": self.log_events,
        }


def fly_docking(spec: DockingRunSpec) -> dict[str, object]:
    """Fly a docking mission in process and return its summary."""
    return DockingFlight(spec).run()
