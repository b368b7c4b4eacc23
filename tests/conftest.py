"""Shared test helpers."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def run_mars(*args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess[str]:
    """Run the `mars` CLI in a child process (the same entry point as the console script), in
    a session of its own: on a timeout every process it started is ended too. Timeouts stay
    below the test's own limit (pytest-timeout, 300 s unless a test says otherwise), so that
    this one acts: the longest flight a test starts measured 111 s with the other worker busy
    (`mars experiment all --quick`), and the tests give such flights 240 s."""
    import os
    import signal

    cmd = [sys.executable, "-m", "flightstack.cli", *args]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=REPO, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        raise
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    return subprocess.CompletedProcess(cmd, proc.returncode, out, err)


@pytest.fixture
def write_toml(tmp_path: Path):
    """Write a TOML document to a file in the test's folder and return its path."""

    def write(text: str, name: str = "cfg.toml") -> Path:
        path = tmp_path / name
        path.write_text(text)
        return path

    return write


def free_udp_base(count: int, lo: int = 20000, hi: int = 60000) -> int:
    """A base port such that ``count`` consecutive UDP ports on 127.0.0.1 are free now."""
    import random
    import socket

    rng = random.Random()
    for _ in range(200):
        base = rng.randrange(lo, hi - count)
        socks = []
        try:
            for k in range(count):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + k))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free block of UDP ports")


class Proc:
    """A child process that is always ended: terminate, then kill after a grace period."""

    def __init__(self, args: list[str], **kw) -> None:
        self.args = args
        self.popen = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                      text=True, cwd=REPO, **kw)
        self.stdout = ""
        self.stderr = ""

    def stop(self, grace_s: float = 5.0) -> int:
        if self.popen.poll() is None:
            self.popen.terminate()
        try:
            self.stdout, self.stderr = self.popen.communicate(timeout=grace_s)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            self.stdout, self.stderr = self.popen.communicate(timeout=grace_s)
        return self.popen.returncode

    def __enter__(self) -> Proc:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def mars_proc(*args: str) -> Proc:
    return Proc([sys.executable, "-m", "flightstack.cli", *args])


def polyomino(n: int, seed: int, preset: str = "hardware") -> dict:
    """A random connected assembly of n units grown cell by cell (a configuration document)."""
    import random

    rng = random.Random(seed)
    cells = {(0, 0)}
    while len(cells) < n:
        cx, cy = rng.choice(sorted(cells))
        dx, dy = rng.choice([(1, 0), (-1, 0), (0, 1), (0, -1)])
        cells.add((cx + dx, cy + dy))
    size = 0.6 if preset == "hardware" else 0.65
    return {"name": f"poly{n}-{seed}", "unit": {"preset": preset},
            "units": [{"position": [size * x, size * y]} for x, y in sorted(cells)]}


class FixedOwnFlight:
    """A stand-in for a unit's own failsafe flight (`sim_bridge.px4_autopilot.Px4Autopilot`)
    that commands ``command`` on every motor: the endpoint tests check when the vehicle hands
    its motors to its own flight, not what that flight does (tested apart)."""

    def __init__(self, command: float) -> None:
        self.command = command
        self.disarm = False
        self.started_at: list[float] = []

    def start(self, t_s: float) -> None:
        self.started_at.append(t_s)

    def commands(self, t_s: float) -> tuple[float, float, float, float]:
        return (self.command,) * 4


# A machine that cannot keep a bare 2 ms loop on time cannot hold any real-time flight: there
# (and only there) a real-time test may say so instead of judging the tracking.
BARE_LOOP_MISSED_PCT = 5.0


def machine_keeps_time(period_s: float = 0.002, duration_s: float = 1.0) -> tuple[bool, float]:
    """A do-nothing loop paced at ``period_s`` for ``duration_s`` (sleeping to each period, as
    the leader does): whether it held its periods (at most `BARE_LOOP_MISSED_PCT` missed) and
    the share it missed (%). On a calm 2-core machine it misses none (measured 0 %)."""
    import time

    from flightstack.runtime.pacing import Pacer

    pacer = Pacer(period_s)
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        wait = pacer.remaining_s()
        if wait > 0:
            time.sleep(wait)
        pacer.due()
    missed_pct = 100.0 * pacer.missed_fraction
    return missed_pct <= BARE_LOOP_MISSED_PCT, missed_pct


def judge_real_time(summary: dict, held_pct: float) -> bool:
    """Whether a real-time flight's tracking is to be judged: always, unless the flight missed
    more than ``held_pct`` of its periods on a machine that cannot keep even a bare loop on time
    (probed now, after the flight); then a warning says why. A flight that missed its periods on
    a machine that keeps time fails here: the stack, not the machine, lost real time."""
    import warnings

    missed = float(summary["deadline_miss_pct"])
    if missed <= held_pct:
        return True
    keeps, bare_pct = machine_keeps_time()
    assert not keeps, (f"the flight missed {missed:.1f} % of its periods on a machine whose bare "
                       f"2 ms loop misses {bare_pct:.1f} %")
    warnings.warn(f"this machine misses {bare_pct:.0f} % of a bare 2 ms loop's periods (the flight "
                  f"{missed:.0f} %): tracking not judged (see docs/known-limits.md)",
                  stacklevel=2)
    return False
