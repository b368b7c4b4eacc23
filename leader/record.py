"""What the leader's control loop measures, period by period, and the flight's summary from it:
tracking errors and the commands in the mission's tracking window, step times, lateness, the
recording's rows (handed to the logging process in blocks)."""

from __future__ import annotations

import json
import math
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from flightstack.control.chatter import command_chatter
from flightstack.control.controllers import APCController
from flightstack.control.flight import FlightController
from flightstack.control.supervisor import FlightSupervisor
from flightstack.model.config import MarsConfig
from flightstack.model.rotations import attitude_error_angle
from flightstack.records.flight_log import FlightLog
from flightstack.runtime.pacing import Pacer
from leader.followers import Followers
from leader.options import LeaderOptions
from leader.standby import PrimaryWatch
from leader.unit_reports import UnitReports

LOG_BLOCK = 25  # control steps per block handed to the logging process (50 ms at 500 Hz)


@dataclass
class FlightRecord:
    """The loop's figures so far. ``log``: the logging process (or None), every ``log_every``-th
    period recorded."""

    period_s: float
    log: object | None = None
    log_every: int = 1
    pos_err: list[float] = field(default_factory=list)
    att_err: list[float] = field(default_factory=list)
    win_forces: list[np.ndarray] = field(default_factory=list)
    ctrl_ms: list[float] = field(default_factory=list)
    alloc_ms: list[float] = field(default_factory=list)
    lateness: list[float] = field(default_factory=list)
    step_walls: list[float] = field(default_factory=list)
    over_period: int = 0  # steps whose computation took longer than a period
    infeasible: int = 0
    # monotonic times of the first and last period in the tracking window (where the CPU the
    # flight's processes used is measured, from the operating system)
    window_wall_s: list[float] = field(default_factory=list)
    _rows: list[np.ndarray] = field(default_factory=list)

    def period(self, step, x: np.ndarray, ref: np.ndarray, in_window: bool) -> float:
        """One control period's step; returns the position error (m) to the reference."""
        wall = time.monotonic()
        self.step_walls.append(wall)
        self.ctrl_ms.append(step.controller_ms)
        self.alloc_ms.append(step.allocation_ms)
        if step.controller_ms + step.allocation_ms > self.period_s * 1e3:
            self.over_period += 1
        self.infeasible += 0 if step.allocation.feasible else 1
        d = x[0:3] - ref[0:3]
        e = math.sqrt(float(d @ d))
        if in_window:
            if not self.window_wall_s:
                self.window_wall_s = [wall, wall]
            self.window_wall_s[1] = wall
            self.pos_err.append(e)
            self.att_err.append(math.degrees(attitude_error_angle(x[3:7], ref[3:7])))
            self.win_forces.append(step.allocation.f.copy())
        return e

    def wants_row(self, k: int) -> bool:
        """Period ``k`` (counted from the mission's start) is recorded."""
        return self.log is not None and k % self.log_every == 0

    def row(self, stamp_s: float, step, x: np.ndarray, ref: np.ndarray, e: float,
            wrench_v: np.ndarray) -> None:
        """The period's row of the recording, on the simulator's clock (like its truth)."""
        d = step.wrench - step.allocation.achieved
        self._rows.append(FlightLog.step_row(
            stamp_s, x, ref[3:7], e, wrench_v, step.allocation.f, step.controller_ms,
            step.allocation_ms, float(step.allocation.feasible), math.sqrt(float(d @ d)),
            ref[0:3], step.allocation.achieved))
        if len(self._rows) >= LOG_BLOCK:
            self.flush()

    def flush(self) -> None:
        if self.log is not None and self._rows:
            self.log.call("steps", np.array(self._rows))  # type: ignore[attr-defined]
            self._rows.clear()

    def figures(self, missed: int, n_rotors: int) -> dict[str, object]:
        """The loop's part of the summary. The control rate is the steps taken in each second
        of the wall clock, measured in both modes: in real time the pace the leader held, in
        lockstep the pace the processes managed together (one step per simulator period)."""
        pos, att, ctrl, lat = self.pos_err, self.att_err, self.ctrl_ms, self.lateness
        rates = _rates(self.step_walls)
        k = len(ctrl)
        return {
            "mean_position_error_m": float(np.mean(pos)) if pos else math.nan,
            "max_position_error_m": float(np.max(pos)) if pos else math.nan,
            "max_attitude_error_deg": float(np.max(att)) if att else math.nan,
            "control_rate_hz": float(np.median(rates)) if rates else 0.0,
            "control_steps": k,
            "deadline_misses": missed,
            "steps_over_period": self.over_period,
            "start_lateness_ms_p50": float(np.median(lat)) * 1e3 if lat else 0.0,
            "start_lateness_ms_p99": float(np.percentile(lat, 99)) * 1e3 if lat else 0.0,
            # missed periods over elapsed periods (those stepped and those missed)
            "deadline_miss_pct": 100.0 * missed / max(1, k + missed),
            # the commands' change from one period to the next in the tracking window
            **command_chatter(np.reshape(self.win_forces, (-1, n_rotors))).as_dict(),
            "controller_ms_median": float(np.median(ctrl)) if ctrl else 0.0,
            "controller_ms_p99": float(np.percentile(ctrl, 99)) if ctrl else 0.0,
            "allocation_ms_median": float(np.median(self.alloc_ms)) if self.alloc_ms else 0.0,
            "infeasible_allocations": self.infeasible,
            "tracking_window_wall_s": self.window_wall_s or None,
            "flight_wall_s": [self.step_walls[0], self.step_walls[-1]] if self.step_walls
            else None,
        }


class FlightAccount(Protocol):
    """What a flight's summary reads: the leader (`leader.app.Leader`)."""

    cfg: MarsConfig
    role: str
    opts: LeaderOptions
    sup: FlightSupervisor | None
    fc: FlightController
    active: bool
    overload: dict[str, object] | None
    refused: Counter
    state_lost_at_s: float | None
    units: UnitReports
    primary: PrimaryWatch
    followers: Followers
    events: list[str]
    log: object | None


def flight_summary(leader: FlightAccount, rec: FlightRecord, pacer: Pacer, t0_us: int
                   ) -> dict[str, object]:
    """The flight's summary (what `mars leader` prints): the loop's figures, the outcome, the
    failsafes' and the estimator's accounts, the windows the errors are taken over."""
    opts, sup = leader.opts, leader.sup
    assert sup is not None
    win0, win1 = sup.mission.tracking_window()
    est = leader.fc.estimator
    health = est.health() if est is not None else None
    if opts.standby and not leader.active and sup.outcome is None:
        outcome = "standby, not needed"
    else:
        outcome = sup.outcome or "no outcome: the loop ended early"
    return {
        "config": leader.cfg.name,
        "role": leader.role,
        "outcome": outcome,
        "mode": "lockstep" if opts.lockstep else "real time",
        **rec.figures(pacer.missed, 4 * leader.cfg.n_units),
        "overload": leader.overload,
        "apc_restarts": leader.fc.controller.apc.stats.restarts
        if isinstance(leader.fc.controller, APCController) else 0,
        "estimator": None if health is None else {
            "accepted": health.accepted, "refused_gate": health.refused_gate,
            "refused_time": health.refused_time, "reacquired": health.reacquired,
            "nis_mean": health.nis_mean,
            "gyro_samples_fused": leader.units.gyro_counts["fused"],
            "gyro_samples_stale": leader.units.gyro_counts["stale"]},
        "refused": dict(leader.refused),
        "state_lost_at_sim_s": leader.state_lost_at_s,
        "rotor_failures": leader.units.rotor_events,
        "takeover": leader.primary.takeover,
        "commands_sent": leader.followers.sent,
        "silent_followers": [
            {"unit": f.index, "system_id": f.system_id,
             "reported_after_s": f.silent_reported_after_s}
            for f in leader.followers.views if f.silent_reported_after_s > 0],
        "unit_losses": leader.unit_losses,
        "events": leader.events,
        "log": str(opts.log_path) if opts.log_path else None,
        "log_samples_dropped": getattr(leader.log, "dropped", 0),
        # the window the errors above are taken over, and the take-off's, on the
        # simulator's clock
        "tracking_window_sim_s": [t0_us * 1e-6 + sup.mission_t0_s + win0,
                                  t0_us * 1e-6 + sup.mission_t0_s + win1],
        "takeoff_window_sim_s": [t0_us * 1e-6 + a for a in sup.takeoff_window()],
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
