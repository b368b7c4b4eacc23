"""The real-time pacer on a clock handed in by the test (no wall time, so no flakiness).

Periods and times are binary fractions (0.25 s, 0.125 s) so that the schedule's sums are exact.
"""

from __future__ import annotations

import pytest

from flightstack.runtime.pacing import Pacer

pytestmark = pytest.mark.concurrent  # the clock is handed in by the test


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



def test_missed_periods_are_counted_over_elapsed_periods_and_judged_per_window() -> None:
    """A 0.25 s loop with a budget of a fifth of the periods of any 2 s (stalls not judged here:
    a hold of 10 s): 7 ticks on time (0 .. 1.5 s), then one 1.125 s late (at 2.875 s, 4
    periods missed): the window (0.875 .. 2.875 s) holds the ticks at 1, 1.25, 1.5 and 2.875 s
    and the 4 missed, 4 of 8 > 1/5, over budget; the fraction over the whole run counts the
    missed periods over all elapsed ones (4 of 4 + 8). The late tick leaves the window once
    its time is more than 2 s ago: after nine good periods, not eight."""
    from flightstack.runtime.pacing import LoopBudget, OverloadMonitor

    clock = FakeClock()
    p = Pacer(0.25, clock)
    m = OverloadMonitor(p, LoopBudget(window_s=2.0, max_missed_fraction=0.2, hold_s=10.0))
    for _ in range(7):
        assert p.due() is not None
        assert m.tick() is None
        clock.now += 0.25
    clock.now += 1.125  # the tick due now comes 1.125 s late
    assert p.due() == 1.125 and p.missed == 4
    assert "50 % of the last 2 s of periods missed" in (m.tick() or "")
    assert m.worst_fraction == pytest.approx(4 / 8)
    assert p.ticks == 8 and p.missed_fraction == pytest.approx(4 / 12)
    for k in range(9):  # nine good periods push the late one out of the window
        clock.now += 0.25
        assert p.due() == 0.0
        over = m.tick()
        assert (over is None) == (k == 8)
    assert m.report()["worst_window_missed_pct"] == pytest.approx(50.0)
    # a first period 0.375 s late (1 missed) is half of what was seen then, but a window not
    # yet full counts as half full at least (32 periods of 8 s: 16): 1 of 16 < 1/5, and after
    # six good periods 1 of 16 still
    clock2 = FakeClock()
    p2 = Pacer(0.25, clock2)
    m2 = OverloadMonitor(p2, LoopBudget(window_s=8.0, max_missed_fraction=0.2, hold_s=10.0))
    clock2.now += 0.375
    assert p2.due() == 0.375 and p2.missed == 1
    assert m2.tick() is None
    for _ in range(6):
        clock2.now += 0.25
        assert p2.due() == 0.0
        assert m2.tick() is None
    assert m2.worst_fraction == pytest.approx(1 / 16)
    with pytest.raises(ValueError, match="max_missed_fraction"):
        LoopBudget(max_missed_fraction=1.5)


def test_a_stall_longer_than_the_units_hold_is_over_budget_a_shorter_one_is_not() -> None:
    """The default budget (0.3 s hold, 40 % of any 1 s) on a 2 ms loop: after 2 s on time, a
    period 0.248 s late (0.25 s after the last start) misses 124 whole periods: with the ticks
    of the second before it (375 of them from 1.25 s, plus this one) that is 124 of 500, under
    40 %, and shorter than the hold: flown through. A period 0.35 s late later on is
    longer than the hold: over budget, whatever the missed fraction."""
    from flightstack.runtime.pacing import OverloadMonitor

    clock = FakeClock()
    p = Pacer(0.002, clock)
    m = OverloadMonitor(p)
    for _ in range(1000):
        assert p.due() is not None and m.tick() is None
        clock.now += 0.002
    clock.now += 0.248  # the period due at 2.0 s starts at 2.248 s: 0.25 s after the last
    assert p.due() == pytest.approx(0.248) and p.missed == 124
    assert m.tick() is None
    assert m.longest_stall_s == pytest.approx(0.25)
    # (the tick at the window's very edge, 1.248 s, falls either side in floating point)
    assert m.worst_fraction == pytest.approx(124 / 500, abs=0.001)
    for _ in range(1000):
        clock.now += 0.002
        assert p.due() is not None and m.tick() is None
    clock.now += 0.35
    assert p.due() is not None
    assert "stalled for 0.35 s, longer than the units' hold (0.3 s)" in (m.tick() or "")
