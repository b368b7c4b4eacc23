"""Rerun recording of a flight (rerun-sdk 0.41): one `.rrd` per process, one recording id per run.

Entity paths (DESIGN.md section 6): ``world/mars`` (pose), ``world/mars/units/{i}`` (unit boxes),
``world/reference`` and ``world/trajectory`` (paths), ``attitude/{roll,pitch,yaw}`` and
``attitude_ref/...`` (degrees), ``position_error``, ``virtual/{F,Mx,My,Mz}``,
``units/{i}/rotor/{j}/force`` (newtons; also as arrows in 3D), ``timing/{apc_ms,alloc_ms}`` and
``link/{i}/{delay_ms,dropped}``. Quaternions are converted to Rerun's ``xyzw`` here and only here.
The world is NED, shown as is (z down), with a blueprint saved into the file.

The file sink writes as it goes, so the log of a killed run is readable up to the kill.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from flightstack.config import MarsConfig
from flightstack.geometry import geometry
from flightstack.rotations import euler_from_quat

TIMELINE = "sim_time"


def blueprint(n_units: int) -> rrb.Blueprint:
    """3D view of the assembly and paths; time series of everything that matters."""
    series = [
        rrb.TimeSeriesView(origin="/attitude", contents=["/attitude/**", "/attitude_ref/**"],
                           name="attitude vs reference (deg)"),
        rrb.TimeSeriesView(origin="/position_error", name="position error (m)"),
        rrb.TimeSeriesView(origin="/virtual", name="virtual wrench"),
        rrb.TimeSeriesView(origin="/units", name="rotor forces (N)"),
        rrb.TimeSeriesView(origin="/timing", name="loop timing (ms)"),
        rrb.TimeSeriesView(origin="/link", name="link"),
        rrb.TextLogView(origin="/events", name="events"),
    ]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="/world", name="assembly"),
            rrb.Grid(*series),
            column_shares=[2, 3],
        ),
        collapse_panels=True,
    )


def xyzw(q: np.ndarray) -> list[float]:
    return [float(q[1]), float(q[2]), float(q[3]), float(q[0])]


class FlightLog:
    """Writes one process's share of a flight to an `.rrd` file."""

    def __init__(self, path: str | Path, cfg: MarsConfig, recording_id: str,
                 application: str = "mars_flightstack", with_blueprint: bool = True) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.cfg = cfg
        self.rec = rr.RecordingStream(application, recording_id=recording_id)
        self.rec.save(str(self.path), default_blueprint=blueprint(cfg.n_units)
                      if with_blueprint else None)
        self._path_points: list[list[float]] = []
        self._rows: list[np.ndarray] = []
        self.batch = 25
        geo = geometry(cfg)
        self._n_rotors = geo.n_rotors
        self._rotor_body = np.column_stack(
            [geo.rotor_xy_m - geo.centroid_m[:2], np.full(geo.n_rotors, -geo.centroid_m[2])])

    def static_scene(self) -> None:
        """Unit boxes and rotor positions in the body frame (logged once)."""
        geo = geometry(self.cfg)
        s = self.cfg.unit.size_m
        for i, u in enumerate(self.cfg.units):
            centre = [u.position_m[0] - geo.centroid_m[0], u.position_m[1] - geo.centroid_m[1],
                      -geo.centroid_m[2]]
            self.rec.log(f"world/mars/units/{i}",
                         rr.Boxes3D(centers=[centre], half_sizes=[[s / 2, s / 2, 0.02]],
                                    labels=[f"unit {i}"]), static=True)

    def reference_path(self, points: np.ndarray) -> None:
        self.rec.log("world/reference", rr.LineStrips3D([np.asarray(points).tolist()],
                                                        colors=[[80, 160, 255]]), static=True)

    def set_time(self, t_s: float) -> None:
        self.rec.set_time(TIMELINE, duration=float(t_s))

    def state(self, t_s: float, x: np.ndarray, q_ref: np.ndarray, position_error_m: float,
              wrench_virtual: np.ndarray | None, forces_n: np.ndarray | None) -> None:
        """Pose, attitude against reference, errors, wrench and rotor forces at one instant.

        Buffered and sent as columns every ``batch`` samples: a few microseconds per sample
        in the control loop instead of a millisecond of individual log calls.
        """
        att = np.degrees(euler_from_quat(x[3:7]))
        ref = np.degrees(euler_from_quat(q_ref))
        w = np.full(4, np.nan) if wrench_virtual is None else np.asarray(wrench_virtual, float)
        f = np.full(self._n_rotors, np.nan) if forces_n is None else np.asarray(forces_n, float)
        self._rows.append(np.concatenate([[t_s], x[0:7], att, ref, [position_error_m], w, f]))
        self._path_points.append(x[0:3].tolist())
        if len(self._rows) >= self.batch:
            self._send_rows()

    def _send_rows(self) -> None:
        if not self._rows:
            return
        data = np.array(self._rows)
        self._rows = []
        rec = self.rec
        times = rr.TimeColumn(TIMELINE, duration=data[:, 0])
        quats = data[:, [4, 5, 6, 3]]  # w x y z -> x y z w
        rec.send_columns("world/mars", indexes=[times],
                         columns=rr.Transform3D.columns(translation=data[:, 1:4],
                                                        quaternion=quats))
        col = 8
        for prefix in ("attitude", "attitude_ref"):
            for name in ("roll", "pitch", "yaw"):
                rec.send_columns(f"{prefix}/{name}", indexes=[times],
                                 columns=rr.Scalars.columns(scalars=data[:, col]))
                col += 1
        rec.send_columns("position_error", indexes=[times],
                         columns=rr.Scalars.columns(scalars=data[:, col]))
        col += 1
        for name in ("F", "Mx", "My", "Mz"):
            if np.isfinite(data[:, col]).any():
                rec.send_columns(f"virtual/{name}", indexes=[times],
                                 columns=rr.Scalars.columns(scalars=data[:, col]))
            col += 1
        for k in range(self._n_rotors):
            rec.send_columns(f"units/{k // 4}/rotor/{k % 4 + 1}/force", indexes=[times],
                             columns=rr.Scalars.columns(scalars=data[:, col + k]))
        last = data[-1]
        self.set_time(float(last[0]))
        forces = last[col:col + self._n_rotors]
        if np.isfinite(forces).all():
            rec.log("world/mars/rotor_forces",
                    rr.Arrows3D(origins=self._rotor_body.tolist(),
                                vectors=[[0.0, 0.0, -0.05 * float(v)] for v in forces]))
        rec.log("world/trajectory", rr.LineStrips3D([self._path_points], colors=[[255, 140, 0]]))

    def timing(self, t_s: float, apc_ms: float, alloc_ms: float) -> None:
        self.set_time(t_s)
        self.rec.log("timing/apc_ms", rr.Scalars(apc_ms))
        self.rec.log("timing/alloc_ms", rr.Scalars(alloc_ms))

    def link(self, t_s: float, unit: int, delay_ms: float, dropped: int) -> None:
        self.set_time(t_s)
        if math.isfinite(delay_ms):
            self.rec.log(f"link/{unit}/delay_ms", rr.Scalars(delay_ms))
        self.rec.log(f"link/{unit}/dropped", rr.Scalars(float(dropped)))

    def event(self, t_s: float, text: str) -> None:
        self.set_time(t_s)
        self.rec.log("events", rr.TextLog(text))

    def flush(self) -> None:
        self._send_rows()
        self.rec.flush()

    def close(self) -> None:
        self._send_rows()
        self.rec.flush()
        self.rec.disconnect()
