"""The real-time pacer: one fixed-period schedule on a clock that is handed in; and the
watchdog that judges a control loop by what its units feel.

The leader's control loop and the simulator's real-time loop tick through `Pacer`. A tick that
comes later than ``max_lag_s`` re-aligns the schedule to now instead of racing to catch up, and
the periods that went by without a tick are counted.

A period that starts late costs the units little: each follower holds the last command for
its hold (0.3 s), bridging a short silence with the mean of the recent commands, and the
controller flies from the newest state. `OverloadMonitor` therefore judges two things against a
`LoopBudget`: a stall (no period for longer than the units' hold: they flew their own descent
meanwhile) and a loop too slow to be the controller it was designed as (fewer than half its
periods over a window of seconds). Either, and the leader refuses to take off, or lands;
slow spells shorter than that are counted, not acted on.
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
    """What a control loop may miss and still fly: no period later than ``hold_s`` after the
    last (the followers' hold on a silent leader: a longer stall has them fly their own
    descent), and at most ``max_missed_fraction`` of the periods of any ``window_s`` (a loop at
    half its rate for two seconds is not the controller it was tuned as; a busy machine's slow
    spells of a tenth of a second stay well inside)."""

    window_s: float = 1.0
    max_missed_fraction: float = 0.4
    hold_s: float = 0.3

    def __post_init__(self) -> None:
        if not self.window_s > 0 or not 0 < self.max_missed_fraction < 1 or \
                not self.hold_s > 0:
            raise ValueError(f"loop budget: window_s and hold_s must be > 0 and "
                             f"max_missed_fraction in (0, 1), got {self.window_s}, "
                             f"{self.hold_s}, {self.max_missed_fraction}")


class OverloadMonitor:
    """A `Pacer`'s ticks against a `LoopBudget`. `tick` once per executed period: the reason
    once the loop is over its budget (a stall longer than the units' hold, or too many missed
    periods in the last ``window_s`` of its clock: a window not yet full counts as half full at
    least), else None."""

    def __init__(self, pacer: Pacer, budget: LoopBudget | None = None) -> None:
        self.pacer = pacer
        self.budget = budget or LoopBudget()
        self._window: deque[tuple[float, int]] = deque()  # (tick time, periods missed before)
        self._missed_in_window = 0
        self._last_missed = pacer.missed
        self._last_tick_s: float | None = None
        self._half_window = 0.5 * self.budget.window_s / pacer.period_s  # periods
        self.worst_fraction = 0.0  # the worst window so far
        self.longest_stall_s = 0.0  # the longest time between two periods' starts

    def tick(self) -> str | None:
        now = self.pacer.clock()
        b = self.budget
        stall = 0.0 if self._last_tick_s is None else now - self._last_tick_s
        self._last_tick_s = now
        self.longest_stall_s = max(self.longest_stall_s, stall)
        missed = self.pacer.missed - self._last_missed
        self._last_missed = self.pacer.missed
        w = self._window
        w.append((now, missed))
        self._missed_in_window += missed
        while w[0][0] < now - b.window_s:
            self._missed_in_window -= w.popleft()[1]
        # over the periods the window has seen (ticked or missed), but never over less than
        # half a window: a start's few late periods (the first solves, cold caches) are not
        # half of everything yet
        seen = max(len(w) + self._missed_in_window, self._half_window)
        fraction = self._missed_in_window / seen
        self.worst_fraction = max(self.worst_fraction, fraction)
        if stall > b.hold_s:
            return (f"control loop stalled for {stall:.2f} s, longer than the units' hold "
                    f"({b.hold_s:g} s): they flew their own descent")
        if fraction > b.max_missed_fraction:
            return (f"control loop overloaded: {100 * fraction:.0f} % of the last "
                    f"{b.window_s:g} s of periods missed (budget "
                    f"{100 * b.max_missed_fraction:.0f} %)")
        return None

    def report(self) -> dict[str, float]:
        b = self.budget
        return {"window_s": b.window_s, "budget_missed_pct": 100.0 * b.max_missed_fraction,
                "worst_window_missed_pct": 100.0 * self.worst_fraction,
                "hold_s": b.hold_s, "longest_stall_s": self.longest_stall_s}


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
