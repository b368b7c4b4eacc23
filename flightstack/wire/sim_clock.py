"""The simulator's clock as a leader keeps it: the last tick, plus (real time) the wall time since.

Each tick of the simulator (or motion capture) sets the clock; between ticks, in real time, it
runs on the computer's monotonic clock. The clock never gives a time earlier than one it already
gave: the simulator runs a little slower or faster than the wall clock, so a tick may come a
little behind the running clock, and then the clock holds until the simulator catches up. The
commands a leader stamps with it therefore never go back in time, which is what the followers
order them by (a command older than the one applied is thrown away as superseded).
In lockstep the clock is the last tick.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field


@dataclass
class SimClock:
    lockstep: bool
    tick_us: int = -1  # the last tick, microseconds of simulator time (-1: none yet)
    tick_wall_s: float = field(default_factory=time.monotonic)  # when it came
    _given_us: int = field(default=-1, init=False)  # the latest time given

    def tick(self, t_us: int, wall_s: float) -> None:
        """The simulator's time ``t_us`` came at ``wall_s`` (monotonic seconds)."""
        self.tick_us = int(t_us)
        self.tick_wall_s = wall_s

    def now_us(self, wall_s: float) -> int:
        """The clock at ``wall_s`` (monotonic seconds): never earlier than a time given before."""
        if self.lockstep or self.tick_us < 0:
            return self.tick_us
        now = max(self._given_us, self.tick_us + int((wall_s - self.tick_wall_s) * 1e6))
        self._given_us = now
        return now
