"""A streaming ULog writer: PX4's log format, written as the flight goes (PX4's logger does the
same), so that PX4's own tools open what a simulated unit logged (pyulog's ``ulog_info`` and
``ulog2csv``, PlotJuggler, Flight Review).

The file is the 16-byte header, the flag bits, then the definitions (formats, information,
parameters) and, from the first subscription on, the data: samples of the subscribed topics,
logged text and parameters changed in flight. Each message is ``uint16 size, uint8 type`` and
its payload, little-endian; a topic's format starts with ``uint64_t timestamp`` (microseconds),
and its samples are packed in the format's field order with no padding. Writes are buffered;
nothing is decoded or sorted afterwards, so a sample must come in time order per topic.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from pathlib import Path

MAGIC = b"ULog\x01\x12\x35"
VERSION = 1
# ULog's scalar types and their struct codes
TYPES = {"int8_t": "b", "uint8_t": "B", "int16_t": "h", "uint16_t": "H", "int32_t": "i",
         "uint32_t": "I", "int64_t": "q", "uint64_t": "Q", "float": "f", "double": "d",
         "bool": "?", "char": "c"}
# the logged text's levels (ASCII digits, as syslog's)
LEVELS = {"emergency": b"0", "alert": b"1", "critical": b"2", "error": b"3", "warning": b"4",
          "notice": b"5", "info": b"6", "debug": b"7"}
_HEADER = struct.Struct("<HB")


def _field_code(type_name: str) -> tuple[str, int]:
    """``float[4]`` -> ("ffff", 4); ``uint8_t`` -> ("B", 1)."""
    if type_name.endswith("]"):
        base, n = type_name[:-1].split("[")
        return TYPES[base] * int(n), int(n)
    return TYPES[type_name], 1


class ULogWriter:
    """One ULog file. Define (`add_format`, `info`, `parameter`), then `subscribe` the topics
    and `write` their samples; `log` text and `parameter` changes go between the samples."""

    def __init__(self, path: str | Path, start_us: int = 0) -> None:
        self.path = Path(path)
        self._f = open(self.path, "wb", buffering=1 << 16)  # noqa: SIM115 (closed in close)
        self._f.write(MAGIC + bytes([VERSION]) + struct.pack("<Q", start_us))
        # flag bits: no compatible or incompatible flags, nothing appended
        self._emit(b"B", bytes(16) + bytes(24))
        self._formats: dict[str, tuple[struct.Struct, int]] = {}
        self._next_id = 0
        self._data = False  # past the definitions (the first subscription)
        self.samples = 0

    def _emit(self, kind: bytes, payload: bytes) -> None:
        self._f.write(_HEADER.pack(len(payload), kind[0]) + payload)

    def add_format(self, name: str, fields: Sequence[tuple[str, str]]) -> None:
        """A topic's format: ``[(type, name), ...]``, ``("uint64_t", "timestamp")`` first."""
        if self._data:
            raise ValueError(f"ULog format {name!r}: formats go before the first subscription")
        if not fields or fields[0] != ("uint64_t", "timestamp"):
            raise ValueError(f"ULog format {name!r}: the first field must be uint64_t timestamp")
        codes, count = [], 0
        for type_name, _ in fields:
            code, n = _field_code(type_name)
            codes.append(code)
            count += n
        self._formats[name] = (struct.Struct("<" + "".join(codes)), count)
        text = name + ":" + "".join(f"{t} {n};" for t, n in fields)
        self._emit(b"F", text.encode())

    def info(self, key: str, value: str) -> None:
        """A piece of information about the log (``sys_name``, ``ver_sw``, ...), as text."""
        raw = value.encode()
        self._key_value(b"I", f"char[{len(raw)}] {key}", raw)

    def parameter(self, name: str, value: float | int) -> None:
        """A parameter's value: in the definitions, the value at the start; in the data, a
        change (PX4 logs one when it is set; readers date it by the sample before)."""
        if isinstance(value, int):
            self._key_value(b"P", f"int32_t {name}", struct.pack("<i", value))
        else:
            self._key_value(b"P", f"float {name}", struct.pack("<f", value))

    def _key_value(self, kind: bytes, key: str, raw: bytes) -> None:
        k = key.encode()
        self._emit(kind, bytes([len(k)]) + k + raw)

    def subscribe(self, name: str, multi_id: int = 0) -> int:
        """Start logging a topic of a known format; returns the id its samples carry."""
        if name not in self._formats:
            raise ValueError(f"ULog topic {name!r}: no format for it")
        self._data = True
        msg_id = self._next_id
        self._next_id += 1
        self._emit(b"A", struct.pack("<BH", multi_id, msg_id) + name.encode())
        return msg_id

    def packer(self, name: str) -> struct.Struct:
        """The struct a topic's samples are packed with (its format's fields, in order)."""
        return self._formats[name][0]

    def write(self, msg_id: int, packed: bytes) -> None:
        """One sample of a subscribed topic, packed by its `packer` (timestamp first)."""
        self._f.write(_HEADER.pack(len(packed) + 2, 68) + struct.pack("<H", msg_id) + packed)
        self.samples += 1

    def log(self, level: str, timestamp_us: int, text: str) -> None:
        """A line of logged text (PX4's ``PX4_INFO``, ``PX4_WARN`` and mavlink_log messages)."""
        self._emit(b"L", LEVELS[level] + struct.pack("<Q", timestamp_us) + text.encode())

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()
