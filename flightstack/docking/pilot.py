"""The leader's side of a docking mission: one controller per body, the mission's steps, the
dock and separation detectors. Measurements in, rotor commands and servo commands out; the
plant is elsewhere (the in-process loop `sim_bridge.docking_loop`, or the simulator process
behind the followers for `leader.docking_app`), and so is the truth the flight is judged on
(`flightstack.docking.figures`).

Motion capture of every unit (one rigid body each) feeds the estimator of the body the leader
believes the unit belongs to; every body's controller runs each period. The leader learns of a
dock from its own detector (the docked pose held for 0.2 s in motion capture) or from the
simulator's locked flag when it hears one, whichever comes first (both logged), and of a
separation from the latch's release flag or the units' poses parting. The next topology's
controllers are built by the owner's worker (``submit``, a `concurrent.futures` executor's) when
a step starts (the leader knows what it commanded) and switched in at the detection: the core
has no threads of its own.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Generator
from concurrent.futures import Future
from dataclasses import dataclass, field

import numpy as np

from flightstack.control.estimation import StateEstimator
from flightstack.control.flight import ControlSpec
from flightstack.control.ground import GearWatch, GroundThrust, join_climb_s
from flightstack.control.reconfiguration import BodyFlight, Reconfigurator
from flightstack.docking.interface import CaptureTolerance, DockDetector, Misalignment, misalignment
from flightstack.docking.missions import DockingMission, DockStep, FlyStep, SeparateStep
from flightstack.mission.trajectories import Braking, Circle, Hover, Line, MinimumSnap, Trajectory
from flightstack.model.config import UnitSpec
from flightstack.model.rotations import cross3, quat_from_yaw, rotation_matrix
from flightstack.model.thrust_curve import force_to_command
from flightstack.model.topology import Dock, Topology, side_normal

SERVO_SEPARATE_PWM_US = 2000.0  # the male's ring to separation mode


@dataclass(frozen=True)
class DockingHardware:
    """What the leader knows of the docking interfaces it flies."""

    repulsion: bool = True  # separation repels (else the parts are flown out of the funnel)
    cone_length_m: float = 0.030  # the funnel: beyond this gap the ports are apart
    magnet_range_m: float = 0.030  # beyond this gap the magnets no longer push or pull
    tolerance: CaptureTolerance = field(default_factory=CaptureTolerance)  # the funnel catches


@dataclass(frozen=True)
class ApproachErrors:
    """Errors put into every final approach on purpose (experiments): the female port's."""

    lateral_m: float = 0.0
    yaw_deg: float = 0.0


class MissionFailed(RuntimeError):
    """A step could not be completed (the fleet lands where it is)."""


@dataclass
class Switch:
    t_s: float
    bodies: list[tuple[int, ...]]
    cause: str
    build_ms: float
    waited_ms: float  # how long the loop waited for the worker at the switch (0: ready)


Submit = Callable[..., Future]
ServoOut = Callable[[int, int, float], None]  # (unit, servo output, PWM us)


class DockingPilot:
    """Flies a docking mission period by period: `pose` / `full_state` / `gyro` / `sim_flag`
    in, then `step` returns every unit's four normalised motor commands."""

    def __init__(self, mission: DockingMission, unit: UnitSpec, control: ControlSpec,
                 hardware: DockingHardware, start_poses: list[tuple[np.ndarray, np.ndarray]],
                 submit: Submit, servo: ServoOut, errors: ApproachErrors | None = None,
                 t0_s: float = 0.0) -> None:
        mission.check()
        self.mission = mission
        self.unit = unit
        self.hw = hardware
        self.errors = errors or ApproachErrors()
        self.submit = submit
        self.servo_out = servo
        self.n = mission.n_units
        self._forces = np.zeros((self.n, 4))  # every unit's rotor forces this period
        self.topology = Topology(self.n)
        self.reconf = Reconfigurator(unit, control, pool_size=self.n + 1)
        self.bodies: list[BodyFlight] = []
        self.full: dict[int, np.ndarray] = {}  # the perfect-state path: each unit's state
        self.last_pose: dict[int, tuple[float, np.ndarray, np.ndarray]] = {}
        self.period_s = 1.0 / control.rate_hz
        for u, (p, q) in enumerate(start_poses):
            body = self.reconf.build(self.topology, (u,))
            body.fc.reset(np.zeros(4))  # standing on the ground, rotors stopped
            here = body.unit_to_reference(u, p, q)
            if body.fc.estimator is not None:
                body.fc.estimator.initialise(t0_s, here, q)
            body.plan(Hover(here, 0.0), t0_s)
            # on its gear until it lifts off (armed at the first period: `_takeoff`)
            body.gear = GearWatch(self._ground_thrust(body), float(here[2]), airborne=False,
                                  armed_s=t0_s)
            self.bodies.append(body)
            self.last_pose[u] = (t0_s, np.asarray(p, float), np.asarray(q, float))
        self.ground_z = {u: float(p[2]) for u, (p, _) in enumerate(start_poses)}
        self.locked_flags: set[tuple[int, int]] = set()
        self.released_flags: set[tuple[int, int]] = set()
        self.switches: list[Switch] = []
        self.docks: list[dict[str, object]] = []
        self.separations: list[dict[str, object]] = []
        self.log_events: list[dict[str, object]] = []
        self.motors_off = False
        self.done = False
        self.failed = False
        self.t_s = t0_s
        self._mission = self._run()

    # -- measurements in -------------------------------------------------------------------------

    def pose(self, unit: int, t_s: float, p: np.ndarray, q: np.ndarray) -> None:
        """A motion-capture sample of one unit, taken at ``t_s``."""
        self.last_pose[unit] = (t_s, np.asarray(p, float), np.asarray(q, float))
        body = self.body_of(unit)
        est = body.fc.estimator
        if est is not None:
            est.correct_pose(t_s, body.unit_to_reference(unit, p, q), q)

    def full_state(self, unit: int, t_s: float, x: np.ndarray) -> None:
        """One unit's exact state ``[p, q, v, w]`` (the ideal plant's perfect-state path)."""
        self.full[unit] = np.asarray(x, float)
        self.last_pose[unit] = (t_s, self.full[unit][0:3], self.full[unit][3:7])

    @property
    def forces_n(self) -> np.ndarray:
        """Every unit's four rotor forces (rows) of the last `step`, N (read, do not keep: the
        array is reused)."""
        return self._forces

    def gyro(self, rates_rps: np.ndarray, noise_rps: float) -> None:
        """Every unit's gyro sample (rows in unit order): a body's are averaged."""
        for body in self.bodies:
            if body.fc.estimator is not None:
                k = len(body.units)
                rates = rates_rps[body.units[0]] if k == 1 else \
                    rates_rps[list(body.units)].mean(axis=0)
                body.fc.estimator.correct_gyro(rates, noise_rps / math.sqrt(k))

    def sim_flag(self, kind: str, units: tuple[int, int]) -> None:
        """The simulator's latch reports (``locked`` / ``released``), when they reach us."""
        if kind == "locked":
            self.locked_flags.add(units)
        elif kind == "released":
            self.released_flags.add(units)

    # -- one period ------------------------------------------------------------------------------

    def step(self, t_s: float) -> np.ndarray:
        """The mission advanced to ``t_s`` and every unit's four motor commands (rows)."""
        self.t_s = t_s
        if not self.done:
            try:
                next(self._mission)
            except StopIteration:
                self.done = True
            except MissionFailed as e:
                self.event("mission failed", why=str(e))
                self._mission = self._land_all(failed=True)
                next(self._mission)
        self.catch_up(t_s)
        forces = self._forces
        for body in self.bodies:
            x = None if body.fc.estimator is not None else self._truth_of(body)
            gear = body.gear
            thrust = None if gear is None else gear.thrust_n(t_s)
            if body.fc.estimator is not None:
                body.fc.estimator.grounded = gear is not None and gear.grounded()
            f = (body.fc.step(t_s - body.t0_s, body.traj, x) if thrust is None else
                 body.fc.ground_step(thrust, gear.settings, x)).allocation.f
            for k, u in enumerate(body.units):
                forces[u] = f[4 * k:4 * k + 4]
        if self.motors_off:
            return np.zeros((self.n, 4))
        return force_to_command(forces, self.unit.f_min_n, self.unit.f_max_n,
                                self.unit.thr_mdl_fac)

    def abort(self, why: str, motors_off: bool = False) -> None:
        """The mission fails now: every body lands from where it is (or, ``motors_off``, still
        on the ground, stops its rotors)."""
        if self.failed or self.done:
            return
        self.event("mission failed", why=why)
        self._mission.close()
        if motors_off:
            self.motors_off = True
            self.done = True
            return
        self._mission = self._land_all(failed=True)

    def overloaded(self, why: str) -> str:
        """The leader's loop missed more than its budget (its watchdog's ``why``): the mission
        fails; a fleet still standing on its gear does not take off (every rotor stops), bodies
        in the air land from where they are. Returns the action: ``take-off refused`` or
        ``landed``."""
        standing = all(b.gear is not None and not b.gear.airborne for b in self.bodies)
        self.abort(why, motors_off=standing)
        return "take-off refused" if standing else "landed"

    def catch_up(self, t_s: float) -> None:
        """Periods gone by without a step (the simulator ran on before the first, a late tick):
        every estimator predicts on its last wrench up to ``t_s``, before
        the samples of ``t_s`` come in."""
        for body in self.bodies:
            est = body.fc.estimator
            while est is not None and est.t_s < t_s - 0.75 * self.period_s:
                est.predict(body.fc.actuators.output)

    def unit_references(self) -> np.ndarray:
        """Every unit's reference position now (rows), from its body's plan: the body's
        reference point and heading carried to the unit's centre."""
        refs = np.empty((self.n, 3))
        for body in self.bodies:
            x = body.fc.controller.reference_at(body.traj, self.t_s - body.t0_s)
            p0, p1, p2, w, qx, qy, qz = x[0:7].tolist()
            yaw = math.atan2(2.0 * (w * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
            c, s = math.cos(yaw), math.sin(yaw)
            for u in body.units:
                dx, dy, dz = body.arms_m[u]
                refs[u] = (p0 + c * dx - s * dy, p1 + s * dx + c * dy, p2 + dz)
        return refs

    def body_index(self) -> tuple[int, ...]:
        """Each unit's body (its index among the bodies) now."""
        return tuple(next(i for i, b in enumerate(self.bodies) if u in b.units)
                     for u in range(self.n))

    def close(self) -> None:
        self._mission.close()

    # -- helpers ---------------------------------------------------------------------------------

    def body_of(self, unit: int) -> BodyFlight:
        return next(b for b in self.bodies if unit in b.units)

    def reference_now(self, body: BodyFlight) -> np.ndarray:
        """The body's reference position now (from its controller's table of the plan)."""
        return body.fc.controller.reference_at(body.traj, self.t_s - body.t0_s)[0:3].copy()

    def hold_here(self, body: BodyFlight) -> None:
        body.plan(Hover(self.reference_now(body), 0.0), self.t_s)

    def event(self, kind: str, **detail: object) -> None:
        self.log_events.append({"t_s": round(self.t_s, 4), "kind": kind, **detail})
        if kind == "mission failed":
            self.failed = True

    def mocap_misalignment(self, dock_step: DockStep | SeparateStep, side: str
                           ) -> Misalignment | None:
        """The dock's misalignment from the latest motion-capture poses of the two units."""
        m, f = dock_step.male, dock_step.female
        _, pm, qm = self.last_pose[m]
        _, pf, qf = self.last_pose[f]
        return misalignment(Dock(m, side, f), self.unit.size_m, pm, qm, pf, qf)

    def state_of(self, body: BodyFlight) -> np.ndarray:
        """What the body's controller acts on: its estimate, or the exact state without one."""
        return body.estimate() if body.fc.estimator is not None else self._truth_of(body)

    def _truth_of(self, body: BodyFlight) -> np.ndarray:
        """The body's reference point from its first unit's exact state (perfect-state path)."""
        u = body.units[0]
        x = self.full[u]
        out = x.copy()
        out[0:3] = body.unit_to_reference(u, x[0:3], x[3:7])
        rot = rotation_matrix(x[3:7])
        out[7:10] = x[7:10] + rot @ cross3(x[10:13], body.reference_m - body.offsets_m[u])
        return out

    # -- the mission -----------------------------------------------------------------------------

    def _run(self) -> Generator[None, None, None]:
        yield from self._takeoff()
        try:
            for i, step in enumerate(self.mission.steps):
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

    def _ground_thrust(self, body: BodyFlight) -> GroundThrust:
        """The thrust a body flies on its gear: its rotors at their minimum, and its weight."""
        return GroundThrust.of(np.full(4 * len(body.units), self.unit.f_min_n), body.mass_kg)

    def _takeoff(self) -> Generator[None, None, None]:
        """Every unit as a flight controller takes off (`flightstack.control.ground`): armed
        now, the spool-up and the thrust ramp on its gear until it is seen to lift off, then
        its climb to the mission's altitude, joined where the climb is as fast as the unit's.
        A unit that does not lift off fails the mission with its rotors stopped."""
        m = self.mission
        climbs = {}
        for body in self.bodies:
            assert body.gear is not None
            body.gear.armed_s = self.t_s
            p0 = self.reference_now(body)
            up = np.array([p0[0], p0[1], -m.altitude_m])
            climbs[body.units] = MinimumSnap([p0, up], durations_s=[m.takeoff_s])
        standing = list(self.bodies)
        while standing:
            for body in list(standing):
                gear = body.gear
                assert gear is not None
                x = self.state_of(body)
                if gear.lifted_off(self.t_s, x):
                    climb = climbs[body.units]
                    join = join_climb_s(climb, 0.0, m.takeoff_s, -float(x[9]))
                    body.plan(climb, self.t_s - join)
                    body.fc.take_over()
                    body.gear = None
                    standing.remove(body)
                    self.event("lift-off", units=list(body.units))
                elif gear.refused(self.t_s):
                    self.abort(f"unit {body.units[0]} did not lift off at "
                               f"{gear.settings.top_ratio:.0%} of its hover thrust",
                               motors_off=True)
                    return
            yield
        yield from self._wait(m.takeoff_s + m.settle_s)

    def _land_all(self, failed: bool) -> Generator[None, None, None]:
        """Every body down to where its units stood; on each one's ground contact its thrust
        falls to idle (`GearWatch`), then the rotors stop. A body still flying once the
        landing's time and 3 s more are over is stopped anyway."""
        m = self.mission
        for body in self.bodies:
            p0 = self.reference_now(body)
            u = body.units[0]
            q = quat_from_yaw(0.0)
            ground = body.unit_to_reference(u, np.array([0.0, 0.0, self.ground_z[u]]), q)
            down = np.array([p0[0], p0[1], ground[2]])
            # (a body whose reference is on the ground already, not yet off it: held there)
            body.plan(MinimumSnap([p0, down], durations_s=[m.land_s])
                      if abs(float(p0[2]) - float(down[2])) > 1e-3 else Hover(down, m.land_s),
                      self.t_s)
            standing = body.gear is not None and not body.gear.airborne
            # flying: watched for ground contact; still standing (a take-off cut short): idle
            body.gear = GearWatch(self._ground_thrust(body), float(ground[2]),
                                  touchdown_s=self.t_s - 1e3 if standing else None)
        self.event("land", failed=failed)
        end = self.t_s + m.land_s + 3.0
        while self.t_s < end - 1e-9:
            down_all = True
            for body in self.bodies:
                gear = body.gear
                assert gear is not None  # every body was given one above
                if gear.touched_down(self.t_s, self.state_of(body)):
                    self.event("touchdown", units=list(body.units))
                down_all = down_all and gear.spooled_down(self.t_s)
            if down_all:
                break
            yield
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

    def _switch(self, future: Future[list[BodyFlight]], parts: list[BodyFlight], cause: str
                ) -> None:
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
                   detected_s=round(self.t_s, 4), build_ms=round(max(b.build_ms for b in new), 3),
                   waited_ms=round(waited, 3), topology=self.topology.describe())

    def _dock(self, step: DockStep) -> Generator[None, None, None]:
        male, female = self.body_of(step.male), self.body_of(step.female)
        if male is female:
            raise MissionFailed(f"dock {step.dock}: the units are already one body")
        try:
            new_topology = self.topology.with_dock(step.dock, self.mission.ports,
                                                   self.unit.size_m)
        except ValueError as e:
            raise MissionFailed(str(e)) from None
        merged_units = new_topology.body_of(step.male)
        future = self.submit(self.reconf.build_all, new_topology, [merged_units])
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
            yaw_err = math.radians(self.errors.yaw_deg)
            q_app = quat_from_yaw(yaw_err)
            lat = self.errors.lateral_m * np.cross([0.0, 0.0, 1.0], axis)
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
            held: list[tuple[StateEstimator, np.ndarray]] | None = None
            while self.t_s < deadline:
                mis = self.mocap_misalignment(step, step.side)
                flag = (step.male, step.female) in self.locked_flags
                seen = mis is not None and detector.update(self.t_s, mis)
                # caught by the funnel (in it, within the capture tolerances): until the switch
                # both estimators keep the horizontal force they had (what the funnel and the
                # magnets do between the two is internal to the body they are becoming, not a
                # disturbance of either); a bounce off the rim is not held
                caught = mis is not None and mis.gap_m < self.hw.cone_length_m and \
                    self.hw.tolerance.admits(mis)
                if caught and held is None:
                    held = [(b.fc.estimator, b.fc.estimator.horizontal_disturbance_mps2)
                            for b in (male, female) if b.fc.estimator is not None]
                elif not caught:
                    held = None
                for est, accel in held or ():
                    est.hold_horizontal_disturbance(accel)
                if flag or seen:
                    self.topology = new_topology
                    self._switch(future, [male, female], "locked flag" if flag else "detector")
                    record["success"] = True
                    record["detected_by"] = "locked flag" if flag else "detector"
                    break
                if mis is not None and mis.gap_m > self.hw.cone_length_m:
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
                mouth = mis is not None and 0.005 < mis.gap_m <= self.hw.cone_length_m + 0.005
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
        record["window_from_s"] = round(window_start if window_start is not None else self.t_s,
                                        4)
        if not record["success"]:
            record["window_to_s"] = round(self.t_s, 4)
            self.docks.append(record)
            raise MissionFailed(f"dock {step.dock} failed after {step.attempts} attempts")
        t_switch = self.t_s
        yield from self._wait(step.hold_s)
        # wait for the latch if the detector was first, so the time to lock is measured
        while (step.male, step.female) not in self.locked_flags and \
                self.t_s < t_switch + 3.0:
            yield
        record["switched_s"] = round(t_switch, 4)
        record["window_to_s"] = round(self.t_s, 4)
        self.docks.append(record)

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
        future = self.submit(self.reconf.build_all, new_topology, parts_units)
        self.hold_here(whole)
        t_cmd = self.t_s
        servo = self.mission.ports.servo_of(step.male, dock.side)
        self.servo_out(step.male, servo, SERVO_SEPARATE_PWM_US)  # MAV_CMD_DO_SET_SERVO
        self.event("servo", unit=step.male, servo=servo, pwm_us=SERVO_SEPARATE_PWM_US)
        record: dict[str, object] = {"units": [step.male, step.female], "success": False,
                                     "repulsion": self.hw.repulsion,
                                     "commanded_s": round(t_cmd, 4)}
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
            self.separations.append({**record, "why": "the latch did not open",
                                     "window_to_s": round(self.t_s, 4)})
            raise MissionFailed(f"separation {step.male}/{step.female}: latch did not open")
        self.topology = new_topology
        self._switch(future, [whole], cause)
        parts = [self.body_of(u) for u in (step.male, step.female)]
        female = parts[1]
        axis = rotation_matrix(quat_from_yaw(0.0)) @ side_normal(dock.side)
        if self.hw.repulsion:
            # let the magnets push: each part's reference starts from its own motion and comes
            # to rest smoothly, planned again once the parts are out of the magnets' reach; while
            # they push, the parts' estimators keep the horizontal force they had (the push is
            # short and known: flown as the motion it gives, not learned as a steady force)
            self._brake(parts, step.brake_s)
            held = [(p.fc.estimator, p.fc.estimator.horizontal_disturbance_mps2)
                    for p in parts if p.fc.estimator is not None]
            pushing = True
            while self.t_s < t_cmd + step.hold_s:
                mis = self.mocap_misalignment(step, dock.side)
                if pushing:
                    for est, accel in held:
                        est.hold_horizontal_disturbance(accel)
                    if mis is not None and mis.gap_m > self.hw.magnet_range_m:
                        self._brake(parts, step.brake_s)
                        pushing = False
                yield
        else:  # nothing pushes: the female's part is flown out of the funnel
            here = self.reference_now(female)
            female.plan(MinimumSnap([here, here + step.backoff_m * axis],
                                    durations_s=[step.backoff_s]), self.t_s)
        while self.t_s < t_cmd + step.hold_s:
            yield
        mis = self.mocap_misalignment(step, dock.side)
        record["parted"] = bool(mis is not None and mis.gap_m > self.hw.cone_length_m)
        record["gap_at_end_m"] = None if mis is None else round(mis.gap_m, 4)
        record["switched_s"] = round(self.switches[-1].t_s, 4)
        record["window_to_s"] = round(self.t_s, 4)
        self.separations.append(record)

    def _brake(self, parts: list[BodyFlight], duration_s: float) -> None:
        for part in parts:
            x = self.state_of(part)
            part.plan(Braking(x[0:3], x[7:10], duration_s), self.t_s)
