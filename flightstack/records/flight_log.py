"""Rerun recording of a flight (rerun-sdk 0.41): one `.rrd` per process, one recording id per run.

Entity paths (DESIGN.md section 6), written by the leader (`FlightLog`): ``world/mars`` (pose),
``world/mars/units/{i}`` (unit boxes), ``world/reference`` and ``world/trajectory`` (paths),
``attitude/{roll,pitch,yaw}`` and ``attitude_ref/...`` (degrees), ``estimate/position/{x,y,z}``
and ``reference/position/{x,y,z}`` (m, NED), ``position_error``, ``virtual/{F,Mx,My,Mz}``,
``units/{i}/rotor/{j}/force`` (newtons, commanded; also as arrows in 3D),
``timing/{apc_ms,alloc_ms}``, ``allocation/{feasible,unmet_n,achieved/{F,Mx,My,Mz}}`` and
``events``. Written by the
simulator (`TruthLog`), into the same recording id:
``world/truth`` (true pose, with ``world/truth/units/{i}`` boxes), ``world/truth_path`` (the
flown path), ``truth/position/{x,y,z}``,
``truth/attitude/{roll,pitch,yaw}``, ``truth/units/{i}/rotor/{j}/thrust`` (newtons, after the
motor dynamics), ``truth/payload/{x,y,z}`` (cable payloads) and ``truth/events`` (failsafes,
faults). Time is the simulator's clock (``sim_time``) in both, so estimate and truth line up.
Quaternions are converted to Rerun's ``xyzw`` here and only here. The world is NED, declared as
such, and both files carry the same active layout with each series' name and colour
(`flightstack.records.layout`); the camera is aimed again at the whole flight when a file closes.

Every sample is kept (the leader's default rate is the control rate); rows are buffered and sent
as columns, so a sample costs microseconds. The file sink writes as it goes, so the log of a
killed run is readable up to the kill.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import rerun as rr

from flightstack.model.config import MarsConfig
from flightstack.model.geometry import geometry
from flightstack.model.rotations import euler_from_quat
from flightstack.records.layout import (
    ARROW_RGB,
    ESTIMATE_RGB,
    OBSTACLE_RGBA,
    REFERENCE_RGB,
    TIMELINE,
    TRUTH_RGB,
    TRUTH_UNIT_RGB,
    UNIT_RGB,
    FlightBounds,
    declare_world,
    flight_blueprint,
    rotor_series,
    send_view,
    style_leader_series,
    style_truth_series,
)


def xyzw(q: np.ndarray) -> list[float]:
    return [float(q[1]), float(q[2]), float(q[3]), float(q[0])]


PATH_POINT_EVERY = 10  # flown path: one point in ten samples
PATH_RELOG_S = 1.0  # the path strip is re-logged whole at most once a second of flight
# Series are sent in chunks of this many rows (5 s at 500 Hz): a viewer redraws after every
# chunk it takes in, so few large ones open a full-rate file in a third of the time that
# 0.5 s chunks take (a 15 s flight: 44 s against 125 s headless)
COLUMN_ROWS = 2500
ARROW_ROWS = 250  # the 3D thrust arrows: once per this many rows (0.5 s at 500 Hz)
ARROW_M_PER_N = 0.08  # thrust arrows in 3D: metres per newton


class _PathStrip:
    """A flown path in 3D: one point in `PATH_POINT_EVERY` samples, the strip re-logged whole at
    most every `PATH_RELOG_S` of flight (a strip cannot grow in place), and its extent (the
    camera's framing)."""

    def __init__(self, rec: rr.RecordingStream, entity: str, rgb: tuple[int, int, int]) -> None:
        self.rec, self.entity, self.rgb = rec, entity, rgb
        self.points: list[list[float]] = []
        self._samples = 0
        self._logged_s = -math.inf
        self._last_t_s: float | None = None

    def add(self, t_s: np.ndarray, positions_m: np.ndarray) -> None:
        """A block of samples (times, positions); logs the strip when it is due."""
        if not len(t_s):
            return
        first = (-self._samples) % PATH_POINT_EVERY
        self.points += positions_m[first::PATH_POINT_EVERY].tolist()
        self._samples += len(t_s)
        self._last_t_s = float(t_s[-1])
        if self._last_t_s - self._logged_s >= PATH_RELOG_S:
            self.log()

    def log(self) -> None:
        """The strip as it is now, at the time of its last sample."""
        if self.points and self._last_t_s is not None:
            self._logged_s = self._last_t_s
            self.rec.set_time(TIMELINE, duration=self._last_t_s)
            self.rec.log(self.entity, rr.LineStrips3D([self.points], colors=[self.rgb]))

    def bounds(self) -> FlightBounds | None:
        return FlightBounds.of(np.array(self.points)) if self.points else None


class _Rows:
    """Samples buffered as rows and sent as columns: pose entities (translation + quaternion)
    and scalar series, each a column range of the row."""

    def __init__(self, rec: rr.RecordingStream, batch: int) -> None:
        self.rec = rec
        self.batch = batch
        self.rows: list[np.ndarray] = []  # blocks of rows
        self._count = 0
        self.poses: list[tuple[str, int]] = []  # entity, first column of p (3) then q wxyz (4)
        self.scalars: list[tuple[str, int]] = []  # entity, column

    def add_block(self, rows: np.ndarray) -> None:
        """Buffer rows; sent once the batch is full."""
        self.rows.append(rows)
        self._count += len(rows)
        if self._count >= self.batch:
            self.send()

    def send(self) -> np.ndarray | None:
        if not self.rows:
            return None
        data = np.concatenate(self.rows)
        self.rows = []
        self._count = 0
        times = rr.TimeColumn(TIMELINE, duration=data[:, 0])
        for entity, c in self.poses:
            self.rec.send_columns(entity, indexes=[times], columns=rr.Transform3D.columns(
                translation=data[:, c:c + 3], quaternion=data[:, [c + 4, c + 5, c + 6, c + 3]]))
        for entity, c in self.scalars:
            column = data[:, c]
            if np.isfinite(column).any():
                self.rec.send_columns(entity, indexes=[times],
                                      columns=rr.Scalars.columns(scalars=column))
        return data


class FlightLog:
    """Writes the leader's share of a flight (its estimate and commands) to an `.rrd` file."""

    def __init__(self, path: str | Path, cfg: MarsConfig, recording_id: str,
                 application: str = "mars_flightstack", with_blueprint: bool = True) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.cfg = cfg
        self.rec = rr.RecordingStream(application, recording_id=recording_id)
        self.rec.save(str(self.path))
        self._with_blueprint = with_blueprint
        if with_blueprint:
            send_view(self.rec, flight_blueprint(cfg.n_units))
        declare_world(self.rec)
        self._path = _PathStrip(self.rec, "world/trajectory", ESTIMATE_RGB)
        geo = geometry(cfg)
        self._n_rotors = geo.n_rotors
        self._rotor_body = np.column_stack(
            [geo.rotor_xy_m - geo.centroid_m[:2], np.full(geo.n_rotors, -geo.centroid_m[2])])
        # row: t, p (3), q (4), attitude (3), attitude_ref (3), position error, virtual wrench
        # (4), rotor forces (n), apc ms, alloc ms, feasible, unmet, reference position (3),
        # achieved wrench (4)
        self._rows = _Rows(self.rec, batch=COLUMN_ROWS)
        self._arrow_rows = 0  # rows since the thrust arrows were last logged
        self._rows.poses.append(("world/mars", 1))
        names = [f"estimate/position/{a}" for a in "xyz"]
        self._rows.scalars += [(n, 1 + k) for k, n in enumerate(names)]
        names = [f"attitude/{a}" for a in ("roll", "pitch", "yaw")] + \
            [f"attitude_ref/{a}" for a in ("roll", "pitch", "yaw")] + ["position_error"] + \
            [f"virtual/{a}" for a in ("F", "Mx", "My", "Mz")] + \
            rotor_series(self._n_rotors, "force") + \
            ["timing/apc_ms", "timing/alloc_ms", "allocation/feasible", "allocation/unmet_n"] + \
            [f"reference/position/{a}" for a in "xyz"] + \
            [f"allocation/achieved/{a}" for a in ("F", "Mx", "My", "Mz")]
        self._rows.scalars += [(n, 8 + k) for k, n in enumerate(names)]
        self._force_col = 8 + names.index(rotor_series(self._n_rotors, "force")[0])
        style_leader_series(self.rec, self._n_rotors)

    def static_scene(self) -> None:
        """Unit boxes and rotor positions in the body frame (logged once)."""
        _unit_boxes(self.rec, self.cfg, "world/mars", UNIT_RGB, solid=False)

    def reference_path(self, points: np.ndarray) -> None:
        self.rec.log("world/reference", rr.LineStrips3D([np.asarray(points).tolist()],
                                                        colors=[REFERENCE_RGB]), static=True)

    def obstacles(self, boxes: list[list[float]], cylinders: list[list[float]]) -> None:
        """A map's obstacles (NED, static): boxes ``[cx, cy, cz, yaw, hx, hy, hz]`` and pillars
        standing on the floor ``[x, y, radius, height]``."""
        if boxes:
            b = np.asarray(boxes, dtype=float)
            self.rec.log("world/obstacles/boxes", rr.Boxes3D(
                centers=b[:, 0:3], half_sizes=b[:, 4:7],
                rotation_axis_angles=[rr.RotationAxisAngle(axis=[0.0, 0.0, 1.0], radians=y)
                                      for y in b[:, 3]],
                colors=[OBSTACLE_RGBA], fill_mode="solid"), static=True)
        if cylinders:
            c = np.asarray(cylinders, dtype=float)
            self.rec.log("world/obstacles/pillars", rr.Cylinders3D(
                lengths=c[:, 3], radii=c[:, 2],
                centers=np.column_stack([c[:, 0:2], -c[:, 3] / 2]),
                colors=[OBSTACLE_RGBA], fill_mode="solid"), static=True)

    def set_time(self, t_s: float) -> None:
        self.rec.set_time(TIMELINE, duration=float(t_s))

    def state(self, t_s: float, x: np.ndarray, q_ref: np.ndarray, position_error_m: float,
              wrench_virtual: np.ndarray | None, forces_n: np.ndarray | None,
              apc_ms: float = math.nan, alloc_ms: float = math.nan,
              feasible: float = math.nan, unmet_n: float = math.nan,
              p_ref: np.ndarray | None = None, achieved: np.ndarray | None = None) -> None:
        """One control step: pose, attitude against reference, errors, wrench, commanded rotor
        forces, loop timing and the allocation's outcome (``achieved``: the wrench its rotor
        forces produce, assembly frame; ``unmet_n``: norm of what it could not deliver)."""
        nan = np.full
        self.steps(self.step_row(
            t_s, x, q_ref, position_error_m,
            nan(4, np.nan) if wrench_virtual is None else wrench_virtual,
            nan(self._n_rotors, np.nan) if forces_n is None else forces_n, apc_ms, alloc_ms,
            feasible, unmet_n, nan(3, np.nan) if p_ref is None else p_ref,
            nan(4, np.nan) if achieved is None else achieved))

    @staticmethod
    def step_row(t_s: float, x: np.ndarray, q_ref: np.ndarray, position_error_m: float,
                 wrench_virtual: np.ndarray, forces_n: np.ndarray, apc_ms: float,
                 alloc_ms: float, feasible: float, unmet_n: float,
                 p_ref: np.ndarray, achieved: np.ndarray) -> np.ndarray:
        """One control step packed flat, as the leader hands it over in blocks (`steps`): a
        copy of plain numbers, cheap to build and to pass between processes."""
        return np.concatenate([[t_s], x[0:7], q_ref, [position_error_m], wrench_virtual,
                               forces_n, [apc_ms, alloc_ms, feasible, unmet_n], p_ref, achieved])

    def steps(self, block: np.ndarray) -> None:
        """A block of `step_row` rows: attitudes to degrees and the recording's columns, all
        rows at once."""
        b = np.atleast_2d(np.asarray(block, dtype=float))
        att = np.degrees(euler_from_quat(b[:, 4:8]))
        ref = np.degrees(euler_from_quat(b[:, 8:12]))
        rows = np.column_stack([b[:, 0:8], att, ref, b[:, 12:]])
        self._path.add(rows[:, 0], rows[:, 1:4])
        self._rows.add_block(rows)
        self._arrow_rows += len(rows)
        if self._arrow_rows >= ARROW_ROWS:
            self._arrows(rows[-1])

    def _arrows(self, last: np.ndarray) -> None:
        """The commanded thrust arrows of the row ``last``, at its time."""
        self._arrow_rows = 0
        self.set_time(float(last[0]))
        forces = last[self._force_col:self._force_col + self._n_rotors]
        if np.isfinite(forces).all():
            self.rec.log("world/mars/rotor_forces",
                         rr.Arrows3D(origins=self._rotor_body.tolist(),
                                     vectors=[[0.0, 0.0, -ARROW_M_PER_N * float(v)]
                                              for v in forces],
                                     colors=[ARROW_RGB]))

    def event(self, t_s: float, text: str) -> None:
        self.set_time(t_s)
        self.rec.log("events", rr.TextLog(text))

    def flush(self) -> None:
        sent = self._rows.send()
        if sent is not None:
            self._arrows(sent[-1])
        self.rec.flush()

    def close(self) -> None:
        self.flush()
        self._path.log()
        bounds = self._path.bounds()
        if self._with_blueprint and bounds is not None:
            send_view(self.rec, flight_blueprint(self.cfg.n_units, bounds))
        self.rec.flush()
        self.rec.disconnect()


def _unit_boxes(rec: rr.RecordingStream, cfg: MarsConfig, parent: str,
                rgb: tuple[int, int, int], solid: bool) -> None:
    """The units as boxes under ``parent`` (the truth's solid, the estimate's outlined)."""
    geo = geometry(cfg)
    s = cfg.unit.size_m
    for i, u in enumerate(cfg.units):
        centre = [u.position_m[0] - geo.centroid_m[0], u.position_m[1] - geo.centroid_m[1],
                  -geo.centroid_m[2]]
        rec.log(f"{parent}/units/{i}", rr.Boxes3D(centers=[centre], half_sizes=[[s / 2, s / 2,
                                                                                0.02]],
                                                  labels=[f"unit {i}"], colors=[rgb],
                                                  fill_mode="solid" if solid else
                                                  "majorwireframe"), static=True)


class TruthLog:
    """Writes the simulator's truth into the flight's recording (its own `.rrd`, the same
    recording id): what really happened, beside the leader's belief."""

    def __init__(self, path: str | Path, cfg: MarsConfig, recording_id: str,
                 n_rotors: int, cable_payload: bool) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.rec = rr.RecordingStream("mars_flightstack", recording_id=recording_id)
        self.rec.save(str(self.path))
        self._cfg = cfg
        send_view(self.rec, flight_blueprint(cfg.n_units))
        declare_world(self.rec)
        style_truth_series(self.rec, n_rotors)
        _unit_boxes(self.rec, cfg, "world/truth", TRUTH_UNIT_RGB, solid=True)
        self._path = _PathStrip(self.rec, "world/truth_path", TRUTH_RGB)
        self._n_rotors = n_rotors
        self._payload = cable_payload
        # row: t, p (3), q (4), attitude (3), thrust (n), payload (3)
        self._rows = _Rows(self.rec, batch=COLUMN_ROWS)
        self._raw: list[np.ndarray] = []  # rows as they come: t, p, q, thrust, payload
        self._rows.poses.append(("world/truth", 1))
        names = [f"truth/position/{a}" for a in "xyz"]
        self._rows.scalars += [(n, 1 + k) for k, n in enumerate(names)]
        names = [f"truth/attitude/{a}" for a in ("roll", "pitch", "yaw")] + \
            [f"truth/{n}" for n in rotor_series(n_rotors, "thrust")] + \
            ([f"truth/payload/{a}" for a in "xyz"] if cable_payload else [])
        self._rows.scalars += [(n, 8 + k) for k, n in enumerate(names)]

    def state(self, t_s: float, x: np.ndarray, thrust_n: np.ndarray,
              payload_m: np.ndarray | None = None) -> None:
        """The true state ``x = [p, q, v, w]`` and rotor thrusts at simulator time ``t_s``
        (buffered as they come; attitudes to degrees a block at a time)."""
        extra = payload_m if self._payload and payload_m is not None else []
        self._raw.append(np.concatenate([[t_s], x[0:7], thrust_n, extra]))
        if len(self._raw) >= ARROW_ROWS:  # the path's cadence; the columns go in COLUMN_ROWS
            self._send_raw()

    def _send_raw(self) -> None:
        if not self._raw:
            return
        raw = np.array(self._raw)
        self._raw = []
        self._path.add(raw[:, 0], raw[:, 1:4])
        att = np.degrees(euler_from_quat(raw[:, 4:8]))
        self._rows.add_block(np.column_stack([raw[:, 0:8], att, raw[:, 8:]]))

    def event(self, t_s: float, text: str) -> None:
        self.rec.set_time(TIMELINE, duration=float(t_s))
        self.rec.log("truth/events", rr.TextLog(text))

    def close(self) -> None:
        self._send_raw()
        self._rows.send()
        self._path.log()
        bounds = self._path.bounds()
        if bounds is not None:
            send_view(self.rec, flight_blueprint(self._cfg.n_units, bounds))
        self.rec.flush()
        self.rec.disconnect()
