"""The simulator process for a docking mission: the fleet of free and docked bodies
(`sim_bridge.fleet`) behind one MAVLink endpoint per unit, as `sim_bridge.server` serves one
assembly.

What differs from an assembly's simulator:

* motion capture tracks one rigid body per unit: each unit's ``ODOMETRY`` comes from component
  ``MOCAP_BODY_COMPONENT_BASE + unit`` of the motion-capture system (`flightstack.wire.protocol`),
  exact on the ideal plant, pose-only with the motion-capture model's latency and noise on the
  realistic one; the ``TIMESYNC`` clock tick is the same;
* each endpoint reports its own unit (pose, velocity, rates, rotor speeds, IMU) and takes
  ``MAV_CMD_DO_SET_SERVO`` for the unit's docking interfaces (`FleetPhysics.set_servo`); the
  male's endpoint reports its latch closing and opening as ``NAMED_VALUE_INT``
  (`flightstack.wire.protocol.LATCH_LOCKED` / `LATCH_RELEASED`, value: the female unit), as a unit
  with a latch switch would;
* the truth (every unit's state at every control period, the bodies, the latch's events) is
  kept and written to ``truth_path`` (.npz) at the end, for the flight to be judged on.

Lockstep and real time as for an assembly; no DDS, injected rotor faults or forged motion capture
here.
"""

from __future__ import annotations

import contextlib
import json
import math
from pathlib import Path

import numpy as np

from flightstack.docking.missions import DockingMission, fleet_config
from flightstack.model.rotations import rotation_matrix
from flightstack.wire.protocol import (
    LATCH_LOCKED,
    LATCH_RELEASED,
    MOCAP_BODY_COMPONENT_BASE,
    MOCAP_SYSTEM_ID,
    EscStatus,
    mavlink,
    new_encoder,
    pack,
)
from sim_bridge.fleet import FleetPhysics
from sim_bridge.outcome import TouchdownMonitor
from sim_bridge.plant import Gyros, MotionCapture
from sim_bridge.server import SimOptions, SimServer


class FleetServer(SimServer):
    """A docking mission's simulator; ``run()`` until ``stop()`` or a duration; ``close()``
    also writes the truth (`save_truth`)."""

    def __init__(self, mission: DockingMission, fleet: FleetPhysics, options: SimOptions,
                 truth_path: Path | None = None) -> None:
        if options.dds is not None:
            raise ValueError("--mission: the units are MAVLink endpoints (no --dds)")
        cfg = fleet_config(mission)
        self.cfg = cfg
        self.mission = mission
        self.fleet = fleet
        self.physics = fleet  # what the shared loop reads: t_s
        self.opt = options
        self.n = fleet.n_units
        self.substeps = max(1, round(1.0 / (options.rate_hz * fleet.params.dt_s)))
        self.period_s = self.substeps * fleet.params.dt_s
        self._open(cfg, options)
        for ep in self.units:
            ep.servo = (lambda output, pwm, u=ep.index: fleet.set_servo(u, output, pwm))
        prof = fleet.plant
        self.mocaps = [MotionCapture(prof.mocap, prof.seed + 31 * u)
                       if prof.mocap is not None else None for u in range(self.n)]
        self.imus = Gyros(prof.imu, self.n, prof.seed) if prof.imu is not None else None
        self._resting: list[list] = [[] for _ in range(self.n)]
        for u, mc in enumerate(self.mocaps):  # the units at rest, seen before time starts
            if mc is not None:
                mc.observe(fleet.t_s, *fleet.unit_pose(u))
        self.body_mav = [new_encoder(MOCAP_SYSTEM_ID, MOCAP_BODY_COMPONENT_BASE + u, options.key)
                         for u in range(self.n)]
        self.touchdowns = [TouchdownMonitor(float(fleet.unit_pose(u)[0][2]))
                           for u in range(self.n)]
        self._px4_units(cfg, options, self.fleet.unit_state)
        self.truth = None  # the truth goes to truth_path, judged by the flight's owner
        self.truth_path = truth_path
        self.rows_t: list[float] = []
        self.rows_x: list[np.ndarray] = []
        self.rows_bodies: list[tuple[int, ...]] = []
        self._events_reported = 0
        self._states: tuple[float, list[np.ndarray]] = (math.nan, [])

    # -- publishing ----------------------------------------------------------------------------

    def _unit_odometry(self, t_us: int, x: np.ndarray, exact: bool) -> mavlink.MAVLink_message:
        nan21 = [math.nan] + [0.0] * 20
        if exact:
            v_body = (rotation_matrix(x[3:7]).T @ x[7:10]).tolist()
            w = x[10:13].tolist()
        else:
            v_body = w = [math.nan] * 3
        return mavlink.MAVLink_odometry_message(
            t_us, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD, *x[0:3].tolist(),
            x[3:7].tolist(), *v_body, *w, nan21, nan21, 0, mavlink.MAV_ESTIMATOR_TYPE_MOCAP, 100)

    def _motion_capture_frames(self, t_us: int, states: list[np.ndarray]) -> list[bytes]:
        """This period's frames to the leader: every unit's exact state or its motion-capture
        samples that have arrived by now, then the clock tick (last: the leader steps on it
        with the period's samples in hand)."""
        fl = self.fleet
        frames: list[bytes] = []
        lost = self.opt.faults.mocap_lost(fl.t_s) and self.steps > 0
        for u, mc in enumerate(self.mocaps):
            if mc is None:
                if not lost:
                    frames.append(pack(self.body_mav[u], self._unit_odometry(t_us, states[u],
                                                                             True)))
                continue
            samples = mc.deliver(fl.t_s)
            if self.steps == 0:  # time stands still: the resting pose at every announcement
                samples = mc.deliver(fl.t_s + mc.m.latency_s) or self._resting[u]
                self._resting[u] = samples
            if lost:
                continue
            for s in samples:
                x = np.concatenate([s.position_m, s.quaternion, np.zeros(6)])
                frames.append(pack(self.body_mav[u],
                                   self._unit_odometry(round(s.t_s * 1e6), x, False)))
        frames.append(pack(self.mocap_mav, mavlink.MAVLink_timesync_message(0, t_us * 1000)))
        return frames

    def _publish(self) -> None:
        fl = self.fleet
        t_us = round(fl.t_s * 1e6)
        t_ms = int(fl.t_s * 1e3)
        states = [fl.unit_state(u) for u in range(self.n)]
        self._states = (fl.t_s, states)  # the truth row of this instant (`_advance`)
        for frame in self._motion_capture_frames(t_us, states):
            self.tlog.write(frame)
            for peer in self.mocap_peers:
                with contextlib.suppress(OSError):
                    self.mocap.sendto(frame, peer)
        slow = self.steps % max(1, round(self.opt.rate_hz / self.opt.telemetry_hz)) == 0
        imu = None
        if self.imus is not None:
            rates = np.array([x[10:13] for x in states])
            force = np.array([fl.body_of(u).physics.specific_force_body for u in range(self.n)])
            imu = self.imus.sample_units(fl.t_s, rates, force)
        to_gcs = slow and self._telemetry_round()
        for ep in self.units:
            u = ep.index
            x = states[u]
            rot = rotation_matrix(x[3:7])
            if self.opt.lockstep or slow:  # the follower's step tick in lockstep
                ep.send(self._unit_odometry(t_us, x, True))
            if imu is not None:
                self._send_imu(ep, t_us, imu[1][u], imu[0][u], rot, -float(x[2]))
            if not slow:
                continue
            q, w, p, v = (x[a:b].tolist() for a, b in ((3, 7), (10, 13), (0, 3), (7, 10)))
            att = mavlink.MAVLink_attitude_quaternion_message(t_ms, *q, *w, [0.0] * 4)
            pos = mavlink.MAVLink_local_position_ned_message(t_ms, *p, *v)
            ep.send(att)
            ep.send(pos)
            rpm = self._unit_rpm(u)
            ep.send(EscStatus(0, t_us, [int(r) for r in rpm], [0.0] * 4, [0.0] * 4))
            body = fl.body_of(u)
            k = body.units.index(u)
            self._px4_side(ep, att, pos, q, w, p, v, body.physics.specific_force_body.tolist(),
                           body.physics.rotor_forces[4 * k:4 * k + 4], rpm, to_gcs)
            if self.imus is None:
                self._send_imu(ep, t_us, fl.body_of(u).physics.specific_force_body, x[10:13],
                               rot, -float(x[2]))

    def _unit_rpm(self, unit: int) -> np.ndarray:
        """What the unit's ESCs report (rpm); from the thrust where the physics has no rotor
        speeds (the ideal plant)."""
        speeds = self.fleet.rotor_speeds_rps(unit)
        if speeds is not None:
            return np.abs(speeds) * 60.0 / (2 * math.pi)
        body = self.fleet.body_of(unit)
        k = body.units.index(unit)
        forces = np.maximum(body.physics.rotor_forces[4 * k:4 * k + 4], 0.0)
        return np.sqrt(forces / self.cfg.unit.k_f) * 60.0 / (2 * math.pi)

    # -- stepping ------------------------------------------------------------------------------

    def _airborne(self) -> list[bool]:
        return [m.airborne for m in self.touchdowns]

    def _now_s(self) -> float:
        return self.fleet.t_s

    def _advance(self) -> None:
        fl = self.fleet
        armed = any(ep.status.armed for ep in self.units)
        t_s, states = self._states
        if t_s != fl.t_s:  # nothing published at this instant yet
            states = [fl.unit_state(u) for u in range(self.n)]
        self.rows_t.append(fl.t_s)
        self.rows_x.append(np.array(states))
        self.rows_bodies.append(tuple(next(i for i, b in enumerate(fl.bodies) if u in b.units)
                                      for u in range(self.n)))
        for ep in self.units:
            fl.set_unit_commands(ep.index, np.asarray(ep.motor_commands(
                fl.t_s, self.own_flights[ep.index])))
        for _ in range(self.substeps):
            fl.step()
            for u, mc in enumerate(self.mocaps):
                if mc is not None and mc.due(fl.t_s):
                    mc.observe(fl.t_s, *fl.unit_pose(u))
        self.steps += 1
        self._report_latches()
        for u, monitor in enumerate(self.touchdowns):
            monitor.observe(fl.t_s, *fl.unit_pose(u), armed)
        for ep in self.units:
            ep.status.commands_this_step = 0

    def _report_latches(self) -> None:
        """The latches that closed or opened this period, from the male unit's endpoint."""
        events = self.fleet.events
        for e in events[self._events_reported:]:
            name = {"locked": LATCH_LOCKED, "released": LATCH_RELEASED}.get(str(e["kind"]))
            if name is None:
                continue
            male, female = (int(u) for u in e["units"])  # type: ignore[union-attr]
            self.units[male].send(mavlink.MAVLink_named_value_int_message(
                int(float(e["t_s"]) * 1e3), name, female))  # type: ignore[arg-type]
        self._events_reported = len(events)

    def close(self) -> None:
        super().close()
        self.save_truth()

    def save_truth(self) -> None:
        """Every unit's true state at every control period, the bodies and the latch's events."""
        if self.truth_path is None:
            return
        self.truth_path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(self.truth_path, t_s=np.asarray(self.rows_t),
                            x=np.asarray(self.rows_x).reshape(len(self.rows_t), self.n, 13),
                            bodies=np.asarray(self.rows_bodies, dtype=int).reshape(
                                len(self.rows_t), self.n),
                            period_s=self.period_s,
                            events=json.dumps(self.fleet.events, default=float))

    def stats(self) -> dict[str, object]:
        return {
            "sim_time_s": self.fleet.t_s,
            "steps": self.steps,
            "overruns": self.overruns,
            "outcome": [m.report() for m in self.touchdowns],
            "topology_at_end": self.fleet.topology.describe(),
            "fleet_events": len(self.fleet.events),
            "truth": None if self.truth_path is None else str(self.truth_path),
            "ulogs": self.ulogs,
            "units": [dict(ep.status.counters) | {"armed": ep.status.armed,
                                                   "custom_mode": ep.status.custom_mode,
                                                   "failsafe": ep.status.failsafe}
                      for ep in self.units],
        }
