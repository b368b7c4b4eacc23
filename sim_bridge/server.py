"""The simulator process: physics behind one MAVLink endpoint per unit plus a motion-capture feed.

Clock modes:

* real time: the physics follows the wall clock, one control period at a time;
* lockstep: time stands still until every unit is armed and in offboard, then each control
  period advances only when every armed unit has sent its command for the current step (as
  PX4 SITL waits for its simulator). Runs are deterministic and as fast as the processes
  allow. A unit that stays silent for ``lockstep_wait_s`` of wall time is no longer waited
  for until it speaks again, so a dead peer cannot stall the simulation (its offboard-loss
  failsafe then runs in simulator time). When every armed unit is such a one (the flight is
  over but a unit whose follower died still flies its own PX4 landing), the steps follow the
  wall clock instead of racing ahead.

Motion capture, from a separate socket to the fixed ``mocap_peer_ports`` (the leader and any
standby; a datagram from elsewhere does not redirect it), signed with the flight key when one is
given: with an exact profile (``ideal``) the assembly's full ``ODOMETRY`` at every control
period; with a motion-capture model (``realistic``) pose-only ``ODOMETRY`` (velocities NaN) at the
model's rate, each sent when its latency has passed and stamped with the time it was taken, as a
real motion-capture system delivers it. Either way a ``TIMESYNC`` carrying the simulator's clock
(``ts1``, ns) goes out at every control period: the leader's step tick in lockstep and its clock.

With ``dds`` set, each unit is PX4 v1.15 behind the Micro XRCE-DDS Agent instead
(`sim_bridge.dds_endpoint`): its uXRCE-DDS topics in its own namespace, real time only.

Units also report ``ESC_STATUS`` (rpm of their four motors) at the telemetry rate, as PX4 does
from DShot telemetry. Injected faults (`SimFaults`): rotors stuck (in the physics), motion capture
lost for a while, and forged motion capture sent from a socket of its own.
"""

from __future__ import annotations

import contextlib
import gc
import json
import math
import selectors
import socket
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from flightstack.model.config import MarsConfig
from flightstack.model.rotations import cross3, quat_multiply, rotation_matrix
from flightstack.records.flight_log import TruthLog
from flightstack.runtime.pacing import Pacer, freeze_heap
from flightstack.runtime.scheduling import SIM_NICENESS, SIM_RT, set_realtime
from flightstack.wire.protocol import (
    MOCAP_SYSTEM_ID,
    EscStatus,
    mavlink,
    new_encoder,
    pack,
)
from flightstack.wire.tlog import open_tlog
from sim_bridge.battery import shaft_power_w
from sim_bridge.endpoint import UnitEndpoint
from sim_bridge.outcome import TouchdownMonitor
from sim_bridge.physics import AssemblyPhysics
from sim_bridge.plant import Gyros, MotionCapture
from sim_bridge.px4_autopilot import Px4Autopilot
from sim_bridge.px4_params import ParameterSet
from sim_bridge.unit_ulog import UnitULog

if TYPE_CHECKING:  # cyclonedds is loaded only for a DDS simulator
    from flightstack.wire.px4_msgs import DdsTarget
    from sim_bridge.dds_endpoint import DdsUnitEndpoint

_EARTH_FIELD_NED_GAUSS = np.array([0.21, 0.0, 0.42])
_NAN21 = [math.nan] + [0.0] * 20  # ODOMETRY's covariances: unknown


@dataclass(frozen=True)
class SensorNoise:
    """Standard deviations of noise on published telemetry (0: exact). Seeded."""

    position_m: float = 0.0
    velocity_mps: float = 0.0
    attitude_rad: float = 0.0
    rate_rps: float = 0.0
    accel_mps2: float = 0.0
    seed: int = 0


GCS_TELEMETRY_HZ = 10.0  # attitude and position on a ground-station link


@dataclass(frozen=True)
class SimFaults:
    """Faults the simulator injects on its own clock (seconds of simulator time)."""

    mocap_loss: tuple[tuple[float, float], ...] = ()  # (from, duration): no samples, ticks go on
    mocap_forge: tuple[float, ...] = ()  # from: 1 s of forged ODOMETRY and TIMESYNC at 50 Hz

    def mocap_lost(self, t_s: float) -> bool:
        return any(a <= t_s < a + d for a, d in self.mocap_loss)

    def forging(self, t_s: float) -> bool:
        return any(a <= t_s < a + 1.0 for a in self.mocap_forge)


@dataclass(frozen=True)
class SimOptions:
    host: str = "127.0.0.1"
    client_base_port: int = 14540  # unit i's client (follower, MAVSDK) at client_base_port + i
    sim_base_port: int = 14580  # unit i's endpoint binds sim_base_port + i
    mocap_peer_ports: tuple[int, ...] = (14530,)  # the leader's (and a standby's) mocap ports
    rate_hz: float = 500.0  # control period; physics runs at params.dt_s inside it
    telemetry_hz: float = 100.0
    lockstep: bool = False
    lockstep_wait_s: float = 1.0
    offboard_timeout_s: float = 0.5  # PX4's COM_OF_LOSS_T (this stack's setting; PX4: 1 s)
    offboard_loss_action: str = "land"  # PX4's COM_OBL_RC_ACT (`sim_bridge.px4_autopilot`)
    noise: SensorNoise = field(default_factory=SensorNoise)
    key: bytes | None = None  # when set, everything sent is signed ...
    refuse_unsigned: bool = True  # ... and unsigned motor commands are refused
    log_path: str | None = None  # the truth recording (.rrd), beside the leader's
    recording_id: str = "mars"  # the flight's recording id (shared with the leader)
    log_rate_hz: float | None = None  # truth samples per second; None: every control period
    tlog_path: str | None = None  # every MAVLink frame sent and received
    faults: SimFaults = field(default_factory=SimFaults)
    dds: DdsTarget | None = None  # units speak PX4's uXRCE-DDS topics instead of MAVLink
    gcs_port: int | None = None  # each unit's ground-station link sends to this port
    ulog_prefix: str | None = None  # each unit's PX4 log: PREFIX-unit{i}.ulg


class SimServer:
    """Owns the physics, the endpoints and the loop. ``run()`` until ``stop()`` or a duration."""

    def __init__(self, cfg: MarsConfig, physics: AssemblyPhysics, options: SimOptions) -> None:
        self.cfg = cfg
        self.physics = physics
        self.opt = options
        period = 1.0 / options.rate_hz
        self.substeps = max(1, round(period / physics.params.dt_s))
        self.period_s = self.substeps * physics.params.dt_s
        self._open(cfg, options)
        self.touchdown = TouchdownMonitor(float(physics.position[2]))
        self.rng = np.random.default_rng(options.noise.seed)
        prof = getattr(physics, "profile", None)
        self.motion_capture = MotionCapture(prof.mocap, prof.seed) \
            if prof is not None and prof.mocap is not None else None
        self._resting: list = []
        self.imus = Gyros(prof.imu, cfg.n_units, prof.seed) \
            if prof is not None and prof.imu is not None else None
        if self.motion_capture is not None:  # the body at rest, seen before time starts
            self.motion_capture.observe(physics.t_s, physics.position, physics.quaternion)
        self._last_slow_s = -math.inf
        self._px4_units(cfg, options, lambda i: physics.unit_states[i])
        self.trajectory: list[np.ndarray] = []  # states at every control period (for tests)
        self.record = False
        self.truth: TruthLog | None = None
        if options.log_path:
            self.truth = TruthLog(options.log_path, cfg, options.recording_id,
                                  physics.n_rotors, bool(getattr(physics, "cable", False)))
        self._log_every = 1 if options.log_rate_hz is None else \
            max(1, round(options.rate_hz / options.log_rate_hz))
        self._failsafe_seen = [False] * cfg.n_units
        self._armed_seen = [False] * cfg.n_units
        self._faults_logged: set[int] = set()
        # what the truth's event log has said of the flight's course (lift-off, touchdowns,
        # the crash, motion-capture outages and forgeries)
        self._airborne_seen = False
        self._touchdowns_seen = 0
        self._crash_seen = ""
        self._mocap_lost_seen = False
        self._forging_seen = False

    def _px4_units(self, cfg: MarsConfig, options: SimOptions,
                   state_of: Callable[[int], np.ndarray]) -> None:
        """What each unit's simulated PX4 has beside its endpoint: its own flight (the
        offboard-loss action on the unit's own state, ``state_of(i)``) taking the parameters
        the endpoint serves (a ground station's set at once), the frames log, and its ULog."""
        self.own_flights = [Px4Autopilot(cfg, (lambda i=i: state_of(i)),
                                         options.offboard_loss_action)
                            for i in range(cfg.n_units)]
        for ep, own in zip(self.units, self.own_flights, strict=True):
            if isinstance(ep, UnitEndpoint):
                ep.on_parameters = (lambda params, own=own: own.configure(
                    params.px4, params.offboard_loss_action))
        self._gcs_every = max(1, round(options.telemetry_hz / GCS_TELEMETRY_HZ))
        self._telemetry_sent = 0
        self.tlog = open_tlog(options.tlog_path)
        self.ulogs: list[str] = []
        for ep in self.units:
            ep.tlog = self.tlog
            if ep.gcs is not None:
                ep.gcs.tlog = self.tlog
            if options.ulog_prefix is not None and isinstance(ep, UnitEndpoint):
                ep.ulog = UnitULog(f"{options.ulog_prefix}-unit{ep.index}.ulg", ep.system_id,
                                   ep.parameters)
                self.ulogs.append(str(ep.ulog.path))

    def _open(self, cfg: MarsConfig, options: SimOptions) -> None:
        """The units' endpoints, the motion-capture socket and the selector over them."""
        if options.sim_base_port < options.client_base_port + cfg.n_units and \
                options.client_base_port < options.sim_base_port + cfg.n_units:
            raise ValueError(f"port ranges overlap: clients {options.client_base_port}+i and "
                             f"simulator {options.sim_base_port}+i for {cfg.n_units} units")
        self.units: list[UnitEndpoint | DdsUnitEndpoint] = []
        if options.dds is not None and options.lockstep:
            raise ValueError("--dds runs in real time only (the follower's lockstep tick is a "
                             "MAVLink ODOMETRY)")
        self._participant = None
        try:
            if options.dds is not None:
                from sim_bridge.dds_endpoint import DdsUnitEndpoint, open_participant

                self._participant = open_participant(options.dds.domain)
                for i, u in enumerate(cfg.units):
                    self.units.append(DdsUnitEndpoint(
                        i, u.system_id, self._participant, options.dds,
                        options.offboard_timeout_s, cfg.unit.thr_mdl_fac))
            for i, u in enumerate(cfg.units if options.dds is None else ()):
                self.units.append(UnitEndpoint(
                    i, u.system_id, (options.host, options.sim_base_port + i),
                    (options.host, options.client_base_port + i), options.offboard_timeout_s,
                    options.key, options.refuse_unsigned,
                    ParameterSet(options.offboard_timeout_s, options.offboard_loss_action),
                    None if options.gcs_port is None else (options.host, options.gcs_port)))
            self.mocap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.mocap.bind((options.host, 0))
            self.mocap.setblocking(False)
        except OSError:
            self.close()
            raise
        self.mocap_peers = [(options.host, port) for port in options.mocap_peer_ports]
        self.mocap_mav = new_encoder(MOCAP_SYSTEM_ID, mavlink.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY,
                                     options.key)
        self._forger: socket.socket | None = None  # fault injection: an attacker's socket
        self.forged_sent = 0
        self.selector = selectors.DefaultSelector()
        # each socket with what reads it (on the simulator's clock)
        for ep in self.units:
            if ep.sock is not None:
                self.selector.register(ep.sock, selectors.EVENT_READ, ep.receive)
            if ep.gcs is not None:
                self.selector.register(ep.gcs.sock, selectors.EVENT_READ, ep.receive_gcs)
        self._unselectable = [ep for ep in self.units if ep.sock is None]
        self.selector.register(self.mocap, selectors.EVENT_READ,
                               lambda _t_s: self._mocap_receive())
        self._running = True
        self.steps = 0
        self.overruns = 0
        self._last_heartbeat_wall = -math.inf
        self._wall0 = time.monotonic()

    def close(self) -> None:
        for ep in self.units:
            ep.close()
            if ep.ulog is not None:
                ep.ulog.close()
        self._participant = None  # cyclonedds deletes the participant with its last reference
        if getattr(self, "truth", None) is not None:
            self.truth.close()  # type: ignore[union-attr]
        if hasattr(self, "tlog"):
            self.tlog.close()
        if hasattr(self, "mocap"):
            self.mocap.close()
        if getattr(self, "_forger", None) is not None:
            self._forger.close()
        if hasattr(self, "selector"):
            self.selector.close()

    def stop(self) -> None:
        self._running = False

    # -- I/O --------------------------------------------------------------------------------

    def _poll(self, timeout_s: float) -> None:
        for key, _ in self.selector.select(max(0.0, timeout_s)):
            key.data(self.physics.t_s)
        for ep in self._unselectable:  # DDS: take what has arrived
            ep.receive(self.physics.t_s)

    def _mocap_receive(self) -> None:
        """Nothing is taken from the motion-capture socket (and nobody redirects it)."""
        while True:
            try:
                self.mocap.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return

    def _noisy(self, x: np.ndarray, std: float) -> np.ndarray:
        return x + self.rng.normal(0.0, std, size=x.shape) if std > 0 else x

    def _publish(self) -> None:
        """This period's telemetry: the motion-capture feed (its clock tick every period), the
        units' odometry, attitude, position and ESC reports at the telemetry rate, their IMUs
        at the IMU model's rate. The state is read only in the periods that send it."""
        ph, noise = self.physics, self.opt.noise
        t_us = round(ph.t_s * 1e6)
        telemetry_every = max(1, round(self.opt.rate_hz / self.opt.telemetry_hz))
        slow = self.steps % telemetry_every == 0
        exact = self.motion_capture is None or self.opt.lockstep or slow
        imu = None if self.imus is None else self.imus.sample_units(
            ph.t_s, ph.rates, ph.specific_force_body)
        odom = None
        if exact or imu is not None:  # (the telemetry's periods are among the exact ones)
            p = self._noisy(ph.position, noise.position_m)
            q = ph.quaternion
            if noise.attitude_rad > 0:
                dq = np.concatenate([[1.0], 0.5 * self.rng.normal(0, noise.attitude_rad, 3)])
                q = quat_multiply(q, dq / np.linalg.norm(dq))
            rot = rotation_matrix(ph.quaternion)
            v_ned = self._noisy(ph.velocity, noise.velocity_mps)
            w = self._noisy(ph.rates, noise.rate_rps)
        if exact:
            # the exact state: the motion-capture feed of a plant without a motion-capture
            # model, and the units' odometry (every step in lockstep, where it is their tick)
            odom = mavlink.MAVLink_odometry_message(
                t_us, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD,
                *p.tolist(), q.tolist(), *(rot.T @ v_ned).tolist(), *w.tolist(), _NAN21,
                _NAN21, 0, mavlink.MAV_ESTIMATOR_TYPE_MOCAP, 100)
        frames = [pack(self.mocap_mav, msg) for msg in self._motion_capture(odom, t_us)]
        self.tlog.write_all(frames)
        data = b"".join(frames)  # the tick and the samples in one datagram
        for peer in self.mocap_peers:
            with contextlib.suppress(OSError):
                self.mocap.sendto(data, peer)
        if self.opt.faults.forging(ph.t_s) and self.steps % 10 == 0:
            self._forge(t_us)
        if odom is not None:
            # units get ODOMETRY every step in lockstep (it is their step tick), else with the
            # rest of the telemetry; the motion-capture feed above always has every step
            for ep in self.units:
                ep.send(odom)
        if slow:
            self._send_telemetry(t_us, p, q, rot, v_ned, w)
        if imu is not None:
            for ep in self.units:
                self._send_imu(ep, t_us, imu[1][ep.index], imu[0][ep.index], rot, -float(p[2]))

    def _send_telemetry(self, t_us: int, p: np.ndarray, q: np.ndarray, rot: np.ndarray,
                        v_ned: np.ndarray, w: np.ndarray) -> None:
        """Each unit's attitude, position, ESC report (and, without an IMU model, its exact
        IMU) at the telemetry rate."""
        ph, noise = self.physics, self.opt.noise
        t_ms = int(ph.t_s * 1e3)
        rpm = self._rotor_rpm()
        q_list, w_list = q.tolist(), w.tolist()
        accel = ph.specific_force_body.tolist()
        to_gcs = self._telemetry_round()
        for ep in self.units:
            offset = np.array([*ep_position(self.cfg, ep.index), 0.0]) - ph.geometry.centroid_m
            pu = p + rot @ offset
            vu = v_ned + rot @ cross3(ph.rates, offset)
            att = mavlink.MAVLink_attitude_quaternion_message(
                t_ms, *q_list, *w_list, [0.0, 0.0, 0.0, 0.0])
            pos = mavlink.MAVLink_local_position_ned_message(t_ms, *pu.tolist(), *vu.tolist())
            ep.send(att)
            ep.send(pos)
            k = 4 * ep.index
            self._px4_side(ep, att, pos, q_list, w_list, pu.tolist(), vu.tolist(), accel,
                           ph.rotor_forces[k:k + 4], rpm[k:k + 4], to_gcs)
            ep.send(EscStatus(0, t_us, [int(r) for r in rpm[4 * ep.index:4 * ep.index + 4]],
                              [0.0] * 4, [0.0] * 4))
            if self.imus is None:  # otherwise at the IMU model's own rate
                acc = self._noisy(ph.specific_force_body, noise.accel_mps2)
                self._send_imu(ep, t_us, acc, w, rot, -float(pu[2]))

    def _magnetometer(self, rot: np.ndarray) -> list[float]:
        """The Earth's field in the body frame (gauss)."""
        return (rot.T @ _EARTH_FIELD_NED_GAUSS).tolist()

    def _rotor_rpm(self) -> np.ndarray:
        """What each ESC reports: the rotor speed (rpm); from the thrust where the physics
        has no rotor speeds (the ideal plant), through the unit's thrust coefficient."""
        speeds = self.physics.rotor_speeds_rps
        if speeds is not None:
            return np.abs(speeds) * 60.0 / (2 * math.pi)
        forces = np.maximum(self.physics.rotor_forces, 0.0)
        return np.sqrt(forces / self.cfg.unit.k_f) * 60.0 / (2 * math.pi)

    def _forge(self, t_us: int) -> None:
        """Fault injection: what an attacker on the network sends the leader's motion-capture
        ports: an unsigned and a wrongly signed far-future pose, and a far-future clock tick."""
        if self._forger is None:
            self._forger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        future = t_us + 600_000_000
        odom = mavlink.MAVLink_odometry_message(
            future, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD, 5.0, 5.0, -3.0,
            [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, _NAN21, _NAN21, 0,
            mavlink.MAV_ESTIMATOR_TYPE_MOCAP, 100)
        tick = mavlink.MAVLink_timesync_message(0, future * 1000)
        frames = [pack(new_encoder(MOCAP_SYSTEM_ID, 197), m) for m in (odom, tick)]
        wrong = new_encoder(MOCAP_SYSTEM_ID, 197, bytes(range(32)))
        frames += [pack(wrong, m) for m in (odom, tick)]
        for frame in frames:
            for peer in self.mocap_peers:
                with contextlib.suppress(OSError):
                    self._forger.sendto(frame, peer)
                    self.forged_sent += 1

    def _send_imu(self, ep: UnitEndpoint, t_us: int, accel: np.ndarray, gyro: np.ndarray,
                  rot: np.ndarray, alt_m: float) -> None:
        """One unit's HIGHRES_IMU: accelerometer, gyro, magnetometer and barometer."""
        pressure_hpa = 1013.25 * (1 - 2.25577e-5 * alt_m) ** 5.25588
        ep.send(mavlink.MAVLink_highres_imu_message(
            t_us, *accel.tolist(), *gyro.tolist(), *self._magnetometer(rot), pressure_hpa, 0.0,
            alt_m, 20.0, 0x1FFF))

    def _motion_capture(self, exact, t_us: int) -> list:
        """This period's messages to the leader: the clock tick, then the exact state or the
        motion-capture samples that have arrived by now."""
        tick = mavlink.MAVLink_timesync_message(0, t_us * 1000)
        mc = self.motion_capture
        if self.opt.faults.mocap_lost(self.physics.t_s) and self.steps > 0:
            if mc is not None:
                mc.deliver(self.physics.t_s)  # taken and lost
            return [tick]
        if mc is None:
            return [tick, exact]
        nan3 = [math.nan] * 3
        out = [tick]
        samples = mc.deliver(self.physics.t_s)
        if self.steps == 0:
            # time stands still (lockstep, before every unit is ready): the resting pose is
            # repeated at every announcement, so that a leader that starts late sees it
            samples = mc.deliver(self.physics.t_s + mc.m.latency_s) or self._resting
            self._resting = samples
        for sample in samples:
            out.append(mavlink.MAVLink_odometry_message(
                round(sample.t_s * 1e6), mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD,
                *sample.position_m.tolist(), sample.quaternion.tolist(), *nan3, *nan3, _NAN21,
                _NAN21, 0, mavlink.MAV_ESTIMATOR_TYPE_MOCAP, 100))
        return out

    def _heartbeats(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last_heartbeat_wall < 1.0:
            return
        self._last_heartbeat_wall = now
        ph = self.physics
        unix_us = int((time.time() if not self.opt.lockstep else 1.7e9 + ph.t_s) * 1e6)
        self._update_landed_states()
        for ep in self.units:
            messages = [ep.heartbeat(),
                        mavlink.MAVLink_system_time_message(unix_us, int(ph.t_s * 1e3))]
            if isinstance(ep, UnitEndpoint):  # on every link, as PX4 streams them
                for msg in messages + ep.status_messages():
                    ep.announce(msg)
                if ep.ulog is not None:
                    self._log_status(ep, force=True)
            else:
                for msg in messages:
                    ep.send(msg)

    def _telemetry_round(self) -> bool:
        """A telemetry period begins: the landed states brought up to date; True when the
        ground-station links get theirs (at `GCS_TELEMETRY_HZ`)."""
        self._update_landed_states()
        self._telemetry_sent += 1
        return self._telemetry_sent % self._gcs_every == 0

    def _px4_side(self, ep, att: mavlink.MAVLink_message, pos: mavlink.MAVLink_message,
                  q: list[float], w: list[float], p_unit: list[float], v_unit: list[float],
                  accel: list[float], forces_n: np.ndarray, rpm: np.ndarray,
                  to_gcs: bool) -> None:
        """What a unit's simulated PX4 does in a telemetry period besides its onboard
        telemetry (``att``, ``pos``): its battery drawn on by its four rotors, its
        ground-station link's attitude and position, its log."""
        if ep.battery is not None:
            ep.battery.draw(shaft_power_w(forces_n, rpm * (2 * math.pi / 60.0),
                                          self.cfg.unit.c_z_m), 1.0 / self.opt.telemetry_hz)
        if to_gcs and ep.gcs is not None:
            ep.gcs.send(att)
            ep.gcs.send(pos)
        if ep.ulog is not None:
            st, t_s = ep.status, self._now_s()
            heading = math.atan2(2.0 * (q[0] * q[3] + q[1] * q[2]),
                                 1.0 - 2.0 * (q[2] ** 2 + q[3] ** 2))
            fresh = st.offboard and t_s - st.last_command_sim_s <= ep.timeout_s
            ep.ulog.state(round(t_s * 1e6), q, w, p_unit, v_unit, heading, accel, ep.outputs,
                          fresh)
            self._log_status(ep)

    def _now_s(self) -> float:
        """The simulator's clock."""
        return self.physics.t_s

    def _log_status(self, ep: UnitEndpoint, force: bool = False) -> None:
        """The unit's status in its PX4 log (when it changed, or ``force``)."""
        st = ep.status
        ep.ulog.status(round(self._now_s() * 1e6), st.armed, st.nav_state,  # type: ignore
                       st.failsafe, ep.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND,
                       st.failsafe, force)

    def _update_landed_states(self) -> None:
        for ep, airborne in zip(self.units, self._airborne(), strict=True):
            if isinstance(ep, UnitEndpoint):
                ep.landed_state = mavlink.MAV_LANDED_STATE_IN_AIR if airborne else \
                    mavlink.MAV_LANDED_STATE_ON_GROUND

    def _airborne(self) -> list[bool]:
        """Each unit in the air (PX4's landed state, as the simulator's truth has it)."""
        return [self.touchdown.airborne] * len(self.units)

    # -- stepping ---------------------------------------------------------------------------

    def _advance(self) -> None:
        ph = self.physics
        ph.set_commands([c for ep in self.units
                         for c in ep.motor_commands(ph.t_s, self.own_flights[ep.index])])
        mc = self.motion_capture
        for _ in range(self.substeps):
            ph.step()
            if mc is not None and mc.due(ph.t_s):
                mc.observe(ph.t_s, ph.position, ph.quaternion)
        self.steps += 1
        self.touchdown.observe(ph.t_s, ph.position, ph.quaternion,
                               any(ep.status.armed for ep in self.units))
        for ep in self.units:
            ep.status.commands_this_step = 0
        if self.record:
            self.trajectory.append(ph.body_state())
        if self.truth is not None:
            self._log_truth()

    def _log_truth(self) -> None:
        """The true state, thrusts and events into the flight's recording (simulator time)."""
        ph, truth = self.physics, self.truth
        assert truth is not None
        if self.steps % self._log_every == 0:
            truth.state(ph.t_s, ph.body_state(), ph.rotor_forces,
                        ph.payload_position if getattr(ph, "cable", False) else None)
        for ep in self.units:
            if ep.status.failsafe != self._failsafe_seen[ep.index]:
                self._failsafe_seen[ep.index] = ep.status.failsafe
                truth.event(ph.t_s, f"unit {ep.index}: "
                            f"{'failsafe (AUTO.LAND)' if ep.status.failsafe else 'failsafe ended'}")
        armed = [ep.status.armed for ep in self.units]
        if armed != self._armed_seen:  # one event for the units armed or disarmed together
            for state in (True, False):
                changed = [i for i, (a, b) in enumerate(zip(armed, self._armed_seen, strict=True))
                           if a != b and a == state]
                if changed:
                    truth.event(ph.t_s, f"unit{'s' if len(changed) > 1 else ''} "
                                f"{', '.join(map(str, changed))} "
                                f"{'armed' if state else 'disarmed'}")
            self._armed_seen = armed
        for k, fault in enumerate(getattr(ph, "faults", ())):
            if k not in self._faults_logged and ph.t_s >= fault.time_s:
                self._faults_logged.add(k)
                truth.event(ph.t_s, f"fault: unit {fault.unit} motor {fault.motor} held at "
                            f"command {fault.command:g}")
        self._log_course(truth)

    def _log_course(self, truth: TruthLog) -> None:
        """The flight's course as the truth saw it: lift-off, each touchdown (its speed), the
        crash, and the injected motion-capture outages and forgeries, each once, when it
        happened."""
        t_s, td, faults = self.physics.t_s, self.touchdown, self.opt.faults
        if td.airborne and not self._airborne_seen:
            truth.event(t_s, f"lift-off (tilt {td.tilt_deg:.1f} deg)")
        self._airborne_seen = td.airborne
        for d in td.touchdowns[self._touchdowns_seen:]:
            truth.event(d["t_s"], f"touchdown at {d['speed_mps']:.2f} m/s "
                                  f"(tilt {d['tilt_deg']:.1f} deg)")
        self._touchdowns_seen = len(td.touchdowns)
        if td.crash and not self._crash_seen:
            truth.event(t_s, f"crashed: {td.crash}")
        self._crash_seen = td.crash
        lost = faults.mocap_lost(t_s)
        if lost != self._mocap_lost_seen:
            truth.event(t_s, "fault: motion capture lost" if lost else
                        "motion capture back")
        self._mocap_lost_seen = lost
        forging = faults.forging(t_s)
        if forging != self._forging_seen:
            truth.event(t_s, "fault: forged motion capture and clock from an attacker"
                        if forging else "forgery over")
        self._forging_seen = forging

    def _lockstep_ready(self, absent: set[int]) -> bool:
        armed = [ep for ep in self.units if ep.status.armed]
        return all(ep.status.commands_this_step > 0 or ep.index in absent for ep in armed)

    def _unpaced(self, absent: set[int]) -> bool:
        """Armed units, and none of them commanded by anyone (each absent: its follower gone,
        its own PX4 flying): nothing paces the steps, so they follow the wall clock."""
        armed = [ep for ep in self.units if ep.status.armed]
        return bool(armed) and all(ep.index in absent for ep in armed)

    def run(self, duration_s: float | None = None) -> None:
        """Serve until ``stop()`` (or the simulated ``duration_s``)."""
        freeze_heap()  # no 100-200 ms collector pause in the physics loop
        self._publish()
        self._heartbeats(force=True)
        if self.opt.lockstep:
            self._run_lockstep(duration_s)
        else:
            # the world does not wait: its loop's thread in the real-time class, below the
            # leader's control loop and above the followers (they have a period of slack)
            self.scheduling = set_realtime(SIM_RT, fallback_niceness=SIM_NICENESS)
            self._run_realtime(duration_s)

    def _flush(self) -> None:
        """Send what every unit's endpoint has queued this round."""
        for ep in self.units:
            ep.flush()

    def _done(self, duration_s: float | None) -> bool:
        return not self._running or (duration_s is not None and self.physics.t_s >= duration_s)

    def _run_realtime(self, duration_s: float | None) -> None:
        """One wake a period: what arrived since the last is read (every command waits for the
        period's step anyway), the world steps, telemetry goes out. The loop makes no reference
        cycles: the collector runs only for the young objects, once a second."""
        # far behind (0.1 s): drop the backlog instead of racing
        pacer = Pacer(self.period_s, max_lag_s=0.1, first_tick_in_s=self.period_s)
        collect_every = max(1, round(1.0 / self.period_s))
        gc.disable()
        try:
            while not self._done(duration_s):
                wait = pacer.remaining_s()
                if wait > 0:
                    time.sleep(wait)
                if pacer.due() is None:
                    continue
                self._poll(0.0)
                self._advance()
                self._publish()
                self._heartbeats()
                self.overruns = pacer.realigned
                self._flush()
                if self.steps % collect_every == 0:
                    gc.collect(0)
        finally:
            gc.enable()

    def _run_lockstep(self, duration_s: float | None) -> None:
        absent: set[int] = set()
        waited_since = free_step_wall = time.monotonic()
        started = False
        while not self._done(duration_s):
            self._flush()
            self._poll(self.period_s if started and self._unpaced(absent) else 0.05)
            for ep in self.units:
                if ep.status.commands_this_step > 0:
                    absent.discard(ep.index)
            self._heartbeats()
            now = time.monotonic()
            if not started:
                if all(ep.status.armed and ep.status.offboard for ep in self.units):
                    # time starts now: only commands sent from here on count for step 0
                    started = True
                    for ep in self.units:
                        ep.status.commands_this_step = 0
                    self._publish()
                    waited_since = now
                elif now - waited_since > self.opt.lockstep_wait_s:
                    self._publish()
                    waited_since = now
                continue
            if self._lockstep_ready(absent):
                if self._unpaced(absent):
                    if now - free_step_wall < self.period_s:
                        continue
                    free_step_wall = now
                self._advance()
                self._publish()
                waited_since = now
                continue
            if now - waited_since > self.opt.lockstep_wait_s:
                absent |= {ep.index for ep in self.units
                               if ep.status.armed and ep.status.commands_this_step == 0}
                self._publish()  # re-announce the current step in case it was missed
                waited_since = now

    def stats(self) -> dict[str, object]:
        return {
            "sim_time_s": self.physics.t_s,
            "steps": self.steps,
            "overruns": self.overruns,
            "outcome": self.touchdown.report() | {
                "armed_at_end": any(ep.status.armed for ep in self.units)},
            "forged_sent": self.forged_sent,
            "ulogs": self.ulogs,
            "units": [dict(ep.status.counters) | {"armed": ep.status.armed,
                                                   "custom_mode": ep.status.custom_mode,
                                                   "failsafe": ep.status.failsafe}
                      for ep in self.units],
        }


def ep_position(cfg: MarsConfig, index: int) -> tuple[float, float]:
    return cfg.units[index].position_m


def print_stats(server: SimServer) -> None:
    print(json.dumps(server.stats()), file=sys.stderr)
