"""The hot standby: the primary streams its controller state every period
(`send_controller_state`); the standby watches it (`PrimaryWatch`: its states, how long it has
been silent when it should have spoken, the takeovers) and shadows it (`shadow`) until it falls
silent."""

from __future__ import annotations

import contextlib
import math
import time
from collections import deque
from typing import Protocol

import numpy as np

from flightstack.control.flight import FlightController
from flightstack.control.supervisor import DESCENT, MISSION, FlightSupervisor
from flightstack.mission.trajectories import Trajectory
from flightstack.wire.protocol import (
    ControllerState,
    encode_controller_state,
    parse_controller_state,
)
from leader.mocap_feed import MocapFeed
from leader.options import MODE_DESCENT, MODE_DONE, MODE_MISSION, LeaderOptions
from leader.sockets import LeaderSockets


class PrimaryWatch:
    """The primary's states as they come (``states``), its last one, and the takeovers."""

    def __init__(self) -> None:
        self.states: deque[ControllerState] = deque()
        self.last_wall = -math.inf
        self.last: ControllerState | None = None
        self.takeover: dict[str, float] | None = None  # the last one
        self.takeovers = 0

    def take(self, msg) -> None:
        st = parse_controller_state(msg)
        if st is not None:
            self.states.append(st)
            self.last_wall = time.monotonic()

    def silent_s(self, lockstep: bool, feed: MocapFeed) -> float:
        """How long the primary has been silent when it should have spoken: in real time, since
        its last state (it speaks every period); in lockstep, since the step it has not
        answered."""
        now = time.monotonic()
        if not lockstep:
            return now - self.last_wall
        behind = self.last is not None and feed.tick_us > self.last.time_usec
        return now - feed.tick_wall if behind else 0.0

    def take_over(self, quiet_s: float, sim_time_s: float) -> None:
        self.takeovers += 1
        lp = self.last
        self.takeover = {"primary_silent_s": quiet_s, "sim_time_s": sim_time_s,
                         "primary_last_state_sim_s": lp.time_usec * 1e-6 if lp else 0.0,
                         "count": self.takeovers}


class Shadowing(Protocol):
    """What a standby's shadowing works with: the leader (`leader.app.Leader`)."""

    opts: LeaderOptions
    fc: FlightController
    feed: MocapFeed
    io: LeaderSockets
    primary: PrimaryWatch
    sup: FlightSupervisor | None
    traj: Trajectory
    period: float
    active: bool
    ref_t0_s: float
    start: tuple[float, ...]

    def poll(self, timeout_s: float) -> bool: ...
    def say(self, text: str) -> None: ...
    def mission_time(self) -> float: ...
    def new_reference(self) -> None: ...
    def watch_followers(self) -> None: ...


def shadow(leader: Shadowing) -> bool:
    """Follow the primary period by period (its wrench drives our rotor and estimator
    models; our APC solves alongside, so its warm start is current). True on takeover,
    False when the primary finished its mission."""
    opts, est, watch = leader.opts, leader.fc.estimator, leader.primary
    assert leader.sup is not None
    while True:
        leader.poll(0.005)
        while watch.states:
            st = watch.states.popleft()
            if st.mode == MODE_DONE:
                leader.say("the primary completed the mission: standby ends")
                return False
            if est is not None and est.initialised:
                while est.t_s < st.time_usec * 1e-6 - 0.75 * leader.period:
                    est.predict(leader.fc.actuators.output)
            if st.mode == MODE_DESCENT and stream_mode(leader.sup) == MODE_MISSION:
                if est is not None:
                    leader.feed.state = est.state()
                assert leader.feed.state is not None
                if leader.sup.land(leader.mission_time(), leader.feed.state,
                                   "the primary is landing"):
                    leader.new_reference()
            leader.fc.shadow(st.mission_s - leader.ref_t0_s, leader.traj, np.array(st.wrench))
            watch.last = st
        leader.watch_followers()
        quiet = watch.silent_s(opts.lockstep, leader.feed)
        if quiet > opts.takeover_s:
            leader.active = True
            watch.take_over(quiet, leader.feed.sim_time_s)
            leader.say(f"primary silent for {quiet * 1e3:.0f} ms: taking over at "
                       f"{leader.feed.sim_time_s:.3f} s")
            return True


def stream_mode(sup: FlightSupervisor | None) -> int:
    """The flight's mode as the controller-state stream carries it to a standby."""
    if sup is None or sup.mode == MISSION:
        return MODE_MISSION
    return MODE_DESCENT if sup.mode == DESCENT else MODE_DONE


def send_controller_state(leader: Shadowing, t: float, wrench: np.ndarray, x: np.ndarray) -> None:
    """The primary's controller state to the standby (once per period)."""
    d = leader.fc.disturbance()
    dist = (0.0,) * 6 if d is None else (*d.force_n, *d.torque_nm)
    st = ControllerState(leader.feed.now_us(), t, leader.start,
                         tuple(float(v) for v in wrench), tuple(float(v) for v in x[:13]),
                         tuple(float(v) for v in dist), stream_mode(leader.sup))
    with contextlib.suppress(OSError):
        leader.io.link.sendto(encode_controller_state(leader.io.mav, st),
                              (leader.opts.ports.host, leader.opts.ports.standby_leader))
