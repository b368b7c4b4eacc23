"""A docking flight's figures, judged on the simulator's truth: every unit's true state at every
control period beside the leader's reference for it, and the simulator's own events (capture,
lock, release, detachment, collisions).

Per dock: the largest height deviation of the docking units from their references and the peak
horizontal and vertical accelerations (each unit's centre, the velocity's change over
`ACCEL_WINDOW_S` on the truth) over the leader's window (final approach to the end of the hold),
and the times from capture and from full insertion (seated) to lock.
Per separation: the largest tilt of the parting units and the time from the servo command until
every one of them stays level (tilt below `STABLE_TILT_DEG`) to the end of the step (at least
`STABLE_HOLD_S`); a success when the ports ended apart and the parts became stable.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flightstack.mission.crash import CRASH_POSITION_ERROR_M, crash_reason
from flightstack.model.rotations import tilt_deg

STABLE_TILT_DEG = 3.0
STABLE_HOLD_S = 0.5
ACCEL_WINDOW_S = 0.02


@dataclass(frozen=True)
class TruthRows:
    """The simulator's truth per control period: times ``t_s`` (k), states ``x`` (k, units, 13:
    p, q, v, w) and the references ``ref_m`` (k, units, 3) the leader flew at those times."""

    t_s: np.ndarray
    x: np.ndarray
    ref_m: np.ndarray
    period_s: float

    def window(self, t_from: float, t_to: float, units: list[int]
               ) -> tuple[np.ndarray, np.ndarray]:
        k0 = int(np.searchsorted(self.t_s, t_from - 1e-9))
        k1 = int(np.searchsorted(self.t_s, t_to + 1e-9))
        return self.x[k0:k1][:, units], self.ref_m[k0:k1][:, units]


def first_crash(rows: TruthRows, limit_m: float = CRASH_POSITION_ERROR_M) -> str:
    """The first crash in a whole flight's truth ("" when there is none)."""
    for k in range(len(rows.t_s)):
        why = crash_reason(float(rows.t_s[k]), rows.x[k], rows.ref_m[k], limit_m)
        if why:
            return why
    return ""


def _event(events: list[dict], kind: str, units: list[int], after_s: float = -np.inf
           ) -> dict | None:
    return next((e for e in events if e["kind"] == kind and list(e["units"]) == units
                 and e["t_s"] >= after_s), None)


def dock_figures(rows: TruthRows, record: dict, events: list[dict]) -> dict[str, object]:
    """Height error, peak horizontal and vertical acceleration (the larger of the docking
    units'), time to lock and collisions of one dock (the pilot's record: ``units``,
    ``window_from_s``, ``window_to_s``)."""
    units = list(record["units"])
    x, ref = rows.window(float(record["window_from_s"]), float(record["window_to_s"]), units)
    height = float(np.max(np.abs(x[:, :, 2] - ref[:, :, 2]))) if len(x) else 0.0
    w = max(1, round(ACCEL_WINDOW_S / rows.period_s))
    v = x[:, :, 7:10]
    acc = (v[w:] - v[:-w]) / (w * rows.period_s)
    peak = float(np.max(np.linalg.norm(acc[:, :, 0:2], axis=2))) if len(acc) else 0.0
    peak_z = float(np.max(np.abs(acc[:, :, 2]))) if len(acc) else 0.0
    lock = _event(events, "locked", units)
    collisions = sum(1 for e in events if e["kind"] == "collision" and list(e["units"]) == units)
    return {"height_error_m": height, "peak_xy_accel_mps2": peak, "peak_z_accel_mps2": peak_z,
            "time_to_lock_s": None if lock is None else float(lock["time_to_lock_s"]),
            # from full insertion, as the paper measures its lock
            "seated_to_lock_s": None if lock is None or "seated_to_lock_s" not in lock
            else float(lock["seated_to_lock_s"]),
            "collisions": collisions}


def separation_figures(rows: TruthRows, record: dict, events: list[dict]) -> dict[str, object]:
    """Largest tilt, time to stable flight and release / detachment times of one separation
    (the pilot's record: ``units``, ``commanded_s``, ``window_to_s``, ``parted``)."""
    units = list(record["units"])
    t_cmd = float(record["commanded_s"])
    x, _ = rows.window(t_cmd, float(record["window_to_s"]), units)
    tilts = np.array([[tilt_deg(q) for q in row] for row in x[:, :, 3:7]]).reshape(len(x), -1)
    level = np.all(tilts < STABLE_TILT_DEG, axis=1)
    # stable from the sample after the last one that was not, if that leaves at least
    # STABLE_HOLD_S of the step
    unsteady = np.nonzero(~level)[0]
    stable_at: int | None = 0 if len(unsteady) == 0 else int(unsteady[-1]) + 1
    if len(level) - stable_at < round(STABLE_HOLD_S / rows.period_s):
        stable_at = None
    release = _event(events, "released", units, t_cmd)
    detach = _event(events, "detached", units, t_cmd)
    time_to_stable = None if stable_at is None else stable_at * rows.period_s
    return {"max_tilt_deg": float(tilts.max()) if tilts.size else 0.0,
            "time_to_stable_s": time_to_stable,
            "release_s": None if release is None else float(release["t_s"]) - t_cmd,
            "detach_after_release_s": None if detach is None or release is None
            else float(detach["t_s"]) - float(release["t_s"]),
            "success": bool(record.get("parted")) and time_to_stable is not None}


def judged(rows: TruthRows, docks: list[dict], separations: list[dict], events: list[dict]
           ) -> tuple[list[dict], list[dict]]:
    """The pilot's records with their figures on the truth (a failed step keeps its record)."""
    out_docks = [d | dock_figures(rows, d, events) if d.get("success") else d for d in docks]
    out_seps = [s | separation_figures(rows, s, events) if "parted" in s else s
                for s in separations]
    return out_docks, out_seps
