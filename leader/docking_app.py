"""The leader process of a docking mission: the pilot (`flightstack.docking.pilot`: one
controller per body, the mission's steps, the detectors) on motion capture of every unit, rotor
commands to every follower as signed SET_ACTUATOR_CONTROL_TARGET and the docking interfaces'
servos as signed ``MAV_CMD_DO_SET_SERVO`` to the male unit's follower.

Motion capture: one rigid body per unit, ``ODOMETRY`` from component
``MOCAP_BODY_COMPONENT_BASE + unit`` of the motion-capture system (exact states on the ideal
plant, poses on the realistic one), and the ``TIMESYNC`` clock tick. Trust as for an assembly's
leader (`leader.app`): signed frames only, time-gated samples, the clock our own step count.
The male units' latch reports (``NAMED_VALUE_INT``, through their followers) are the pilot's
locked / released flags; its own detectors on the poses run beside them (whichever is first).

Real time: a period every 2 ms on the leader's own monotonic clock, disciplined by the
simulator's signed clock ticks (as the assembly's leader does); lockstep: each simulator tick is
one control period. The controller builds of a reconfiguration run in a worker thread of this
process. At the end the references the pilot
flew (every unit's, every period) go to ``references_path`` (.npz) so that the flight can be
judged on the simulator's truth, and the summary (the docks, separations and switches as the
leader saw them) to stdout.
"""

from __future__ import annotations

import json
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flightstack.control.chatter import STEADY_AFTER_S, command_chatter
from flightstack.control.estimation import EstimatorSettings
from flightstack.control.flight import ControlSpec
from flightstack.docking.missions import DockingMission, fleet_config, mission_unit
from flightstack.docking.pilot import ApproachErrors, DockingHardware, DockingPilot
from flightstack.runtime.pacing import LoopBudget, OverloadMonitor, Pacer
from flightstack.runtime.scheduling import (
    GIL_SWITCH_S,
    LEADER_RT,
    pin_process,
    set_helper,
    set_helpers,
    set_realtime,
)
from flightstack.wire.ports import PortPlan
from flightstack.wire.protocol import (
    HIGHRES_IMU_GYRO,
    LATCH_LOCKED,
    LATCH_RELEASED,
    LEADER_SYSTEM_ID,
    MOCAP_BODY_COMPONENT_BASE,
    MOCAP_SYSTEM_ID,
    Frame,
    mavlink,
)
from flightstack.wire.sim_clock import SimClock
from leader.followers import Followers
from leader.mocap_feed import gated_pose, read_mocap
from leader.sockets import LeaderError, LeaderSockets, wait_until

# the follower frames the docking leader decodes whole (rare): latch reports, acknowledgements
_DECODED = frozenset((mavlink.MAVLINK_MSG_ID_NAMED_VALUE_INT, mavlink.MAVLINK_MSG_ID_COMMAND_ACK))


@dataclass(frozen=True)
class DockingLeaderOptions:
    ports: PortPlan = field(default_factory=PortPlan)
    key: bytes = b"\0" * 32
    control: ControlSpec = field(default_factory=ControlSpec)
    hardware: DockingHardware = field(default_factory=DockingHardware)
    errors: ApproachErrors = field(default_factory=ApproachErrors)
    connect_timeout_s: float = 60.0
    heartbeat_timeout_s: float = 0.3
    time_gate_s: float = 0.5
    max_duration_s: float = 300.0
    references_path: Path | None = None
    lockstep: bool = False
    cpu: int | None = None  # real time: run the control loop on this CPU
    loop_budget: LoopBudget = field(default_factory=LoopBudget)  # real time: what it may miss


class DockingLeader:
    def __init__(self, mission: DockingMission, opts: DockingLeaderOptions) -> None:
        self.mission = mission
        self.opts = opts
        self.cfg = fleet_config(mission)
        self.n = mission.n_units
        opts.ports.check(self.n)
        self.period_s = 1.0 / opts.control.rate_hz
        self.io = LeaderSockets(opts.ports.host, opts.ports.mocap, opts.ports.leader,
                                LEADER_SYSTEM_ID, opts.key)
        self.refused = self.io.refused
        self.followers = Followers([u.system_id for u in self.cfg.units], self.io.link,
                                   self.io.mav, opts.ports)
        self.poses: dict[int, tuple[float, np.ndarray, np.ndarray, np.ndarray | None]] = {}
        self._pending: list[tuple[int, float, np.ndarray, np.ndarray, np.ndarray | None]] = []
        self._sample_us = [-1] * self.n
        self.clock = SimClock(opts.lockstep)  # the simulator's clock; t_us its last tick
        self.servo_acks: list[dict[str, object]] = []
        self.events: list[str] = []
        self.overload: dict[str, object] | None = None  # the loop over its budget (real time)
        # controller builds in a helper thread, just below the control loop (`set_helper`)
        self.worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="reconfigure",
                                         initializer=set_helper)
        self.pilot: DockingPilot | None = None
        self.rows_t: list[float] = []
        self.rows_ref: list[np.ndarray] = []
        self.rows_forces: list[np.ndarray] = []  # the rotor forces commanded, (n, 4) a period
        self._gyros: dict[int, dict[int, np.ndarray]] = {}  # sample time (us) -> unit -> rates
        est = opts.control.estimator or EstimatorSettings()
        self.gyro_noise_rps = est.gyro_noise_rps

    def close(self) -> None:
        self.worker.shutdown(wait=True)
        if self.pilot is not None:
            self.pilot.close()
        self.io.close()

    def say(self, text: str) -> None:
        print(f"leader: {text}", file=sys.stderr, flush=True)
        self.events.append(text)

    # -- I/O -------------------------------------------------------------------------------------

    def _poll(self, timeout_s: float) -> bool:
        """Read everything pending; True when the clock ticked."""
        return self.io.poll(timeout_s, self._on_mocap, self._on_follower)

    def _on_mocap(self, frame: Frame, arrival_wall: float) -> bool:
        if frame.system != MOCAP_SYSTEM_ID:
            return False
        got = read_mocap(frame, self.refused)
        gate_us = self.opts.time_gate_s * 1e6
        if isinstance(got, int):  # the clock's tick
            t_us = got
            if t_us <= self.t_us:
                return False
            expected = self._now_us() + (self.period_s * 1e6 if self.opts.lockstep else 0)
            if self.t_us >= 0 and abs(t_us - expected) > gate_us:
                self.refused["mocap_time_jump"] += 1
                return False
            self.clock.tick(t_us, arrival_wall)
            return True
        u = frame.component - MOCAP_BODY_COMPONENT_BASE
        if got is None or not 0 <= u < self.n:
            self.refused["mocap_unknown_body"] += 1
            return False
        pose = gated_pose(got, self._sample_us[u], self._now_us if self.t_us >= 0 else None,
                          gate_us, self.refused)
        if pose is None:
            return False
        p, q = pose
        self._sample_us[u] = got.time_usec
        full = got.full_state(p, q)
        t_s = got.time_usec * 1e-6
        self.poses[u] = (t_s, p, q, full)
        self._pending.append((u, t_s, p, q, full))
        return False

    @property
    def t_us(self) -> int:
        """The simulator's clock at its last tick, microseconds (-1 before the first)."""
        return self.clock.tick_us

    def _now_us(self) -> int:
        """The clock now (`SimClock`: never back in time)."""
        return self.clock.now_us(time.monotonic())

    def _on_follower(self, frame: Frame) -> None:
        f = self.followers.sender(frame)
        if f is None:
            self.refused["link_unknown_sender"] += 1
            return
        kind = frame.msg_id
        if kind == mavlink.MAVLINK_MSG_ID_HIGHRES_IMU:
            v = frame.fields()
            if v is not None:
                self._on_gyro(f.index, int(v[0]), v[HIGHRES_IMU_GYRO])
            return
        if kind == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            v = frame.fields()
            if v is not None and self.followers.heartbeat(f, v):
                self.say(f"follower of unit {f.index} is back")
            return
        if kind not in _DECODED:  # attitude, position, ESC reports: not read here
            return
        msg = frame.msg
        if msg is None:
            return
        if kind == mavlink.MAVLINK_MSG_ID_NAMED_VALUE_INT:
            self._on_latch(f.index, msg)
        elif kind == mavlink.MAVLINK_MSG_ID_COMMAND_ACK and \
                msg.command == mavlink.MAV_CMD_DO_SET_SERVO:
            ok = msg.result == mavlink.MAV_RESULT_ACCEPTED
            self.servo_acks.append({"unit": f.index, "result": int(msg.result),
                                    "t_s": self.t_us * 1e-6})
            self.say(f"unit {f.index}: servo command {'accepted' if ok else 'REFUSED'} "
                     f"(result {msg.result})")

    def _on_gyro(self, unit: int, t_us: int, rates: tuple) -> None:
        """A unit's gyro sample; once every unit's of the same instant is in, to the pilot."""
        w = np.array(rates, dtype=float)
        if not np.all(np.isfinite(w)) or self.pilot is None:
            return
        got = self._gyros.setdefault(t_us, {})
        got[unit] = w
        if len(got) == self.n:
            self.pilot.gyro(np.array([got[u] for u in range(self.n)]), self.gyro_noise_rps)
            for old in [k for k in self._gyros if k <= t_us]:
                del self._gyros[old]

    def _on_latch(self, male: int, msg) -> None:
        """A male unit's latch report: the pilot's locked / released flag (logged)."""
        name = msg.name.encode() if isinstance(msg.name, str) else bytes(msg.name)
        name = name.rstrip(b"\0")
        kind = {LATCH_LOCKED: "locked", LATCH_RELEASED: "released"}.get(name)
        female = int(msg.value)
        if kind is None or not 0 <= female < self.n or self.pilot is None:
            self.refused["link_bad_latch_report"] += 1
            return
        self.say(f"unit {male}: latch to unit {female} {kind} (its report)")
        self.pilot.sim_flag(kind, (male, female))

    def _send_servo(self, unit: int, servo: int, pwm_us: float) -> None:
        self.say(f"unit {unit}: servo {servo} to {pwm_us:g} us")
        self.followers.send_command(unit, mavlink.MAV_CMD_DO_SET_SERVO, servo, pwm_us)

    def _watch_followers(self) -> None:
        for f, quiet in self.followers.newly_silent(
                self.opts.heartbeat_timeout_s, self.io.read_wall):
            self.say(f"follower of unit {f.index} silent for {quiet:.3f} s (its unit flies "
                     "its own descent; the mission goes on without re-deriving its body)")

    def _overloaded(self, pilot: DockingPilot, watchdog: OverloadMonitor, why: str) -> None:
        """The loop is over its budget (``why``): the pilot decides (`DockingPilot.overloaded`:
        bodies in the air land from where they are, a fleet still on its gear does not take
        off); said, with the watchdog's figures in the summary."""
        report = watchdog.report()
        action = pilot.overloaded(why)
        self.overload = {"action": action, "at_sim_s": self.t_us * 1e-6, **report}
        self.say(f"{why}: {action}")

    # -- phases ----------------------------------------------------------------------------------

    def _wait(self, what: str, done, idle: bool) -> None:
        wait_until(what, done, self.opts.connect_timeout_s, self._poll,
                   self._idle if idle else None, self.followers,
                   lambda: f"motion capture of units {sorted(self.poses)}")

    def _idle(self) -> None:
        """Motors off."""
        self.followers.send_controls(max(self._now_us(), 0), np.zeros((self.n, 4)))

    def run(self) -> dict[str, object]:
        opts = self.opts
        self.say(f"docking mission {self.mission.name}: waiting for motion capture of "
                 f"{self.n} units and their followers")
        self._wait("motion capture and follower heartbeats",
                   lambda: len(self.poses) == self.n and self.followers.all_heard(), idle=False)
        # the controllers are built now, on the ground (hundreds of milliseconds): not once
        # the simulator's clock runs
        unit = mission_unit(self.mission)
        start = [(self.poses[u][1], self.poses[u][2]) for u in range(self.n)]
        self.pilot = pilot = DockingPilot(self.mission, unit, opts.control, opts.hardware, start,
                                          self.worker.submit, self._send_servo, opts.errors,
                                          t0_s=max(self.t_us, 0) * 1e-6)
        self._wait("every follower armed and in offboard",
                   self.followers.all_ready, idle=True)
        self.say(f"all units armed in offboard: {self.mission.description or self.mission.name}")
        last_t_us = self.t_us
        wall0 = time.monotonic()
        step_ms: list[float] = []
        pacer = Pacer(self.period_s)
        cpu = dict.fromkeys(("receive", "control", "send", "record"), 0.0)  # the loop's CPU, s
        watchdog = None if opts.lockstep else OverloadMonitor(pacer, opts.loop_budget)
        if not opts.lockstep:
            self.scheduling = set_realtime(LEADER_RT)
            set_helpers()
            # a controller build in the worker thread holds the interpreter lock: it hands the
            # lock to the waiting control loop within half a millisecond, not five
            sys.setswitchinterval(GIL_SWITCH_S)
            if opts.cpu is not None:
                pin_process(0, {opts.cpu})
        while not pilot.done:
            if opts.lockstep:
                if not self._poll(1.0) and self.t_us == last_t_us:
                    self._watch_followers()
                    if time.monotonic() - wall0 > opts.max_duration_s * 20:
                        raise LeaderError("the simulator's clock stopped")
                    continue
                if self.t_us == last_t_us:
                    continue
                last_t_us = self.t_us
            else:
                c_in = time.thread_time()
                self._poll(pacer.remaining_s())
                cpu["receive"] += time.thread_time() - c_in
                if pacer.due() is None:
                    continue
            now_us = self._now_us()
            t_s = now_us * 1e-6
            if t_s > opts.max_duration_s:
                self.say(f"mission not over after {opts.max_duration_s:.0f} s: disarming")
                break
            over = watchdog.tick() if watchdog is not None else None
            if over is not None and self.overload is None:
                assert watchdog is not None
                self._overloaded(pilot, watchdog, over)
            c0 = time.perf_counter()
            c_step = time.thread_time()
            pilot.catch_up(t_s)
            for u, ts, p, q, full in self._pending:
                if full is not None and pilot.bodies[0].fc.estimator is None:
                    pilot.full_state(u, ts, full)
                else:
                    pilot.pose(u, ts, p, q)
            self._pending.clear()
            try:
                commands = pilot.step(t_s)
            except (ValueError, RuntimeError) as exc:
                self.say(f"control step failed at {t_s:.3f} s ({exc}): no more commands; the "
                         "followers fly their own descent")
                raise LeaderError(f"control step failed: {exc}") from exc
            c_send = time.thread_time()
            self.followers.send_controls(max(now_us, 0), commands)
            step_ms.append((time.perf_counter() - c0) * 1e3)
            c_rec = time.thread_time()
            self.rows_t.append(t_s)
            self.rows_ref.append(pilot.unit_references())
            self.rows_forces.append(pilot.forces_n.copy())
            self._watch_followers()
            c_end = time.thread_time()
            cpu["control"] += c_send - c_step
            cpu["send"] += c_rec - c_send
            cpu["record"] += c_end - c_rec
        wall_end = time.monotonic()
        for _ in range(5):
            self.followers.send_disarm()
            self._poll(0.02)
        if opts.references_path is not None:
            opts.references_path.parent.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(opts.references_path, t_s=np.asarray(self.rows_t),
                                ref_m=np.asarray(self.rows_ref).reshape(len(self.rows_t),
                                                                        self.n, 3))
        completed = pilot.done and not pilot.failed
        outcome = "completed" if completed else "mission failed" if pilot.failed \
            else "not completed"
        if self.overload is not None:
            outcome = f"{self.overload['action']}: control loop overloaded"
        return {
            "mission": self.mission.name,
            "outcome": outcome,
            "mode": "lockstep" if opts.lockstep else "real time",
            "periods_missed": pacer.missed,
            "missed_pct": 100.0 * pacer.missed / max(1, len(step_ms) + pacer.missed),
            "overload": self.overload,
            # the commands' change per period, past the first seconds (docks included)
            **command_chatter(np.reshape(self.rows_forces, (-1, 4 * self.n)),
                              np.asarray(self.rows_t) >= STEADY_AFTER_S).as_dict(),
            "docks": pilot.docks,
            "separations": pilot.separations,
            "switches": [s.__dict__ | {"bodies": [list(b) for b in s.bodies]}
                         for s in pilot.switches],
            "pilot_events": pilot.log_events,
            "events": self.events,
            "servo_acks": self.servo_acks,
            "topology_at_end": pilot.topology.describe(),
            "control_steps": len(step_ms),
            "step_ms_median": float(np.median(step_ms)) if step_ms else 0.0,
            "step_ms_max": float(np.max(step_ms)) if step_ms else 0.0,
            "flight_wall_s": [wall0, wall_end],  # monotonic: the flight's processes' CPU
            # the control loop's CPU time per period, by part (its share of one core is the
            # total over the period); in real time the receiving includes the wait's wake-ups
            "loop_cpu_ms_per_period": {k: 1e3 * v / max(1, len(step_ms)) for k, v in cpu.items()},
            "commands_sent": self.followers.sent,
            "refused": dict(self.refused),
            "silent_followers": self.followers.silent_units(),
            "references": None if opts.references_path is None else str(opts.references_path),
        }


def print_summary(summary: dict[str, object]) -> None:
    print(json.dumps(summary, default=float), flush=True)
