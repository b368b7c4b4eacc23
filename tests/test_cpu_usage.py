"""Where a flight's CPU goes (`flightstack.runtime.cpu_usage`): the window's shares from the
cumulative curves (by hand), and the meter against processes whose load is known (a busy loop
takes one core, a sleeping process none)."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest

from flightstack.runtime.cpu_usage import TOTAL, CpuMeter, CpuSample, cores_over, cpu_line


def test_shares_are_interpolated_between_samples_by_hand() -> None:
    """A process at 0.5 core from 0 to 2 s and idle after; another at 0.2 throughout. The
    window 1.5-3.0 s: (0.25 + 0) / 1.5 = 0.1667 and 0.2 (ends interpolated between samples)."""
    samples = [CpuSample(t, {"a": min(t, 2.0) * 0.5, "b": 0.2 * t}) for t in (0.0, 1.0, 2.0,
                                                                             3.0, 4.0)]
    cores = cores_over(samples, 1.5, 3.0)
    assert cores["a"] == pytest.approx(0.25 / 1.5)
    assert cores["b"] == pytest.approx(0.2)
    assert cores[TOTAL] == pytest.approx(0.25 / 1.5 + 0.2)
    assert cores_over(samples, 3.0, 1.5) == {}  # an empty window
    assert cores_over(samples, -1.0, 2.0) == {}  # not covered by the samples


def test_the_meter_sees_a_busy_child_at_one_core_and_itself_idle_at_none() -> None:
    """A child spinning for 1.5 s is one core (within 0.15: the other core runs this test's own
    sampling; measured 0.98-1.00), then 0 once it sleeps; this process, sleeping between
    samples, well under 0.1."""
    child = subprocess.Popen([sys.executable, "-c",
                              "import time\nt = time.monotonic() + 1.5\n"
                              "while time.monotonic() < t: pass\ntime.sleep(3)"])
    try:
        meter = CpuMeter()
        meter.watch("busy", child.pid)
        meter.watch_own("me")
        t0 = time.monotonic()
        while time.monotonic() - t0 < 3.0:
            meter.sample()
            time.sleep(0.1)
        busy = cores_over(meter.samples, t0 + 0.3, t0 + 1.3)
        idle = cores_over(meter.samples, t0 + 1.8, t0 + 2.8)
    finally:
        child.kill()
        child.wait()
    assert busy["busy"] == pytest.approx(1.0, abs=0.15), busy
    assert idle["busy"] < 0.02, idle
    assert busy["me"] < 0.1 and idle["me"] < 0.1, (busy, idle)


def test_the_summary_line_names_each_process_and_the_followers_as_a_range() -> None:
    line = cpu_line({"leader": 0.25, "simulator": 0.2, "follower0": 0.05, "follower1": 0.07,
                     "launcher": 0.01, TOTAL: 0.58}, 2)
    assert line == ("leader 0.25, simulator 0.20, mars fly itself 0.01, followers 0.05-0.07 "
                    "each; the flight 0.58 of 2 cores")
