"""The leader: APC + allocation at the control rate on the motion-capture state, commands to
every follower as signed SET_ACTUATOR_CONTROL_TARGET, a watch on follower heartbeats and rotors.

Trust: every frame on both sockets must carry a valid MAVLink 2 signature with the flight key
(new streams within a minute of local time); the rest is refused and counted. The mission clock
is the leader's own (a step count in lockstep, the monotonic clock in real time): no packet moves
it. What comes in: motion capture and the clock (`leader.mocap_feed`: ticks and samples more than
0.5 s from the expected time are refused; the estimator, `flightstack.control.estimation`, fuses
every pose, or with ``--state truth`` full states are taken as they are), the units' reports
(`leader.unit_reports`: gyros, their own attitude and height, rotor failures, heartbeats).

The flight's phases and failsafes are the supervisor's (`flightstack.control.supervisor`): state
loss (a descent on the units' attitude and vertical telemetry), a silent unit or a failed rotor
(pinned, `flightstack.control.failsafe.pinned_rotors`, and the virtual quadrotor re-derived from
the rest within the loop; a landing when hovering would leave too little headroom), overload,
crashes; this process acts on its decisions. With ``standby`` it is a hot standby
(`leader.standby`): it shadows the primary's controller state and takes over when the primary
has been silent for ``takeover_s``. The figures and the summary: `leader.record`.

Real time: a 500 Hz timer. Lockstep: one control step per simulator tick (the simulator waits for
the followers, which wait for us).
"""

from __future__ import annotations

import gc
import math
import os
import sys
import time

import numpy as np

from flightstack.control.estimation import EstimatorSettings
from flightstack.control.failsafe import pinned_rotors
from flightstack.control.feasibility import HoverVerdict, hover_verdict
from flightstack.control.flight import FlightController, make_flight_controller
from flightstack.control.ground import GroundThrust
from flightstack.control.supervisor import (
    MISSION,
    FlightSupervisor,
    SupervisorSettings,
)
from flightstack.mission.missions import build_mission
from flightstack.mission.trajectories import ReferenceTable
from flightstack.model.config import MarsConfig
from flightstack.model.geometry import geometry
from flightstack.model.rotations import euler_from_quat
from flightstack.model.thrust_curve import force_to_command
from flightstack.planning.maps import obstacle_rows
from flightstack.runtime.pacing import OverloadMonitor, Pacer, burn_cpu, freeze_heap
from flightstack.runtime.scheduling import LEADER_RT, pin_loop, set_helpers, set_realtime
from flightstack.wire.protocol import (
    LEADER_SYSTEM_ID,
    STANDBY_SYSTEM_ID,
    Frame,
    mavlink,
)
from leader.followers import Followers
from leader.mocap_feed import MocapFeed
from leader.options import LeaderOptions
from leader.record import FlightRecord, flight_summary, print_summary
from leader.sockets import LeaderError, LeaderSockets, wait_until
from leader.standby import PrimaryWatch, send_controller_state, shadow
from leader.unit_reports import UnitReports

__all__ = ["Leader", "LeaderOptions", "print_summary"]

STANDBY_ANNOUNCE_S = 0.5  # a standby's heartbeat to the followers (they then send it telemetry)

class Leader:
    def __init__(self, cfg: MarsConfig, opts: LeaderOptions) -> None:
        self.cfg = cfg
        self.opts = opts
        opts.ports.check(cfg.n_units)
        self.role = "standby" if opts.standby else "primary"
        self.system_id = STANDBY_SYSTEM_ID if opts.standby else LEADER_SYSTEM_ID
        self.fc: FlightController = make_flight_controller(cfg, opts.control)
        self.period = 1.0 / opts.control.rate_hz
        self.geo = geometry(cfg)
        ports = opts.ports
        self.io = LeaderSockets(ports.host, ports.standby_mocap if opts.standby else ports.mocap,
                                ports.standby_leader if opts.standby else ports.leader,
                                self.system_id, opts.key)
        self.refused = self.io.refused
        self.events: list[str] = []
        self.feed = MocapFeed(self.fc.estimator, opts.lockstep, self.period, opts.time_gate_s,
                              self.refused)
        self.followers = Followers([u.system_id for u in cfg.units], self.io.link, self.io.mav,
                                   opts.ports)
        self.units = UnitReports(
            self.followers, self.fc.estimator,
            (opts.control.estimator or EstimatorSettings()).gyro_noise_rps, self.refused,
            self.say, self.feed.now_us, lambda: self.feed.sim_time_s)
        # what the rest can do when one unit is lost (its rotors at the failsafe thrust):
        # worked out before the flight, since each takes tens of milliseconds of LPs
        self.loss_verdicts: dict[int, HoverVerdict] = {} if cfg.n_units < 2 else {
            u: hover_verdict(cfg, pinned_rotors(cfg, {}, [u], opts.failsafe_thrust_fraction))
            for u in range(cfg.n_units)}
        self.unit_losses: list[dict[str, object]] = []  # each loss with its verdict
        self.sup: FlightSupervisor | None = None  # the flight's phases and failsafes
        self._sup_said = 0  # the supervisor's events reported so far
        self.active = not opts.standby
        self.primary = PrimaryWatch()  # a standby's
        self._announced_wall = -math.inf
        self.state_lost_at_s: float | None = None
        # real time: the loop over its budget of missed periods -> "take-off refused" (still on
        # the ground) or "landed" (a descent from where it is), with the figures
        self.overload: dict[str, object] | None = None
        self.log = None
        if opts.log_path is not None:
            from leader.log_worker import FlightLogWorker

            self.log = FlightLogWorker(opts.log_path, cfg, opts.recording_id)

    def close(self) -> None:
        self.io.close()
        if self.log is not None:
            self.log.close()

    def say(self, text: str) -> None:
        """Report on stderr, keep for the summary, and put it in the recording's event log."""
        print(f"leader: {text}", file=sys.stderr, flush=True)
        self.events.append(text)
        if self.log is not None:
            self.log.call("event", self.feed.sim_time_s, text)

    # -- I/O --------------------------------------------------------------------------------

    def poll(self, timeout_s: float) -> bool:
        """Read everything pending (waiting up to ``timeout_s`` for the first); True when a new
        state arrived. A standby announces itself to the followers here, twice a second."""
        moved = self.io.poll(timeout_s, self.feed.take, self._on_follower)
        self.units.fuse_gyros()
        if self.opts.standby:
            now = time.monotonic()
            if now - self._announced_wall > STANDBY_ANNOUNCE_S:
                self._announced_wall = now
                self.followers.announce()
        return moved

    def _on_follower(self, frame: Frame) -> None:
        if frame.msg_id == mavlink.MAVLINK_MSG_ID_DEBUG_FLOAT_ARRAY and \
                frame.system == LEADER_SYSTEM_ID and self.opts.standby:
            if frame.msg is not None:
                self.primary.take(frame.msg)
            return
        f = self.followers.sender(frame)
        if f is None:
            self.refused["link_unknown_sender"] += 1
            return
        self.units.take(f, frame)

    def _send_forces(self, forces: np.ndarray) -> None:
        controls = force_to_command(forces, self.geo.f_min_n, self.geo.f_max_n,
                                    self.cfg.unit.thr_mdl_fac)
        self.followers.send_controls(self.feed.now_us(), controls.reshape(-1, 4))

    def watch_followers(self) -> None:
        for f, quiet in self.followers.newly_silent(
                self.opts.heartbeat_timeout_s, self.io.read_wall):
            self.say(f"follower of unit {f.index} (system id {f.system_id}) silent for "
                     f"{quiet:.3f} s: treating its rotors as stuck at its failsafe thrust")
            self.units.changed = True
            verdict = self._loss_verdict(f.index)
            self.unit_losses.append({"unit": f.index, "sim_time_s": self.feed.sim_time_s,
                                     "flyable": verdict.flyable, "verdict": verdict.text(),
                                     "roll_pitch_margin_nm": verdict.roll_pitch_margin_nm,
                                     "yaw_margin_nm": verdict.yaw_margin_nm})
            if self.feed.flying and self.sup is not None and self.feed.state is not None and \
                    self.sup.unit_lost(self.mission_time(), self.feed.state, f.index, quiet,
                                       verdict.text()):
                self.new_reference()
        if self.units.changed:
            self.units.changed = False
            self._update_effectiveness()

    def _loss_verdict(self, unit: int) -> HoverVerdict:
        """The rest's verdict now that ``unit`` is lost too: worked out before the flight for
        one lost unit; for a second, here (in the loop: tens of milliseconds)."""
        silent = self.followers.silent_units()
        if silent == [unit] and unit in self.loss_verdicts:
            return self.loss_verdicts[unit]
        return hover_verdict(self.cfg, pinned_rotors(
            self.cfg, self.units.rotor_failures, silent, self.opts.failsafe_thrust_fraction))

    def _update_effectiveness(self) -> None:
        """Pin failed rotors and lost units' rotors, re-derive the virtual quadrotor of the rest;
        land at once when hovering would leave too little headroom (the supervisor's call)."""
        fixed = pinned_rotors(self.cfg, self.units.rotor_failures, self.followers.silent_units(),
                              self.opts.failsafe_thrust_fraction)
        try:
            done = self.fc.pin_rotors(self.cfg, fixed)
        except RuntimeError as exc:  # too few rotors left for a virtual quadrotor
            self.say(f"cannot re-derive the virtual quadrotor ({exc}): keeping the last one")
            return
        if done is None:
            return
        self.say(done)
        if self.units.rotor_failures and self.feed.flying and self.sup is not None and \
                self.feed.state is not None and self.sup.rotors_failed(
                    self.mission_time(), self.feed.state,
                    *self.fc.hover_load(self.geo.mass_kg, self.geo.f_max_n)):
            self.new_reference()

    def new_reference(self) -> None:
        """Fly the supervisor's reference from now; say why (its newest event)."""
        assert self.sup is not None
        self.traj = self.sup.trajectory
        self.ref_t0_s = self.sup.ref_t0_s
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

    def _begin(self) -> int:
        """The mission starts: the rotors idle (the commands sent while waiting), the estimator
        flies from here; returns the clock at the start (us)."""
        self.fc.reset(self.geo.G_M @ self.geo.f_min_n)
        self.feed.flying = self.units.flying = True
        return self.feed.tick_us

    def mission_time(self) -> float:
        """The leader's own clock since the mission began: lockstep, its step count; real time,
        its monotonic clock disciplined by the world's signed, gated clock ticks (the
        simulator's, which may fall behind the wall under load), else the monotonic clock alone.
        A standby's: the primary's last mission time plus the time since its state."""
        if not self.opts.standby:
            return self._k * self.period if self.opts.lockstep else \
                (self.feed.now_us() - self._t0_us) * 1e-6
        st = self.primary.last
        assert st is not None
        return st.mission_s + (self.feed.now_us() - st.time_usec) * 1e-6

    def _vanish(self) -> None:
        """Fault injection: end at once, with no word to anyone (the recording is closed)."""
        print(f"leader: fault injection: exiting at {self.feed.sim_time_s:.3f} s",
              file=sys.stderr, flush=True)
        if self.log is not None:
            self.log.close()
        os._exit(3)

    def _wait(self, what: str, done, timeout_s: float, idle: bool) -> None:
        wait_until(what, done, timeout_s, self.poll, self._idle if idle else None,
                   self.followers, lambda: "motion capture "
                   f"{'seen' if self.feed.state is not None else 'not seen'}")

    def _idle(self) -> None:
        """Motors off (every rotor at its minimum force), once there is a state."""
        if self.feed.state is not None:
            self._send_forces(self.geo.f_min_n)

    def run(self) -> dict[str, object]:
        opts = self.opts
        # the control loop's thread in the real-time class (real time only: a lockstep flight
        # runs as fast as it can and must not starve the computer)
        self.scheduling = set_realtime(LEADER_RT) if not opts.lockstep else "default"
        if not opts.lockstep:
            set_helpers()  # the log queue's feeder thread
        if opts.cpu is not None:
            pin_loop(opts.cpu, self.log.pid if self.log is not None else None)
        # the start-up heap out of the collector's reach now, while nothing waits on us: a full
        # collection takes 100-200 ms, which between take-off's start and the first control
        # period left the estimator without motion capture for longer than state_loss_s
        freeze_heap()
        self.say(f"{self.cfg.name} ({self.role}): waiting for motion capture and "
                 f"{self.cfg.n_units} follower(s)")
        self._wait("motion capture and follower heartbeats",
                   lambda: self.feed.state is not None and self.followers.all_heard(),
                   opts.connect_timeout_s, idle=False)
        if opts.standby:
            self._wait("the primary leader's controller state",
                       lambda: bool(self.primary.states), opts.connect_timeout_s, idle=False)
            first = self.primary.states[0]
            start = np.array(first.start)
            self.primary.last = first
        else:
            self._wait("every follower armed and in offboard",
                       self.followers.all_ready,
                       opts.connect_timeout_s, idle=True)
            assert self.feed.state is not None
            x0 = self.fc.estimator.state() if self.fc.estimator is not None else self.feed.state
            start = np.array([*x0[0:3], float(euler_from_quat(x0[3:7])[2])])
        ground_z = float(start[2])
        if opts.standby:  # shadowing from here: the primary is flying already
            t0_us = self._begin()
        mission = build_mission(opts.mission, start[0:3], float(start[3]),
                                {name: p.trajectory for name, p in opts.plans.items()})
        self._sup_said = 0
        # a primary starts on the gear (spool-up, the thrust ramp, lift-off: the mission from
        # there); a standby flies the primary's mission clock
        self.sup = FlightSupervisor(
            mission, ground_z,
            GroundThrust.of(self.geo.f_min_n, self.geo.mass_kg),
            SupervisorSettings(state_loss_s=opts.state_loss_s, descent_mps=opts.descent_mps,
                               landing_margin=opts.landing_margin),
            starts_on_gear=not opts.standby)
        self.traj = self.sup.trajectory
        self.table = ReferenceTable(self.traj, self.cfg.total_mass_kg)
        self.fc.controller.prepare(self.traj, self.table)
        self.fc.warm_up(np.concatenate([start[0:3], [1.0, 0, 0, 0], np.zeros(6)])
                        if self.fc.estimator is None else self.fc.estimator.state(), self.traj)
        if not opts.standby:
            # everything slow is done: what arrived meanwhile is read (at rest the estimator
            # starts from the newest sample), and the mission's clock starts now, with the first
            # period
            self.poll(0.0)
            t0_us = self._begin()
        self.start = tuple(float(v) for v in start)
        self.ref_t0_s = 0.0  # mission time at which the reference trajectory starts
        self._k = 0
        self._t0_us = t0_us
        self.say(f"{'all units armed in offboard' if not opts.standby else 'shadowing the primary'}"
                 f": mission of {mission.trajectory.duration_s:.1f} s")
        if self.log is not None:
            times = np.arange(0.0, mission.trajectory.duration_s, 0.05)
            self.log.call("reference_path", mission.trajectory.flat_at(times).p)
            for planned in opts.plans.values():
                self.log.call("obstacles", *obstacle_rows(planned.map))
        # no collector pauses inside the 2 ms loop: the loop allocates no reference cycles
        # (the heap was collected and frozen at start-up; freezing what came since is instant)
        gc.freeze()
        gc.disable()
        try:
            if not opts.standby:
                return self._fly(t0_us)
            # a standby shadows the primary, flies while the primary is silent, and yields
            # (shadows again) as soon as the primary speaks
            while shadow(self):
                summary = self._fly(t0_us)
                if summary is not None:
                    return summary
            return flight_summary(self, FlightRecord(self.period), Pacer(self.period), t0_us)
        finally:
            gc.enable()

    # -- the loop ---------------------------------------------------------------------------

    def _fly(self, t0_us: int) -> dict[str, object] | None:
        """The control loop to the mission's end (the summary); a standby returns None when
        the primary speaks again."""
        opts, sup, feed = self.opts, self.sup, self.feed
        assert sup is not None
        win0, win1 = sup.mission.tracking_window()
        rec = FlightRecord(self.period, self.log, 1 if opts.log_rate_hz is None else
                           max(1, round(opts.control.rate_hz / opts.log_rate_hz)))
        # real time: a step that starts more than one period late counts the periods missed
        pacer = Pacer(self.period)
        watchdog = None if opts.lockstep else OverloadMonitor(pacer, opts.loop_budget)
        last_t_us = -1
        est = self.fc.estimator
        stall = opts.stall_at
        while True:
            if opts.lockstep:
                if not self.poll(1.0) and feed.tick_us == last_t_us:
                    self.watch_followers()
                    continue
            else:
                # the period's own timer (not a datagram) wakes the loop; what came since the
                # last period is read at its start
                wait = pacer.remaining_s()
                if wait > 0:
                    time.sleep(wait)
                late = pacer.due()
                if late is None:
                    continue
                self.poll(0.0)
                rec.lateness.append(late)
            if feed.tick_us == last_t_us and opts.lockstep:
                continue
            last_t_us = feed.tick_us
            if opts.exit_at_s is not None and feed.sim_time_s >= opts.exit_at_s:
                self._vanish()
            if opts.standby and self.primary.states:
                self.active = False
                self.say(f"the primary speaks again at {feed.sim_time_s:.3f} s: yielding")
                return None
            assert feed.state is not None
            t = self.mission_time()
            # the simulator's time this period flies for (its last tick plus the wall time
            # since): the recording's time stamp, so that the truth pairs with this reference
            now_us = feed.now_us()
            stamp_s = now_us * 1e-6
            if est is None:  # a full state is of the time it was taken
                age_s = max(0.0, (now_us - feed.sample_us) * 1e-6)
                t -= age_s
                stamp_s -= age_s
            self._k += 1
            if est is not None:  # on the gear the ground holds the body: no model input then
                est.grounded = sup.grounded()
                feed.predict(now_us * 1e-6, self.fc.actuators.output)
            lost = feed.lost(opts.state_loss_s)
            flying_mission = sup.mode == MISSION
            if lost and flying_mission:
                self.state_lost_at_s = feed.sim_time_s
                if est is not None:
                    est.forget_horizontal_disturbance()
            x = self.units.blind_state(feed.state) if lost else feed.state
            if opts.overload_at is not None and feed.sim_time_s >= opts.overload_at[0]:
                burn_cpu(opts.overload_at[1] * 1e-3)
            if stall is not None and feed.sim_time_s >= stall[0]:
                os.write(stall[1], b"s")  # the launcher stops this process for a while
                stall = None
            over = watchdog.tick() if watchdog is not None else None  # every period
            why = None
            if over is not None and flying_mission and self.overload is None:
                assert watchdog is not None
                self.overload = sup.overload(t, x, watchdog.report(), feed.sim_time_s)
                why = over
            decision = sup.step(t, x, state_lost=lost, overload=why)
            if decision.new_reference:
                self.new_reference()
                if decision.lifted_off:
                    self.fc.take_over()
            elif len(sup.events) > self._sup_said:
                self._say_supervisor()
            if decision.end is not None:  # the supervisor's "flight over" said it
                break
            t_ref = t - self.ref_t0_s
            thrust = sup.ground_thrust_n(t)
            try:
                step = self.fc.step(t_ref, self.traj, x) if thrust is None else \
                    self.fc.ground_step(thrust, sup.ground.settings, x)
            except (ValueError, RuntimeError) as exc:  # a non-finite wrench, a solver failure
                self.say(f"control step failed at {feed.sim_time_s:.3f} s ({exc}): no more "
                         "commands; the followers fly their own descent")
                raise LeaderError(f"control step failed: {exc}") from exc
            self._send_forces(step.allocation.f)
            if not opts.standby and opts.standby_feed:
                send_controller_state(self, sup.mission_time(t), step.allocation.achieved, x)
            ref = self.table.at_time(t_ref)
            e = rec.period(step, x, ref, win0 <= sup.mission_time(t) <= win1 and
                           sup.mode == MISSION)
            if rec.wants_row(self._k):
                rec.row(stamp_s, step, x, ref, e, self.fc.virtual_wrench(step))
            self.watch_followers()
        rec.flush()
        for _ in range(5):
            if not opts.standby and opts.standby_feed:
                send_controller_state(self, sup.mission_time(self.mission_time()),
                                 self.fc.actuators.output, feed.state)
            self.followers.send_disarm()
            self.poll(0.02)
        return flight_summary(self, rec, pacer, t0_us)
