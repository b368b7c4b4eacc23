"""The view a recording opens in (rerun-sdk 0.41): the designed layout, the world's axes, and
each series' fixed name and colour.

Every file of a flight carries the same blueprint, sent *active* (not only as the default), under
the same application id, so the layout is ours whichever file the viewer reads first. The world
is NED, declared as such (``RIGHT_HAND_Z_DOWN``): up is up on screen and thrust arrows point up.
The camera frames the whole flight once its extent is known (`FlightBounds`, sent again when a
file closes). Series are styled as PX4 Flight Review and PlotJuggler do: one plot per quantity,
estimate, reference and truth in fixed colours under explicit names; each unit's rotors in one
plot, one colour per rotor, the true thrust a lighter shade of its command.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

TIMELINE = "sim_time"  # every file's clock: the simulator's time in seconds

# fixed colours (RGB): the browser test finds our plots by them
ESTIMATE_RGB = (31, 119, 180)
REFERENCE_RGB = (110, 110, 110)
TRUTH_RGB = (255, 127, 14)
ROTOR_RGB = ((214, 39, 40), (44, 160, 44), (148, 103, 189), (23, 190, 207))  # rotors 1-4
ARROW_RGB = (230, 0, 200)  # the commanded thrust arrows in 3D
UNIT_RGB = ESTIMATE_RGB  # the leader's unit boxes (outlines)
TRUTH_UNIT_RGB = (110, 200, 110)  # the truth's unit boxes (solid)
OBSTACLE_RGBA = (150, 120, 90, 110)  # a plan's obstacles in 3D (solid, see-through)
EVENT_ENTITIES = ("/events", "/truth/events")
AXES = ("x", "y", "z")
ANGLES = ("roll", "pitch", "yaw")


def lighter(rgb: tuple[int, int, int], amount: float = 0.55) -> tuple[int, int, int]:
    """``rgb`` blended towards white by ``amount`` (0: itself, 1: white)."""
    return tuple(round(c + (255 - c) * amount) for c in rgb)  # type: ignore[return-value]


@dataclass(frozen=True)
class FlightBounds:
    """The box the flight filled (NED, metres): the camera is aimed at its centre from far
    enough to see all of it."""

    low_m: tuple[float, float, float]
    high_m: tuple[float, float, float]

    @classmethod
    def of(cls, points_m: np.ndarray) -> FlightBounds | None:
        p = np.asarray(points_m, dtype=float).reshape(-1, 3)
        p = p[np.isfinite(p).all(axis=1)]
        if not len(p):
            return None
        return cls(tuple(p.min(axis=0).tolist()), tuple(p.max(axis=0).tolist()))  # type: ignore

    def eye(self) -> rrb.EyeControls3D:
        """An orbiting eye behind and above the flight (south-west of it, looking north-east
        and down), at about 2.2 times the flight's radius (at least 1.5 m: a hover is framed
        with its surroundings)."""
        low, high = np.array(self.low_m), np.array(self.high_m)
        centre = (low + high) / 2.0
        radius = max(float(np.linalg.norm(high - low)) / 2.0, 1.5)
        direction = np.array([-0.62, -0.55, -0.56])  # NED: south, west, up
        position = centre + 2.2 * radius * direction / np.linalg.norm(direction)
        return rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, position=position.tolist(),
                                 look_target=centre.tolist(), eye_up=[0.0, 0.0, -1.0])


def rotor_series(n_rotors: int, leaf: str) -> list[str]:
    """Each rotor's series, unit-major, motors 1..4: ``units/{unit}/rotor/{motor}/{leaf}``."""
    return [f"units/{k // 4}/rotor/{k % 4 + 1}/{leaf}" for k in range(n_rotors)]


def _series_plot(name: str, entities: list[str], legend: bool = True) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(origin="/", contents=entities, name=name,
                              plot_legend=rrb.PlotLegend(corner=rrb.Corner2D.LeftTop,
                                                         visible=legend))


def _rows_of(views: list, per_row: int = 3) -> list:
    """``views`` in rows of at most ``per_row``, as evenly filled as possible (no empty cell)."""
    n_rows = max(1, -(-len(views) // per_row))
    size = -(-len(views) // n_rows)
    return [rrb.Horizontal(*views[k:k + size]) for k in range(0, len(views), size)]


def flight_blueprint(n_units: int, bounds: FlightBounds | None = None) -> rrb.Blueprint:
    """The flight's layout: the assembly in 3D (estimate and truth) above the events, and
    beside them position and attitude one plot per axis, each unit's rotors, then the wrench,
    the error and the loop's timing as tabs."""
    position = [_series_plot(f"position {a} (m, NED)",
                             [f"/estimate/position/{a}", f"/reference/position/{a}",
                              f"/truth/position/{a}"]) for a in AXES]
    attitude = [_series_plot(f"{a} (deg)", [f"/attitude/{a}", f"/attitude_ref/{a}",
                                            f"/truth/attitude/{a}"]) for a in ANGLES]
    # the legend would cover the data: the title names the colours
    rotors = [_series_plot(f"unit {i} rotor forces (N): 1 red, 2 green, 3 purple, 4 cyan; "
                           "commanded, true lighter",
                           [f"/units/{i}/rotor/**", f"/truth/units/{i}/rotor/**"], legend=False)
              for i in range(n_units)]
    details = rrb.Tabs(
        _series_plot("position error (m)", ["/position_error"]),
        _series_plot("virtual wrench (N, N m)", ["/virtual/**"]),
        _series_plot("achieved wrench (assembly frame; N, N m)", ["/allocation/achieved/**"]),
        _series_plot("loop (ms), allocation feasible, unmet (N)",
                     ["/timing/**", "/allocation/feasible", "/allocation/unmet_n"]),
        _series_plot("cable payload (m, NED)", ["/truth/payload/**"]),
        name="details")
    world = rrb.Spatial3DView(origin="/world", name="assembly and paths: estimate (blue), "
                              "truth (orange), reference (grey)",
                              eye_controls=bounds.eye() if bounds is not None else None)
    events = rrb.TextLogView(origin="/", contents=list(EVENT_ENTITIES), name="events")
    plots = rrb.Vertical(rrb.Horizontal(*position), rrb.Horizontal(*attitude),
                         *_rows_of(rotors), details)
    return _blueprint(rrb.Horizontal(rrb.Vertical(world, events, row_shares=[3, 2]), plots,
                                     column_shares=[2, 3]))


def docking_blueprint(n_units: int, bounds: FlightBounds | None = None) -> rrb.Blueprint:
    """A docking flight's layout: the units in 3D (coloured by body) above the events and the
    topology, beside them each unit's height, tilt and error, one plot per quantity."""
    plots = [_series_plot(name, [f"/units/{i}/{leaf}" for i in range(n_units)])
             for name, leaf in (("height above ground (m)", "height_m"),
                                ("tilt (deg)", "tilt_deg"),
                                ("position error (m)", "position_error_m"))]
    world = rrb.Spatial3DView(origin="/world", name="units (colour: body)",
                              eye_controls=bounds.eye() if bounds is not None else None)
    left = rrb.Vertical(world,
                        rrb.TextLogView(origin="/", contents=["/events"], name="events"),
                        rrb.TextDocumentView(origin="/topology", name="topology"),
                        row_shares=[4, 2, 1])
    return _blueprint(rrb.Horizontal(left, rrb.Vertical(*plots), column_shares=[3, 2]))


def _blueprint(root: rrb.Container) -> rrb.Blueprint:
    return rrb.Blueprint(root, rrb.BlueprintPanel(state="collapsed"),
                         rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(state="expanded", timeline=TIMELINE),
                         auto_layout=False, auto_views=False)


def declare_world(rec: rr.RecordingStream) -> None:
    """The world is NED (x north, y east, z down)."""
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_DOWN, static=True)


def style_series(rec: rr.RecordingStream, entity: str, name: str,
                 rgb: tuple[int, int, int], width: float = 1.5) -> None:
    """The series at ``entity``: its legend name and colour, once for the whole recording."""
    rec.log(entity, rr.SeriesLines(colors=[rgb], names=[name], widths=[width]), static=True)


def style_leader_series(rec: rr.RecordingStream, n_rotors: int) -> None:
    """Names and colours of the leader's series (estimate, reference, commanded forces)."""
    for a in AXES:
        style_series(rec, f"estimate/position/{a}", "estimate", ESTIMATE_RGB)
        style_series(rec, f"reference/position/{a}", "reference", REFERENCE_RGB, 1.0)
    for a in ANGLES:
        style_series(rec, f"attitude/{a}", "estimate", ESTIMATE_RGB)
        style_series(rec, f"attitude_ref/{a}", "reference", REFERENCE_RGB, 1.0)
    for k, entity in enumerate(rotor_series(n_rotors, "force")):
        style_series(rec, entity, f"rotor {k % 4 + 1} commanded", ROTOR_RGB[k % 4])


def style_truth_series(rec: rr.RecordingStream, n_rotors: int) -> None:
    """Names and colours of the simulator's series (the truth of each)."""
    for a in AXES:
        style_series(rec, f"truth/position/{a}", "truth", TRUTH_RGB)
    for a in ANGLES:
        style_series(rec, f"truth/attitude/{a}", "truth", TRUTH_RGB)
    for k, entity in enumerate(rotor_series(n_rotors, "thrust")):
        style_series(rec, f"truth/{entity}", f"rotor {k % 4 + 1} true",
                     lighter(ROTOR_RGB[k % 4]), 1.0)


def send_view(rec: rr.RecordingStream, blueprint: rrb.Blueprint) -> None:
    """Make ``blueprint`` the recording's active (and default) layout."""
    rec.send_blueprint(blueprint, make_active=True, make_default=True)
