"""The follower of one unit: leader commands in, checked, through the simulated Wi-Fi link, out to
its vehicle; heartbeats back to the leader.

Checks, in order: MAVLink 2 signature with the shared key (unsigned, badly signed, replayed and
stale-stream packets are refused and counted), the sender (the primary leader, or a standby only
while the primary has been silent for ``standby_after_s``), target system, finite values in
[0, 1], then staleness: a command older than ``stale_limit_s`` on the leader's clock, mapped to
this computer's clock by the smallest delay seen, allowed to drift by 1 ms per second
(`flightstack.wire.clock_offset`; lockstep: the simulator's clock), is dropped.

Watchdog: when no valid command from any leader has arrived for ``hold_s``, the follower flies
its unit's own controlled descent (`flightstack.control.descent`) on the vehicle's attitude,
rates and vertical speed, lands, disarms and exits. The vehicle's own offboard-loss failsafe
covers a dead follower. Everything the leaders act on from this unit (heartbeat, attitude, vertical
position, ESC rpm, gyros) is forwarded to them signed; a standby leader gets it only while it
announces itself (its heartbeat, at least every `STANDBY_HEARD_S`).

A relay's cost (real time): the follower wakes when a leader's datagram arrives and when a timer
it set is due (the heartbeat, a command whose simulated delay has passed while the leader is
quiet, the hold), never on a fixed tick. In each wake it reads both sockets dry, delivers every
command due within `DELIVERY_GRAIN_S` of now (the simulated Wi-Fi's delays are kept to a
millisecond, so that a command rides the wake of the next one instead of waking the follower a
second time), forwards it at once, and sends what goes to the leaders in one datagram. Of the
vehicle's frames it reads only those it acts on (heartbeat, acknowledgements, ESC reports, the
vehicle's clock) and checks their signatures; those it only passes on go unchanged and unread,
and their signature is checked once, by the leader that acts on them.
"""

from __future__ import annotations

import contextlib
import gc
import heapq
import json
import math
import os
import select
import socket
import struct
import sys
import time
from collections import Counter, deque
from dataclasses import dataclass, field

import numpy as np

from flightstack.control.descent import UnitDescent
from flightstack.control.failsafe import FAILSAFE_THRUST_FRACTION, failsafe_command
from flightstack.control.rotor_health import RotorMonitor
from flightstack.mission.faults import window_left_s
from flightstack.model.config import MarsConfig
from flightstack.model.thrust_curve import commands_to_forces, force_to_command
from flightstack.runtime.pacing import freeze_heap
from flightstack.runtime.scheduling import FOLLOWER_RT, set_realtime
from flightstack.wire.clock_offset import ClockOffset
from flightstack.wire.link import LinkModel
from flightstack.wire.ports import PortPlan
from flightstack.wire.protocol import (
    ACCEPTED,
    LEADER_SYSTEM_ID,
    MSG_ID_ESC_STATUS,
    STANDBY_SYSTEM_ID,
    CommandRejected,
    Frame,
    MotorCommand,
    RotorReport,
    SignatureVerifier,
    encode_rotor_report,
    frames_in,
    mavlink,
    new_encoder,
    pack,
    px4_custom_mode,
    read_motor_command,
)
from flightstack.wire.tlog import open_tlog
from follower.vehicle import Vehicle


@dataclass(frozen=True)
class FollowerOptions:
    ports: PortPlan = field(default_factory=PortPlan)
    key: bytes = b"\0" * 32
    link: LinkModel = field(default_factory=LinkModel)
    vehicle: str = "sim"  # "sim" (pymavlink), "mavsdk:URL" or "px4-dds[:NS[@DOMAIN]]"
    lockstep: bool = False
    hold_s: float = 0.3
    stale_limit_s: float = 0.1
    failsafe_thrust_fraction: float = FAILSAFE_THRUST_FRACTION
    leader_wait_s: float = 1.0  # lockstep: how long to wait for the leader's step
    tlog_path: str | None = None  # every MAVLink frame sent and received (leader and vehicle)
    standby_after_s: float = 0.05  # a standby's commands count once the primary is this quiet
    exit_at_s: float | None = None  # fault injection: vanish at this vehicle time
    link_bursts: tuple[tuple[float, float], ...] = ()  # fault: (from, duration) all lost
    link_stalls: tuple[tuple[float, float], ...] = ()  # fault: (from, duration) all held
    exit_when_landed: bool = True  # after a failsafe landing: disarm and end
    docking: bool = False  # NAMED_VALUE_INT (latch reports) on to a docking leader too; every
    # HIGHRES_IMU (the unit's gyros, for the leader's estimator) goes on in any flight


# what the follower passes on to the leaders, unread (their signatures are the leaders' to
# check): the unit's gyros every time, its own attitude and position every other time (50 Hz)
FORWARDED_ALWAYS = frozenset({mavlink.MAVLINK_MSG_ID_HIGHRES_IMU})
FORWARDED_HALF = frozenset({mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED})
GAP_S = 0.02  # no command for this long: the recent mean is applied instead of the last one
MEAN_WEIGHT = 0.04  # of each new command in the running mean (about 25 commands, 50 ms)
RECENT = 100  # the commands the mean is taken over (the older weigh 2 % together)
PERIOD_S = 0.002  # the pace of what the follower flies on its own (a gap's mean, its descent)
HEARTBEAT_S = 0.05  # to the leaders
# a command is delivered in the first wake within this of the time its simulated delay ends
DELIVERY_GRAIN_S = 0.001
STANDBY_HEARD_S = 2.0  # a standby that announced itself this recently gets the telemetry


class Follower:
    def __init__(self, cfg: MarsConfig, unit: int, opts: FollowerOptions) -> None:
        if not 0 <= unit < cfg.n_units:
            raise ValueError(f"--unit {unit}: the configuration has units 0..{cfg.n_units - 1}")
        self.cfg, self.unit, self.opts = cfg, unit, opts
        self.system_id = cfg.units[unit].system_id
        u = cfg.unit
        host = opts.ports.host
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((host, opts.ports.follower(unit)))
        except OSError as exc:
            self.sock.close()
            raise OSError(f"cannot listen for the leader on UDP {host}:"
                          f"{opts.ports.follower(unit)}: {exc}") from exc
        self.sock.setblocking(False)
        self.primary_addr = (host, opts.ports.leader)
        self.standby_addr = (host, opts.ports.standby_leader)
        self.mav = new_encoder(self.system_id, mavlink.MAV_COMP_ID_ONBOARD_COMPUTER, opts.key)
        self.verifier = SignatureVerifier(opts.key)
        self.tlog = open_tlog(opts.tlog_path)
        self.vehicle: Vehicle = self._vehicle()
        self.vehicle.tlog = self.tlog  # a backend with I/O of its own (MAVSDK) ignores it
        # the vehicle's frames this follower only passes on go unread and unchecked
        self.vehicle.unchecked = FORWARDED_ALWAYS | FORWARDED_HALF
        self.counts: Counter = Counter()
        # commands on the simulated link: (delivery time, order, command, its frame)
        self._queue: list[tuple[float, int, MotorCommand, bytes]] = []
        self._link = opts.link.channel()  # the simulated Wi-Fi from the leaders to here
        self._seq = 0
        self.current: MotorCommand | None = None
        self._current_frame = b""  # the leader's frame of it (relayed as it came)
        # the hot path's counts (the rest in ``counts``)
        self.received = self.delivered = self.forwarded = 0
        self.relayed = 0  # the leader's frames passed on as they came
        self.disarm_requested = False
        # the recent commands delivered (their mean is what a gap flies), and that mean
        self._recent: deque[tuple[float, ...]] = deque(maxlen=RECENT)
        self._gap_mean: list[float] = [u.f_min_n] * 4
        # fault windows on the link (bursts, stalls) are looked at only when there are any
        self._faulty_link = bool(opts.link_bursts or opts.link_stalls)
        self.last_valid_wall = -math.inf
        self.last_valid_sim = -math.inf
        self.latest_leader_stamp = -1
        self.failsafe = False
        self._last_hb = -math.inf
        self._running = True
        self.delays_ms: list[float] = []
        self.failsafe_controls = (failsafe_command(cfg, opts.failsafe_thrust_fraction),) * 4
        self._f_min, self._f_max, self._fac = u.f_min_n, u.f_max_n, u.thr_mdl_fac
        # the unit's rotors against what this follower sends its vehicle (no link between)
        self.monitor = RotorMonitor(4, u.k_f, u.rotor_speed_max_rps, 0.0, u.motor_tau_s, 0.002,
                                    u.f_min_n, to_force=self._forces)
        self.rotor_reports: list[dict[str, float]] = []
        self.descent = UnitDescent(cfg, unit)
        self.primary_last_wall = -math.inf  # the last valid command of the primary leader
        self.standby_heard_wall = -math.inf  # the standby's last announcement
        self.source = 0  # system id of the leader now obeyed (0: none yet)
        self.switches: list[dict[str, float]] = []
        self._leader_clock = ClockOffset()  # the leader's clock here (real time)
        self.landed = False
        self._gap = False  # not applying fresh leader commands (reported in the heartbeat)
        self._half: dict[int, int] = {}  # frames of each FORWARDED_HALF kind seen
        self._out: list[bytes] = []  # frames for the leaders, sent together after each wake
        # the vehicle's clock: its newest ODOMETRY's time and when that came (real time: the
        # clock runs on from there)
        self._vehicle_t = 0.0
        self._vehicle_t_wall = time.monotonic()

    def _vehicle(self) -> Vehicle:
        o = self.opts
        if o.vehicle == "sim":
            from follower.mavlink_vehicle import MavlinkVehicle

            return MavlinkVehicle(self.system_id, (o.ports.host, o.ports.vehicle(self.unit)),
                                  o.key)
        if o.vehicle.startswith("mavsdk:"):
            if o.lockstep:
                raise ValueError("--vehicle mavsdk: real time only (no lockstep through MAVSDK)")
            from follower.mavsdk_vehicle import MavsdkVehicle

            return MavsdkVehicle(self.system_id, o.vehicle[len("mavsdk:"):])
        if o.vehicle == "px4-dds" or o.vehicle.startswith("px4-dds:"):
            if o.lockstep:
                raise ValueError("--vehicle px4-dds: real time only (no lockstep through DDS)")
            from flightstack.wire.px4_msgs import parse_dds_target
            from follower.px4_dds_vehicle import Px4DdsVehicle

            target = parse_dds_target(o.vehicle[len("px4-dds:"):])
            return Px4DdsVehicle(self.system_id, self.unit, target, self.cfg.unit.thr_mdl_fac,
                                 self.mav)
        raise ValueError(f"--vehicle: expected 'sim', 'mavsdk:URL' or "
                         f"'px4-dds[:NAMESPACE[@DOMAIN]]', got {o.vehicle!r}")

    def stop(self) -> None:
        self._running = False

    def close(self) -> None:
        self.sock.close()
        self.vehicle.close()
        self.tlog.close()

    # -- leader side ------------------------------------------------------------------------

    def _receive_leader(self, now_wall: float) -> None:
        """Every datagram waiting from the leaders (lockstep's loop)."""
        while True:
            try:
                data = self.sock.recv(65535, socket.MSG_DONTWAIT)
            except (BlockingIOError, InterruptedError):
                return
            self._leader_datagram(data, now_wall)

    def _leader_datagram(self, data: bytes, now_wall: float) -> None:
        """One datagram from the leaders: each frame checked, commands queued on the simulated
        link."""
        frames = frames_in(data)
        if not frames:
            self.counts["refused_malformed"] += 1
        self.tlog.write_all([f.data for f in frames])
        for frame in frames:
            self._leader_frame(frame, now_wall)

    def _leader_frame(self, frame: Frame, now_wall: float) -> None:
        verdict = self.verifier.check(frame.data)
        if verdict is not ACCEPTED:
            self.counts[f"refused_{verdict.value}"] += 1
            return
        sender = frame.system
        if sender != LEADER_SYSTEM_ID:
            if sender != STANDBY_SYSTEM_ID:
                self.counts["refused_wrong_sender"] += 1
                return
            if frame.msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
                self.standby_heard_wall = now_wall  # a standby is there: it gets the telemetry
                return
            if now_wall - self.primary_last_wall < self.opts.standby_after_s:
                self.counts["refused_standby_while_primary"] += 1
                return
        if frame.msg_id == mavlink.MAVLINK_MSG_ID_COMMAND_LONG:
            if frame.msg is None:
                self.counts["refused_malformed"] += 1
            else:
                self._leader_command(frame.msg)
            return
        try:
            cmd = read_motor_command(frame, self.system_id)
        except CommandRejected as exc:
            self.counts[f"refused_{exc.reason}"] += 1
            return
        if self._faulty_link and self._in_burst():
            self.counts["dropped_burst"] += 1
            return
        self.received += 1
        if sender == LEADER_SYSTEM_ID:
            self.primary_last_wall = now_wall
        if sender != self.source:
            self._switched(sender, cmd)
        stamp_s = cmd.time_usec * 1e-6
        if cmd.time_usec > self.latest_leader_stamp:
            self.latest_leader_stamp = cmd.time_usec
        self._leader_clock.observe(now_wall, stamp_s)
        base = stamp_s if self.opts.lockstep else now_wall
        held = 0.0
        if self._faulty_link:
            held = window_left_s(self._vehicle_t, self.opts.link_stalls)
            if held > 0:
                self.counts["held_by_stall"] += 1
        delay = self._link.fate(base, held)
        self._seq += 1
        if delay is None:
            self.counts["dropped"] += 1
            return
        heapq.heappush(self._queue, (base + delay, self._seq, cmd, frame.data))
        self.delays_ms.append(delay * 1e3)

    def _switched(self, sender: int, cmd: MotorCommand) -> None:
        """Commands from another leader than before (the first, or a standby taking over)."""
        self.switches.append({"vehicle_time_s": self._vehicle_t,
                              "stamp_s": cmd.time_usec * 1e-6,
                              "from": self.source, "to": sender})
        if self.source:
            print(f"follower {self.unit}: now obeying leader {sender} (was "
                  f"{self.source})", file=sys.stderr, flush=True)
        self.source = sender

    def _in_burst(self) -> bool:
        return window_left_s(self._vehicle_t, self.opts.link_bursts) > 0

    def _leader_command(self, msg) -> None:
        if msg.command == mavlink.MAV_CMD_DO_SET_SERVO:
            self._servo(msg)
            return
        if msg.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and msg.param1 < 0.5:
            self.counts["disarm_requests"] += 1
            self.disarm_requested = True
            if self.vehicle.armed:
                try:
                    self.vehicle.arm(False)
                except TimeoutError:
                    self.counts["vehicle_timeouts"] += 1

    def _servo(self, msg) -> None:
        """``MAV_CMD_DO_SET_SERVO`` from the leader (a docking interface's ring) on to the
        vehicle, and the vehicle's answer back to the leaders as a COMMAND_ACK."""
        self.counts["servo_requests"] += 1
        command = getattr(self.vehicle, "command", None)
        if command is None:
            result = mavlink.MAV_RESULT_UNSUPPORTED
        else:
            try:
                result = command(mavlink.MAV_CMD_DO_SET_SERVO, (msg.param1, msg.param2),
                                 timeout_s=0.5)
            except TimeoutError:
                self.counts["vehicle_timeouts"] += 1
                result = mavlink.MAV_RESULT_FAILED
        self.counts["servo_accepted" if result == mavlink.MAV_RESULT_ACCEPTED
                    else "servo_refused"] += 1
        print(f"follower {self.unit}: servo {msg.param1:g} to {msg.param2:g} us: "
              f"{'accepted' if result == mavlink.MAV_RESULT_ACCEPTED else f'result {result}'}",
              file=sys.stderr, flush=True)
        self._to_leaders(pack(self.mav, mavlink.MAVLink_command_ack_message(
            mavlink.MAV_CMD_DO_SET_SERVO, result, 0, 0, msg.get_srcSystem(),
            msg.get_srcComponent())))

    def _deliver(self, now: float, vehicle_time_s: float, grain_s: float = 0.0) -> bool:
        """Commands whose simulated Wi-Fi delay ends by ``now + grain_s`` become current (if
        not stale); True when a new one did."""
        fresh = False
        queue = self._queue
        while queue and queue[0][0] <= now + grain_s + 1e-9:
            _, _, cmd, data = heapq.heappop(queue)
            # age on the leader's clock: lockstep, the simulator's (the vehicle's); real time,
            # mapped here by the smallest delay seen, allowed to drift (no vehicle clock is
            # assumed to match)
            age = vehicle_time_s - cmd.time_usec * 1e-6 if self.opts.lockstep else \
                self._leader_clock.age_s(now, cmd.time_usec * 1e-6)
            if age > self.opts.stale_limit_s:
                self.counts["refused_stale"] += 1
                continue
            current = self.current
            if current is not None and cmd.time_usec < current.time_usec:
                self.counts["superseded"] += 1  # reordered: a newer command is already applied
                continue
            self.current = cmd
            self._current_frame = data
            self._recent.append(cmd.controls)
            self.delivered += 1
            self.last_valid_wall = now
            self.last_valid_sim = vehicle_time_s
            fresh = True
        return fresh

    def _forces(self, controls) -> list[float]:
        """A unit's four commands as rotor forces."""
        return commands_to_forces(controls, self._f_min, self._f_max, self._fac)

    def _recent_mean(self) -> list[float]:
        """The running mean of the recent commands' forces (weight `MEAN_WEIGHT` for the newest;
        over the last `RECENT` commands, started at the oldest): what a gap and the unit's own
        descent fly on, worked out when they begin."""
        recent = iter(self._recent)
        mean = self._forces(next(recent))
        for controls in recent:
            f = self._forces(controls)
            mean = [m + MEAN_WEIGHT * (v - m) for m, v in zip(mean, f, strict=True)]
        return mean

    # -- vehicle side -----------------------------------------------------------------------

    def _forward(self, vehicle_time_s: float, now: float) -> None:
        """One command to the vehicle: the leader's newest, the recent mean in a gap, or the
        unit's own descent once the leader has been silent for ``hold_s``."""
        cmd = self.current
        quiet = vehicle_time_s - self.last_valid_sim if self.opts.lockstep else \
            now - self.last_valid_wall
        if self.disarm_requested:  # the leader ended the flight: nothing to hold
            cmd = None
        gap = cmd is not None and quiet > GAP_S
        if gap != self._gap:
            self._gap = gap
            if gap:
                self.counts["gaps"] += 1
                self._gap_mean = self._recent_mean()
            self._heartbeat(force=True)  # tell the leaders at once
        frame = None
        if cmd is not None and quiet > self.opts.hold_s:
            if not self.failsafe:
                self.failsafe = True
                self.counts["failsafe_entered"] += 1
                self.descent.start(np.asarray(self._gap_mean))
                print(f"follower {self.unit}: leader silent for {quiet:.2f} s: controlled "
                      "descent on the unit's own attitude", file=sys.stderr, flush=True)
            out = MotorCommand(self.system_id, cmd.time_usec, self._descent(vehicle_time_s))
        elif gap:
            # a gap: the mean of the recent commands, not the last one (whose torque may be a
            # correction meant for one period only)
            out = MotorCommand(self.system_id, cmd.time_usec, tuple(force_to_command(
                np.asarray(self._gap_mean), self._f_min, self._f_max, self._fac).tolist()))
        elif cmd is not None:
            if self.failsafe:
                self.counts["failsafe_left"] += 1
                self.descent = UnitDescent(self.cfg, self.unit)
                self.failsafe = False
            # the leader's command as it came (signed by the leader, for this unit), once: a
            # relay; sent again (lockstep's next step), it is signed here (a frame sent twice
            # is a replay to the vehicle)
            out, frame = cmd, self._current_frame or None
            self._current_frame = b""
            self.relayed += frame is not None
        else:
            out = MotorCommand(self.system_id, 0, (0.0, 0.0, 0.0, 0.0))
        vehicle = self.vehicle
        vehicle.send_motor_command(out, frame)
        self.forwarded += 1
        if vehicle.armed:
            self.monitor.commanded(vehicle_time_s, out.controls)
        # arming is control plane: it follows the first valid leader command at once
        elif self.received and not self.landed and self.counts["arm_attempts"] < 5 and \
                not self.disarm_requested:
            self._arm()

    def _descent(self, t_s: float) -> tuple[float, float, float, float]:
        """The unit's own controlled descent; open loop at the failsafe thrust without
        attitude telemetry. Landed: motors off, the vehicle disarmed, the follower done."""
        att = self.vehicle.latest.get("ATTITUDE_QUATERNION")
        if att is None:
            return self.failsafe_controls
        pos = self.vehicle.latest.get("LOCAL_POSITION_NED")
        out = self.descent.commands(
            t_s, [att.q1, att.q2, att.q3, att.q4], [att.rollspeed, att.pitchspeed, att.yawspeed],
            None if pos is None else float(pos.vz),
            None if pos is None else np.array([pos.vx, pos.vy, pos.vz]))
        if self.descent.landed and not self.landed:
            self.landed = True
            print(f"follower {self.unit}: failsafe descent landed: disarming",
                  file=sys.stderr, flush=True)
            try:
                self.vehicle.arm(False)
            except TimeoutError:
                self.counts["vehicle_timeouts"] += 1
            if self.opts.exit_when_landed:
                self._running = False
        return out

    def _arm(self) -> None:
        self.counts["arm_attempts"] += 1
        try:
            if self.vehicle.arm(True):
                self.vehicle.send_motor_command(
                    self.current or MotorCommand(self.system_id, 0, (0.0, 0.0, 0.0, 0.0)))
                if self.vehicle.set_offboard():
                    print(f"follower {self.unit}: vehicle armed, offboard", file=sys.stderr,
                          flush=True)
        except TimeoutError:
            self.counts["vehicle_timeouts"] += 1

    def _heartbeat(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last_hb < HEARTBEAT_S:
            return
        self._last_hb = now
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.vehicle.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        mode = self.vehicle.main_mode or 0
        # critical: not applying the leader's commands (a gap, or its own descent)
        status = mavlink.MAV_STATE_CRITICAL if self.failsafe or self._gap else \
            mavlink.MAV_STATE_ACTIVE
        hb = mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, base,
            px4_custom_mode(mode), status, 3)
        self._to_leaders(pack(self.mav, hb))

    def _to_leaders(self, frame: bytes) -> None:
        """Queue a frame for the leaders (`_flush_leaders` sends what is queued)."""
        self.tlog.write(frame)
        self._out.append(frame)

    def _flush_leaders(self) -> None:
        """What is queued for the leaders, in one datagram to each: the primary, and a standby
        that announced itself lately."""
        if not self._out:
            return
        data = b"".join(self._out)
        self._out.clear()
        with contextlib.suppress(OSError):
            self.sock.sendto(data, self.primary_addr)
        if time.monotonic() - self.standby_heard_wall < STANDBY_HEARD_S:
            with contextlib.suppress(OSError):
                self.sock.sendto(data, self.standby_addr)

    def _relayed(self, frame: Frame) -> bytes:
        """A vehicle frame for the leaders: unchanged when the vehicle signs with the flight
        key (a MAVLink router passes such frames on as they are), otherwise packed and signed
        here."""
        if self.vehicle.signs_frames:
            return frame.data
        return pack(self.mav, frame.msg)

    def _vehicle_clock(self, t_us: int) -> None:
        self._vehicle_t = t_us * 1e-6
        self._vehicle_t_wall = time.monotonic()
        if self.opts.exit_at_s is not None and self._vehicle_t >= self.opts.exit_at_s:
            print(f"follower {self.unit}: fault injection: exiting at {self._vehicle_t:.3f} s",
                  file=sys.stderr, flush=True)
            os._exit(3)

    def _on_vehicle(self, frame: Frame) -> None:
        """A frame from the vehicle: passed on to the leaders, or acted on here."""
        kind = frame.msg_id
        if kind in FORWARDED_ALWAYS or (kind == mavlink.MAVLINK_MSG_ID_NAMED_VALUE_INT
                                        and self.opts.docking):
            self._to_leaders(self._relayed(frame))
        elif kind in FORWARDED_HALF:
            self._half[kind] = n = self._half.get(kind, 0) + 1
            if n % 2:
                self._to_leaders(self._relayed(frame))
        elif kind == mavlink.MAVLINK_MSG_ID_ODOMETRY:
            f = frame.fields()
            t_us = int(f[0]) if f is not None else getattr(frame.msg, "time_usec", None)
            if t_us is not None:
                self._vehicle_clock(t_us)
        elif kind == MSG_ID_ESC_STATUS and self.vehicle.armed:  # its own rotors, judged here
            f = frame.fields()
            if f is None:
                return
            t_us, rpm = f[0], f[1:5]
            t = t_us * 1e-6
            known = set(self.monitor.failed)
            for failure in self.monitor.observe(0, rpm, t):
                motor = failure.rotor + 1
                if failure.rotor not in known:
                    print(f"follower {self.unit}: motor {motor} not following its command "
                          f"({100 * failure.speed_fraction:.0f} % of top speed)",
                          file=sys.stderr, flush=True)
                    self.rotor_reports.append({"motor": motor, "time_s": t})
                self._to_leaders(encode_rotor_report(self.mav, RotorReport(
                    t_us, motor, failure.force_n, failure.speed_fraction)))

    def _drain_vehicle(self) -> list[Frame]:
        """Everything the vehicle has sent, acted on or queued for the leaders."""
        frames = self.vehicle.receive(0.0)
        for frame in frames:
            self._on_vehicle(frame)
        return frames

    # -- loops ------------------------------------------------------------------------------

    def run(self) -> dict[str, object]:
        print(f"follower {self.unit}: system id {self.system_id}, leader -> "
              f"{self.opts.ports.follower(self.unit)}, vehicle {self.opts.vehicle}",
              file=sys.stderr, flush=True)
        self.vehicle.wait_for("HEARTBEAT", 60.0)
        freeze_heap()  # no 100 ms collector pause in the forwarding loop
        gc.disable()  # nor any other: the loop makes no reference cycles
        try:
            if self.opts.lockstep:
                self._run_lockstep()
            else:
                self.scheduling = set_realtime(FOLLOWER_RT, fallback_niceness=0)
                self._run_realtime()
        finally:
            gc.enable()
        return self.summary()

    def _run_realtime(self) -> None:
        """Each round waits in one system call for the leaders' next datagram, at most a period
        (the socket's own receive timeout): the follower wakes once per command while the
        leader speaks, and every period when it flies on its own or is not commanded yet.
        Then it reads the vehicle dry, delivers what the link has delivered, forwards it, and
        sends the leaders what is queued for them."""
        sock = self.sock
        sock.setblocking(True)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO,
                        struct.pack("@ll", 0, round(PERIOD_S * 1e6)))
        while self._running:
            try:
                data = sock.recv(65535)
            except (BlockingIOError, InterruptedError):  # the period passed in silence
                data = None
            now = time.monotonic()
            if data is not None:
                self._leader_datagram(data, now)
            self._drain_vehicle()
            vehicle_t = self._vehicle_t + (now - self._vehicle_t_wall)
            if self._deliver(now, vehicle_t, DELIVERY_GRAIN_S) or (
                    self.current is not None and (
                        self._gap or self.failsafe or now - self.last_valid_wall > GAP_S)):
                self._forward(vehicle_t, now)
            if now - self._last_hb >= HEARTBEAT_S:
                self._heartbeat()
            if self._out:
                self._flush_leaders()

    def _run_lockstep(self) -> None:
        last_step = -1
        self._missed = 0  # steps in a row the leader did not answer
        while self._running:
            r, _, _ = select.select([self.sock, self.vehicle.fileno()], [], [], 0.05)
            if self.sock in r:
                self._receive_leader(time.monotonic())
            new_step = None
            if self.vehicle.fileno() in r:
                for frame in self._drain_vehicle():
                    # every announcement of a step is answered (the simulator re-announces
                    # the current step when it starts or waited too long)
                    if frame.msg_id == mavlink.MAVLINK_MSG_ID_ODOMETRY:
                        t_us = round(self._vehicle_t * 1e6)
                        if t_us >= last_step:
                            new_step = t_us
            self._heartbeat()
            self._flush_leaders()
            if new_step is None:
                continue
            last_step = new_step
            # the leader answers every step: wait for its command for this one (briefly once
            # the leader has missed steps: a dead leader must not stall the simulation)
            wait = self.opts.leader_wait_s if self._missed == 0 else \
                0.005 if self._missed < 50 else 0.0005
            deadline = time.monotonic() + wait
            while self.latest_leader_stamp < new_step and time.monotonic() < deadline \
                    and self._running:
                r, _, _ = select.select([self.sock], [], [], 0.01)
                if r:
                    self._receive_leader(time.monotonic())
                self._heartbeat()
                self._flush_leaders()
            self._missed = 0 if self.latest_leader_stamp >= new_step else self._missed + 1
            t = new_step * 1e-6
            self._deliver(t, t)
            if self.received:
                self._forward(t, time.monotonic())
            self._flush_leaders()

    def summary(self) -> dict[str, object]:
        d = dict(self.counts)
        d.update({k: v for k, v in (("received", self.received), ("delivered", self.delivered),
                                    ("forwarded", self.forwarded), ("relayed", self.relayed))
                  if v})
        d["unit"] = self.unit
        d["vehicle"] = self.opts.vehicle
        d["mean_delay_ms"] = sum(self.delays_ms) / len(self.delays_ms) if self.delays_ms else 0.0
        d["leader_switches"] = self.switches
        d["failsafe_landed"] = self.landed
        d["rotor_failures"] = self.rotor_reports
        d["vehicle_io"] = dict(self.vehicle.counts)  # its own backend's counts
        if self.opts.tlog_path:
            d["tlog"] = self.opts.tlog_path
            d["tlog_frames"] = self.tlog.frames
        return d


def print_summary(summary: dict[str, object]) -> None:
    print(json.dumps(summary), flush=True)
