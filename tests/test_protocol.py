"""MAVLink 2 signing checks, against frames built here with chosen keys and timestamps.

A replay is a validly signed frame whose signing timestamp is not newer than the last one
accepted on its stream (MAVLink 2 signing, "timestamp"). A verifier that only recognised a
second copy of the same bytes would pass a plain resend; the captured-earlier frame below has
different bytes from the last one accepted and must be refused all the same.
"""

from __future__ import annotations

import secrets

import pytest

from flightstack.wire.protocol import (
    FrameDecoder,
    MotorCommand,
    SignatureVerifier,
    Verdict,
    encode_motor_command,
    new_encoder,
)

pytestmark = pytest.mark.concurrent  # judges nothing on the wall clock

KEY = secrets.token_bytes(32)
T0 = 1.8e9  # a unix time in seconds for the signing timestamps


def _frame(unix_s: float, system_id: int = 250, key: bytes | None = KEY,
           controls: tuple[float, ...] = (0.1, 0.2, 0.3, 0.4)) -> bytes:
    return encode_motor_command(new_encoder(system_id, 191, key, unix_s=unix_s),
                                MotorCommand(1, 0, controls))  # type: ignore[arg-type]


def test_a_frame_captured_earlier_is_a_replay_even_with_other_bytes() -> None:
    v = SignatureVerifier(KEY, clock=lambda: T0)  # local time: the frames are fresh
    early = _frame(T0, controls=(0.9, 0.9, 0.9, 0.9))
    late = _frame(T0 + 1.0)
    assert early != late
    assert v.check(late) is Verdict.ACCEPTED
    assert v.check(early) is Verdict.REPLAYED  # older timestamp, different bytes
    assert v.check(late) is Verdict.REPLAYED  # the same bytes again
    assert v.check(_frame(T0 + 2.0)) is Verdict.ACCEPTED  # the stream goes on


def test_streams_are_kept_apart_by_link_and_source() -> None:
    v = SignatureVerifier(KEY, clock=lambda: T0)  # local time: the frames are fresh
    assert v.check(_frame(T0 + 5.0, system_id=250)) is Verdict.ACCEPTED
    # another source's first frame is new even though its timestamp is older
    assert v.check(_frame(T0, system_id=251)) is Verdict.ACCEPTED


def test_unsigned_wrong_key_and_tampered_frames_are_refused_and_leave_no_trace() -> None:
    v = SignatureVerifier(KEY, clock=lambda: T0)  # local time: the frames are fresh
    assert v.check(_frame(T0, key=None)) is Verdict.UNSIGNED
    assert v.check(_frame(T0 + 9.0, key=secrets.token_bytes(32))) is Verdict.BAD_SIGNATURE
    good = bytearray(_frame(T0 + 9.0))
    good[12] ^= 0x01  # one payload bit
    assert v.check(bytes(good)) is Verdict.BAD_SIGNATURE
    # none of the refused frames moved the stream's timestamp: an honest older frame still passes
    assert v.check(_frame(T0 + 1.0)) is Verdict.ACCEPTED


def test_decoder_never_raises_on_garbage() -> None:
    dec = FrameDecoder()
    frames = list(dec.decode_datagram(b"\xfd\x09garbage" + _frame(T0)[:-3]))
    # the garbage and the truncated frame come back as one undecodable frame, not as nothing
    assert len(frames) == 1 and frames[0][1] is None
