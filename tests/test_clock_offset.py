"""The follower's map of the leader's clock: minimum delay, allowed to drift at 1 ms/s."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from flightstack.wire.clock_offset import DRIFT_RATE, ClockOffset
from flightstack.wire.sim_clock import SimClock

pytestmark = pytest.mark.concurrent  # judges nothing on the wall clock


def _stream(c: ClockOffset, t0: float, t1: float, offset, delay, rng, period=0.002):
    """Messages every ``period`` of our clock from t0 to t1; returns their ages."""
    ages = []
    for t in np.arange(t0, t1, period):
        stamp = t - offset(t)  # the sender's clock reading at our time t
        d = delay(t) + rng.uniform(0.0, 0.004)  # 0-4 ms jitter above the base delay
        c.observe(t + d, stamp)
        ages.append(c.age_s(t + d, stamp))
    return np.array(ages)


def test_a_steady_link_maps_to_the_jitter_above_the_fastest_transit() -> None:
    c, rng = ClockOffset(), np.random.default_rng(1)
    ages = _stream(c, 0.0, 10.0, lambda t: 5.0, lambda t: 0.010, rng)
    # after the first second the fastest transit has been seen: ages are the jitter, 0-4 ms,
    # plus at most drift_rate x the time since the fastest one (a few ms at most here)
    assert ages[500:].min() >= -1e-12 and ages[500:].max() < 0.004 + 0.002
    assert c.age_s(0.0, 0.0) == pytest.approx(-c.offset_s)


def test_clocks_100_ppm_apart_stay_mapped_for_an_hour() -> None:
    """Without the drift allowance the age would grow by 100 us per second: 0.36 s after an hour."""
    c, rng = ClockOffset(), np.random.default_rng(2)
    ages = _stream(c, 0.0, 3600.0, lambda t: 5.0 + 1e-4 * t, lambda t: 0.010, rng, period=0.05)
    assert ages[100:].max() < 0.004 + 1e-4 * 0.05 + 0.01  # jitter, one period's drift, margin
    c2, rng2 = ClockOffset(drift_rate=0.0), np.random.default_rng(2)
    assert _stream(c2, 0.0, 3600.0, lambda t: 5.0 + 1e-4 * t, lambda t: 0.010, rng2,
                   period=0.05)[-1] > 0.35


def test_a_sudden_extra_delay_counts_as_age_until_drifted_away() -> None:
    c, rng = ClockOffset(), np.random.default_rng(3)
    _stream(c, 0.0, 5.0, lambda t: 0.0, lambda t: 0.010, rng)
    # from t = 5 s every message takes 0.2 s longer: 0.2 s old at once. A message with jitter j
    # is older than the follower's 0.1 s limit until the offset has risen by 0.1 + j, so the
    # last stale one comes (0.1 + up to 0.004) / DRIFT_RATE after the step: 100-104 s (by hand)
    ages = _stream(c, 5.0, 200.0, lambda t: 0.0, lambda t: 0.210, rng, period=0.01)
    times = np.arange(5.0, 200.0, 0.01)
    assert ages[0] == pytest.approx(0.2, abs=0.005)
    stale_until = times[np.nonzero(ages > 0.1)[0][-1]]
    assert 5.0 + 0.1 / DRIFT_RATE - 1.0 < stale_until < 5.0 + 0.104 / DRIFT_RATE + 1.0
    assert ages[-1] < 0.006  # forgiven in the end


def test_a_sender_clock_that_jumps_ahead_is_taken_at_once() -> None:
    c, rng = ClockOffset(), np.random.default_rng(4)
    _stream(c, 0.0, 2.0, lambda t: 3.0, lambda t: 0.010, rng)
    ages = _stream(c, 2.0, 3.0, lambda t: 2.5, lambda t: 0.010, rng)  # sender 0.5 s ahead
    assert ages.max() < 0.0045  # never stale: the smaller offset replaces the old one


def test_the_leaders_clock_never_goes_back_when_a_tick_comes_behind_it() -> None:
    """Ticks every 2 ms of simulator time arriving every 2.1 ms of wall time (a simulator 5 %
    slow): between ticks the clock runs on the wall clock and gets 2.079 ms ahead of the last
    tick, so the next tick (2 ms on) is behind it. The times given never decrease, and the
    clock's lead over the simulator does not accumulate: at the last tick it is the 2.079 ms
    run since the one before (hand count), as at the first."""
    clock = SimClock(lockstep=False)
    assert clock.now_us(0.0) == -1  # no tick yet
    given = []
    for k in range(1000):
        wall = k * 0.0021
        clock.tick(k * 2000, wall)
        for frac in (0.0, 0.5, 0.99):
            given.append(clock.now_us(wall + frac * 0.0021))
    assert all(b >= a for a, b in itertools.pairwise(given))
    assert given[3] == given[2]  # the second tick is behind: held at the last time given
    assert given[3] - 2000 == pytest.approx(79, abs=1)  # 2.079 ms after the first tick
    assert given[-1] - 999 * 2000 == pytest.approx(2079, abs=1)  # the same lead at the last
    lock = SimClock(lockstep=True)
    lock.tick(5000, 0.0)
    assert lock.now_us(3.0) == 5000  # lockstep: the last tick, whatever the wall clock
