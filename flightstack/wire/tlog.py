"""MAVLink telemetry logs (``.tlog``): every frame a process sends or receives, as pymavlink's
``mavlogfile`` reads them (``mavutil.mavlink_connection("F.tlog")``, ``mavlogdump.py``): each
frame is preceded by its wall-clock time in microseconds since the Unix epoch, as a big-endian
unsigned 64-bit integer. Frames keep their bytes, signatures included.

A `NullTlog` stands in when no log is wanted, so callers never test for ``None``.
"""

from __future__ import annotations

import struct
import time
from pathlib import Path

_STAMP = struct.Struct(">Q")


class Tlog:
    """Appends frames to a ``.tlog`` file (buffered; ``close`` flushes)."""

    def __init__(self, path: str | Path, clock=time.time) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("wb", buffering=1 << 16)
        self._clock = clock
        self.frames = 0

    def write(self, frame: bytes) -> None:
        self._file.write(_STAMP.pack(int(self._clock() * 1e6)) + frame)
        self.frames += 1

    def write_all(self, frames: list[bytes]) -> None:
        """Frames sent or received together (one datagram): one time stamp for all, one
        write."""
        if not frames:
            return
        stamp = _STAMP.pack(int(self._clock() * 1e6))
        self._file.write(stamp + stamp.join(frames))
        self.frames += len(frames)

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()


class NullTlog:
    """No log: the same calls, nothing written."""

    frames = 0

    def write(self, frame: bytes) -> None:
        pass

    def write_all(self, frames: list[bytes]) -> None:
        pass

    def close(self) -> None:
        pass


def open_tlog(path: str | Path | None) -> Tlog | NullTlog:
    return Tlog(path) if path else NullTlog()
