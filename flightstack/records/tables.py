"""Recordings as tables: what `mars export` writes and `mars view` summarises.

Rerun's chunk store (``rr.chunk.RrdReader``) hands every chunk over as an Arrow record batch
with its timeline and components. Time series become one table per *series group*: the first
component of the entity path (``attitude``, ``units``, ``timing`` ...; under ``truth/`` the first
two, ``truth_attitude``), with ``time_s`` (the simulator's clock, seconds) as the first column
and one column per series, named by the rest of the path (``roll``, ``0_rotor_1_force``).
Scalars give one column, text logs one (``text``); a pose is a table of its own (``world_mars``:
``tx, ty, tz, qx, qy, qz, qw``).
Series logged together share their time stamps, so a group's rows are its series' samples;
where they differ the group is joined on time and the gaps are empty.
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from flightstack.records.layout import TIMELINE

_POSE = (("Transform3D:translation", ("tx", "ty", "tz")),
         ("Transform3D:quaternion", ("qx", "qy", "qz", "qw")))


@dataclass
class Series:
    """One entity's samples: times [s] and named value columns."""

    entity: str
    time_s: np.ndarray
    columns: dict[str, np.ndarray]


def _group_and_name(entity: str, pose: bool = False) -> tuple[str, str]:
    parts = entity.strip("/").split("/")
    if pose:  # a pose is a group of its own: world/mars -> world_mars
        return "_".join(parts), ""
    head = 2 if parts[0] == "truth" and len(parts) > 2 else 1
    group = "_".join(parts[:head])
    rest = "_".join(parts[head:])
    return group, rest


def _values(batch: pa.RecordBatch, name: str) -> np.ndarray | None:
    if name not in batch.schema.names:
        return None
    col = batch.column(name)
    if pa.types.is_list(col.type) or pa.types.is_large_list(col.type):
        flat = col.flatten()
        if pa.types.is_fixed_size_list(flat.type):
            flat = flat.flatten()
        return np.asarray(flat.to_numpy(zero_copy_only=False))
    return np.asarray(col.to_numpy(zero_copy_only=False))


def read_series(paths: list[str | Path]) -> tuple[list[Series], list[str]]:
    """Every time series in the recordings (files of one recording may be given together), and
    the entities that hold only static or non-series data."""
    import rerun as rr

    chunks: dict[str, list[pa.RecordBatch]] = defaultdict(list)
    static: set[str] = set()
    for path in paths:
        store = rr.chunk.RrdReader(Path(path)).stream().collect()
        for chunk in store.stream():
            if chunk.is_static or TIMELINE not in chunk.timeline_names:
                static.add(chunk.entity_path)
            else:
                chunks[chunk.entity_path].append(chunk.to_record_batch())
    series, not_series = [], set()
    for entity, batches in sorted(chunks.items()):
        times, cols = [], defaultdict(list)
        for b in batches:
            t = np.asarray(b.column(TIMELINE).cast(pa.int64()).to_numpy()) * 1e-9
            if "Scalars:scalars" in b.schema.names:
                parts = [(_values(b, "Scalars:scalars"), ("value",))]
            elif "Transform3D:translation" in b.schema.names:
                parts = [(_values(b, comp), names) for comp, names in _POSE]
            elif "TextLog:text" in b.schema.names:
                parts = [(np.asarray(b.column("TextLog:text").flatten().to_pylist(),
                                     dtype=object), ("text",))]
            else:
                continue  # arrows, line strips, boxes: not a time series
            for v, names in parts:
                if v is None or len(v) != len(names) * len(t):
                    raise ValueError(f"{entity}: {len(t)} time stamps but "
                                     f"{0 if v is None else len(v)} values for {names}")
                block = v.reshape(len(t), len(names))
                for k, n in enumerate(names):
                    cols[n].append(block[:, k])
            times.append(t)
        if not times:
            not_series.add(entity)
            continue
        t_all = np.concatenate(times)
        order = np.argsort(t_all, kind="stable")
        series.append(Series(entity, t_all[order],
                             {k: np.concatenate(v)[order] for k, v in cols.items()}))
    return series, sorted((static - set(chunks)) | not_series)


def _occurrence(t: np.ndarray) -> np.ndarray:
    """0 for the first sample at a time, 1 for the second at the same time, ... (sorted ``t``)."""
    if len(t) == 0:
        return np.zeros(0, dtype=np.int64)
    new = np.r_[True, t[1:] != t[:-1]]
    starts = np.flatnonzero(new)
    run = np.repeat(starts, np.diff(np.r_[starts, len(t)]))
    return np.arange(len(t)) - run


def tables(series: list[Series]) -> dict[str, pa.Table]:
    """One table per series group, ``time_s`` first. Series logged in the same rows share their
    time column and sit side by side; others are joined on time (a repeated time stamp, as when
    the leader steps twice on one motion-capture sample, pairs first with first)."""
    groups: dict[str, list[Series]] = defaultdict(list)
    for s in series:
        groups[_group_and_name(s.entity, "tx" in s.columns)[0]].append(s)
    out = {}
    for group, members in sorted(groups.items()):
        table = None
        for s in members:
            name = _group_and_name(s.entity, "tx" in s.columns)[1]
            data = {}
            for col, values in s.columns.items():
                label = col if not name else (name if col == "value" else f"{name}_{col}")
                data[label] = values
            if table is not None and len(s.time_s) == table.num_rows and np.array_equal(
                    s.time_s, table.column("time_s").to_numpy()):
                for label, values in data.items():
                    table = table.append_column(label, pa.array(values))
                continue
            t = pa.table({"time_s": s.time_s, "_n": _occurrence(s.time_s), **data})
            if table is None:
                table = t
            else:
                if "_n" not in table.column_names:
                    table = table.append_column(
                        "_n", pa.array(_occurrence(table.column("time_s").to_numpy())))
                table = table.join(t, ["time_s", "_n"], join_type="full outer")
        assert table is not None
        table = table.sort_by([("time_s", "ascending"), ("_n", "ascending")]) \
            if "_n" in table.column_names else table.sort_by("time_s")
        if "_n" in table.column_names:
            table = table.drop_columns(["_n"])
        out[group] = table
    return out


def export(paths: list[str | Path], out_dir: str | Path, fmt: str = "csv") -> dict[str, Path]:
    """Write every series group of the recordings as ``out_dir/GROUP.csv`` (or ``.parquet``)."""
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    if fmt not in ("csv", "parquet"):
        raise ValueError(f"--format: expected csv or parquet, got {fmt!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    series, _ = read_series(paths)
    written = {}
    for group, table in tables(series).items():
        path = out / f"{group}.{fmt}"
        if fmt == "csv":
            pacsv.write_csv(table, path)
        else:
            pq.write_table(table, path)
        written[group] = path
    return written


def summary(paths: list[str | Path]) -> dict[str, object]:
    """What the recordings hold: every series with its samples, time span and mean rate."""
    series, other = read_series(paths)
    rows = []
    for s in series:
        span = float(s.time_s[-1] - s.time_s[0]) if len(s.time_s) > 1 else 0.0
        rows.append({"entity": s.entity, "samples": len(s.time_s),
                     "start_s": float(s.time_s[0]), "end_s": float(s.time_s[-1]),
                     "rate_hz": (len(s.time_s) - 1) / span if span > 0 else 0.0})
    start = min((r["start_s"] for r in rows), default=0.0)
    end = max((r["end_s"] for r in rows), default=0.0)
    return {"files": [str(p) for p in paths], "duration_s": end - start, "series": rows,
            "other_entities": other}


def truth_tracking(paths: list[str | Path], window_s: tuple[float, float],
                   takeoff_s: tuple[float, float] | None = None) -> dict[str, float]:
    """A flight judged on the simulator's truth: the true position (``truth/position``) against
    the leader's reference (``reference/position``) at the leader's samples inside ``window_s``
    (simulator time), the truth interpolated linearly between its own samples; the largest
    true tilt over the whole recording, and over the take-off (``takeoff_s``) when given."""
    series, _ = read_series(paths)
    by = {s.entity: s for s in series}
    needed = [f"/{p}/position/{a}" for p in ("truth", "reference") for a in "xyz"]
    missing = [e for e in [*needed, "/truth/attitude/roll"] if e not in by]
    if missing:
        raise ValueError(f"recording lacks {', '.join(missing)} (truth file not given?)")
    t_ref = by["/reference/position/x"].time_s
    inside = (t_ref >= window_s[0]) & (t_ref <= window_s[1])
    t = t_ref[inside]
    err = np.zeros(len(t))
    for a in "xyz":
        truth = by[f"/truth/position/{a}"]
        ref = by[f"/reference/position/{a}"].columns["value"][inside]
        err += (np.interp(t, truth.time_s, truth.columns["value"]) - ref) ** 2
    err = np.sqrt(err)
    roll = np.radians(by["/truth/attitude/roll"].columns["value"])
    pitch = np.radians(by["/truth/attitude/pitch"].columns["value"])
    tilt = np.degrees(np.arccos(np.clip(np.cos(roll) * np.cos(pitch), -1.0, 1.0)))
    out = {"mean_position_error_m": float(err.mean()) if len(err) else math.nan,
           "max_position_error_m": float(err.max()) if len(err) else math.nan,
           "max_tilt_deg": float(tilt.max()), "samples": len(err)}
    if takeoff_s is not None:
        t_tilt = by["/truth/attitude/roll"].time_s
        during = (t_tilt >= takeoff_s[0]) & (t_tilt <= takeoff_s[1])
        out["takeoff_max_tilt_deg"] = float(tilt[during].max()) if during.any() else math.nan
    return out


def truth_poses(paths: list[str | Path]) -> tuple[np.ndarray, np.ndarray]:
    """The simulator's true poses in a recording: times (s) and ``(n, 13)`` states
    ``[p, q, 0, 0]`` (position, attitude from the recorded Euler angles; no velocities)."""
    from flightstack.model.rotations import quat_from_euler

    series, _ = read_series(paths)
    by = {s.entity: s for s in series}
    names = [*(f"/truth/position/{a}" for a in "xyz"),
             *(f"/truth/attitude/{a}" for a in ("roll", "pitch", "yaw"))]
    missing = [e for e in names if e not in by]
    if missing:
        raise ValueError(f"recording lacks {', '.join(missing)} (truth file not given?)")
    t = by[names[0]].time_s
    cols = [np.interp(t, by[e].time_s, by[e].columns["value"]) for e in names]
    q = quat_from_euler(*(np.radians(c) for c in cols[3:6]))
    return t, np.column_stack([*cols[0:3], q, np.zeros((len(t), 6))])
