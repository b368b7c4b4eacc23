"""Wire protocol: MAVLink 2 framing, signing and the motor-command message (pure, no sockets).

Leader -> follower and follower -> vehicle carry ``SET_ACTUATOR_CONTROL_TARGET`` (139):
``controls[0..3]`` are motors 1..4 normalised to [0, 1] through the unit's thrust curve,
``controls[4..7]`` are NaN from us and ignored on receipt (MAVSDK sends zeros there).
``time_usec`` is the time of the state the command was computed from.

Signature checks are done here rather than in pymavlink's parser, which records a stream's
timestamp before it has verified the signature (so one forged packet could block a stream).
"""

from __future__ import annotations

import hashlib
import math
import struct
import time
from collections.abc import Iterator
from dataclasses import dataclass
from enum import Enum
from typing import ClassVar, NamedTuple

from flightstack.wire import mavlink_codec
from flightstack.wire.dialect import mavlink

MSG_ID_SET_ACTUATOR_CONTROL_TARGET = mavlink.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET
LEADER_SYSTEM_ID = 250  # the leader's MAVLink system id (followers accept commands from it)
STANDBY_SYSTEM_ID = 251  # a hot-standby leader: obeyed only while the primary is silent
MOCAP_SYSTEM_ID = 200  # the motion-capture feed's system id (the leader reads state from it)
# a docking fleet's motion capture: unit i's rigid body is component MOCAP_BODY_COMPONENT_BASE + i
MOCAP_BODY_COMPONENT_BASE = mavlink.MAV_COMP_ID_USER1
# a male unit's latch reports (NAMED_VALUE_INT, value: the female unit)
LATCH_LOCKED = b"latch_lock"
LATCH_RELEASED = b"latch_open"
PX4_MAIN_MODE_OFFBOARD = 6
PX4_MAIN_MODE_POSCTL = 3
_STX_V2 = 0xFD
_STX_V1 = 0xFE
_SIGNED_FLAG = 0x01
_SIGNATURE_LEN = 13
# MAVLink signing timestamps count 10 us ticks since 2015-01-01T00:00:00Z.
_SIGNING_EPOCH_UNIX_S = 1420070400


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """PX4's heartbeat ``custom_mode``: ``sub_mode << 24 | main_mode << 16``."""
    return (sub_mode << 24) | (main_mode << 16)


def px4_main_mode(custom_mode: int) -> int:
    return (custom_mode >> 16) & 0xFF


def key_from_passphrase(passphrase: str) -> bytes:
    """32-byte signing key (SHA-256 of the passphrase, as QGroundControl and MAVProxy do)."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def signing_timestamp(unix_s: float) -> int:
    return int((unix_s - _SIGNING_EPOCH_UNIX_S) * 100_000)


def new_encoder(system_id: int, component_id: int, key: bytes | None = None,
                link_id: int = 0, unix_s: float | None = None) -> mavlink.MAVLink:
    """A MAVLink 2 encoder; with a key it signs everything it packs."""
    mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
    mav.robust_parsing = True
    if key is not None:
        if len(key) != 32:
            raise ValueError("a MAVLink signing key has 32 bytes")
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = link_id
        mav.signing.timestamp = signing_timestamp(time.time() if unix_s is None else unix_s)
    return mav


def pack(mav: mavlink.MAVLink, msg: mavlink.MAVLink_message) -> bytes:
    """Serialise one message with the encoder's sequence (advanced), ids and signing."""
    return mavlink_codec.encode(mav, msg)


def split_frames(datagram: bytes) -> tuple[list[bytes], int]:
    """Cut a datagram into MAVLink frames. Returns the frames and the count of bytes skipped."""
    frames: list[bytes] = []
    skipped = 0
    i, n = 0, len(datagram)
    while i < n:
        stx = datagram[i]
        if stx == _STX_V2 and i + 10 <= n:
            length = datagram[i + 1] + 12 + (_SIGNATURE_LEN if datagram[i + 2] & _SIGNED_FLAG
                                             else 0)
        elif stx == _STX_V1 and i + 6 <= n:
            length = datagram[i + 1] + 8
        else:
            skipped += 1
            i += 1
            continue
        if i + length > n:
            skipped += n - i
            break
        frames.append(bytes(datagram[i:i + length]))
        i += length
    return frames, skipped


class Verdict(Enum):
    ACCEPTED = "accepted"
    UNSIGNED = "unsigned"
    BAD_SIGNATURE = "bad_signature"
    REPLAYED = "replayed"
    STALE_STREAM = "stale_stream"


ACCEPTED = Verdict.ACCEPTED

NEW_STREAM_WINDOW_S = 60.0  # MAVLink 2 signing: a new stream's timestamp within a minute of now


class SignatureVerifier:
    """Checks MAVLink 2 signatures and refuses replays: timestamps must increase per stream, and
    a stream not seen before must start within ``window_s`` of local time (so a recording cannot
    be replayed after a restart)."""

    def __init__(self, key: bytes, window_s: float = NEW_STREAM_WINDOW_S,
                 clock=time.time) -> None:
        self.key = key
        self.window_s = window_s
        self.clock = clock
        self._last: dict[tuple[int, int, int], int] = {}

    def check(self, frame: bytes) -> Verdict:
        if len(frame) < 12 or frame[0] != _STX_V2 or not frame[2] & _SIGNED_FLAG:
            return Verdict.UNSIGNED
        body, sig = frame[:-6], frame[-6:]
        if hashlib.sha256(self.key + body).digest()[:6] != sig:
            return Verdict.BAD_SIGNATURE
        link_id = frame[-13]
        low, high = struct.unpack("<IH", frame[-12:-6])
        stamp = low + (high << 32)
        stream = (link_id, frame[5], frame[6])
        last = self._last.get(stream)
        if last is None:
            if abs(stamp - signing_timestamp(self.clock())) > self.window_s * 100_000:
                return Verdict.STALE_STREAM
        elif stamp <= last:
            return Verdict.REPLAYED
        self._last[stream] = stamp
        return Verdict.ACCEPTED


class FrameDecoder:
    """Decodes single frames (CRC checked), never raising: MAVLink 2 by `mavlink_codec`,
    MAVLink 1 by pymavlink."""

    def __init__(self) -> None:
        self._mav = mavlink.MAVLink(None)
        self._mav.robust_parsing = True

    def decode(self, frame: bytes) -> mavlink.MAVLink_message | None:
        if frame[:1] == b"\xfd":
            return mavlink_codec.decode(frame)
        try:
            msg = self._mav.decode(bytearray(frame))
        except (mavlink.MAVError, struct.error, ValueError, TypeError, IndexError):
            return None
        if msg is None or msg.get_type() == "BAD_DATA" or isinstance(msg, mavlink.MAVLink_unknown):
            return None  # unknown ids cannot be CRC-checked: treat them as malformed
        return msg

    def decode_datagram(
            self, datagram: bytes) -> Iterator[tuple[bytes, mavlink.MAVLink_message | None]]:
        for frame in frames_in(datagram):
            yield frame.data, frame.msg


_DECODER = FrameDecoder()

# where a HIGHRES_IMU's gyro rates sit in its fields (`Frame.fields`): both leaders read them
_IMU_FIELDS = mavlink_codec.field_index(mavlink.MAVLINK_MSG_ID_HIGHRES_IMU)
HIGHRES_IMU_GYRO = slice(_IMU_FIELDS["xgyro"], _IMU_FIELDS["zgyro"] + 1)
_UNDECODED = object()


class Frame:
    """One MAVLink frame of a datagram as it came: its bytes, and the message id and sender
    read from its header. Nothing else is parsed until it is asked for: `fields` (the payload
    as numbers, CRC checked, the hot paths' reading) or `msg` (pymavlink's message object,
    decoded once). A process that only passes a frame on, or acts on a few of its fields,
    never builds the message."""

    __slots__ = ("_msg", "component", "data", "msg_id", "system")

    def __init__(self, data: bytes) -> None:
        self.data = data
        if data[0] == _STX_V2:
            self.msg_id = data[7] | data[8] << 8 | data[9] << 16
            self.system, self.component = data[5], data[6]
        else:  # MAVLink 1
            self.msg_id, self.system, self.component = data[5], data[3], data[4]
        self._msg = _UNDECODED

    @classmethod
    def of(cls, mav: mavlink.MAVLink, msg: mavlink.MAVLink_message) -> Frame:
        """``msg`` packed by ``mav``, the message already at hand (nothing left to decode)."""
        frame = cls(pack(mav, msg))
        frame._msg = msg
        return frame

    @property
    def msg(self) -> mavlink.MAVLink_message | None:
        """The decoded message (None when malformed or of an unknown type)."""
        if self._msg is _UNDECODED:
            self._msg = _DECODER.decode(self.data)
        return self._msg  # type: ignore[return-value]

    def fields(self) -> tuple | None:
        """The payload's fields in wire order (arrays flattened), CRC checked; None when
        malformed, unknown or MAVLink 1."""
        return mavlink_codec.fields(self.data)


def frames_in(datagram: bytes) -> list[Frame]:
    """The frames of a datagram (`split_frames`), each read no further than its header."""
    return [Frame(f) for f in split_frames(datagram)[0]]


class MotorCommand(NamedTuple):
    """One unit's motor command as carried by SET_ACTUATOR_CONTROL_TARGET (a named tuple:
    every relay makes one a period)."""

    target_system: int
    time_usec: int
    controls: tuple[float, float, float, float]  # motors 1..4, normalised [0, 1]


class CommandRejected(ValueError):
    """A SET_ACTUATOR_CONTROL_TARGET that must not be applied; ``reason`` is a short key."""

    def __init__(self, reason: str, detail: str) -> None:
        self.reason = reason
        super().__init__(f"SET_ACTUATOR_CONTROL_TARGET refused ({reason}): {detail}")


# SET_ACTUATOR_CONTROL_TARGET's payload in wire order: time_usec, controls[8], group_mlx,
# target_system, target_component
_MOTOR_PAYLOAD = struct.Struct("<Q8fBBB")
_MOTOR_CRC_EXTRA = bytes([mavlink.MAVLink_set_actuator_control_target_message.crc_extra])
_NAN = math.nan


def encode_motor_command(mav: mavlink.MAVLink, cmd: MotorCommand) -> bytes:
    """The command as a frame from ``mav`` (signed when it signs); slots 4..7 NaN."""
    c0, c1, c2, c3 = cmd.controls
    return mavlink_codec.encode_payload(
        mav, MSG_ID_SET_ACTUATOR_CONTROL_TARGET, _MOTOR_PAYLOAD.pack(
            cmd.time_usec, c0, c1, c2, c3, _NAN, _NAN, _NAN, _NAN, 0, cmd.target_system, 1))


def _motor_fields(data: bytes) -> tuple | None:
    """SET_ACTUATOR_CONTROL_TARGET's fields from a MAVLink 2 frame, length and CRC checked
    (`mavlink_codec.fields` for the one message every relay reads every period)."""
    if data[0] != _STX_V2:
        return None
    n = data[1]
    end = 10 + n
    if len(data) != end + 2 + (_SIGNATURE_LEN if data[2] & _SIGNED_FLAG else 0) or \
            n > _MOTOR_PAYLOAD.size or \
            mavlink_codec.crc(data[1:end] + _MOTOR_CRC_EXTRA) != data[end] | data[end + 1] << 8:
        return None
    return _MOTOR_PAYLOAD.unpack(data[10:end] + bytes(_MOTOR_PAYLOAD.size - n))


def read_motor_command(frame: Frame, own_system: int) -> MotorCommand:
    """Validate a received frame as this unit's motor command (its fields read straight from
    the payload). Raises CommandRejected with the reason."""
    if frame.msg_id != MSG_ID_SET_ACTUATOR_CONTROL_TARGET:
        kind = frame.msg.get_type() if frame.msg is not None else f"id {frame.msg_id}"
        raise CommandRejected("wrong_message", kind)
    f = _motor_fields(frame.data)
    if f is None:  # MAVLink 1 (pymavlink decodes it) or malformed
        m = frame.msg
        if m is None:
            raise CommandRejected("malformed", "length or checksum")
        f = (m.time_usec, *m.controls, m.group_mlx, m.target_system, m.target_component)
    time_usec, c0, c1, c2, c3, _, _, _, _, group, target, _ = f
    if target != own_system:
        raise CommandRejected("wrong_target",
                              f"target_system {target}, this unit is {own_system}")
    if group != 0:
        raise CommandRejected("wrong_group", f"group_mlx {group}, only group 0 is used")
    controls = (c0, c1, c2, c3)
    for k, c in enumerate(controls):
        if not 0.0 <= c <= 1.0:  # NaN fails both comparisons
            reason = "out_of_range" if math.isfinite(c) else "not_finite"
            raise CommandRejected(reason, f"controls[{k}] = {c} is outside [0, 1]"
                                  if reason == "out_of_range" else f"controls[{k}] is {c}")
    return MotorCommand(target, time_usec, controls)


class EscStatus(mavlink.MAVLink_message):
    """ESC_STATUS (291, common.xml): rpm, voltage and current of four ESCs from ``index`` on.

    pymavlink's bundled common dialect lacks it; defined here on pymavlink's own machinery
    (layout and CRC extra 10 as in the MAVLink definition) and registered with the decoder.
    """

    id = 291
    msgname = "ESC_STATUS"
    fieldnames: ClassVar = ["index", "time_usec", "rpm", "voltage", "current"]
    ordered_fieldnames: ClassVar = ["time_usec", "rpm", "voltage", "current", "index"]
    fieldtypes: ClassVar = ["uint8_t", "uint64_t", "int32_t", "float", "float"]
    fielddisplays_by_name: ClassVar[dict[str, str]] = {}
    fieldenums_by_name: ClassVar[dict[str, str]] = {}
    fieldunits_by_name: ClassVar[dict[str, str]] = {"time_usec": "us", "rpm": "rpm",
                                                    "voltage": "V", "current": "A"}
    native_format = bytearray(b"<QiffB")
    orders: ClassVar = [4, 0, 1, 2, 3]
    lengths: ClassVar = [1, 4, 4, 4, 1]
    array_lengths: ClassVar = [0, 4, 4, 4, 0]
    crc_extra = 10
    unpacker = struct.Struct("<Q4i4f4fB")
    instance_field = "index"
    instance_offset = 56

    def __init__(self, index: int, time_usec: int, rpm, voltage, current) -> None:
        mavlink.MAVLink_message.__init__(self, EscStatus.id, EscStatus.msgname)
        self._fieldnames = EscStatus.fieldnames
        self._instance_field = EscStatus.instance_field
        self._instance_offset = EscStatus.instance_offset
        self.index = index
        self.time_usec = time_usec
        self.rpm = list(rpm)
        self.voltage = list(voltage)
        self.current = list(current)

    def pack(self, mav, force_mavlink1: bool = False) -> bytes:
        return self._pack(mav, self.crc_extra, self.unpacker.pack(
            self.time_usec, *self.rpm, *self.voltage, *self.current, self.index),
            force_mavlink1=force_mavlink1)


mavlink.mavlink_map[EscStatus.id] = EscStatus
MSG_ID_ESC_STATUS = EscStatus.id

# Leader -> standby: the primary's controller state once per control period, as a
# DEBUG_FLOAT_ARRAY named ``CONTROLLER_STATE`` (see `ControllerState` for the layout).
CONTROLLER_STATE_NAME = b"mars_ctl"


@dataclass(frozen=True)
class ControllerState:
    """What a hot standby needs to take over without a jump: mission time, the mission's start
    pose, the wrench commanded this period and the estimate (a cross-check of its own)."""

    time_usec: int  # the state's time (motion-capture clock)
    mission_s: float
    start: tuple[float, float, float, float]  # x, y, z (NED, m), yaw (rad) the mission began at
    wrench: tuple[float, float, float, float]  # achieved [F, Mx, My, Mz] pushed this period
    state: tuple[float, ...]  # [p, q, v, w] (13) estimate now
    disturbance: tuple[float, ...]  # force (3, world, N) and torque (3, body, N m)
    mode: int  # 0 mission, 1 state-loss descent, 2 landed

    N_FLOATS = 1 + 4 + 4 + 13 + 6 + 1


def encode_controller_state(mav: mavlink.MAVLink, s: ControllerState) -> bytes:
    data = [s.mission_s, *s.start, *s.wrench, *s.state, *s.disturbance, float(s.mode)]
    data += [0.0] * (58 - len(data))
    return pack(mav, mavlink.MAVLink_debug_float_array_message(
        s.time_usec, CONTROLLER_STATE_NAME, 0, [float(v) for v in data]))


def parse_controller_state(msg: mavlink.MAVLink_message) -> ControllerState | None:
    """The controller state of a DEBUG_FLOAT_ARRAY, or None when it is not one or not finite."""
    if msg.get_type() != "DEBUG_FLOAT_ARRAY" or msg.name != CONTROLLER_STATE_NAME.decode():
        return None
    d = [float(v) for v in msg.data[:ControllerState.N_FLOATS]]
    if not all(math.isfinite(v) for v in d):
        return None
    return ControllerState(int(msg.time_usec), d[0], tuple(d[1:5]), tuple(d[5:9]),
                           tuple(d[9:22]), tuple(d[22:28]), round(d[28]))


# Follower -> leaders: a rotor of its unit found failed (or its force re-estimated), as a
# DEBUG_FLOAT_ARRAY named ``mars_rot``: [motor (1..4), force (N), speed over top speed].
ROTOR_REPORT_NAME = b"mars_rot"


@dataclass(frozen=True)
class RotorReport:
    time_usec: int  # the ESC report's time that confirmed it
    motor: int  # 1..4
    force_n: float
    speed_fraction: float


def encode_rotor_report(mav: mavlink.MAVLink, r: RotorReport) -> bytes:
    data = [float(r.motor), r.force_n, r.speed_fraction] + [0.0] * 55
    return pack(mav, mavlink.MAVLink_debug_float_array_message(r.time_usec, ROTOR_REPORT_NAME,
                                                               0, data))


def parse_rotor_report(msg: mavlink.MAVLink_message) -> RotorReport | None:
    """The rotor report of a DEBUG_FLOAT_ARRAY, or None (not one, or out of range)."""
    if msg.get_type() != "DEBUG_FLOAT_ARRAY" or msg.name != ROTOR_REPORT_NAME.decode():
        return None
    motor, force, frac = (float(v) for v in msg.data[:3])
    if motor not in (1.0, 2.0, 3.0, 4.0) or not (math.isfinite(force) and force >= 0) or \
            not (math.isfinite(frac) and frac >= 0):
        return None
    return RotorReport(int(msg.time_usec), int(motor), force, frac)
