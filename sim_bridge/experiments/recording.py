"""Rerun recording of one in-process run (same entity layout and blueprint as `mars fly`)."""

from __future__ import annotations

import uuid
from pathlib import Path

from flightstack.model.config import MarsConfig
from flightstack.records.flight_log import FlightLog
from sim_bridge.closed_loop import RunResult

LOG_RATE_HZ = 25.0


def write_recording(path: Path, cfg: MarsConfig, r: RunResult,
                    rate_hz: float = LOG_RATE_HZ) -> Path:
    """Write ``r`` at ``rate_hz`` (default 25 Hz: the experiments' plots need no more; at or
    above the control rate, every period)."""
    log = FlightLog(path, cfg, str(uuid.uuid4()), application="mars_experiment")
    try:
        log.static_scene()
        dt = float(r.t[1] - r.t[0]) if len(r.t) > 1 else 0.002
        every = max(1, round(1.0 / (rate_hz * dt)))
        log.reference_path(r.ref_p[::every])
        pe = r.position_error
        for k in range(0, len(r.t), every):
            log.state(float(r.t[k]), r.states[k], r.ref_q[k], float(pe[k]), r.wrench[k],
                      r.forces[k])
        if r.crashed:
            log.event(float(r.t[-1]), f"crashed: {r.crash_reason}")
    finally:
        log.close()
    return path
