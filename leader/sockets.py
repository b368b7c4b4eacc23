"""The leaders' sockets (the formation leader's and the docking leader's): a UDP socket bound
with room for a second of traffic, every pending datagram read and its frames' signatures
checked before anything acts on them, and a wait that keeps the followers' idle commands
flowing. The error a leader stops with names what failed.

A real-time leader wakes on its own timer, not on each datagram, and reads both sockets dry at
the start of the period; the motion-capture socket carries each datagram's arrival time from
the kernel (``SO_TIMESTAMPNS`` on Linux; elsewhere the time it is read), so the simulator's
clock ticks are placed at the moment they came, however late in the period they are read.
"""

from __future__ import annotations

import contextlib
import math
import select
import socket
import struct
import sys
import time
from collections import Counter
from collections.abc import Callable

from flightstack.wire.protocol import (
    Frame,
    SignatureVerifier,
    Verdict,
    frames_in,
    mavlink,
    new_encoder,
)
from leader.followers import Followers

# the kernel's receive time of a datagram (Linux: SO_TIMESTAMPNS, a struct timespec on the
# realtime clock in a control message of the same number); Python's socket module names neither
_SO_TIMESTAMPNS = 35 if sys.platform.startswith("linux") else None
_TIMESPEC = struct.Struct("@qq")


class LeaderError(RuntimeError):
    """The flight could not start or go on; the message says why."""


def bind_udp(host: str, port: int, what: str) -> socket.socket:
    """A non-blocking UDP socket bound to ``host:port`` with room for a second of traffic (a
    busy moment must not cost heartbeats or states); LeaderError names ``what`` otherwise."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    with contextlib.suppress(OSError):
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    try:
        s.bind((host, port))
    except OSError as exc:
        s.close()
        raise LeaderError(f"{what}: cannot bind UDP {host}:{port}: {exc}") from exc
    s.setblocking(False)
    return s


def wait_until(what: str, done: Callable[[], bool], timeout_s: float,
               poll: Callable[[float], bool], idle: Callable[[], None] | None,
               followers: Followers, situation: Callable[[], str]) -> None:
    """Poll until ``done()``. With ``idle`` (motors-off commands, which let the followers arm
    and switch to offboard), send it on every poll that brought news and at least every 20 ms.
    LeaderError after ``timeout_s``, naming the units not ready and ``situation()``."""
    deadline = time.monotonic() + timeout_s
    last_idle = -math.inf
    while not done():
        now = time.monotonic()
        if now > deadline:
            raise LeaderError(f"timed out after {timeout_s:.0f} s waiting for {what} (units not "
                              f"ready: {followers.not_ready()}; {situation()})")
        fresh = poll(0.01)
        if idle is not None and (fresh or now - last_idle > 0.02):
            idle()
            last_idle = now


class LeaderSockets:
    """A leader's two sockets (motion capture, the follower link), bound on ``host``, its frame
    encoder (system ``system_id``, signed with ``key``), the signature check of what arrives,
    and the count of what was refused."""

    def __init__(self, host: str, mocap_port: int, link_port: int, system_id: int,
                 key: bytes) -> None:
        self.mocap = bind_udp(host, mocap_port, "motion capture")
        try:
            self.link = bind_udp(host, link_port, "follower link")
        except LeaderError:
            self.mocap.close()
            raise
        self._stamped = False
        if _SO_TIMESTAMPNS is not None:
            with contextlib.suppress(OSError):
                self.mocap.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                self._stamped = True
        self._ancillary = socket.CMSG_SPACE(_TIMESPEC.size)
        self.mav = new_encoder(system_id, mavlink.MAV_COMP_ID_ONBOARD_COMPUTER, key)
        self.verifier = SignatureVerifier(key)
        self.refused: Counter = Counter()
        self.read_wall = time.monotonic()  # when both sockets were last read dry (monotonic)

    def poll(self, timeout_s: float, on_mocap: Callable[[Frame, float], bool],
             on_link: Callable[[Frame], None]) -> bool:
        """Wait up to ``timeout_s`` for a datagram on either socket (none: read what is there
        now), then read both dry: frames that are malformed or not signed with the flight key
        are refused and counted, the rest handed to ``on_mocap(frame, arrival)`` (the arrival's
        monotonic time) and ``on_link(frame)``. True when ``on_mocap`` said so for any frame
        (the clock moved)."""
        if timeout_s > 0:
            select.select([self.mocap, self.link], [], [], timeout_s)
        moved = False
        self.read_wall = time.monotonic()  # what was sent before this is read below
        for frame, arrival in self._drain_mocap():
            if self._accepted(frame, "mocap"):
                moved |= bool(on_mocap(frame, arrival))
        while True:
            try:
                data = self.link.recv(65535)
            except (BlockingIOError, InterruptedError):
                break
            for frame in self._frames(data):
                if self._accepted(frame, "link"):
                    on_link(frame)
        return moved

    def _drain_mocap(self) -> list[tuple[Frame, float]]:
        """Every motion-capture datagram waiting, its frames with their arrival (monotonic)."""
        out = []
        offset = time.time() - time.monotonic()  # the realtime clock's lead, now
        while True:
            try:
                if self._stamped:
                    data, anc, _, _ = self.mocap.recvmsg(65535, self._ancillary)
                else:
                    data, anc = self.mocap.recv(65535), []
            except (BlockingIOError, InterruptedError):
                return out
            arrival = time.monotonic()
            for level, kind, raw in anc:
                if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and \
                        len(raw) >= _TIMESPEC.size:
                    sec, nsec = _TIMESPEC.unpack(raw[:_TIMESPEC.size])
                    arrival = min(arrival, sec + nsec * 1e-9 - offset)
            out.extend((f, arrival) for f in self._frames(data))

    def _frames(self, data: bytes) -> list[Frame]:
        frames = frames_in(data)
        if not frames:
            self.refused["malformed"] += 1
        return frames

    def _accepted(self, frame: Frame, source: str) -> bool:
        verdict = self.verifier.check(frame.data)
        if verdict is not Verdict.ACCEPTED:
            self.refused[f"{source}_{verdict.value}"] += 1
            return False
        return True

    def close(self) -> None:
        self.mocap.close()
        self.link.close()
