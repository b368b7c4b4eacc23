"""Rerun recording of a docking flight: every unit as its own box, coloured by the body it
belongs to (bodies merge and split on screen), each unit's truth against its reference, the
leader's topology as text whenever it changes, and the flight's events; in the docking layout of
`flightstack.records.layout`, the world NED."""

from __future__ import annotations

import uuid
from pathlib import Path

import numpy as np
import rerun as rr

from flightstack.docking.figures import TruthRows
from flightstack.model.rotations import tilt_deg
from flightstack.records.flight_log import xyzw
from flightstack.records.layout import (
    TIMELINE,
    FlightBounds,
    declare_world,
    docking_blueprint,
    send_view,
    style_series,
)

COLOURS = [[230, 90, 60], [60, 140, 230], [90, 190, 90], [220, 180, 40], [170, 90, 200],
           [40, 190, 190]]


def write_docking_recording(path: Path, rows: TruthRows, bodies: list[tuple[int, ...]],
                            size_m: float, summary: dict[str, object], rate_hz: float = 50.0
                            ) -> Path:
    """The flight's truth and references (``rows``), each unit's body index per period
    (``bodies``), the unit's size and the flight's summary (its events) into ``path``."""
    t, x, ref = rows.t_s, rows.x, rows.ref_m
    size = size_m
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream("mars_docking", recording_id=str(uuid.uuid4()))
    rec.save(str(path))
    try:
        n = x.shape[1] if x.ndim == 3 else 0
        send_view(rec, docking_blueprint(n, FlightBounds.of(x[:, :, 0:3]) if n else None))
        declare_world(rec)
        for u in range(n):
            for leaf in ("position_error_m", "height_m", "tilt_deg"):
                style_series(rec, f"units/{u}/{leaf}", f"unit {u}",
                             tuple(COLOURS[u % len(COLOURS)]))  # type: ignore[arg-type]
            rec.log(f"world/units/{u}", rr.Boxes3D(half_sizes=[[size / 2, size / 2, 0.02]],
                                                    labels=[f"unit {u}"]), static=True)
        dt = float(t[1] - t[0]) if len(t) > 1 else 0.002
        every = max(1, round(1.0 / (rate_hz * dt)))
        last_bodies = None
        for k in range(0, len(t), every):
            rec.set_time(TIMELINE, duration=float(t[k]))
            for u in range(n):
                rec.log(f"world/units/{u}", rr.Transform3D(
                    translation=x[k, u, 0:3].tolist(), quaternion=rr.Quaternion(
                        xyzw=xyzw(x[k, u, 3:7]))))
                rec.log(f"world/units/{u}", rr.Boxes3D.from_fields(
                    colors=[COLOURS[bodies[k][u] % len(COLOURS)]]))
                rec.log(f"units/{u}/position_error_m",
                        rr.Scalars(float(np.linalg.norm(x[k, u, 0:3] - ref[k, u]))))
                rec.log(f"units/{u}/height_m", rr.Scalars(-float(x[k, u, 2])))
                rec.log(f"units/{u}/tilt_deg", rr.Scalars(tilt_deg(x[k, u, 3:7])))
            if bodies[k] != last_bodies:
                groups: dict[int, list[int]] = {}
                for u, b in enumerate(bodies[k]):
                    groups.setdefault(b, []).append(u)
                text = "\n".join(f"body {b}: units {g}" for b, g in sorted(groups.items()))
                rec.log("topology", rr.TextDocument(text))
                last_bodies = bodies[k]
        for e in summary.get("events", []):  # type: ignore[union-attr]
            if not isinstance(e, dict):
                continue
            rec.set_time(TIMELINE, duration=float(e.get("t_s", 0.0)))
            detail = ", ".join(f"{k}={v}" for k, v in e.items()
                               if k not in ("t_s", "kind", "misalignment"))
            rec.log("events", rr.TextLog(f"{e.get('kind')}: {detail}"))
    finally:
        rec.flush()
        rec.disconnect()
    return path
