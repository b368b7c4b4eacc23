"""A unit's vehicle reached over MAVLink with pymavlink: the simulator, or PX4 SITL.

Listens on its own UDP port (as a GCS or companion computer does on 14540+i), learns the
vehicle's address from its heartbeat and talks back to it. With a key, everything sent is signed
and only correctly signed frames from the vehicle are taken (the rest are counted), except the
kinds its user only passes on (``unchecked``: whoever acts on them checks them).
"""

from __future__ import annotations

import select
import socket
import time
from collections import Counter

from flightstack.wire.protocol import (
    ACCEPTED,
    PX4_MAIN_MODE_OFFBOARD,
    Frame,
    MotorCommand,
    SignatureVerifier,
    encode_motor_command,
    frames_in,
    mavlink,
    new_encoder,
    pack,
    px4_main_mode,
)
from flightstack.wire.tlog import NullTlog, Tlog
from follower.vehicle import MESSAGE_NAMES, Latest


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
        self.verifier = SignatureVerifier(key) if key is not None else None
        self.signs_frames = self.verifier is not None  # every frame kept is signed
        self.unchecked: frozenset[int] = frozenset()
        self.peer: tuple[str, int] | None = None
        self.tlog: Tlog | NullTlog = NullTlog()  # every frame sent and received, when set
        self.latest = Latest()
        self.armed = False  # as the newest heartbeat says
        self.main_mode: int | None = None
        self.counts: Counter = Counter()
        self._ready = select.poll()  # whether a datagram waits (no exception when none does)
        self._ready.register(self.sock, select.POLLIN)
        self.acks: list[mavlink.MAVLink_message] = []

    def close(self) -> None:
        self.sock.close()

    def fileno(self) -> int:
        return self.sock.fileno()

    # -- receive ----------------------------------------------------------------------------

    def receive(self, timeout_s: float = 0.0) -> list[Frame]:
        """The frames that have arrived from the vehicle (waiting up to ``timeout_s`` for the
        first datagram), each read no further than it must be: frames of another system are
        dropped, signatures checked but for the ``unchecked`` kinds, acknowledgements kept."""
        out: list[Frame] = []
        ready = self._ready.poll
        if not ready(timeout_s * 1e3 if timeout_s > 0 else 0):
            return out
        verifier, unchecked, counts, latest = self.verifier, self.unchecked, self.counts, \
            self.latest
        while True:
            data, addr = self.sock.recvfrom(65535)
            frames = frames_in(data)
            self.tlog.write_all([f.data for f in frames])
            for frame in frames:
                if frame.system != self.system_id:
                    continue
                kind = frame.msg_id
                if verifier is not None and kind not in unchecked:
                    verdict = verifier.check(frame.data)
                    if verdict is not ACCEPTED:
                        counts[f"refused_{verdict.value}"] += 1
                        continue
                self.peer = addr
                latest.put(frame)
                counts[MESSAGE_NAMES.get(kind, kind)] += 1
                if kind == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
                    self._heartbeat(frame.msg)
                elif kind == mavlink.MAVLINK_MSG_ID_COMMAND_ACK and frame.msg is not None:
                    self.acks.append(frame.msg)
                out.append(frame)
            if not ready(0):
                return out

    def _heartbeat(self, hb: mavlink.MAVLink_message | None) -> None:
        """Arming and mode, as the vehicle's heartbeat says."""
        if hb is not None:
            self.armed = bool(hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            self.main_mode = px4_main_mode(hb.custom_mode)

    def poll(self, timeout_s: float = 0.0) -> list[mavlink.MAVLink_message]:
        """What has arrived, decoded (malformed frames left out)."""
        return [f.msg for f in self.receive(timeout_s) if f.msg is not None]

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

    def send_motor_command(self, cmd: MotorCommand, frame: bytes | None = None) -> None:
        self.send_raw(frame if frame is not None else encode_motor_command(self.mav, cmd))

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
