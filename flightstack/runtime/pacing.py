"""The real-time pacer: one fixed-period schedule on a clock that is handed in.

The leader's control loop, the follower's forwarding loop and the simulator's real-time loop
all tick through it. A tick that comes later than ``max_lag_s`` re-aligns the schedule to now
instead of racing to catch up, and the periods that went by without a tick are counted.
"""

from __future__ import annotations

import gc
import time
from collections.abc import Callable
from dataclasses import dataclass, field


@dataclass
class Pacer:
    """Ticks every ``period_s`` of ``clock`` (seconds); ``max_lag_s`` defaults to one period."""

    period_s: float
    clock: Callable[[], float] = time.monotonic
    max_lag_s: float | None = None
    first_tick_in_s: float = 0.0
    missed: int = field(default=0, init=False)  # periods skipped by re-alignment
    realigned: int = field(default=0, init=False)  # how often the schedule was re-aligned

    def __post_init__(self) -> None:
        if not self.period_s > 0:
            raise ValueError(f"period_s: must be positive, got {self.period_s}")
        self.next_s = self.clock() + self.first_tick_in_s

    def remaining_s(self) -> float:
        """Time until the next tick (0 when it is due)."""
        return max(0.0, self.next_s - self.clock())

    def due(self) -> float | None:
        """Lateness (s) of the tick that is due now, advancing the schedule; None if none is."""
        now = self.clock()
        if now < self.next_s:
            return None
        late = now - self.next_s
        limit = self.period_s if self.max_lag_s is None else self.max_lag_s
        if late > limit:
            self.missed += int(late / self.period_s)
            self.realigned += 1
            self.next_s = now + self.period_s
        else:
            self.next_s += self.period_s
        return late


def freeze_heap() -> None:
    """Move everything allocated so far out of the garbage collector's reach, before a
    real-time loop: a full collection of a start-up heap (numpy, rerun, cyclonedds, pymavlink)
    otherwise stalls the loop for 100-200 ms (measured on the simulator, 2-core VM)."""
    gc.collect()
    gc.freeze()
