"""MAVLink 2 frames packed and unpacked in a few microseconds, as pymavlink's own messages.

pymavlink's generic ``pack`` and ``decode`` walk every field's layout in Python at every call
(17-30 us a message here), and every process of a flight packs and decodes several messages per
2 ms period. This codec does the same with each message type's layout worked out once
(`_Layout`): the wire-order fields, the arrays, the strings, the CRC extra byte. It reads and
writes pymavlink's message objects (`mavlink.MAVLink_*_message`), uses the encoder's sequence
number, ids and signing state as pymavlink does, and is tested against pymavlink both ways on
every message of the dialect.

Frames are MAVLink 2 (``0xFD``); MAVLink 1 frames are left to pymavlink.
"""

from __future__ import annotations

import hashlib
import struct

import fastcrc

from flightstack.wire.dialect import mavlink

crc = _crc = fastcrc.crc16.mcrf4xx  # MAVLink's X.25 checksum (of bytes)
_HEADER = struct.Struct("<BBBBBBBHB")
_SIGNED = 0x01
_SIGNATURE_LEN = 13
_LINK_STAMP = struct.Struct("<BQ")


class _Layout:
    """One message type's wire layout: fields in wire order, their array lengths, which are
    strings (pymavlink keeps their raw bytes in ``_<name>_raw``)."""

    __slots__ = ("arrays", "attrs", "base", "cls", "crc_extra", "fields", "plain", "size",
                 "strings", "unpacker", "wire")

    def __init__(self, cls: type[mavlink.MAVLink_message]) -> None:
        self.cls = cls
        self.unpacker = cls.unpacker
        self.size = cls.unpacker.size
        self.crc_extra = bytes([cls.crc_extra])
        wire = list(cls.ordered_fieldnames)
        lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
        types = dict(zip(cls.fieldnames, cls.fieldtypes, strict=True))
        strings = {n for n in wire if types[n] == "char" and lengths[n] > 0}
        # (attribute to read when packing, array length: 0 a scalar or a string)
        self.wire = [(f"_{n}_raw" if n in strings else n, 0 if n in strings else lengths[n])
                     for n in wire]
        self.plain = all(length == 0 for _, length in self.wire)
        self.attrs = [n for n, _ in self.wire]
        # unpacking: the constructor's arguments in its (declaration) order from the tuple
        starts, k = {}, 0
        for n in wire:
            starts[n] = k
            k += 1 if n in strings else max(1, lengths[n])
        self.arrays = [(starts[n], 0 if n in strings else lengths[n]) for n in cls.fieldnames]
        # building a message without its constructor (which assigns field by field): the
        # attributes every message of the type shares, taken from the first one built, plus the
        # fields; not for types with strings (their constructor also decodes the text)
        self.strings = bool(strings)
        self.fields = [(n, starts[n], lengths[n]) for n in cls.fieldnames]
        self.base: dict | None = None

    def payload(self, msg: mavlink.MAVLink_message) -> bytes:
        if self.plain:
            return self.unpacker.pack(*[getattr(msg, n) for n in self.attrs])
        values: list = []
        for name, length in self.wire:
            v = getattr(msg, name)
            if length:
                values.extend(v)
            else:
                values.append(v)
        return self.unpacker.pack(*values)

    def message(self, t: tuple) -> mavlink.MAVLink_message:
        base = self.base
        if base is not None:
            d = base.copy()
            if self.plain:
                d.update(zip(self.attrs, t, strict=True))
            else:
                for name, start, length in self.fields:
                    d[name] = list(t[start:start + length]) if length else t[start]
            msg = object.__new__(self.cls)
            msg.__dict__ = d
            return msg
        args = []
        for start, length in self.arrays:
            if length:
                args.append(list(t[start:start + length]))
            else:
                v = t[start]
                args.append(v.rstrip(b"\x00") if isinstance(v, bytes) else v)
        msg = self.cls(*args)
        if not self.strings:
            names = set(self.cls.fieldnames)
            self.base = {k: v for k, v in msg.__dict__.items() if k not in names}
        return msg


_LAYOUTS: dict[int, _Layout] = {}


def _layout(msg_id: int) -> _Layout | None:
    lay = _LAYOUTS.get(msg_id)
    if lay is None:
        cls = mavlink.mavlink_map.get(msg_id)
        if cls is None:
            return None
        lay = _LAYOUTS[msg_id] = _Layout(cls)
    return lay


def field_index(msg_id: int) -> dict[str, int | slice]:
    """Where each field of message ``msg_id`` sits in `fields`' tuple: an index for a scalar or
    a string, a slice for an array (readers of the hot messages look their fields up once)."""
    lay = _layout(msg_id)
    if lay is None:
        raise ValueError(f"message id {msg_id} is not in the dialect")
    out: dict[str, int | slice] = {}
    k = 0
    for (_, length), name in zip(lay.wire, lay.cls.ordered_fieldnames, strict=True):
        out[name] = slice(k, k + length) if length else k
        k += max(1, length)
    return out


def encode(mav: mavlink.MAVLink, msg: mavlink.MAVLink_message) -> bytes:
    """``msg`` as a MAVLink 2 frame from ``mav`` (its sequence number, ids and, when it signs,
    its key, link id and timestamp), as ``msg.pack(mav)`` makes it."""
    msg_id = msg.get_msgId()
    lay = _layout(msg_id)
    if lay is None or type(msg) is not lay.cls:
        return msg.pack(mav)
    return encode_payload(mav, msg_id, lay.payload(msg))


def encode_payload(mav: mavlink.MAVLink, msg_id: int, payload: bytes) -> bytes:
    """A frame of message ``msg_id`` around its packed ``payload`` (wire order, full length):
    what `encode` does once a message is packed, for callers that pack their hot messages with
    a `struct.Struct` of their own (no message object)."""
    lay = _layout(msg_id)
    if lay is None:
        raise ValueError(f"message id {msg_id} is not in the dialect")
    n = len(payload)
    while n > 1 and payload[n - 1] == 0:  # MAVLink 2 drops trailing zero bytes
        n -= 1
    signing = mav.signing
    sign = signing.sign_outgoing
    buf = bytearray(_HEADER.pack(0xFD, n, _SIGNED if sign else 0, 0, mav.seq, mav.srcSystem,
                                 mav.srcComponent, msg_id & 0xFFFF, msg_id >> 16))
    buf += payload[:n]
    buf += struct.pack("<H", _crc(bytes(buf[1:]) + lay.crc_extra))
    if sign:
        buf += _LINK_STAMP.pack(signing.link_id, signing.timestamp)[:7]
        buf += hashlib.sha256(signing.secret_key + buf).digest()[:6]
        signing.timestamp += 1
    mav.seq = (mav.seq + 1) % 256
    mav.total_packets_sent += 1
    mav.total_bytes_sent += len(buf)
    return bytes(buf)


def _checked(frame: bytes) -> tuple[_Layout, int, bytes] | None:
    """A MAVLink 2 frame's layout, message id and payload (zero bytes put back up to the full
    length) once its length and CRC check out; None otherwise or for an unknown type."""
    if len(frame) < 12 or frame[0] != 0xFD:
        return None
    n, flags = frame[1], frame[2]
    sig = _SIGNATURE_LEN if flags & _SIGNED else 0
    if len(frame) != n + 12 + sig:
        return None
    msg_id = frame[7] | frame[8] << 8 | frame[9] << 16
    lay = _layout(msg_id)
    if lay is None:
        return None
    end = 10 + n
    if _crc(frame[1:end] + lay.crc_extra) != frame[end] | frame[end + 1] << 8:
        return None
    body = frame[10:end]
    if n < lay.size:
        body = body + bytes(lay.size - n)
    return lay, msg_id, body[:lay.size]


def fields(frame: bytes) -> tuple | None:
    """The fields of one MAVLink 2 frame in wire order (arrays flattened, strings as raw
    bytes), CRC checked, with no message object built: the hot paths' reading of the few
    messages they act on every period. None when malformed or of an unknown type."""
    checked = _checked(frame)
    if checked is None:
        return None
    try:
        return checked[0].unpacker.unpack(checked[2])
    except struct.error:
        return None


def decode(frame: bytes) -> mavlink.MAVLink_message | None:
    """The message of one MAVLink 2 frame (CRC checked; the signature is not: that is
    `flightstack.wire.protocol.SignatureVerifier`'s), or None when it is malformed, of an unknown
    type, or not MAVLink 2."""
    checked = _checked(frame)
    if checked is None:
        return None
    lay, msg_id, body = checked
    try:
        msg = lay.message(lay.unpacker.unpack(body))
    except (struct.error, ValueError, TypeError, UnicodeDecodeError):
        return None
    n = frame[1]
    msg._header = mavlink.MAVLink_header(msg_id, frame[2], frame[3], n, frame[4], frame[5],
                                         frame[6])
    msg._msgbuf = bytearray(frame)
    msg._crc = frame[10 + n] | frame[11 + n] << 8
    return msg
