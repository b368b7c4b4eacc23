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
position, ESC rpm) is forwarded to them signed.
"""

from __future__ import annotations

import contextlib
import heapq
import json
import math
import os
import select
import socket
import sys
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from flightstack.control.descent import UnitDescent
from flightstack.control.failsafe import FAILSAFE_THRUST_FRACTION, failsafe_command
from flightstack.control.rotor_health import RotorMonitor
from flightstack.mission.faults import window_left_s
from flightstack.model.config import MarsConfig
from flightstack.model.thrust_curve import command_to_force, force_to_command
from flightstack.runtime.pacing import Pacer, freeze_heap
from flightstack.runtime.scheduling import FOLLOWER_RT, set_realtime
from flightstack.wire.clock_offset import ClockOffset
from flightstack.wire.link import LinkModel
from flightstack.wire.ports import PortPlan
from flightstack.wire.protocol import (
    LEADER_SYSTEM_ID,
    STANDBY_SYSTEM_ID,
    CommandRejected,
    FrameDecoder,
    MotorCommand,
    RotorReport,
    SignatureVerifier,
    Verdict,
    encode_rotor_report,
    mavlink,
    new_encoder,
    pack,
    parse_motor_command,
    px4_custom_mode,
)
from flightstack.wire.tlog import open_tlog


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


FORWARDED = ("ATTITUDE_QUATERNION", "LOCAL_POSITION_NED")  # every other one: 50 Hz
GAP_S = 0.02  # no command for this long: the recent mean is applied instead of the last one
MEAN_WEIGHT = 0.04  # of each new command in the running mean (about 25 commands, 50 ms)


class Follower:
    def __init__(self, cfg: MarsConfig, unit: int, opts: FollowerOptions) -> None:
        if not 0 <= unit < cfg.n_units:
            raise ValueError(f"--unit {unit}: the configuration has units 0..{cfg.n_units - 1}")
        self.cfg, self.unit, self.opts = cfg, unit, opts
        self.system_id = cfg.units[unit].system_id
        host = opts.ports.host
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((host, opts.ports.follower(unit)))
        except OSError as exc:
            self.sock.close()
            raise OSError(f"cannot listen for the leader on UDP {host}:"
                          f"{opts.ports.follower(unit)}: {exc}") from exc
        self.sock.setblocking(False)
        self.leader_addrs = [(host, opts.ports.leader), (host, opts.ports.standby_leader)]
        self.mav = new_encoder(self.system_id, mavlink.MAV_COMP_ID_ONBOARD_COMPUTER, opts.key)
        self.decoder = FrameDecoder()
        self.verifier = SignatureVerifier(opts.key)
        self.tlog = open_tlog(opts.tlog_path)
        self.vehicle = self._vehicle()
        if hasattr(self.vehicle, "tlog"):  # MAVSDK does its own I/O: only the leader side
            self.vehicle.tlog = self.tlog
        self.counts: Counter = Counter()
        self._queue: list[tuple[float, int, MotorCommand]] = []
        self._link = opts.link.channel()  # the simulated Wi-Fi from the leaders to here
        self._seq = 0
        self.current: MotorCommand | None = None
        self.last_valid_wall = -math.inf
        self.last_valid_sim = -math.inf
        self.latest_leader_stamp = -1
        self.failsafe = False
        self._last_hb = -math.inf
        self._running = True
        self.delays_ms: list[float] = []
        self.failsafe_controls = (failsafe_command(cfg, opts.failsafe_thrust_fraction),) * 4
        u = cfg.unit
        # the unit's rotors against what this follower sends its vehicle (no link between)
        self.monitor = RotorMonitor(4, u.k_f, u.rotor_speed_max_rps, 0.0, u.motor_tau_s, 0.002,
                                    u.f_min_n)
        self.rotor_reports: list[dict[str, float]] = []
        self.descent = UnitDescent(cfg, unit)
        self._mean_forces: np.ndarray | None = None  # running mean of the delivered commands
        self.primary_last_wall = -math.inf  # the last valid command of the primary leader
        self.source = 0  # system id of the leader now obeyed (0: none yet)
        self.switches: list[dict[str, float]] = []
        self._leader_clock = ClockOffset()  # the leader's clock here (real time)
        self.landed = False
        self._gap = False  # not applying fresh leader commands (reported in the heartbeat)
        self._forwarded: dict[str, int] = {}
        # the simulated vehicle signs with the flight key and its frames are verified on
        # arrival: they can go on to the leaders unchanged
        self._vehicle_signs = bool(getattr(self.vehicle, "verifies_signatures", False))
        self._vehicle_t = 0.0

    def _vehicle(self):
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
            return Px4DdsVehicle(self.system_id, self.unit, target, self.cfg.unit.thr_mdl_fac)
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
        while True:
            try:
                data, _ = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            frames = list(self.decoder.decode_datagram(data))
            if not frames:
                self.counts["refused_malformed"] += 1
            for frame, msg in frames:
                self.tlog.write(frame)
                if msg is None:
                    self.counts["refused_malformed"] += 1
                    continue
                verdict = self.verifier.check(frame)
                if verdict is not Verdict.ACCEPTED:
                    self.counts[f"refused_{verdict.value}"] += 1
                    continue
                sender = msg.get_srcSystem()
                if sender not in (LEADER_SYSTEM_ID, STANDBY_SYSTEM_ID):
                    self.counts["refused_wrong_sender"] += 1
                    continue
                if sender == STANDBY_SYSTEM_ID and \
                        now_wall - self.primary_last_wall < self.opts.standby_after_s:
                    self.counts["refused_standby_while_primary"] += 1
                    continue
                if msg.get_type() == "COMMAND_LONG":
                    self._leader_command(msg)
                    continue
                try:
                    cmd = parse_motor_command(msg, self.system_id)
                except CommandRejected as exc:
                    self.counts[f"refused_{exc.reason}"] += 1
                    continue
                if self._in_burst():
                    self.counts["dropped_burst"] += 1
                    continue
                self.counts["received"] += 1
                if sender == LEADER_SYSTEM_ID:
                    self.primary_last_wall = now_wall
                if sender != self.source:
                    self.switches.append({"vehicle_time_s": self._vehicle_t,
                                          "stamp_s": cmd.time_usec * 1e-6,
                                          "from": self.source, "to": sender})
                    if self.source:
                        print(f"follower {self.unit}: now obeying leader {sender} (was "
                              f"{self.source})", file=sys.stderr, flush=True)
                    self.source = sender
                self.latest_leader_stamp = max(self.latest_leader_stamp, cmd.time_usec)
                self._leader_clock.observe(now_wall, cmd.time_usec * 1e-6)
                base = cmd.time_usec * 1e-6 if self.opts.lockstep else now_wall
                held = window_left_s(self._vehicle_t, self.opts.link_stalls) \
                    if self.opts.link_stalls else 0.0
                if held > 0:
                    self.counts["held_by_stall"] += 1
                delay = self._link.fate(base, held)
                self._seq += 1
                if delay is None:
                    self.counts["dropped"] += 1
                    continue
                heapq.heappush(self._queue, (base + delay, self._seq, cmd))
                self.delays_ms.append(delay * 1e3)

    def _in_burst(self) -> bool:
        return window_left_s(self._vehicle_t, self.opts.link_bursts) > 0

    def _leader_command(self, msg) -> None:
        if msg.command == mavlink.MAV_CMD_DO_SET_SERVO:
            self._servo(msg)
            return
        if msg.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and msg.param1 < 0.5:
            self.counts["disarm_requests"] += 1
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

    def _deliver(self, now: float, vehicle_time_s: float) -> None:
        """Commands whose simulated Wi-Fi delay has passed become current (if not stale)."""
        while self._queue and self._queue[0][0] <= now + 1e-9:
            _, _, cmd = heapq.heappop(self._queue)
            # age on the leader's clock: lockstep, the simulator's (the vehicle's); real time,
            # mapped here by the smallest delay seen, allowed to drift (no vehicle clock is
            # assumed to match)
            age = vehicle_time_s - cmd.time_usec * 1e-6 if self.opts.lockstep else \
                self._leader_clock.age_s(time.monotonic(), cmd.time_usec * 1e-6)
            if age > self.opts.stale_limit_s:
                self.counts["refused_stale"] += 1
                continue
            if self.current is not None and cmd.time_usec < self.current.time_usec:
                self.counts["superseded"] += 1  # reordered: a newer command is already applied
                continue
            self.current = cmd
            u = self.cfg.unit
            f = command_to_force(np.asarray(cmd.controls), u.f_min_n, u.f_max_n, u.thr_mdl_fac)
            self._mean_forces = f if self._mean_forces is None else \
                self._mean_forces + MEAN_WEIGHT * (f - self._mean_forces)
            self.counts["delivered"] += 1
            self.last_valid_wall = time.monotonic()
            self.last_valid_sim = vehicle_time_s

    # -- vehicle side -----------------------------------------------------------------------

    def _forward(self, vehicle_time_s: float) -> None:
        cmd = self.current
        quiet = (vehicle_time_s - self.last_valid_sim if self.opts.lockstep
                 else time.monotonic() - self.last_valid_wall)
        if self.counts["disarm_requests"]:  # the leader ended the flight: nothing to hold
            cmd = None
        gap = cmd is not None and quiet > GAP_S
        if gap != self._gap:
            self._gap = gap
            self.counts["gaps"] += gap
            self._heartbeat(force=True)  # tell the leaders at once
        if cmd is not None and quiet > self.opts.hold_s:
            if not self.failsafe:
                self.failsafe = True
                self.counts["failsafe_entered"] += 1
                self.descent.start(self._mean_forces)
                print(f"follower {self.unit}: leader silent for {quiet:.2f} s: controlled "
                      "descent on the unit's own attitude", file=sys.stderr, flush=True)
            out = MotorCommand(self.system_id, cmd.time_usec, self._descent(vehicle_time_s))
        elif gap:
            # a gap: the mean of the recent commands, not the last one (whose torque may be a
            # correction meant for one period only)
            out = MotorCommand(self.system_id, cmd.time_usec, tuple(float(c) for c in
                               force_to_command(self._mean_forces, self.cfg.unit.f_min_n,
                                                self.cfg.unit.f_max_n,
                                                self.cfg.unit.thr_mdl_fac)))
        elif cmd is not None:
            if self.failsafe:
                self.counts["failsafe_left"] += 1
                self.descent = UnitDescent(self.cfg, self.unit)
            self.failsafe = False
            out = cmd
        else:
            out = MotorCommand(self.system_id, 0, (0.0, 0.0, 0.0, 0.0))
        self.vehicle.send_motor_command(out)
        self.counts["forwarded"] += 1
        u = self.cfg.unit
        if self.vehicle.armed:
            self.monitor.commanded(vehicle_time_s, command_to_force(
                np.asarray(out.controls), u.f_min_n, u.f_max_n, u.thr_mdl_fac))
        # arming is control plane: it follows the first valid leader command at once
        if self.counts["received"] and not self.vehicle.armed and not self.landed \
                and self.counts["arm_attempts"] < 5 and not self.counts["disarm_requests"]:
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
        if not force and now - self._last_hb < 0.05:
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
        self.tlog.write(frame)
        for addr in self.leader_addrs:
            with contextlib.suppress(OSError):
                self.sock.sendto(frame, addr)

    def _relayed(self, msg) -> bytes:
        """A vehicle message as a frame for the leaders: unchanged when the vehicle signed it
        with the flight key (checked on arrival: a MAVLink router passes such frames on as
        they are), otherwise packed and signed here."""
        if self._vehicle_signs:
            return bytes(msg.get_msgbuf())
        return pack(self.mav, msg)

    def _on_vehicle(self, msg) -> None:
        """Telemetry the leaders act on goes on to them, signed by this follower."""
        kind = msg.get_type()
        if kind == "ODOMETRY":
            self._vehicle_t = msg.time_usec * 1e-6
            if self.opts.exit_at_s is not None and self._vehicle_t >= self.opts.exit_at_s:
                print(f"follower {self.unit}: fault injection: exiting at {self._vehicle_t:.3f} s",
                      file=sys.stderr, flush=True)
                os._exit(3)
        elif kind == "HIGHRES_IMU" or (kind == "NAMED_VALUE_INT" and self.opts.docking):
            self._to_leaders(self._relayed(msg))
        elif kind in FORWARDED:
            self._forwarded[kind] = n = self._forwarded.get(kind, 0) + 1
            if n % 2:
                self._to_leaders(self._relayed(msg))
        elif kind == "ESC_STATUS" and self.vehicle.armed:  # its own rotors, judged here
            t = msg.time_usec * 1e-6
            known = set(self.monitor.failed)
            for failure in self.monitor.observe(0, msg.rpm, t):
                motor = failure.rotor + 1
                if failure.rotor not in known:
                    print(f"follower {self.unit}: motor {motor} not following its command "
                          f"({100 * failure.speed_fraction:.0f} % of top speed)",
                          file=sys.stderr, flush=True)
                    self.rotor_reports.append({"motor": motor, "time_s": t})
                self._to_leaders(encode_rotor_report(self.mav, RotorReport(
                    msg.time_usec, motor, failure.force_n, failure.speed_fraction)))

    # -- loops ------------------------------------------------------------------------------

    def run(self) -> dict[str, object]:
        print(f"follower {self.unit}: system id {self.system_id}, leader -> "
              f"{self.opts.ports.follower(self.unit)}, vehicle {self.opts.vehicle}",
              file=sys.stderr, flush=True)
        self.vehicle.wait_for("HEARTBEAT", 60.0)
        freeze_heap()  # no 100 ms collector pause in the forwarding loop
        if self.opts.lockstep:
            self._run_lockstep()
        else:
            self.scheduling = set_realtime(FOLLOWER_RT, fallback_niceness=0)
            self._run_realtime()
        return self.summary()

    def _vehicle_time(self) -> float:
        odo = self.vehicle.latest.get("ODOMETRY")
        return odo.time_usec * 1e-6 if odo is not None else 0.0

    def _run_realtime(self) -> None:
        pacer = Pacer(0.002, max_lag_s=0.1)
        try:  # wait on both sockets, read only what is ready
            vehicle_fd: int | None = self.vehicle.fileno()
        except OSError:  # a vehicle without a socket (MAVSDK, DDS): polled every round
            vehicle_fd = None
        watched = [self.sock] if vehicle_fd is None else [self.sock, vehicle_fd]
        while self._running:
            r, _, _ = select.select(watched, [], [], pacer.remaining_s())
            now = time.monotonic()
            if self.sock in r:
                self._receive_leader(now)
            if vehicle_fd is None or vehicle_fd in r:
                for msg in self.vehicle.poll(0.0):
                    self._on_vehicle(msg)
            if pacer.due() is not None:
                self._deliver(now, self._vehicle_time())
                if self.counts["received"]:
                    self._forward(self._vehicle_time())
            self._heartbeat()

    def _run_lockstep(self) -> None:
        last_step = -1
        self._missed = 0  # steps in a row the leader did not answer
        while self._running:
            r, _, _ = select.select([self.sock, self.vehicle.fileno()], [], [], 0.05)
            if self.sock in r:
                self._receive_leader(time.monotonic())
            new_step = None
            if self.vehicle.fileno() in r:
                for msg in self.vehicle.poll(0.0):
                    self._on_vehicle(msg)
                    # every announcement of a step is answered (the simulator re-announces
                    # the current step when it starts or waited too long)
                    if msg.get_type() == "ODOMETRY" and msg.time_usec >= last_step:
                        new_step = msg.time_usec
            self._heartbeat()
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
            self._missed = 0 if self.latest_leader_stamp >= new_step else self._missed + 1
            t = new_step * 1e-6
            self._deliver(t, t)
            if self.counts["received"]:
                self._forward(t)

    def summary(self) -> dict[str, object]:
        d = dict(self.counts)
        d["unit"] = self.unit
        d["vehicle"] = self.opts.vehicle
        d["mean_delay_ms"] = sum(self.delays_ms) / len(self.delays_ms) if self.delays_ms else 0.0
        d["leader_switches"] = self.switches
        d["failsafe_landed"] = self.landed
        d["rotor_failures"] = self.rotor_reports
        d["vehicle_io"] = dict(getattr(self.vehicle, "counts", {}))  # its own backend's counts
        if self.opts.tlog_path:
            d["tlog"] = self.opts.tlog_path
            d["tlog_frames"] = self.tlog.frames
        return d


def print_summary(summary: dict[str, object]) -> None:
    print(json.dumps(summary), flush=True)
