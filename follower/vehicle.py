"""What a follower needs of its unit's vehicle, whatever reaches it: the simulator or PX4 SITL over
MAVLink (`follower.mavlink_vehicle`), PX4 v1.13 and older through MAVSDK
(`follower.mavsdk_vehicle`), PX4 v1.15 and later over uXRCE-DDS (`follower.px4_dds_vehicle`).

A vehicle hands over what it received as `flightstack.wire.protocol.Frame`s (read no further
than their headers until asked), keeps the newest of each kind in `Latest` (decoded when read),
and takes motor commands, arming and mode requests.
"""

from __future__ import annotations

from collections import Counter
from typing import Protocol

from flightstack.wire.dialect import mavlink
from flightstack.wire.protocol import Frame, MotorCommand
from flightstack.wire.tlog import NullTlog, Tlog

_IDS = {cls.msgname: msg_id for msg_id, cls in mavlink.mavlink_map.items()}
MESSAGE_NAMES = {msg_id: name for name, msg_id in _IDS.items()}  # the dialect's, by id


class Latest:
    """The newest frame of each message type, its message decoded when it is read: a vehicle
    keeps every type's last frame at no cost, and the follower reads the few it needs (the
    heartbeat for arming, its own attitude in a descent)."""

    def __init__(self) -> None:
        self._frames: dict[int, Frame] = {}

    def put(self, frame: Frame) -> None:
        self._frames[frame.msg_id] = frame

    def frame(self, kind: str) -> Frame | None:
        return self._frames.get(_IDS.get(kind, -1))

    def get(self, kind: str, default=None):
        """The newest message of type ``kind`` (a MAVLink name), decoded."""
        frame = self.frame(kind)
        msg = frame.msg if frame is not None else None
        return default if msg is None else msg

    def __getitem__(self, kind: str):
        msg = self.get(kind)
        if msg is None:
            raise KeyError(kind)
        return msg

    def __contains__(self, kind: object) -> bool:
        return isinstance(kind, str) and self.get(kind) is not None


class Vehicle(Protocol):
    """A unit's vehicle as the follower drives it."""

    system_id: int
    counts: Counter  # the backend's own counts (frames by kind, refusals), for the summary
    tlog: Tlog | NullTlog  # every frame sent and received, when the backend does the I/O
    # message ids whose frames the follower only passes on: not checked here (the leaders check
    # them), where the backend checks signatures at all
    unchecked: frozenset[int]
    # frames come signed with the flight key (the follower may pass them on unchanged)
    signs_frames: bool

    @property
    def latest(self) -> Latest: ...

    @property
    def armed(self) -> bool: ...

    @property
    def main_mode(self) -> int | None: ...

    def fileno(self) -> int:
        """The socket to wait on; OSError for a backend without one (read it every period)."""
        ...

    def receive(self, timeout_s: float = 0.0) -> list[Frame]:
        """What has arrived (waiting up to ``timeout_s`` for the first)."""
        ...

    def wait_for(self, kind: str, timeout_s: float): ...

    def arm(self, arm: bool = True, timeout_s: float = 2.0) -> bool: ...

    def set_offboard(self, timeout_s: float = 2.0) -> bool: ...

    def send_motor_command(self, cmd: MotorCommand, frame: bytes | None = None) -> None:
        """The command to the vehicle; ``frame``: the command as a signed MAVLink frame
        already (the leader's), which a MAVLink vehicle is sent as it is."""
        ...

    def close(self) -> None: ...
