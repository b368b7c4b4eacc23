"""A unit's vehicle reached over MAVLink with pymavlink: the simulator, or PX4 SITL.

Listens on its own UDP port (as a GCS or companion computer does on 14540+i), learns the
vehicle's address from its heartbeat and talks back to it. With a key, everything sent is signed
and only correctly signed frames from the vehicle are taken (the rest are counted).
"""

from __future__ import annotations

import select
import socket
import time
from collections import Counter

from flightstack.wire.protocol import (
    PX4_MAIN_MODE_OFFBOARD,
    FrameDecoder,
    MotorCommand,
    SignatureVerifier,
    Verdict,
    encode_motor_command,
    mavlink,
    new_encoder,
    pack,
    px4_main_mode,
)
from flightstack.wire.tlog import NullTlog, Tlog


class VehicleTimeout(TimeoutError):
    """The vehicle did not answer in time."""


def first_of_kind(poll, kind: str, timeout_s: float) -> mavlink.MAVLink_message | None:
    """The first message of type ``kind`` that ``poll(timeout_s)`` hands over within
    ``timeout_s``; None when none came (every vehicle backend waits so)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for msg in poll(min(0.05, max(0.0, deadline - time.monotonic()))):
            if msg.get_type() == kind:
                return msg
    return None


class MavlinkVehicle:
    """Arm, switch to offboard, stream motor commands and read telemetry of one unit."""

    def __init__(self, system_id: int, listen: tuple[str, int], key: bytes | None = None,
                 own_system_id: int = 245, own_component: int = 191) -> None:
        self.system_id = system_id
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind(listen)
        except OSError as exc:
            self.sock.close()
            raise OSError(f"cannot listen on UDP {listen[0]}:{listen[1]}: {exc}") from exc
        self.sock.setblocking(False)
        self.mav = new_encoder(own_system_id, own_component, key)
        self.decoder = FrameDecoder()
        self.verifier = SignatureVerifier(key) if key is not None else None
        self.verifies_signatures = self.verifier is not None  # every frame kept is signed
        self.peer: tuple[str, int] | None = None
        self.tlog: Tlog | NullTlog = NullTlog()  # every frame sent and received, when set
        self.latest: dict[str, mavlink.MAVLink_message] = {}
        self.counts: Counter = Counter()
        self.acks: list[mavlink.MAVLink_message] = []

    def close(self) -> None:
        self.sock.close()

    def fileno(self) -> int:
        return self.sock.fileno()

    # -- receive ----------------------------------------------------------------------------

    def poll(self, timeout_s: float = 0.0) -> list[mavlink.MAVLink_message]:
        """Read what has arrived (waiting up to ``timeout_s`` for the first datagram)."""
        out: list[mavlink.MAVLink_message] = []
        if timeout_s > 0:
            ready, _, _ = select.select([self.sock], [], [], timeout_s)
            if not ready:
                return out
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            for frame, msg in self.decoder.decode_datagram(data):
                self.tlog.write(frame)
                if msg is None or msg.get_srcSystem() != self.system_id:
                    continue
                if self.verifier is not None:
                    verdict = self.verifier.check(frame)
                    if verdict is not Verdict.ACCEPTED:
                        self.counts[f"refused_{verdict.value}"] += 1
                        continue
                self.peer = addr
                kind = msg.get_type()
                self.latest[kind] = msg
                self.counts[kind] += 1
                if kind == "COMMAND_ACK":
                    self.acks.append(msg)
                out.append(msg)
        return out

    def wait_for(self, kind: str, timeout_s: float) -> mavlink.MAVLink_message:
        msg = first_of_kind(self.poll, kind, timeout_s)
        if msg is None:
            raise VehicleTimeout(f"unit {self.system_id}: no {kind} within {timeout_s} s")
        return msg

    # -- send -------------------------------------------------------------------------------

    def send_raw(self, data: bytes) -> None:
        if self.peer is None:
            raise VehicleTimeout(f"unit {self.system_id}: no heartbeat heard yet")
        self.tlog.write(data)
        self.sock.sendto(data, self.peer)

    def send(self, msg: mavlink.MAVLink_message) -> None:
        self.send_raw(pack(self.mav, msg))

    def send_motor_command(self, cmd: MotorCommand) -> None:
        self.send_raw(encode_motor_command(self.mav, cmd))

    def command(self, command: int, params: tuple[float, ...], timeout_s: float = 2.0) -> int:
        """Send COMMAND_LONG and wait for its ACK; returns the MAV_RESULT."""
        p = list(params) + [0.0] * (7 - len(params))
        self.acks.clear()
        deadline = time.monotonic() + timeout_s
        attempt = 0
        while time.monotonic() < deadline:
            self.send(mavlink.MAVLink_command_long_message(self.system_id, 1, command, attempt,
                                                           *p))
            attempt += 1
            end = min(deadline, time.monotonic() + 0.3)
            while time.monotonic() < end:
                self.poll(0.05)
                for ack in self.acks:
                    if ack.command == command:
                        return int(ack.result)
        raise VehicleTimeout(f"unit {self.system_id}: no ACK for command {command}")

    def arm(self, arm: bool = True, timeout_s: float = 2.0) -> bool:
        return self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0 if arm else 0.0,),
                            timeout_s) == mavlink.MAV_RESULT_ACCEPTED

    def set_offboard(self, timeout_s: float = 2.0) -> bool:
        return self.command(mavlink.MAV_CMD_DO_SET_MODE,
                            (float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
                             float(PX4_MAIN_MODE_OFFBOARD), 0.0), timeout_s) == \
            mavlink.MAV_RESULT_ACCEPTED

    # -- state ------------------------------------------------------------------------------

    @property
    def armed(self) -> bool:
        hb = self.latest.get("HEARTBEAT")
        return bool(hb and hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def main_mode(self) -> int | None:
        hb = self.latest.get("HEARTBEAT")
        return px4_main_mode(hb.custom_mode) if hb else None
