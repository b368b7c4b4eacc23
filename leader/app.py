"""The leader: APC + allocation at the control rate on the motion-capture state, commands to
every follower as signed SET_ACTUATOR_CONTROL_TARGET, a watch on follower heartbeats.

The state: by default the estimator (`flightstack.estimation`) fuses every motion-capture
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
import selectors
import socket
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flightstack.config import MarsConfig
from flightstack.control import (
    APCController,
    ControlSpec,
    FlightController,
    make_flight_controller,
)
from flightstack.failsafe import FAILSAFE_THRUST_FRACTION, failsafe_force_n
from flightstack.flight_log import FlightLog
from flightstack.geometry import geometry
from flightstack.mission import MissionSpec, build_mission
from flightstack.pacing import Pacer
from flightstack.ports import PortPlan
from flightstack.protocol import (
    LEADER_SYSTEM_ID,
    MOCAP_SYSTEM_ID,
    PX4_MAIN_MODE_OFFBOARD,
    FrameDecoder,
    MotorCommand,
    encode_motor_command,
    mavlink,
    new_encoder,
    pack,
    px4_main_mode,
)
from flightstack.rotations import attitude_error_angle, euler_from_quat, rotation_matrix
from flightstack.thrust_curve import force_to_command
from flightstack.trajectory import ReferenceTable
from leader.scheduling import pin_process, raise_priority

LOG_BLOCK = 25  # control steps per block handed to the logging process (50 ms at 500 Hz)


class LeaderError(RuntimeError):
    """The flight could not start or go on; the message says why."""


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


@dataclass
class FollowerView:
    index: int
    system_id: int
    last_seen_wall: float = -math.inf
    armed: bool = False
    offboard: bool = False
    silent: bool = False
    silent_reported_after_s: float = 0.0


class Leader:
    def __init__(self, cfg: MarsConfig, opts: LeaderOptions) -> None:
        self.cfg = cfg
        self.opts = opts
        opts.ports.check(cfg.n_units)
        self.fc: FlightController = make_flight_controller(cfg, opts.control)
        self.vq = self.fc.controller.vq
        self.period = 1.0 / opts.control.rate_hz
        self.geo = geometry(cfg)
        host = opts.ports.host
        self.sel = selectors.DefaultSelector()
        self.mocap = self._bind(host, opts.ports.mocap, "motion capture")
        self.link = self._bind(host, opts.ports.leader, "follower link")
        self.sel.register(self.mocap, selectors.EVENT_READ, "mocap")
        self.sel.register(self.link, selectors.EVENT_READ, "link")
        self.mav = new_encoder(LEADER_SYSTEM_ID, mavlink.MAV_COMP_ID_ONBOARD_COMPUTER, opts.key)
        self.decoder = FrameDecoder()
        self.followers = [FollowerView(i, u.system_id) for i, u in enumerate(cfg.units)]
        self._by_sysid = {f.system_id: f for f in self.followers}
        self.state: np.ndarray | None = None  # the newest full state (truth path) or pose seen
        self.state_time_us = -1  # the clock (simulator or motion-capture time), microseconds
        self._clock_wall = time.monotonic()  # when state_time_us was last set
        self._sample_us = -1  # time stamp of the newest motion-capture sample
        self.flying = False
        self.sent = 0
        self.events: list[str] = []
        self.sim_time_s = 0.0  # the simulator's clock (motion-capture time): the log's timeline
        self.log = None
        if opts.log_path is not None:
            from leader.log_worker import FlightLogWorker

            self.log = FlightLogWorker(opts.log_path, cfg, opts.recording_id)

    def _bind(self, host: str, port: int, what: str) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind((host, port))
        except OSError as exc:
            s.close()
            raise LeaderError(f"{what}: cannot bind UDP {host}:{port}: {exc}") from exc
        s.setblocking(False)
        return s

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
        fresh = False
        for key, _ in self.sel.select(max(0.0, timeout_s)):
            sock = key.fileobj
            while True:
                try:
                    data, _ = sock.recvfrom(65535)  # type: ignore[union-attr]
                except (BlockingIOError, InterruptedError):
                    break
                for _, msg in self.decoder.decode_datagram(data):
                    if msg is None:
                        continue
                    if key.data == "mocap":
                        fresh |= self._on_mocap(msg)
                    else:
                        self._on_follower(msg)
        return fresh

    def _set_clock(self, t_us: int) -> None:
        self.state_time_us = t_us
        self._clock_wall = time.monotonic()
        self.sim_time_s = t_us * 1e-6

    def _now_us(self) -> int:
        """The clock now: the last tick plus the wall time since (real time)."""
        if self.opts.lockstep:
            return self.state_time_us
        return self.state_time_us + int((time.monotonic() - self._clock_wall) * 1e6)

    def _on_mocap(self, msg) -> bool:
        """True when the clock moved (a tick, or a sample when there are no ticks)."""
        if msg.get_srcSystem() != MOCAP_SYSTEM_ID:
            return False
        kind = msg.get_type()
        if kind == "TIMESYNC":
            t_us = int(msg.ts1) // 1000
            if t_us <= self.state_time_us:
                return False
            self._ticks = True
            self._set_clock(t_us)
            return True
        if kind != "ODOMETRY" or msg.time_usec <= self._sample_us:
            return False
        p = np.array([msg.x, msg.y, msg.z], dtype=float)
        q = np.array(msg.q, dtype=float)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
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
        if msg.get_type() != "HEARTBEAT":
            return
        f = self._by_sysid.get(msg.get_srcSystem())
        if f is None:
            return
        f.last_seen_wall = time.monotonic()
        f.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        f.offboard = px4_main_mode(msg.custom_mode) == PX4_MAIN_MODE_OFFBOARD
        if f.silent:
            f.silent = False
            self.say(f"follower of unit {f.index} (system id {f.system_id}) is back")

    def _send_forces(self, forces: np.ndarray) -> None:
        controls = force_to_command(forces, self.geo.f_min_n, self.geo.f_max_n,
                                    self.cfg.unit.thr_mdl_fac)
        for f in self.followers:
            cmd = MotorCommand(f.system_id, self._now_us(),
                               tuple(float(c) for c in controls[4 * f.index:4 * f.index + 4]))
            try:
                self.link.sendto(encode_motor_command(self.mav, cmd),
                                 (self.opts.ports.host, self.opts.ports.follower(f.index)))
                self.sent += 1
            except OSError:
                pass

    def _send_disarm(self) -> None:
        for f in self.followers:
            msg = mavlink.MAVLink_command_long_message(
                f.system_id, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0)
            with contextlib.suppress(OSError):
                self.link.sendto(pack(self.mav, msg),
                                 (self.opts.ports.host, self.opts.ports.follower(f.index)))

    def _watch_followers(self) -> None:
        now = time.monotonic()
        for f in self.followers:
            quiet = now - f.last_seen_wall
            if not f.silent and math.isfinite(f.last_seen_wall) and \
                    quiet > self.opts.heartbeat_timeout_s:
                f.silent = True
                f.silent_reported_after_s = quiet
                self.say(f"follower of unit {f.index} (system id {f.system_id}) silent for "
                         f"{quiet:.3f} s: treating its rotors as stuck at its failsafe thrust")
                fs = failsafe_force_n(self.cfg, self.opts.failsafe_thrust_fraction)
                self.fc.allocator.override_unit(f.index, fs, fs)

    # -- phases -----------------------------------------------------------------------------

    def _wait(self, what: str, done, timeout_s: float, idle: bool) -> None:
        deadline = time.monotonic() + timeout_s
        last_idle = -math.inf
        while not done():
            now = time.monotonic()
            if now > deadline:
                missing = [f.index for f in self.followers
                           if not (math.isfinite(f.last_seen_wall) and f.armed and f.offboard)]
                raise LeaderError(f"timed out after {timeout_s:.0f} s waiting for {what} "
                                  f"(units not ready: {missing}; motion capture "
                                  f"{'seen' if self.state is not None else 'not seen'})")
            fresh = self._poll(0.01)
            # idle commands (motors off) let the followers arm and switch to offboard
            if idle and self.state is not None and (fresh or now - last_idle > 0.02):
                self._send_forces(self.geo.f_min_n)
                last_idle = now

    def _pin(self, cpu: int) -> None:
        """The control loop gets ``cpu`` to itself; the logging process runs elsewhere."""
        import os

        others = set(range(os.cpu_count() or 1)) - {cpu}
        pin_process(0, {cpu})
        if self.log is not None and others:
            pin_process(self.log.pid, others)

    def run(self) -> dict[str, object]:
        opts = self.opts
        raise_priority()
        if opts.cpu is not None:
            self._pin(opts.cpu)
        self.say(f"{self.cfg.name}: waiting for motion capture on {opts.ports.mocap} and "
                 f"{self.cfg.n_units} follower(s) on {opts.ports.leader}")
        self._wait("motion capture and follower heartbeats",
                   lambda: self.state is not None and all(
                       math.isfinite(f.last_seen_wall) for f in self.followers),
                   opts.connect_timeout_s, idle=False)
        self._wait("every follower armed and in offboard",
                   lambda: all(f.armed and f.offboard for f in self.followers),
                   opts.connect_timeout_s, idle=True)
        assert self.state is not None
        t0_us = self.state_time_us
        start = self.state.copy()
        est = self.fc.estimator
        if est is not None:
            start = est.state()
        # the rotors idle (the commands sent while waiting) and the estimator flies from here
        self.fc.reset(self.geo.G_M @ self.geo.f_min_n)
        self.flying = True
        mission = build_mission(opts.mission, start[0:3], float(euler_from_quat(start[3:7])[2]))
        table = ReferenceTable(mission.trajectory, self.cfg.total_mass_kg)
        self.fc.controller.prepare(mission.trajectory, table)
        # the first solves build the QP's factorisation and the warm start (milliseconds each):
        # done here, on the ground, not in the first control periods of the flight
        for _ in range(5):
            self.fc.controller.update(0.0, start, mission.trajectory)
        self.say(f"all units armed in offboard: mission of {mission.trajectory.duration_s:.1f} s")
        if self.log is not None:
            self.log.call("reference_path", table.states[::10, 0:3])
        import gc

        # no collector pauses inside the 2 ms loop: the loop allocates no reference cycles
        gc.collect()
        gc.freeze()
        gc.disable()
        try:
            return self._fly(mission, table, t0_us)
        finally:
            gc.enable()

    def _fly(self, mission, table: ReferenceTable, t0_us: int) -> dict[str, object]:
        opts = self.opts
        traj = mission.trajectory
        duration = traj.duration_s + 0.5
        win0, win1 = mission.tracking_window()
        pos_err: list[float] = []
        att_err: list[float] = []
        ctrl_ms: list[float] = []
        alloc_ms: list[float] = []
        over_period = 0  # steps whose computation took longer than a period
        lateness: list[float] = []
        step_walls: list[float] = []
        infeasible = 0
        log_every = 1 if opts.log_rate_hz is None else \
            max(1, round(opts.control.rate_hz / opts.log_rate_hz))
        k = 0
        # real time: a step that starts more than one period late counts the periods missed
        pacer = Pacer(self.period)
        log_rows: list[np.ndarray] = []
        last_t_us = -1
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
            assert self.state is not None
            # the estimate is of now; a full state (truth path) is of the time it was taken
            now_us = self._now_us() if self.fc.estimator is not None else self._sample_us
            t = (now_us - t0_us) * 1e-6
            if t > duration:
                break
            est = self.fc.estimator
            if est is not None:
                # catch up after a late step; the estimator's clock is the motion-capture clock
                while est.t_s < now_us * 1e-6 - 0.75 * self.period:
                    est.predict(self.fc.actuators.output)
                # within 15 cm of the ground at take-off and landing the landing gear's contact
                # pushes and twists the body in ways the model does not know
                est.contact = mission.phase_at(t) in ("takeoff", "land") and \
                    est.state()[2] > traj.start[2] - 0.15
                self.state = est.state()
            x = self.state
            step = self.fc.step(t, traj, x)
            self._send_forces(step.allocation.f)
            wall = time.monotonic()
            step_walls.append(wall)
            ctrl_ms.append(step.controller_ms)
            alloc_ms.append(step.allocation_ms)
            if step.controller_ms + step.allocation_ms > self.period * 1e3:
                over_period += 1
            infeasible += 0 if step.allocation.feasible else 1
            ref = table.at(np.array([t]))[0]
            e = float(np.linalg.norm(x[0:3] - ref[0:3]))
            a = math.degrees(attitude_error_angle(x[3:7], ref[3:7]))
            if win0 <= t <= win1:
                pos_err.append(e)
                att_err.append(a)
            if self.log is not None and k % log_every == 0:
                w_v = self.vq.G_V @ self.fc.controller.last_forces_v \
                    if hasattr(self.fc.controller, "last_forces_v") else step.wrench
                unmet = float(np.linalg.norm(step.wrench - step.allocation.achieved))
                # on the simulator's clock, like the simulator's truth in the same recording;
                # handed to the logging process in blocks, one queue put per LOG_BLOCK steps
                log_rows.append(FlightLog.step_row(
                    self.sim_time_s, x, ref[3:7], e, w_v, step.allocation.f, step.controller_ms,
                    step.allocation_ms, float(step.allocation.feasible), unmet, ref[0:3],
                    step.allocation.achieved))
                if len(log_rows) >= LOG_BLOCK:
                    self.log.call("steps", np.array(log_rows))
                    log_rows.clear()
            k += 1
            self._watch_followers()
        if self.log is not None and log_rows:
            self.log.call("steps", np.array(log_rows))
        for _ in range(5):
            self._send_disarm()
            self._poll(0.02)
        rates = _rates(step_walls) if not opts.lockstep else [opts.control.rate_hz]
        est = self.fc.estimator
        misses = pacer.missed
        return {
            "config": self.cfg.name,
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
            "deadline_miss_pct": 100.0 * misses / max(1, k),
            "controller_ms_median": float(np.median(ctrl_ms)) if ctrl_ms else 0.0,
            "controller_ms_p99": float(np.percentile(ctrl_ms, 99)) if ctrl_ms else 0.0,
            "allocation_ms_median": float(np.median(alloc_ms)) if alloc_ms else 0.0,
            "infeasible_allocations": infeasible,
            "apc_restarts": self.fc.controller.apc.stats.restarts
            if isinstance(self.fc.controller, APCController) else 0,
            "estimator": None if est is None else {
                "accepted": est.health().accepted, "refused_gate": est.health().refused_gate,
                "refused_time": est.health().refused_time,
                "reacquired": est.health().reacquired,
                "nis_mean": est.health().nis_mean},
            "commands_sent": self.sent,
            "silent_followers": [
                {"unit": f.index, "system_id": f.system_id,
                 "reported_after_s": f.silent_reported_after_s}
                for f in self.followers if f.silent_reported_after_s > 0],
            "events": self.events,
            "log": str(opts.log_path) if opts.log_path else None,
            "log_samples_dropped": self.log.dropped if self.log is not None else 0,
            # the window the errors above are taken over, on the simulator's clock
            "tracking_window_sim_s": [t0_us * 1e-6 + win0, t0_us * 1e-6 + win1],
        }


def _rates(walls: list[float]) -> list[float]:
    """Control steps in each whole second of wall time."""
    if len(walls) < 2:
        return []
    w = np.asarray(walls) - walls[0]
    counts = np.bincount(w.astype(int))
    return [float(c) for c in counts[:-1]] or [float(len(walls) / max(w[-1], 1e-9))]


def print_summary(summary: dict[str, object]) -> None:
    print(json.dumps(summary), flush=True)
