"""How old a stamped message is on the receiver's clock when sender and receiver clocks are free.

The smallest ``arrival - stamp`` seen is the offset between the two clocks plus the fastest
transit; the age of a later message is how much longer than that it took. Two free-running
clocks drift apart (crystals: up to about 100 ppm; a simulator that drops time: a step), so the
smallest offset is allowed to rise at ``drift_rate`` seconds per second: a drift below that rate
stays mapped for hours, while a sudden extra delay (a queue, a burst, a stalled sender) still
counts as age, for ``extra / drift_rate`` seconds before it is forgiven.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

DRIFT_RATE = 1e-3  # s/s: ten times the drift of two poor crystals


@dataclass
class ClockOffset:
    drift_rate: float = DRIFT_RATE
    offset_s: float = field(default=math.inf, init=False)  # receiver time - sender time, lowest
    _last_s: float | None = field(default=None, init=False)

    def observe(self, now_s: float, stamp_s: float) -> None:
        """One message stamped ``stamp_s`` (sender's clock) arrived at ``now_s`` (ours)."""
        if self._last_s is not None and math.isfinite(self.offset_s):
            self.offset_s += self.drift_rate * max(0.0, now_s - self._last_s)
        self._last_s = now_s
        self.offset_s = min(self.offset_s, now_s - stamp_s)

    def age_s(self, now_s: float, stamp_s: float) -> float:
        """How long ago, on our clock, the sender stamped ``stamp_s`` (beyond the fastest
        transit); infinite before the first message."""
        return now_s - (stamp_s + self.offset_s)
