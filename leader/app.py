"""The leader: APC + allocation at the control rate on the motion-capture state, commands to
every follower as signed SET_ACTUATOR_CONTROL_TARGET, a watch on follower heartbeats and rotors.

Trust: every frame on both sockets must carry a valid MAVLink 2 signature with the flight key
(new streams within a minute of local time); the rest is refused and counted. The mission clock
is the leader's own (a step count in lockstep, the monotonic clock in real time): no packet moves
it. Clock ticks and samples more than 0.5 s from the expected time are refused.

Failsafes (decided by `flightstack.control.supervisor`, acted on here): motion capture silent
for ``state_loss_s``: a descent at ``descent_mps`` on the units' attitude and vertical telemetry,
then disarm and a non-zero exit. A rotor its follower
reports failed (its ESC speed disagrees with the commands applied), or a silent unit: pinned at
its believed force, and the virtual quadrotor re-derived from the rest within the loop (back when a
unit returns). With ``standby``
the process is a hot standby: it shadows the primary's controller state and takes over when the
primary has been silent for ``takeover_s``.

The state: by default the estimator (`flightstack.control.estimation`) fuses every motion-capture
``ODOMETRY`` pose, delayed and noisy as it comes, and outputs the full state at the control rate;
with ``--state truth`` the leader flies on full ``ODOMETRY`` states as they are (the ideal
simulator's exact feed). The clock: the simulator's ``TIMESYNC`` ticks (its time) when present,
otherwise the newest sample's time plus the nominal latency, advanced by the wall clock.

Real time: a 500 Hz timer. Lockstep: one control step per simulator tick (the simulator waits for
the followers, which wait for us).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import selectors
import sys
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flightstack.control.chatter import command_chatter
from flightstack.control.controllers import APCController
from flightstack.control.estimation import EstimatorSettings
from flightstack.control.failsafe import (
    FAILSAFE_THRUST_FRACTION,
    LANDING_LOAD_LIMIT,
    failsafe_force_n,
)
from flightstack.control.flight import ControlSpec, FlightController, make_flight_controller
from flightstack.control.ground import GroundThrust
from flightstack.control.supervisor import (
    DESCENT,
    MISSION,
    FlightSupervisor,
    SupervisorSettings,
    blind_state,
)
from flightstack.mission.missions import MissionSpec, build_mission
from flightstack.mission.trajectories import ReferenceTable
from flightstack.model.config import MarsConfig
from flightstack.model.geometry import geometry
from flightstack.model.rotations import attitude_error_angle, euler_from_quat, rotation_matrix
from flightstack.model.thrust_curve import force_to_command
from flightstack.records.flight_log import FlightLog
from flightstack.runtime.pacing import LoopBudget, OverloadMonitor, Pacer, freeze_heap
from flightstack.runtime.scheduling import (
    LEADER_RT,
    pin_process,
    set_helpers,
    set_priority,
    set_realtime,
)
from flightstack.wire.ports import PortPlan
from flightstack.wire.protocol import (
    LEADER_SYSTEM_ID,
    MOCAP_SYSTEM_ID,
    STANDBY_SYSTEM_ID,
    ControllerState,
    FrameDecoder,
    SignatureVerifier,
    encode_controller_state,
    mavlink,
    new_encoder,
    parse_controller_state,
    parse_rotor_report,
)
from flightstack.wire.sim_clock import SimClock
from leader.followers import Followers, FollowerView
from leader.sockets import LeaderError, bind_udp, receive_signed, wait_until

LOGGER_NICENESS = 19  # the logging process runs only when the control loop does not
LOG_BLOCK = 25  # control steps per block handed to the logging process (50 ms at 500 Hz)
GYRO_STALE_US = 4000  # a gyro sample further than this from now is not fused as "now"


@dataclass(frozen=True)
class LeaderOptions:
    ports: PortPlan = field(default_factory=PortPlan)
    key: bytes = b"\0" * 32
    lockstep: bool = False
    mission: MissionSpec = field(default_factory=MissionSpec)
    control: ControlSpec = field(default_factory=ControlSpec)
    heartbeat_timeout_s: float = 0.3
    connect_timeout_s: float = 60.0
    log_path: Path | None = None
    recording_id: str = "mars"
    log_rate_hz: float | None = None  # recording rate; None: every control step
    failsafe_thrust_fraction: float = FAILSAFE_THRUST_FRACTION  # what a lost unit does
    cpu: int | None = None  # pin the control loop to this CPU (its logger to the others)
    standby: bool = False  # a hot standby (system id 251) instead of the primary (250)
    takeover_s: float = 0.05  # standby: primary silent this long -> take over
    standby_feed: bool = True  # primary: stream the controller state to a standby
    state_loss_s: float = 0.2  # no motion capture this long -> descend and land
    descent_mps: float = 0.5
    time_gate_s: float = 0.5  # ticks and samples further than this from expected are refused
    landing_margin: float = LANDING_LOAD_LIMIT  # after a rotor failure (see failsafe.py)
    exit_at_s: float | None = None  # fault injection: vanish at this simulator time
    # fault injection: from this simulator time every control period also spends this much CPU
    # (a computer too slow for its loop): (time s, milliseconds)
    overload_at: tuple[float, float] | None = None
    loop_budget: LoopBudget = field(default_factory=LoopBudget)  # real time: what it may miss


MODE_MISSION, MODE_DESCENT, MODE_DONE = 0, 1, 2


@dataclass
class UnitTelemetry:
    """What a unit's own autopilot reports through its follower (signed)."""

    q: np.ndarray | None = None
    rates: np.ndarray | None = None
    attitude_wall: float = -math.inf
    z_m: float | None = None  # at the unit (NED), its own estimate
    vz_mps: float | None = None
    position_wall: float = -math.inf


class Leader:
    def __init__(self, cfg: MarsConfig, opts: LeaderOptions) -> None:
        self.cfg = cfg
        self.opts = opts
        opts.ports.check(cfg.n_units)
        self.role = "standby" if opts.standby else "primary"
        self.system_id = STANDBY_SYSTEM_ID if opts.standby else LEADER_SYSTEM_ID
        self.fc: FlightController = make_flight_controller(cfg, opts.control)
        self.vq = self.fc.controller.vq
        self.period = 1.0 / opts.control.rate_hz
        self.geo = geometry(cfg)
        host = opts.ports.host
        self.sel = selectors.DefaultSelector()
        ports = opts.ports
        self.mocap = bind_udp(host, ports.standby_mocap if opts.standby else ports.mocap,
                                "motion capture")
        self.link = bind_udp(host, ports.standby_leader if opts.standby else ports.leader,
                               "follower link")
        self.sel.register(self.mocap, selectors.EVENT_READ, "mocap")
        self.sel.register(self.link, selectors.EVENT_READ, "link")
        self.mav = new_encoder(self.system_id, mavlink.MAV_COMP_ID_ONBOARD_COMPUTER, opts.key)
        self.decoder = FrameDecoder()
        self.verifier = SignatureVerifier(opts.key)
        self.refused: Counter = Counter()
        self.unit_telemetry = [UnitTelemetry() for _ in cfg.units]
        self.rotor_failures: dict[int, float] = {}  # rotor -> its believed force (N)
        self._kept_disturbance: tuple[np.ndarray, np.ndarray] | None = None
        self.rotor_events: list[dict[str, float]] = []
        self._new_failures = False
        self.sup: FlightSupervisor | None = None  # the flight's phases and failsafes
        self._sup_said = 0  # the supervisor's events reported so far
        self.active = not opts.standby
        self.primary_states: deque[ControllerState] = deque()
        self.primary_last_wall = -math.inf
        self.last_primary: ControllerState | None = None
        self.takeover: dict[str, float] | None = None  # the last one
        self.takeovers = 0
        self.state_lost_at_s: float | None = None
        self.ground_z = math.nan
        # real time: the loop over its budget of missed periods -> "take-off refused" (still on
        # the ground) or "landed" (a descent from where it is), with the figures
        self.overload: dict[str, object] | None = None
        # the units' gyros (HIGHRES_IMU through their followers), one sample at a time
        self.gyro_counts = {"fused": 0, "stale": 0}
        self.gyro_noise_rps = (opts.control.estimator or EstimatorSettings()).gyro_noise_rps
        self._tick_wall = -math.inf  # when the current clock tick arrived
        self.followers = Followers([u.system_id for u in cfg.units], self.link, self.mav,
                                   opts.ports)
        self.state: np.ndarray | None = None  # the newest full state (truth path) or pose seen
        # the clock (simulator or motion-capture time): its last tick is state_time_us
        self.clock = SimClock(opts.lockstep)
        self._sample_us = -1  # time stamp of the newest motion-capture sample
        self.flying = False
        self.events: list[str] = []
        self.sim_time_s = 0.0  # the simulator's clock (motion-capture time): the log's timeline
        self.log = None
        if opts.log_path is not None:
            from leader.log_worker import FlightLogWorker

            self.log = FlightLogWorker(opts.log_path, cfg, opts.recording_id)

    def close(self) -> None:
        self.mocap.close()
        self.link.close()
        self.sel.close()
        if self.log is not None:
            self.log.close()

    def say(self, text: str) -> None:
        """Report on stderr, keep for the summary, and put it in the recording's event log."""
        print(f"leader: {text}", file=sys.stderr, flush=True)
        self.events.append(text)
        if self.log is not None:
            self.log.call("event", self.sim_time_s, text)

    # -- I/O --------------------------------------------------------------------------------

    def _poll(self, timeout_s: float) -> bool:
        """Read everything pending; True when a new state arrived."""
        return receive_signed(self.sel, self.decoder, self.verifier, self.refused, timeout_s,
                              self._on_mocap, self._on_follower)

    @property
    def state_time_us(self) -> int:
        """The clock's last tick, microseconds (-1 before the first)."""
        return self.clock.tick_us

    def _set_clock(self, t_us: int) -> None:
        self._tick_wall = time.monotonic()
        self.clock.tick(t_us, self._tick_wall)
        self.sim_time_s = t_us * 1e-6

    def _now_us(self) -> int:
        """The clock now (`SimClock`: never back in time)."""
        return self.clock.now_us(time.monotonic())

    def _on_mocap(self, msg) -> bool:
        """True when the clock moved (a tick, or a sample when there are no ticks)."""
        if msg.get_srcSystem() != MOCAP_SYSTEM_ID:
            return False
        kind = msg.get_type()
        gate_us = self.opts.time_gate_s * 1e6
        if kind == "TIMESYNC":
            t_us = int(msg.ts1) // 1000
            if t_us <= self.state_time_us:
                return False
            if self.state_time_us >= 0 and abs(t_us - self._now_us() - (
                    self.period * 1e6 if self.opts.lockstep else 0)) > gate_us:
                self.refused["mocap_time_jump"] += 1
                return False
            if not self.opts.lockstep and self.state_time_us >= 0 and t_us - self.state_time_us \
                    > 1.1 * (time.monotonic() - self._tick_wall) * 1e6 + 2000:
                # real time: the clock may be disciplined by signed ticks, never driven faster
                # than 1.1 times the leader's own clock
                self.refused["mocap_clock_too_fast"] += 1
                return False
            self._ticks = True
            self._set_clock(t_us)
            return True
        if kind != "ODOMETRY" or msg.time_usec <= self._sample_us:
            return False
        if self.state_time_us >= 0 and abs(msg.time_usec - self._now_us()) > gate_us:
            self.refused["mocap_time_jump"] += 1
            return False
        p = np.array([msg.x, msg.y, msg.z], dtype=float)
        q = np.array(msg.q, dtype=float)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
            self.refused["mocap_not_finite"] += 1
            return False
        self._sample_us = int(msg.time_usec)
        est = self.fc.estimator
        if est is not None:
            if not self.flying:  # at rest before take-off: start from the newest sample
                est.initialise(self._sample_us * 1e-6, p, q)
            else:
                est.correct_pose(self._sample_us * 1e-6, p, q)
            x = est.state() if self.state is None or not self.flying else self.state
        else:
            v_body = np.array([msg.vx, msg.vy, msg.vz])
            w = np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed])
            if not (np.all(np.isfinite(v_body)) and np.all(np.isfinite(w))):
                raise LeaderError("motion capture sends poses only (no velocities): the leader "
                                  "needs its estimator (--state estimate)")
            x = np.concatenate([p, q, rotation_matrix(q) @ v_body, w])
        self.state = x
        if not getattr(self, "_ticks", False):
            latency_us = 0 if est is None else int(est.s.latency_s * 1e6)
            if self._sample_us + latency_us > self.state_time_us:
                self._set_clock(self._sample_us + latency_us)
                return True
        return False

    def _on_follower(self, msg) -> None:
        kind = msg.get_type()
        if kind == "DEBUG_FLOAT_ARRAY" and msg.get_srcSystem() == LEADER_SYSTEM_ID \
                and self.opts.standby:
            st = parse_controller_state(msg)
            if st is not None:
                self.primary_states.append(st)
                self.primary_last_wall = time.monotonic()
            return
        f = self.followers.sender(msg)
        if f is None:
            self.refused["link_unknown_sender"] += 1
            return
        if kind == "HIGHRES_IMU":
            self._on_gyro(msg)
            return
        tel = self.unit_telemetry[f.index]
        if kind == "ATTITUDE_QUATERNION":
            tel.q = np.array([msg.q1, msg.q2, msg.q3, msg.q4])
            tel.rates = np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed])
            tel.attitude_wall = time.monotonic()
            return
        if kind == "LOCAL_POSITION_NED":
            tel.z_m, tel.vz_mps = float(msg.z), float(msg.vz)
            tel.position_wall = time.monotonic()
            return
        if kind == "DEBUG_FLOAT_ARRAY":
            report = parse_rotor_report(msg)
            if report is None:
                self.refused["link_bad_report"] += 1
                return
            rotor = 4 * f.index + report.motor - 1
            if rotor not in self.rotor_failures:
                self.say(f"rotor {rotor} (unit {f.index} motor {report.motor}) failed, says its "
                         f"follower: at {100 * report.speed_fraction:.0f} % of top speed, "
                         "against its command")
                self.rotor_events.append({
                    "rotor": rotor, "unit": f.index, "motor": report.motor,
                    "detected_sim_s": report.time_usec * 1e-6,
                    "acted_sim_s": self.sim_time_s, "force_n": report.force_n})
            self.rotor_failures[rotor] = report.force_n
            self._new_failures = True
            return
        if kind != "HEARTBEAT":
            return
        back = self.followers.heartbeat(f, msg)
        self._obeying(f, msg.system_status != mavlink.MAV_STATE_CRITICAL)
        if back:
            self.say(f"follower of unit {f.index} (system id {f.system_id}) is back: its "
                     "rotors count again")
            self._new_failures = True

    def _on_gyro(self, msg) -> None:
        """One unit's gyro sample into the estimator, as taken now (it left the unit well under
        a period ago); one of another instant than now (a follower that stalled) is dropped.
        The units' samples are fused one by one: with independent noise that is the same
        correction as their mean at the averaged noise."""
        est = self.fc.estimator
        if est is None or not est.initialised or not self.flying:
            return
        w = (msg.xgyro, msg.ygyro, msg.zgyro)
        if not all(math.isfinite(v) for v in w):
            self.refused["gyro_not_finite"] += 1
            return
        if abs(self._now_us() - int(msg.time_usec)) > GYRO_STALE_US:
            self.gyro_counts["stale"] += 1
            return
        est.correct_gyro(np.array(w), self.gyro_noise_rps)
        self.gyro_counts["fused"] += 1

    def _send_forces(self, forces: np.ndarray) -> None:
        controls = force_to_command(forces, self.geo.f_min_n, self.geo.f_max_n,
                                    self.cfg.unit.thr_mdl_fac)
        self.followers.send_controls(self._now_us(), controls.reshape(-1, 4))

    def _obeying(self, f: FollowerView, obeying: bool) -> None:
        """While a follower does not apply our commands, what the estimator learns as external
        force and torque is our own unapplied commands: the estimate from before is kept and
        put back once every follower obeys again."""
        if obeying == f.obeying:
            return
        est = self.fc.estimator
        was_all = all(g.obeying for g in self.followers.views)
        f.obeying = obeying
        if not self.flying or est is None:
            return
        if was_all and not obeying:
            self._kept_disturbance = (est.lin[:, 2].copy(), est.att[:, 2].copy())
            self.say(f"follower of unit {f.index} is not applying commands: the disturbance "
                     "estimate is kept")
        elif obeying and all(g.obeying for g in self.followers.views) and \
                self._kept_disturbance is not None:
            est.lin[:, 2], est.att[:, 2] = self._kept_disturbance
            self._kept_disturbance = None
            self.say("every follower applies commands again: the disturbance estimate from "
                     "before is restored")

    def _watch_followers(self) -> None:
        for f, quiet in self.followers.newly_silent(self.opts.heartbeat_timeout_s):
            self.say(f"follower of unit {f.index} (system id {f.system_id}) silent for "
                     f"{quiet:.3f} s: treating its rotors as stuck at its failsafe thrust")
            self._new_failures = True
            if self.flying and self.sup is not None and self.state is not None and \
                    self.sup.unit_lost(self._mission_time(), self.state, f.index):
                self._new_reference()
        if self._new_failures:
            self._new_failures = False
            self._update_effectiveness()

    def _update_effectiveness(self) -> None:
        """Pin failed rotors and lost units' rotors, re-derive the virtual quadrotor of the rest;
        land at once when hovering would leave too little headroom."""
        fs = failsafe_force_n(self.cfg, self.opts.failsafe_thrust_fraction)
        fixed = dict(self.rotor_failures)
        for f in self.followers.views:
            if f.silent:
                fixed.update({4 * f.index + k: fs for k in range(4)})
        if fixed == self.fc.fixed_rotors:
            return
        t0 = time.perf_counter()
        try:
            vq = self.fc.set_fixed_rotors(self.cfg, fixed)
        except RuntimeError as exc:  # too few rotors left for a virtual quadrotor
            self.say(f"cannot re-derive the virtual quadrotor ({exc}): keeping the last one")
            return
        ms = (time.perf_counter() - t0) * 1e3
        self.say(f"effectiveness: {len(fixed)} rotor(s) pinned {sorted(fixed)}; virtual "
                 f"quadrotor re-derived in {ms:.1f} ms (yaw offset "
                 f"{math.degrees(vq.theta_z_rad):.1f} deg, forces {vq.f_rotor_min_n:.2f}.."
                 f"{vq.f_rotor_max_n:.2f} N)")
        if self.rotor_failures and self.flying and self.sup is not None and \
                self.state is not None and self.sup.rotors_failed(
                    self._mission_time(), self.state,
                    *self.fc.hover_load(self.geo.mass_kg, self.geo.f_max_n)):
            self._new_reference()

    @property
    def mode(self) -> int:
        """The flight's mode as the controller-state stream carries it to a standby."""
        if self.sup is None or self.sup.mode == MISSION:
            return MODE_MISSION
        return MODE_DESCENT if self.sup.mode == DESCENT else MODE_DONE

    def _land(self, reason: str) -> None:
        """A failsafe's landing from where the body is (the supervisor's descent)."""
        assert self.sup is not None and self.state is not None
        if self.sup.land(self._mission_time(), self.state, reason):
            self._new_reference()

    def _new_reference(self) -> None:
        """Fly the supervisor's reference from now; say why (its newest event)."""
        assert self.sup is not None
        self.traj = self.sup.trajectory
        self._ref_t0 = self.sup.ref_t0_s
        self.table = ReferenceTable(self.traj, self.cfg.total_mass_kg)
        self.fc.controller.prepare(self.traj, self.table)
        self._say_supervisor()

    def _say_supervisor(self) -> None:
        """Report the supervisor's events not yet reported (phase changes, landings, the
        end): the recording's event log on the simulator's clock."""
        assert self.sup is not None
        for _, text in self.sup.events[self._sup_said:]:
            self.say(text)
        self._sup_said = len(self.sup.events)

    def _takeoff_window(self) -> tuple[float, float]:
        """The take-off on the leader's clock: from arming (the spool-up) to the mission's
        first segment."""
        assert self.sup is not None
        t0 = self.sup.mission_t0_s
        return next(((0.0, t0 + b) for name, _, b in self.sup.mission.phases
                     if name == "takeoff"), (0.0, t0))

    def _overload_reason(self, t: float, x: np.ndarray, watchdog: OverloadMonitor) -> str:
        """The loop missed more than its budget: on the ground at take-off the supervisor
        refuses the take-off, in the air it lands from here (what PX4 does when its rate
        controller cannot keep up is no better: it trusts nothing it computes)."""
        assert self.sup is not None
        action = "take-off refused" if self.sup.on_the_gear(t, float(x[2])) else "landed"
        report = watchdog.report()
        self.overload = {"action": action, "at_sim_s": self.sim_time_s, **report}
        return (f"control loop overloaded: {report['worst_window_missed_pct']:.0f} "
                f"% of the last {watchdog.budget.window_s:g} s of periods missed (budget "
                f"{100 * watchdog.budget.max_missed_fraction:.0f} %)")

    def _blind_state(self, x: np.ndarray) -> np.ndarray:
        """Without motion capture: `blind_state` on the units' own estimates (attitude and
        rates, height and sink rate), averaged over the reports fresher than 0.1 s."""
        now = time.monotonic()
        att = [u for u in self.unit_telemetry if now - u.attitude_wall < 0.1]
        pos = [u for u in self.unit_telemetry if now - u.position_wall < 0.1]
        return blind_state(
            self.fc.estimator, x,
            np.mean([u.q for u in att], axis=0) if att else None,
            np.mean([u.rates for u in att], axis=0) if att else None,
            float(np.mean([u.z_m for u in pos])) if pos else None,
            float(np.mean([u.vz_mps for u in pos])) if pos else None)

    def _state_lost(self) -> bool:
        est = self.fc.estimator
        if est is not None:
            return est.health().since_last_s > self.opts.state_loss_s
        return (self._now_us() - self._sample_us) * 1e-6 > self.opts.state_loss_s

    def _begin(self) -> int:
        """The mission starts: the rotors idle (the commands sent while waiting), the estimator
        flies from here; returns the clock at the start (us)."""
        self.fc.reset(self.geo.G_M @ self.geo.f_min_n)
        self.flying = True
        return self.state_time_us

    def _mission_time(self) -> float:
        """The leader's own clock since the mission began: lockstep, its step count; real time,
        its monotonic clock disciplined by the world's signed, gated clock ticks (the
        simulator's, which may fall behind the wall under load), else the monotonic clock alone.
        A standby's: the primary's last mission time plus the time since its state."""
        if not self.opts.standby:
            return self._k * self.period if self.opts.lockstep else \
                (self._now_us() - self._t0_us) * 1e-6
        st = self.last_primary
        assert st is not None
        return st.mission_s + (self._now_us() - st.time_usec) * 1e-6

    def _vanish(self) -> None:
        """Fault injection: end at once, with no word to anyone (the recording is closed)."""
        print(f"leader: fault injection: exiting at {self.sim_time_s:.3f} s", file=sys.stderr,
              flush=True)
        if self.log is not None:
            self.log.close()
        os._exit(3)

    # -- phases -----------------------------------------------------------------------------

    def _wait(self, what: str, done, timeout_s: float, idle: bool) -> None:
        wait_until(what, done, timeout_s, self._poll, self._idle if idle else None,
                   self.followers,
                   lambda: f"motion capture {'seen' if self.state is not None else 'not seen'}")

    def _idle(self) -> None:
        """Motors off (every rotor at its minimum force), once there is a state."""
        if self.state is not None:
            self._send_forces(self.geo.f_min_n)

    def _pin(self, cpu: int) -> None:
        """The control loop runs on ``cpu``, at a raised priority; the logging process shares
        that CPU at the lowest priority (it works in bursts of 50 ms of samples and never holds
        up a period: the scheduler runs the control loop first whenever it wakes). The flight's
        other processes keep the other CPUs."""
        pin_process(0, {cpu})
        if self.log is not None:
            pin_process(self.log.pid, {cpu})
            set_priority(self.log.pid, LOGGER_NICENESS)

    def run(self) -> dict[str, object]:
        opts = self.opts
        # the control loop's thread in the real-time class (real time only: a lockstep flight
        # runs as fast as it can and must not starve the computer)
        self.scheduling = set_realtime(LEADER_RT) if not opts.lockstep else "default"
        if not opts.lockstep:
            set_helpers()  # the log queue's feeder thread
        if opts.cpu is not None:
            self._pin(opts.cpu)
        # the start-up heap out of the collector's reach now, while nothing waits on us: a full
        # collection takes 100-200 ms, which between take-off's start and the first control
        # period left the estimator without motion capture for longer than state_loss_s
        freeze_heap()
        self.say(f"{self.cfg.name} ({self.role}): waiting for motion capture and "
                 f"{self.cfg.n_units} follower(s)")
        self._wait("motion capture and follower heartbeats",
                   lambda: self.state is not None and self.followers.all_heard(),
                   opts.connect_timeout_s, idle=False)
        if opts.standby:
            self._wait("the primary leader's controller state",
                       lambda: bool(self.primary_states), opts.connect_timeout_s, idle=False)
            first = self.primary_states[0]
            start = np.array(first.start)
            self.last_primary = first
        else:
            self._wait("every follower armed and in offboard",
                       self.followers.all_ready,
                       opts.connect_timeout_s, idle=True)
            assert self.state is not None
            x0 = self.fc.estimator.state() if self.fc.estimator is not None else self.state
            start = np.array([*x0[0:3], float(euler_from_quat(x0[3:7])[2])])
        self.ground_z = float(start[2])
        if opts.standby:  # shadowing from here: the primary is flying already
            t0_us = self._begin()
        mission = build_mission(opts.mission, start[0:3], float(start[3]))
        self._sup_said = 0
        # a primary starts on the gear (spool-up, the thrust ramp, lift-off: the mission from
        # there); a standby flies the primary's mission clock
        self.sup = FlightSupervisor(
            mission, self.ground_z,
            GroundThrust.of(self.geo.f_min_n, self.geo.mass_kg),
            SupervisorSettings(state_loss_s=opts.state_loss_s, descent_mps=opts.descent_mps,
                               landing_margin=opts.landing_margin),
            starts_on_gear=not opts.standby)
        self.traj = self.sup.trajectory
        self.table = ReferenceTable(self.traj, self.cfg.total_mass_kg)
        self.fc.controller.prepare(self.traj, self.table)
        # the first solves build the QP's factorisation and the warm start (milliseconds each):
        # done here, on the ground, not in the first control periods of the flight
        x_ground = np.concatenate([start[0:3], [1.0, 0, 0, 0], np.zeros(6)])
        if self.fc.estimator is not None:
            x_ground = self.fc.estimator.state()
        for _ in range(5):
            self.fc.controller.update(0.0, x_ground, self.traj)
        if not opts.standby:
            # everything slow is done: what arrived meanwhile is read (at rest the estimator
            # starts from the newest sample), and the mission's clock starts now, with the first
            # period
            self._poll(0.0)
            t0_us = self._begin()
        self._start = tuple(float(v) for v in start)
        self._ref_t0 = 0.0  # mission time at which the reference trajectory starts
        self._k = 0
        self._t0_us = t0_us
        self.say(f"{'all units armed in offboard' if not opts.standby else 'shadowing the primary'}"
                 f": mission of {mission.trajectory.duration_s:.1f} s")
        if self.log is not None:
            times = np.arange(0.0, mission.trajectory.duration_s, 0.05)
            self.log.call("reference_path", mission.trajectory.flat_at(times).p)
        import gc

        # no collector pauses inside the 2 ms loop: the loop allocates no reference cycles
        # (the heap was collected and frozen at start-up; freezing what came since is instant)
        gc.freeze()
        gc.disable()
        try:
            if not opts.standby:
                return self._fly(t0_us)
            # a standby shadows the primary, flies while the primary is silent, and yields
            # (shadows again) as soon as the primary speaks
            while self._shadow():
                summary = self._fly(t0_us)
                if summary is not None:
                    return summary
            return self._summary(t0_us, [], [], [], [], [], [], 0, 0, Pacer(self.period))
        finally:
            gc.enable()

    # -- standby ----------------------------------------------------------------------------

    def _shadow(self) -> bool:
        """Follow the primary period by period (its wrench drives our rotor and estimator
        models; our APC solves alongside, so its warm start is current). True on takeover,
        False when the primary finished its mission."""
        opts = self.opts
        est = self.fc.estimator
        while True:
            self._poll(0.005)
            while self.primary_states:
                st = self.primary_states.popleft()
                if st.mode == MODE_DONE:
                    self.say("the primary completed the mission: standby ends")
                    return False
                if est is not None and est.initialised:
                    while est.t_s < st.time_usec * 1e-6 - 0.75 * self.period:
                        est.predict(self.fc.actuators.output)
                if st.mode == MODE_DESCENT and self.mode == MODE_MISSION:
                    self.state = est.state() if est is not None else self.state
                    self._land("the primary is landing")
                self.fc.shadow(st.mission_s - self._ref_t0, self.traj, np.array(st.wrench))
                self.last_primary = st
            self._watch_followers()
            # silent for ``takeover_s`` when it should have spoken: in real time, since its last
            # state (it speaks every period); in lockstep, since the step it has not answered
            now = time.monotonic()
            if opts.lockstep:
                lp = self.last_primary
                behind = lp is not None and self.state_time_us > lp.time_usec
                quiet = now - self._tick_wall if behind else 0.0
            else:
                quiet = now - self.primary_last_wall
            if quiet > opts.takeover_s:
                self.active = True
                lp = self.last_primary
                self.takeovers += 1
                self.takeover = {"primary_silent_s": quiet, "sim_time_s": self.sim_time_s,
                                 "primary_last_state_sim_s": lp.time_usec * 1e-6 if lp else 0.0,
                                 "count": self.takeovers}
                self.say(f"primary silent for {quiet * 1e3:.0f} ms: taking over at "
                         f"{self.sim_time_s:.3f} s")
                return True

    # -- the loop ---------------------------------------------------------------------------

    def _fly(self, t0_us: int) -> dict[str, object] | None:
        """The control loop to the mission's end (the summary); a standby returns None when
        the primary speaks again."""
        opts = self.opts
        sup = self.sup
        assert sup is not None
        win0, win1 = self.sup.mission.tracking_window()
        pos_err: list[float] = []
        att_err: list[float] = []
        win_forces: list[np.ndarray] = []  # the rotor forces commanded in the tracking window
        ctrl_ms: list[float] = []
        alloc_ms: list[float] = []
        over_period = 0  # steps whose computation took longer than a period
        lateness: list[float] = []
        step_walls: list[float] = []
        infeasible = 0
        log_every = 1 if opts.log_rate_hz is None else \
            max(1, round(opts.control.rate_hz / opts.log_rate_hz))
        # real time: a step that starts more than one period late counts the periods missed
        pacer = Pacer(self.period)
        watchdog = None if opts.lockstep else OverloadMonitor(pacer, opts.loop_budget)
        log_rows: list[np.ndarray] = []
        last_t_us = -1
        est = self.fc.estimator
        while True:
            if opts.lockstep:
                if not self._poll(1.0) and self.state_time_us == last_t_us:
                    self._watch_followers()
                    continue
            else:
                self._poll(pacer.remaining_s())
                late = pacer.due()
                if late is None:
                    continue
                lateness.append(late)
            if self.state_time_us == last_t_us and opts.lockstep:
                continue
            last_t_us = self.state_time_us
            if opts.exit_at_s is not None and self.sim_time_s >= opts.exit_at_s:
                self._vanish()
            if opts.standby and self.primary_states:
                self.active = False
                self.say(f"the primary speaks again at {self.sim_time_s:.3f} s: yielding")
                return None
            assert self.state is not None
            t = self._mission_time()
            # the simulator's time this period flies for (its last tick plus the wall time
            # since): the recording's time stamp, so that the truth pairs with this reference
            now_us = self._now_us()
            stamp_s = now_us * 1e-6
            if self.fc.estimator is None:  # a full state is of the time it was taken
                age_s = max(0.0, (now_us - self._sample_us) * 1e-6)
                t -= age_s
                stamp_s -= age_s
            self._k += 1
            if est is not None:
                # catch up after a late step; the estimator's clock is the motion-capture clock
                while est.t_s < now_us * 1e-6 - 0.75 * self.period:
                    est.predict(self.fc.actuators.output)
                # on the gear the ground holds the body: the model has no input then
                est.grounded = sup.grounded()
                self.state = est.state()
            lost = self._state_lost()
            flying_mission = sup.mode == MISSION
            if lost and flying_mission:
                self.state_lost_at_s = self.sim_time_s
                if est is not None:
                    est.forget_horizontal_disturbance()
            x = self._blind_state(self.state) if lost else self.state
            if opts.overload_at is not None and self.sim_time_s >= opts.overload_at[0]:
                _spin(opts.overload_at[1] * 1e-3)
            over = watchdog is not None and watchdog.tick()  # ticked every period
            why = self._overload_reason(t, x, watchdog) if over and flying_mission and \
                self.overload is None else None
            decision = sup.step(t, x, state_lost=lost, overload=why)
            if decision.new_reference:
                self._new_reference()
                if decision.lifted_off:
                    self.fc.take_over()
            elif len(sup.events) > self._sup_said:
                self._say_supervisor()
            if decision.end is not None:  # the supervisor's "flight over" said it
                break
            t_ref = t - self._ref_t0
            thrust = sup.ground_thrust_n(t)
            try:
                step = self.fc.step(t_ref, self.traj, x) if thrust is None else \
                    self.fc.ground_step(thrust, sup.ground.settings, x)
            except (ValueError, RuntimeError) as exc:  # a non-finite wrench, a solver failure
                self.say(f"control step failed at {self.sim_time_s:.3f} s ({exc}): no more "
                         "commands; the followers fly their own descent")
                raise LeaderError(f"control step failed: {exc}") from exc
            self._send_forces(step.allocation.f)
            if not opts.standby and opts.standby_feed:
                self._send_state(sup.mission_time(t), step.allocation.achieved, x)
            wall = time.monotonic()
            step_walls.append(wall)
            ctrl_ms.append(step.controller_ms)
            alloc_ms.append(step.allocation_ms)
            if step.controller_ms + step.allocation_ms > self.period * 1e3:
                over_period += 1
            infeasible += 0 if step.allocation.feasible else 1
            ref = self.table.at_time(t_ref)
            d = x[0:3] - ref[0:3]
            e = math.sqrt(float(d @ d))
            a = math.degrees(attitude_error_angle(x[3:7], ref[3:7]))
            if win0 <= sup.mission_time(t) <= win1 and sup.mode == MISSION:
                pos_err.append(e)
                att_err.append(a)
                win_forces.append(step.allocation.f.copy())
            if self.log is not None and self._k % log_every == 0:
                w_v = self.vq.G_V @ self.fc.controller.last_forces_v \
                    if hasattr(self.fc.controller, "last_forces_v") else step.wrench
                d = step.wrench - step.allocation.achieved
                unmet = math.sqrt(float(d @ d))
                # on the simulator's clock, like the simulator's truth in the same recording;
                # handed to the logging process in blocks, one queue put per LOG_BLOCK steps
                log_rows.append(FlightLog.step_row(
                    stamp_s, x, ref[3:7], e, w_v, step.allocation.f, step.controller_ms,
                    step.allocation_ms, float(step.allocation.feasible), unmet, ref[0:3],
                    step.allocation.achieved))
                if len(log_rows) >= LOG_BLOCK:
                    self.log.call("steps", np.array(log_rows))
                    log_rows.clear()
            self._watch_followers()
        if self.log is not None and log_rows:
            self.log.call("steps", np.array(log_rows))
        for _ in range(5):
            if not opts.standby and opts.standby_feed:
                self._send_state(sup.mission_time(self._mission_time()),
                                 self.fc.actuators.output, self.state)
            self.followers.send_disarm()
            self._poll(0.02)
        return self._summary(t0_us, pos_err, att_err, ctrl_ms, alloc_ms, lateness, step_walls,
                             over_period, infeasible, pacer, win_forces)

    def _send_state(self, t: float, wrench: np.ndarray, x: np.ndarray) -> None:
        """The primary's controller state to the standby (once per period)."""
        d = self.fc.disturbance()
        dist = (0.0,) * 6 if d is None else (*d.force_n, *d.torque_nm)
        st = ControllerState(self._now_us(), t, self._start,
                             tuple(float(v) for v in wrench), tuple(float(v) for v in x[:13]),
                             tuple(float(v) for v in dist), self.mode)
        with contextlib.suppress(OSError):
            self.link.sendto(encode_controller_state(self.mav, st),
                             (self.opts.ports.host, self.opts.ports.standby_leader))

    def _summary(self, t0_us, pos_err, att_err, ctrl_ms, alloc_ms, lateness, step_walls,
                 over_period, infeasible, pacer, win_forces) -> dict[str, object]:
        opts = self.opts
        win0, win1 = self.sup.mission.tracking_window()
        rates = _rates(step_walls) if not opts.lockstep else [opts.control.rate_hz]
        est = self.fc.estimator
        health = est.health() if est is not None else None
        misses = pacer.missed
        k = len(ctrl_ms)
        sup_outcome = self.sup.outcome if self.sup is not None else None
        if self.opts.standby and not self.active and sup_outcome is None:
            outcome = "standby, not needed"
        else:
            outcome = sup_outcome or "no outcome: the loop ended early"
        return {
            "config": self.cfg.name,
            "role": self.role,
            "outcome": outcome,
            "mode": "lockstep" if opts.lockstep else "real time",
            "mean_position_error_m": float(np.mean(pos_err)) if pos_err else math.nan,
            "max_position_error_m": float(np.max(pos_err)) if pos_err else math.nan,
            "max_attitude_error_deg": float(np.max(att_err)) if att_err else math.nan,
            "control_rate_hz": float(np.median(rates)) if rates else 0.0,
            "control_steps": k,
            "deadline_misses": misses,
            "steps_over_period": over_period,
            "start_lateness_ms_p50": float(np.median(lateness)) * 1e3 if lateness else 0.0,
            "start_lateness_ms_p99": float(np.percentile(lateness, 99)) * 1e3 if lateness else 0.0,
            # missed periods over elapsed periods (those stepped and those missed)
            "deadline_miss_pct": 100.0 * misses / max(1, k + misses),
            "overload": self.overload,
            # the commands' change from one period to the next in the tracking window
            **command_chatter(np.reshape(win_forces, (-1, 4 * self.cfg.n_units))).as_dict(),
            "controller_ms_median": float(np.median(ctrl_ms)) if ctrl_ms else 0.0,
            "controller_ms_p99": float(np.percentile(ctrl_ms, 99)) if ctrl_ms else 0.0,
            "allocation_ms_median": float(np.median(alloc_ms)) if alloc_ms else 0.0,
            "infeasible_allocations": infeasible,
            "apc_restarts": self.fc.controller.apc.stats.restarts
            if isinstance(self.fc.controller, APCController) else 0,
            "estimator": None if health is None else {
                "accepted": health.accepted, "refused_gate": health.refused_gate,
                "refused_time": health.refused_time, "reacquired": health.reacquired,
                "nis_mean": health.nis_mean, "gyro_samples_fused": self.gyro_counts["fused"],
                "gyro_samples_stale": self.gyro_counts["stale"]},
            "refused": dict(self.refused),
            "state_lost_at_sim_s": self.state_lost_at_s,
            "rotor_failures": self.rotor_events,
            "takeover": self.takeover,
            "commands_sent": self.followers.sent,
            "silent_followers": [
                {"unit": f.index, "system_id": f.system_id,
                 "reported_after_s": f.silent_reported_after_s}
                for f in self.followers.views if f.silent_reported_after_s > 0],
            "events": self.events,
            "log": str(opts.log_path) if opts.log_path else None,
            "log_samples_dropped": self.log.dropped if self.log is not None else 0,
            # the window the errors above are taken over, and the take-off's, on the
            # simulator's clock
            "tracking_window_sim_s": [t0_us * 1e-6 + self.sup.mission_t0_s + win0,
                                      t0_us * 1e-6 + self.sup.mission_t0_s + win1],
            "takeoff_window_sim_s": [t0_us * 1e-6 + a for a in self._takeoff_window()],
        }


def _spin(duration_s: float) -> None:
    """Burn ``duration_s`` of CPU (the `leader-overload` fault)."""
    end = time.perf_counter() + duration_s
    while time.perf_counter() < end:
        pass


def _rates(walls: list[float]) -> list[float]:
    """Control steps in each whole second of wall time."""
    if len(walls) < 2:
        return []
    w = np.asarray(walls) - walls[0]
    counts = np.bincount(w.astype(int))
    return [float(c) for c in counts[:-1]] or [float(len(walls) / max(w[-1], 1e-9))]


def print_summary(summary: dict[str, object]) -> None:
    print(json.dumps(summary), flush=True)
