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
import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from enum import Enum

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink

MSG_ID_SET_ACTUATOR_CONTROL_TARGET = mavlink.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET
LEADER_SYSTEM_ID = 250  # the leader's MAVLink system id (followers accept commands from it)
MOCAP_SYSTEM_ID = 200  # the motion-capture feed's system id (the leader reads state from it)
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
    import time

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
    """Serialise one message with the encoder's sequence, ids and signing."""
    return msg.pack(mav)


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


class SignatureVerifier:
    """Checks MAVLink 2 signatures and refuses replays (timestamps must increase per stream)."""

    def __init__(self, key: bytes) -> None:
        self.key = key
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
        if stamp <= self._last.get(stream, -1):
            return Verdict.REPLAYED
        self._last[stream] = stamp
        return Verdict.ACCEPTED


class FrameDecoder:
    """Decodes single frames with pymavlink (CRC checked), never raising."""

    def __init__(self) -> None:
        self._mav = mavlink.MAVLink(None)
        self._mav.robust_parsing = True

    def decode(self, frame: bytes) -> mavlink.MAVLink_message | None:
        try:
            msg = self._mav.decode(bytearray(frame))
        except (mavlink.MAVError, struct.error, ValueError, TypeError, IndexError):
            return None
        if msg is None or msg.get_type() == "BAD_DATA" or isinstance(msg, mavlink.MAVLink_unknown):
            return None  # unknown ids cannot be CRC-checked: treat them as malformed
        return msg

    def decode_datagram(
            self, datagram: bytes) -> Iterator[tuple[bytes, mavlink.MAVLink_message | None]]:
        frames, _ = split_frames(datagram)
        for frame in frames:
            yield frame, self.decode(frame)


@dataclass(frozen=True)
class MotorCommand:
    """One unit's motor command as carried by SET_ACTUATOR_CONTROL_TARGET."""

    target_system: int
    time_usec: int
    controls: tuple[float, float, float, float]  # motors 1..4, normalised [0, 1]


class CommandRejected(ValueError):
    """A SET_ACTUATOR_CONTROL_TARGET that must not be applied; ``reason`` is a short key."""

    def __init__(self, reason: str, detail: str) -> None:
        self.reason = reason
        super().__init__(f"SET_ACTUATOR_CONTROL_TARGET refused ({reason}): {detail}")


def encode_motor_command(mav: mavlink.MAVLink, cmd: MotorCommand) -> bytes:
    controls = [float(c) for c in cmd.controls] + [math.nan] * 4
    msg = mavlink.MAVLink_set_actuator_control_target_message(
        cmd.time_usec, 0, cmd.target_system, 1, controls)
    return pack(mav, msg)


def parse_motor_command(msg: mavlink.MAVLink_message, own_system: int) -> MotorCommand:
    """Validate a decoded message for this unit. Raises CommandRejected with the reason."""
    if msg.get_msgId() != MSG_ID_SET_ACTUATOR_CONTROL_TARGET:
        raise CommandRejected("wrong_message", msg.get_type())
    if msg.target_system != own_system:
        raise CommandRejected("wrong_target",
                              f"target_system {msg.target_system}, this unit is {own_system}")
    if msg.group_mlx != 0:
        raise CommandRejected("wrong_group", f"group_mlx {msg.group_mlx}, only group 0 is used")
    controls = tuple(float(c) for c in msg.controls[:4])
    for k, c in enumerate(controls):
        if not math.isfinite(c):
            raise CommandRejected("not_finite", f"controls[{k}] is {c}")
        if not 0.0 <= c <= 1.0:
            raise CommandRejected("out_of_range", f"controls[{k}] = {c} is outside [0, 1]")
    return MotorCommand(int(msg.target_system), int(msg.time_usec), controls)  # type: ignore[arg-type]
