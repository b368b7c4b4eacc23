"""Property tests: random and mutated datagrams at every port the processes read (follower
command port, leader motion-capture and follower ports, simulator unit ports). Nothing raises,
nothing unsigned or damaged is acted on, and every datagram is counted somewhere."""

from __future__ import annotations

import socket
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flightstack.model.config import load_config
from flightstack.wire.ports import PortPlan
from flightstack.wire.protocol import (
    EscStatus,
    MotorCommand,
    encode_motor_command,
    key_from_passphrase,
    mavlink,
    new_encoder,
    pack,
)
from tests.conftest import free_udp_base

pytestmark = pytest.mark.concurrent  # judges nothing on the wall clock

KEY = key_from_passphrase("fuzz")
WRONG = key_from_passphrase("not the key")
FUZZ = settings(max_examples=120, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])


def _valid_frames() -> list[bytes]:
    """Frames of every kind the processes take, signed with the right key, the wrong one and
    none: the seeds the mutations start from."""
    out = []
    for key in (KEY, WRONG, None):
        for sysid in (250, 251, 200, 1):
            mav = new_encoder(sysid, 1, key)
            out += [
                encode_motor_command(mav, MotorCommand(1, 123, (0.1, 0.2, 0.3, 0.4))),
                pack(mav, mavlink.MAVLink_heartbeat_message(18, 8, 128, 6 << 16, 4, 3)),
                pack(mav, mavlink.MAVLink_timesync_message(0, 10**15)),
                pack(mav, mavlink.MAVLink_odometry_message(
                    10**9, 1, 8, 1.0, 2.0, -3.0, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0,
                    [0.0] * 21, [0.0] * 21, 0, 6, 100)),
                pack(mav, EscStatus(0, 5, [1, 2, 3, 4], [0.0] * 4, [0.0] * 4)),
                pack(mav, mavlink.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0,
                                                               0)),  # arm
            ]
    return out


SEEDS = _valid_frames()
GENUINE = SEEDS[:len(SEEDS) // 3]  # signed with the right key


def _carries_genuine(data: bytes) -> bool:
    """A datagram that still holds a whole, correctly signed frame may be acted on (once)."""
    return any(frame in data for frame in GENUINE)


@st.composite
def datagrams(draw) -> bytes:
    """Random bytes, or one to three seed frames mutated: bytes flipped, cut, inserted."""
    if draw(st.booleans()):
        return draw(st.binary(min_size=0, max_size=300))
    frames = draw(st.lists(st.sampled_from(SEEDS), min_size=1, max_size=3))
    data = bytearray(b"".join(frames))
    for _ in range(draw(st.integers(1, 6))):
        op = draw(st.sampled_from(("flip", "cut", "insert")))
        i = draw(st.integers(0, max(0, len(data) - 1)))
        if op == "flip" and data:
            data[i] ^= draw(st.integers(1, 255))
        elif op == "cut":
            del data[i:i + draw(st.integers(1, 20))]
        else:
            data[i:i] = draw(st.binary(min_size=1, max_size=8))
    return bytes(data)


def _send(port: int, data: bytes) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(data, ("127.0.0.1", port))


def _wait_readable(sock: socket.socket) -> None:
    import select

    select.select([sock], [], [], 0.5)


@pytest.fixture(scope="module")
def follower():
    from follower.app import Follower, FollowerOptions

    base = free_udp_base(170, lo=30000) + 20
    f = Follower(load_config("2x1"), 0, FollowerOptions(PortPlan(base), KEY))
    yield f
    f.close()


@pytest.fixture(scope="module")
def leader():
    from leader.app import Leader, LeaderOptions

    base = free_udp_base(170, lo=30000) + 20
    ld = Leader(load_config("2x1"), LeaderOptions(PortPlan(base), KEY))
    yield ld
    ld.close()


@pytest.fixture(scope="module")
def endpoint():
    from sim_bridge.endpoint import UnitEndpoint

    ep = UnitEndpoint(0, 1, ("127.0.0.1", 0), ("127.0.0.1", 9), 0.5, KEY)
    yield ep
    ep.close()


@FUZZ
@given(data=datagrams())
def test_follower_command_port_refuses_and_counts(follower, data: bytes) -> None:
    before = sum(follower.counts.values())
    applied_before = follower.counts["received"]
    _send(follower.opts.ports.follower(0), data)
    _wait_readable(follower.sock)
    follower._receive_leader(time.monotonic())
    assert sum(follower.counts.values()) > before  # every datagram leaves a trace
    if not _carries_genuine(data):
        assert follower.counts["received"] == applied_before  # nothing damaged is taken


@FUZZ
@given(data=datagrams(), port=st.sampled_from(("mocap", "link")))
def test_leader_ports_refuse_and_count(leader, data: bytes, port: str) -> None:
    before = sum(leader.refused.values())
    clock = leader.feed.tick_us
    sock = leader.io.mocap if port == "mocap" else leader.io.link
    _send(sock.getsockname()[1], data)
    _wait_readable(sock)
    leader.poll(0.0)
    if not _carries_genuine(data):
        assert sum(leader.refused.values()) > before
        assert leader.feed.tick_us == clock  # no clock tick taken


@FUZZ
@given(data=datagrams())
def test_simulator_unit_port_refuses_and_counts(endpoint, data: bytes) -> None:
    endpoint.status.armed = False
    before = sum(endpoint.status.counters.values())
    applied = endpoint.status.counters["commands_applied"]
    _send(endpoint.sock.getsockname()[1], data)
    _wait_readable(endpoint.sock)
    endpoint.receive(0.0)
    assert sum(endpoint.status.counters.values()) > before
    if not _carries_genuine(data):
        assert endpoint.status.counters["commands_applied"] == applied
        assert not endpoint.status.armed  # no unsigned or damaged command got through
