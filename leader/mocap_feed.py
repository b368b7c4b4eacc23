"""The leader's clock and state from motion capture: signed ``TIMESYNC`` ticks (the simulator's
time) and ``ODOMETRY`` samples, each gated against the time expected, into the estimator (or, on
the truth path, taken whole).

The clock is the simulator's ticks when they come, else the newest sample's time plus the nominal
latency, advanced by the wall clock in between (`flightstack.wire.sim_clock.SimClock`). A tick or
sample further than ``time_gate_s`` from the time expected is refused and counted, and in real
time the ticks may discipline the clock but never drive it faster than 1.1 times the leader's
own."""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Callable

import numpy as np

from flightstack.control.estimation import StateEstimator
from flightstack.model.rotations import rotation_matrix
from flightstack.wire.mavlink_codec import field_index
from flightstack.wire.protocol import MOCAP_SYSTEM_ID, Frame, mavlink
from flightstack.wire.sim_clock import SimClock
from leader.sockets import LeaderError

_ODO = field_index(mavlink.MAVLINK_MSG_ID_ODOMETRY)
_TS1 = field_index(mavlink.MAVLINK_MSG_ID_TIMESYNC)["ts1"]


class Odometry:
    """What the leaders read of a motion-capture ``ODOMETRY``: its time, pose and (on an exact
    feed) velocities, straight from the frame's fields."""

    __slots__ = ("p", "q", "rates", "time_usec", "v_body")

    def __init__(self, fields: tuple) -> None:
        self.time_usec = int(fields[0])
        self.p = fields[_ODO["x"]:_ODO["z"] + 1]
        self.q = fields[_ODO["q"]]
        self.v_body = fields[_ODO["vx"]:_ODO["vz"] + 1]
        self.rates = fields[_ODO["rollspeed"]:_ODO["yawspeed"] + 1]

    def full_state(self, p: np.ndarray, q: np.ndarray) -> np.ndarray | None:
        """The whole state ``[p, q, v (world), w]`` when the sample carries velocities (an
        exact feed), else None (a pose: the estimator's to fill in)."""
        v, w = self.v_body, self.rates
        if not all(math.isfinite(c) for c in (*v, *w)):
            return None
        return np.concatenate([p, q, rotation_matrix(q) @ np.asarray(v), w])


def read_mocap(frame: Frame, refused: Counter) -> int | Odometry | None:
    """A motion-capture frame as the leaders take it: a clock tick (``TIMESYNC``: the
    simulator's time, us), a sample (`Odometry`), or None (another kind; malformed ones
    counted)."""
    if frame.msg_id not in (mavlink.MAVLINK_MSG_ID_TIMESYNC, mavlink.MAVLINK_MSG_ID_ODOMETRY):
        return None
    f = frame.fields()
    if f is None:
        refused["mocap_malformed"] += 1
        return None
    if frame.msg_id == mavlink.MAVLINK_MSG_ID_TIMESYNC:
        return int(f[_TS1]) // 1000
    return Odometry(f)


def gated_pose(sample: Odometry, last_us: int, now_us: Callable[[], int] | None, gate_us: float,
               refused: Counter) -> tuple[np.ndarray, np.ndarray] | None:
    """A sample's position and attitude, or None: not newer than ``last_us``, or further than
    ``gate_us`` from the clock ``now_us`` (None before the clock runs), or not finite; the last
    two counted in ``refused`` (both leaders' gate)."""
    if sample.time_usec <= last_us:
        return None
    if now_us is not None and abs(sample.time_usec - now_us()) > gate_us:
        refused["mocap_time_jump"] += 1
        return None
    if not all(math.isfinite(c) for c in (*sample.p, *sample.q)):
        refused["mocap_not_finite"] += 1
        return None
    return np.array(sample.p, dtype=float), np.array(sample.q, dtype=float)


class MocapFeed:
    """The newest state (``state``), the clock (``tick_us``, `now_us`) and the simulator's
    time (``sim_time_s``: the recordings' timeline). ``flying``: before take-off the estimator
    starts again from every sample (at rest)."""

    def __init__(self, estimator: StateEstimator | None, lockstep: bool, period_s: float,
                 time_gate_s: float, refused: Counter) -> None:
        self.estimator = estimator
        self.lockstep = lockstep
        self.period_s = period_s
        self.gate_us = time_gate_s * 1e6
        self.refused = refused
        self.clock = SimClock(lockstep)
        self.tick_wall = -float("inf")  # when the current clock tick arrived
        self.sample_us = -1  # time stamp of the newest motion-capture sample
        self.state: np.ndarray | None = None  # the newest full state (truth path) or estimate
        self.sim_time_s = 0.0
        self.flying = False
        self._ticks = False  # the simulator's ticks seen (they then drive the clock)

    @property
    def tick_us(self) -> int:
        """The clock's last tick, microseconds (-1 before the first)."""
        return self.clock.tick_us

    def now_us(self) -> int:
        """The clock now (`SimClock`: never back in time)."""
        return self.clock.now_us(time.monotonic())

    def _set_clock(self, t_us: int, arrival_wall: float) -> None:
        self.tick_wall = arrival_wall
        self.clock.tick(t_us, self.tick_wall)
        self.sim_time_s = t_us * 1e-6

    def take(self, frame: Frame, arrival_wall: float) -> bool:
        """One signed frame from motion capture, arrived at ``arrival_wall`` (monotonic);
        True when the clock moved (a tick, or a sample when there are no ticks)."""
        if frame.system != MOCAP_SYSTEM_ID:
            return False
        got = read_mocap(frame, self.refused)
        if got is None:
            return False
        if isinstance(got, int):
            return self._tick(got, arrival_wall)
        pose = gated_pose(got, self.sample_us, self.now_us if self.tick_us >= 0 else None,
                          self.gate_us, self.refused)
        if pose is None:
            return False
        p, q = pose
        self.sample_us = got.time_usec
        est = self.estimator
        if est is not None:
            if not self.flying:  # at rest before take-off: start from the newest sample
                est.initialise(self.sample_us * 1e-6, p, q)
            else:
                est.correct_pose(self.sample_us * 1e-6, p, q)
            x = est.state() if self.state is None or not self.flying else self.state
        else:
            full = got.full_state(p, q)
            if full is None:
                raise LeaderError("motion capture sends poses only (no velocities): the leader "
                                  "needs its estimator (--state estimate)")
            x = full
        self.state = x
        if not self._ticks:
            latency_us = 0 if est is None else int(est.s.latency_s * 1e6)
            if self.sample_us + latency_us > self.tick_us:
                self._set_clock(self.sample_us + latency_us, arrival_wall)
                return True
        return False

    def _tick(self, t_us: int, arrival_wall: float) -> bool:
        if t_us <= self.tick_us:
            return False
        if self.tick_us >= 0 and abs(t_us - self.now_us() - (
                self.period_s * 1e6 if self.lockstep else 0)) > self.gate_us:
            self.refused["mocap_time_jump"] += 1
            return False
        if not self.lockstep and self.tick_us >= 0 and t_us - self.tick_us \
                > 1.1 * (arrival_wall - self.tick_wall) * 1e6 + 2000:
            # real time: the clock may be disciplined by signed ticks, never driven faster
            # than 1.1 times the leader's own clock
            self.refused["mocap_clock_too_fast"] += 1
            return False
        self._ticks = True
        self._set_clock(t_us, arrival_wall)
        return True

    def predict(self, t_s: float, applied: np.ndarray) -> None:
        """The estimate carried to ``t_s`` (within most of a period) under the wrench
        ``applied``, as ``state``: catching up after a late step, or to a primary's time."""
        est = self.estimator
        assert est is not None
        while est.t_s < t_s - 0.75 * self.period_s:
            est.predict(applied)
        self.state = est.state()

    def lost(self, state_loss_s: float) -> bool:
        """No motion capture for longer than ``state_loss_s`` (the estimator's own account, or
        the newest sample's age on the truth path)."""
        if self.estimator is not None:
            return self.estimator.health().since_last_s > state_loss_s
        return (self.now_us() - self.sample_us) * 1e-6 > state_loss_s
