"""The leaders' sockets (the formation leader's and the docking leader's): a UDP socket bound
with room for a second of traffic, every pending datagram read and its frames' signatures
checked before anything acts on them, and a wait that keeps the followers' idle commands
flowing. The error a leader stops with names what failed.
"""

from __future__ import annotations

import contextlib
import math
import selectors
import socket
import time
from collections import Counter
from collections.abc import Callable

from flightstack.wire.protocol import (
    FrameDecoder,
    SignatureVerifier,
    Verdict,
    mavlink,
    new_encoder,
)
from leader.followers import Followers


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


def receive_signed(sel: selectors.BaseSelector, decoder: FrameDecoder,
                   verifier: SignatureVerifier, refused: Counter, timeout_s: float,
                   on_mocap, on_link) -> bool:
    """Read every datagram pending on the selector's sockets (registered with data "mocap" or
    "link"): frames that are malformed or not signed with the flight key are refused and
    counted, the rest handed to ``on_mocap`` / ``on_link``. True when ``on_mocap`` said so for
    any frame (the clock moved)."""
    moved = False
    for key, _ in sel.select(max(0.0, timeout_s)):
        while True:
            try:
                data, _ = key.fileobj.recvfrom(65535)  # type: ignore[union-attr]
            except (BlockingIOError, InterruptedError):
                break
            frames = list(decoder.decode_datagram(data))
            if not frames:
                refused["malformed"] += 1
            for frame, msg in frames:
                if msg is None:
                    refused["malformed"] += 1
                    continue
                verdict = verifier.check(frame)
                if verdict is not Verdict.ACCEPTED:
                    refused[f"{key.data}_{verdict.value}"] += 1
                    continue
                if key.data == "mocap":
                    moved |= bool(on_mocap(msg))
                else:
                    on_link(msg)
    return moved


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
    encoder (system ``system_id``, signed with ``key``), the decoder and signature check of what
    arrives, and the count of what was refused."""

    def __init__(self, host: str, mocap_port: int, link_port: int, system_id: int,
                 key: bytes) -> None:
        self.mocap = bind_udp(host, mocap_port, "motion capture")
        try:
            self.link = bind_udp(host, link_port, "follower link")
        except LeaderError:
            self.mocap.close()
            raise
        self.sel = selectors.DefaultSelector()
        self.sel.register(self.mocap, selectors.EVENT_READ, "mocap")
        self.sel.register(self.link, selectors.EVENT_READ, "link")
        self.mav = new_encoder(system_id, mavlink.MAV_COMP_ID_ONBOARD_COMPUTER, key)
        self.decoder = FrameDecoder()
        self.verifier = SignatureVerifier(key)
        self.refused: Counter = Counter()

    def poll(self, timeout_s: float, on_mocap: Callable, on_link: Callable) -> bool:
        """`receive_signed` on both sockets."""
        return receive_signed(self.sel, self.decoder, self.verifier, self.refused, timeout_s,
                              on_mocap, on_link)

    def close(self) -> None:
        self.mocap.close()
        self.link.close()
        self.sel.close()
