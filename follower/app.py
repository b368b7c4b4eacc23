"""The follower of one unit: leader commands in, checked, through the simulated Wi-Fi link, out to
its vehicle; heartbeats back to the leader.

Checks, in order: MAVLink 2 signature with the shared key (unsigned, badly signed and replayed
packets are refused and counted), target system, finite values in [0, 1], then staleness (a
command whose state is older than ``stale_limit_s`` of vehicle time is not applied).

Watchdog: when no valid leader command has arrived for ``hold_s``, the follower stops holding
the last command and commands its failsafe: every motor at ``failsafe_thrust_fraction`` of the
unit's hover share, an open-loop descent (a lone unit cannot stabilise a docked assembly; see
the README). The vehicle's own offboard-loss failsafe covers a dead follower.
"""

from __future__ import annotations

import contextlib
import heapq
import json
import math
import select
import socket
import sys
import time
from collections import Counter
from dataclasses import dataclass, field

from flightstack.config import MarsConfig
from flightstack.failsafe import FAILSAFE_THRUST_FRACTION, failsafe_command
from flightstack.link import LinkModel
from flightstack.pacing import Pacer
from flightstack.ports import PortPlan
from flightstack.protocol import (
    CommandRejected,
    FrameDecoder,
    MotorCommand,
    SignatureVerifier,
    Verdict,
    mavlink,
    new_encoder,
    pack,
    parse_motor_command,
    px4_custom_mode,
)
from flightstack.tlog import open_tlog


@dataclass(frozen=True)
class FollowerOptions:
    ports: PortPlan = field(default_factory=PortPlan)
    key: bytes = b"\0" * 32
    link: LinkModel = field(default_factory=LinkModel)
    vehicle: str = "sim"  # "sim" (pymavlink) or "mavsdk:URL"
    lockstep: bool = False
    hold_s: float = 0.3
    stale_limit_s: float = 0.1
    failsafe_thrust_fraction: float = FAILSAFE_THRUST_FRACTION
    leader_wait_s: float = 1.0  # lockstep: how long to wait for the leader's step
    tlog_path: str | None = None  # every MAVLink frame sent and received (leader and vehicle)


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
        self.leader_addr = (host, opts.ports.leader)
        self.mav = new_encoder(self.system_id, mavlink.MAV_COMP_ID_ONBOARD_COMPUTER)
        self.decoder = FrameDecoder()
        self.verifier = SignatureVerifier(opts.key)
        self.tlog = open_tlog(opts.tlog_path)
        self.vehicle = self._vehicle()
        if hasattr(self.vehicle, "tlog"):  # MAVSDK does its own I/O: only the leader side
            self.vehicle.tlog = self.tlog
        self.counts: Counter = Counter()
        self._queue: list[tuple[float, int, MotorCommand]] = []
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

    def _vehicle(self):
        o = self.opts
        if o.vehicle == "sim":
            from follower.mavlink_vehicle import MavlinkVehicle

            return MavlinkVehicle(self.system_id, (o.ports.host, o.ports.vehicle(self.unit)))
        if o.vehicle.startswith("mavsdk:"):
            if o.lockstep:
                raise ValueError("--vehicle mavsdk: real time only (no lockstep through MAVSDK)")
            from follower.mavsdk_vehicle import MavsdkVehicle

            return MavsdkVehicle(self.system_id, o.vehicle[len("mavsdk:"):])
        raise ValueError(f"--vehicle: expected 'sim' or 'mavsdk:URL', got {o.vehicle!r}")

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
                if msg.get_type() == "COMMAND_LONG":
                    self._leader_command(msg)
                    continue
                try:
                    cmd = parse_motor_command(msg, self.system_id)
                except CommandRejected as exc:
                    self.counts[f"refused_{exc.reason}"] += 1
                    continue
                self.counts["received"] += 1
                self.latest_leader_stamp = max(self.latest_leader_stamp, cmd.time_usec)
                delay = self.opts.link.fate(self._seq)
                self._seq += 1
                if delay is None:
                    self.counts["dropped"] += 1
                    continue
                base = cmd.time_usec * 1e-6 if self.opts.lockstep else now_wall
                heapq.heappush(self._queue, (base + delay, self._seq, cmd))
                self.delays_ms.append(delay * 1e3)

    def _leader_command(self, msg) -> None:
        if msg.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and msg.param1 < 0.5:
            self.counts["disarm_requests"] += 1
            if self.vehicle.armed:
                try:
                    self.vehicle.arm(False)
                except TimeoutError:
                    self.counts["vehicle_timeouts"] += 1

    def _deliver(self, now: float, vehicle_time_s: float) -> None:
        """Commands whose simulated Wi-Fi delay has passed become current (if not stale)."""
        while self._queue and self._queue[0][0] <= now + 1e-9:
            _, _, cmd = heapq.heappop(self._queue)
            if vehicle_time_s - cmd.time_usec * 1e-6 > self.opts.stale_limit_s:
                self.counts["refused_stale"] += 1
                continue
            if self.current is not None and cmd.time_usec < self.current.time_usec:
                self.counts["superseded"] += 1  # reordered: a newer command is already applied
                continue
            self.current = cmd
            self.counts["delivered"] += 1
            self.last_valid_wall = time.monotonic()
            self.last_valid_sim = vehicle_time_s

    # -- vehicle side -----------------------------------------------------------------------

    def _forward(self, vehicle_time_s: float) -> None:
        cmd = self.current
        quiet = (vehicle_time_s - self.last_valid_sim if self.opts.lockstep
                 else time.monotonic() - self.last_valid_wall)
        if cmd is not None and quiet > self.opts.hold_s:
            if not self.failsafe:
                self.failsafe = True
                self.counts["failsafe_entered"] += 1
                print(f"follower {self.unit}: leader silent for {quiet:.2f} s: failsafe descent",
                      file=sys.stderr, flush=True)
            out = MotorCommand(self.system_id, cmd.time_usec, self.failsafe_controls)
        elif cmd is not None:
            self.failsafe = False
            out = cmd
        else:
            out = MotorCommand(self.system_id, 0, (0.0, 0.0, 0.0, 0.0))
        self.vehicle.send_motor_command(out)
        self.counts["forwarded"] += 1
        # arming is control plane: it follows the first valid leader command at once
        if self.counts["received"] and not self.vehicle.armed \
                and self.counts["arm_attempts"] < 5 and not self.counts["disarm_requests"]:
            self._arm()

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

    def _heartbeat(self) -> None:
        now = time.monotonic()
        if now - self._last_hb < 0.05:
            return
        self._last_hb = now
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.vehicle.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        mode = self.vehicle.main_mode or 0
        status = mavlink.MAV_STATE_CRITICAL if self.failsafe else mavlink.MAV_STATE_ACTIVE
        hb = mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, base,
            px4_custom_mode(mode), status, 3)
        frame = pack(self.mav, hb)
        self.tlog.write(frame)
        with contextlib.suppress(OSError):
            self.sock.sendto(frame, self.leader_addr)

    # -- loops ------------------------------------------------------------------------------

    def run(self) -> dict[str, object]:
        print(f"follower {self.unit}: system id {self.system_id}, leader -> "
              f"{self.opts.ports.follower(self.unit)}, vehicle {self.opts.vehicle}",
              file=sys.stderr, flush=True)
        self.vehicle.wait_for("HEARTBEAT", 60.0)
        if self.opts.lockstep:
            self._run_lockstep()
        else:
            self._run_realtime()
        return self.summary()

    def _vehicle_time(self) -> float:
        odo = self.vehicle.latest.get("ODOMETRY")
        return odo.time_usec * 1e-6 if odo is not None else 0.0

    def _run_realtime(self) -> None:
        pacer = Pacer(0.002, max_lag_s=0.1)
        while self._running:
            r, _, _ = select.select([self.sock], [], [], pacer.remaining_s())
            now = time.monotonic()
            if r:
                self._receive_leader(now)
            self.vehicle.poll(0.0)
            if pacer.due() is not None:
                self._deliver(now, self._vehicle_time())
                if self.counts["received"]:
                    self._forward(self._vehicle_time())
            self._heartbeat()

    def _run_lockstep(self) -> None:
        last_step = -1
        while self._running:
            r, _, _ = select.select([self.sock, self.vehicle.fileno()], [], [], 0.05)
            if self.sock in r:
                self._receive_leader(time.monotonic())
            new_step = None
            if self.vehicle.fileno() in r:
                for msg in self.vehicle.poll(0.0):
                    # every announcement of a step is answered (the simulator re-announces
                    # the current step when it starts or waited too long)
                    if msg.get_type() == "ODOMETRY" and msg.time_usec >= last_step:
                        new_step = msg.time_usec
            self._heartbeat()
            if new_step is None:
                continue
            last_step = new_step
            # the leader answers every step: wait for its command for this one
            deadline = time.monotonic() + self.opts.leader_wait_s
            while self.latest_leader_stamp < new_step and time.monotonic() < deadline \
                    and self._running:
                r, _, _ = select.select([self.sock], [], [], 0.01)
                if r:
                    self._receive_leader(time.monotonic())
                self._heartbeat()
            t = new_step * 1e-6
            self._deliver(t, t)
            if self.counts["received"]:
                self._forward(t)

    def summary(self) -> dict[str, object]:
        d = dict(self.counts)
        d["unit"] = self.unit
        d["vehicle"] = self.opts.vehicle
        d["mean_delay_ms"] = sum(self.delays_ms) / len(self.delays_ms) if self.delays_ms else 0.0
        if self.opts.tlog_path:
            d["tlog"] = self.opts.tlog_path
            d["tlog_frames"] = self.tlog.frames
        return d


def print_summary(summary: dict[str, object]) -> None:
    print(json.dumps(summary), flush=True)
