"""The real-time pacer: one fixed-period schedule on a clock that is handed in; and the loop's
budget of missed periods.

The leader's control loop, the follower's forwarding loop and the simulator's real-time loop
all tick through `Pacer`. A tick that comes later than ``max_lag_s`` re-aligns the schedule to
now instead of racing to catch up, and the periods that went by without a tick are counted.
`OverloadMonitor` judges those counts against a `LoopBudget`: a control loop that misses more
than its budget of the periods of any second cannot fly (the leader then refuses to take off,
or lands).
"""

from __future__ import annotations

import gc
import time
from collections import deque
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
        self._ticks = 0

    def remaining_s(self) -> float:
        """Time until the next tick (0 when it is due)."""
        return max(0.0, self.next_s - self.clock())

    @property
    def ticks(self) -> int:
        """Periods that ticked so far."""
        return self._ticks

    @property
    def missed_fraction(self) -> float:
        """Missed periods over elapsed periods (those that ticked and those that did not)."""
        return self.missed / max(1, self._ticks + self.missed)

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
        self._ticks += 1
        return late


@dataclass(frozen=True)
class LoopBudget:
    """What a control loop may miss and still fly: ``max_missed_fraction`` of the periods of
    any ``window_s``. The default, a quarter of a second's periods, is far beyond what a loop
    that keeps up misses (a few in a thousand over a flight), above the spells of a loaded
    virtual machine in which a loop that flies well misses a tenth of a second's periods (a
    fresh clone's demo landed at 11 % with 4.3 mm of mean error on the truth), below what a loop
    that cannot keep up misses (half, with 2.5 ms of work in a 2 ms period), and inside what the
    followers' hold on a silent leader (0.3 s) tolerates."""

    window_s: float = 1.0
    max_missed_fraction: float = 0.25

    def __post_init__(self) -> None:
        if not self.window_s > 0 or not 0 < self.max_missed_fraction < 1:
            raise ValueError(f"loop budget: window_s must be > 0 and max_missed_fraction in "
                             f"(0, 1), got {self.window_s}, {self.max_missed_fraction}")


class OverloadMonitor:
    """Missed periods over the last ``window_s`` of a `Pacer`'s ticks, against a `LoopBudget`.
    `tick` once per executed period; True once the window's missed fraction is over budget
    (a window not yet full counts as half full at least)."""

    def __init__(self, pacer: Pacer, budget: LoopBudget | None = None) -> None:
        self.pacer = pacer
        self.budget = budget or LoopBudget()
        self._window = deque(maxlen=max(1, round(self.budget.window_s / pacer.period_s)))
        self._missed_in_window = 0
        self._last_missed = pacer.missed
        self.worst_fraction = 0.0  # the worst window so far

    def tick(self) -> bool:
        missed = self.pacer.missed - self._last_missed
        self._last_missed = self.pacer.missed
        w = self._window
        if len(w) == w.maxlen:
            self._missed_in_window -= w[0]
        w.append(missed)
        self._missed_in_window += missed
        # over what the window has seen, but never over less than half a window: a start's
        # few late periods (the first solves, cold caches) are not half of everything yet
        seen = max(len(w) + self._missed_in_window, w.maxlen / 2)
        fraction = self._missed_in_window / seen
        self.worst_fraction = max(self.worst_fraction, fraction)
        return fraction > self.budget.max_missed_fraction

    def report(self) -> dict[str, float]:
        return {"window_s": self.budget.window_s,
                "budget_missed_pct": 100.0 * self.budget.max_missed_fraction,
                "worst_window_missed_pct": 100.0 * self.worst_fraction}


def freeze_heap() -> None:
    """Move everything allocated so far out of the garbage collector's reach, before a
    real-time loop: a full collection of a start-up heap (numpy, rerun, cyclonedds, pymavlink)
    otherwise stalls the loop for 100-200 ms (measured on the simulator, 2-core VM)."""
    gc.collect()
    gc.freeze()


def burn_cpu(duration_s: float) -> None:
    """Spend ``duration_s`` of CPU (fault injection: a computer too slow for its loop)."""
    end = time.perf_counter() + duration_s
    while time.perf_counter() < end:
        pass
