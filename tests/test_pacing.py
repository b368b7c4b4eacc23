"""The real-time pacer on a clock handed in by the test (no wall time, so no flakiness).

Periods and times are binary fractions (0.25 s, 0.125 s) so that the schedule's sums are exact.
"""

from __future__ import annotations

import pytest

from flightstack.runtime.pacing import Pacer


class FakeClock:
    def __init__(self) -> None:
        self.now = 64.0

    def __call__(self) -> float:
        return self.now


def test_ticks_every_period_and_reports_lateness() -> None:
    clock = FakeClock()
    p = Pacer(0.25, clock)
    assert p.due() == 0.0  # the first tick is due at once
    assert p.due() is None
    assert p.remaining_s() == 0.25
    clock.now += 0.375
    assert p.due() == 0.125
    clock.now += 0.125  # the schedule kept its phase: next tick at +0.5
    assert p.due() == 0.0
    assert p.missed == 0 and p.realigned == 0


def test_a_long_stall_realigns_and_counts_the_missed_periods() -> None:
    clock = FakeClock()
    p = Pacer(0.25, clock)
    p.due()
    clock.now += 1.375  # 1.125 s late for the tick at +0.25: four whole periods missed
    assert p.due() == 1.125
    assert p.missed == 4 and p.realigned == 1
    assert p.remaining_s() == 0.25  # from now, not racing to catch up


def test_max_lag_tolerates_catch_up_below_it() -> None:
    clock = FakeClock()
    p = Pacer(0.25, clock, max_lag_s=2.0, first_tick_in_s=0.25)
    assert p.due() is None
    clock.now += 1.5
    ticks = 0
    while p.due() is not None:
        ticks += 1
    assert ticks == 6 and p.realigned == 0  # catches up the 6 periods it was behind


def test_a_non_positive_period_is_refused() -> None:
    with pytest.raises(ValueError, match="period_s"):
        Pacer(0.0)

