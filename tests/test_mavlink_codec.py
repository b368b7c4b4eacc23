"""The fast MAVLink 2 codec against pymavlink, both ways, on every message of the dialect:
random field values (of each field's type and length), signed and unsigned, packed by one and
read back by the other field for field, with the same frame bytes."""

from __future__ import annotations

import math
import random

import pytest

from flightstack.wire import mavlink_codec
from flightstack.wire.dialect import mavlink
from flightstack.wire.protocol import EscStatus, SignatureVerifier, Verdict, new_encoder

pytestmark = pytest.mark.concurrent  # judges nothing on the wall clock

KEY = bytes(range(32))
_INTS = {"int8_t": (-128, 127), "uint8_t": (0, 255), "int16_t": (-32768, 32767),
         "uint16_t": (0, 65535), "int32_t": (-2**31, 2**31 - 1), "uint32_t": (0, 2**32 - 1),
         "int64_t": (-2**63, 2**63 - 1), "uint64_t": (0, 2**64 - 1)}


def _value(rng: random.Random, kind: str, length: int):
    def one():
        if kind in _INTS:
            lo, hi = _INTS[kind]
            return rng.randint(lo, hi)
        if kind == "float":
            return float(struct_float(rng.uniform(-1e3, 1e3)))
        if kind == "double":
            return rng.uniform(-1e6, 1e6)
        raise AssertionError(kind)

    if kind == "char":
        n = rng.randint(1, length) if length else 1
        return bytes(rng.choice(b"abcdefghijklmnopqrstuvwxyz_") for _ in range(n))
    if length:
        return [one() for _ in range(length)]
    return one()


def struct_float(x: float) -> float:
    import struct

    return struct.unpack("<f", struct.pack("<f", x))[0]


def _random_message(cls, rng: random.Random):
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    args = [_value(rng, t, lengths[n])
            for n, t in zip(cls.fieldnames, cls.fieldtypes, strict=True)]
    return cls(*args)


def _private(msg) -> dict:
    skip = ("_header", "_msgbuf", "_payload")
    return {k: v for k, v in vars(msg).items() if k.startswith("_") and k not in skip}


def _fields(msg) -> dict:
    return {n: msg.format_attr(n) for n in msg.get_fieldnames()}


CLASSES = sorted({**mavlink.mavlink_map, EscStatus.id: EscStatus}.values(), key=lambda c: c.id)


@pytest.mark.parametrize("signed", [False, True])
def test_every_message_packs_and_decodes_as_pymavlink_does(signed) -> None:
    rng = random.Random(7)
    assert len(CLASSES) > 200
    ours = new_encoder(42, 7, KEY if signed else None, unix_s=1.7e9)
    theirs = new_encoder(42, 7, KEY if signed else None, unix_s=1.7e9)
    reader = mavlink.MAVLink(None)
    for cls in CLASSES:
        for _ in range(3):
            msg = _random_message(cls, rng)
            theirs.seq = ours.seq
            want = msg.pack(theirs)
            got = mavlink_codec.encode(ours, msg)
            assert got == want, cls.msgname
            theirs.seq = (theirs.seq + 1) % 256
            back = mavlink_codec.decode(want)
            ref = reader.decode(bytearray(want))
            assert back is not None and type(back) is cls
            assert back.get_srcSystem() == 42 and back.get_srcComponent() == 7
            assert back.get_header().incompat_flags == (1 if signed else 0)
            assert _fields(back) == _fields(ref), cls.msgname
            # the second and later of a type are built without the constructor: the same
            # attributes as pymavlink's own message (its raw payload aside)
            assert set(vars(back)) | {"_payload"} == set(vars(ref)), cls.msgname
            assert _private(back) == _private(ref), cls.msgname


def test_a_signed_frame_verifies_and_the_sequence_advances() -> None:
    enc = new_encoder(250, 191, KEY)
    frames = [mavlink_codec.encode(enc, mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 0, 3))
              for _ in range(300)]
    assert [f[4] for f in frames[:3]] == [0, 1, 2] and frames[256][4] == 0
    v = SignatureVerifier(KEY)
    assert all(v.check(f) is Verdict.ACCEPTED for f in frames)


def test_corrupt_truncated_and_unknown_frames_decode_to_none() -> None:
    enc = new_encoder(1, 1)
    frame = bytearray(mavlink_codec.encode(
        enc, mavlink.MAVLink_timesync_message(5, 123456789)))
    assert mavlink_codec.decode(bytes(frame)).ts1 == 123456789
    bad = bytearray(frame)
    bad[12] ^= 0x10  # one payload bit: the CRC no longer matches
    assert mavlink_codec.decode(bytes(bad)) is None
    assert mavlink_codec.decode(bytes(frame[:-1])) is None  # length disagrees with the header
    unknown = bytearray(frame)
    unknown[7:10] = (0xFF, 0xFF, 0x00)  # no such message id in the dialect
    assert mavlink_codec.decode(bytes(unknown)) is None
    assert mavlink_codec.decode(b"\xfe\x00") is None  # MAVLink 1: not this codec's


def test_nan_fields_and_zero_trimmed_payloads_survive() -> None:
    enc = new_encoder(200, 1)
    msg = mavlink.MAVLink_set_actuator_control_target_message(
        10, 0, 1, 1, [0.5, 0.0, 0.0, 0.0, math.nan, math.nan, math.nan, math.nan])
    back = mavlink_codec.decode(mavlink_codec.encode(enc, msg))
    assert back.controls[:4] == [0.5, 0.0, 0.0, 0.0]
    assert all(math.isnan(c) for c in back.controls[4:])
    zero = mavlink.MAVLink_timesync_message(0, 0)
    frame = mavlink_codec.encode(enc, zero)
    assert frame[1] == 1  # MAVLink 2 keeps one byte of an all-zero payload
    assert mavlink_codec.decode(frame).tc1 == 0
