"""Collision-free navigation: maps, the footprint's distances, a plan through the window."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightstack.mission.trajectories import references
from flightstack.model.config import ConfigError, load_config
from flightstack.planning.collision import Footprint, Scene, min_clearance
from flightstack.planning.maps import builtin_names, load_map, resolve_map
from flightstack.planning.planner import plan
from tests.conftest import run_mars

pytestmark = pytest.mark.concurrent  # judges nothing on the wall clock


def test_builtin_maps_load():
    assert builtin_names() == ["pillars", "window"]
    window = resolve_map("window")
    assert window.margin_m == 0.15 and len(window.boxes) == 4


def test_bad_map_names_its_field(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('bounds_x_m = [0, 5]\nbounds_y_m = [-1, 1]\ngoal = [4, 0]\n'
                   '[[cylinder]]\ncenter = [2, 0]\nradius = -0.1\nheight = 2\n')
    with pytest.raises(ConfigError, match=r"cylinder\[0\]\.radius"):
        load_map(bad)
    bad.write_text('bounds_x_m = [0, 5]\nbounds_y_m = [-1, 1]\ngoal = [9, 0]\n')
    with pytest.raises(ConfigError, match="goal"):
        load_map(bad)


def test_clearance_against_hand_calculation(tmp_path):
    """A 2x1 (two 0.6 m squares side by side along y, 0.2 m tall) beside a 0.15 m pillar:
    level, the gap is the pillar's distance to the nearest face; yawed 90 deg, to the end."""
    m = tmp_path / "one.toml"
    m.write_text('bounds_x_m = [-3, 3]\nbounds_y_m = [-3, 3]\ngoal = [2, 0]\n'
                 '[[cylinder]]\ncenter = [1.0, 0.0]\nradius = 0.15\nheight = 3\n')
    scene = Scene(load_map(m), Footprint.of(load_config("2x1")))
    p = np.array([0.0, 0.0, -1.5])
    # level: the front face at x = 0.3, so 1.0 - 0.15 - 0.3
    assert scene.clearance_level(p, 0.0) == pytest.approx(0.55, abs=1e-6)
    # yawed a quarter turn: the assembly's 1.2 m length along x, its end at 0.6
    assert scene.clearance_level(p, math.pi / 2) == pytest.approx(0.25, abs=1e-6)
    # overlapping by 5 cm: the signed distance is the depth
    assert scene.clearance_level(np.array([0.6, 0.0, -1.5]), 0.0) == pytest.approx(-0.05,
                                                                                  abs=1e-3)


def test_window_plan_turns_the_2x1_through_the_window():
    """The window is 1.15 m wide, the 2x1 1.2 m across: the plan passes it yawed, and its
    reference keeps the margin, checked here on the window's own geometry (not FCL): while the
    assembly's centre is within 0.7 m of the wall, its outline stays inside the window's width
    less the margin wherever they are within the wall's depth."""
    cfg = load_config("2x1")
    window = resolve_map("window")
    planned = plan(cfg, window, np.array([0.0, 0.0, -1.5]))
    traj = planned.trajectory
    end = traj.flat(traj.duration_s)
    assert np.allclose(end.p, [6.0, 0.0, -1.5], atol=1e-6)
    assert planned.min_clearance_m >= window.margin_m
    times = np.arange(0.0, traj.duration_s, 0.01)
    flat = traj.flat_at(times)
    states, _ = references(flat, cfg.total_mass_kg)
    # straight through, not round the wall's end (the detour is 3 m longer)
    assert np.all(np.abs(flat.p[:, 1]) < 0.3)
    at_wall = np.abs(flat.p[:, 0] - 3.0) < 0.1
    assert np.all(np.abs(np.abs(np.degrees(flat.yaw[at_wall])) - 90.0) < 20.0)
    # points every 5 cm round both units' outlines, level footprint, near the wall
    edge = np.linspace(-0.3, 0.3, 13)
    outline = np.array([pt for cy in (-0.3, 0.3) for e in edge for pt in
                        ((e, cy - 0.3), (e, cy + 0.3), (-0.3, cy + e), (0.3, cy + e))])
    for k in np.flatnonzero(np.abs(flat.p[:, 0] - 3.0) < 0.7):
        c, s = math.cos(flat.yaw[k]), math.sin(flat.yaw[k])
        xy = flat.p[k, 0:2] + outline @ np.array([[c, s], [-s, c]])
        inside = np.abs(xy[:, 0] - 3.0) <= 0.1
        assert np.all(np.abs(xy[inside, 1]) <= 0.575 - window.margin_m + 1e-9)
    # and FCL's measure of the same reference agrees with the plan's own figure
    c, _ = min_clearance(Scene(window, Footprint.of(cfg)), states)
    assert c == pytest.approx(planned.min_clearance_m, abs=0.01)


def test_run_refuses_an_unknown_map():
    r = run_mars("run", "2x1", "--trajectory", "plan:nosuch", timeout_s=60)
    assert r.returncode == 2
    assert "--trajectory" in r.stderr and "nosuch" in r.stderr


def test_plan_list_on_one_line():
    r = run_mars("plan", "--list", timeout_s=60)
    assert r.returncode == 0 and r.stdout.strip() == "pillars window"


def test_yaw_acceleration_limit_against_the_rotors_by_hand():
    """At hover each rotor has ``min(f_max - f_h, f_h - f_min)`` of room; yaw takes the same
    change on every rotor, signed by its spin, so the torque is ``c_z n_rotors room`` (the
    virtual quadrotor's ``G_V`` inverse must agree), over the assembly's yaw inertia."""
    from flightstack.model.abstraction import virtual_quadrotor
    from flightstack.model.geometry import mass_properties
    from flightstack.planning.planner import yaw_acceleration_limit

    for name in ("2x1", "2x2", "L4"):
        cfg = load_config(name)
        mass, _, inertia = mass_properties(cfg)
        n = 4 * cfg.n_units
        hover = mass * 9.80665 / n
        room = min(cfg.unit.f_max_n - hover, hover - cfg.unit.f_min_n)
        by_hand = cfg.unit.c_z_m * n * room / inertia[2, 2]
        assert yaw_acceleration_limit(virtual_quadrotor(cfg)) == pytest.approx(by_hand, rel=0.01)


def test_a_planned_segment_is_flown_from_where_it_starts():
    """A mission's plan was made above the origin; flown from a take-off point 10 cm off, the
    whole plan moves by those 10 cm (its shape, yaw and timing unchanged)."""
    from flightstack.mission.missions import MissionSpec, Segment, build_mission
    from flightstack.planning.planner import plan_mission

    cfg = load_config("2x1")
    spec = MissionSpec((Segment("plan:window"),), altitude_m=1.5)
    plans = plan_mission(cfg, spec)
    planned = plans["plan:window"].trajectory
    ground = np.array([0.1, -0.05, 0.0])
    mission = build_mission(spec, ground, 0.0, {k: p.trajectory for k, p in plans.items()})
    name, t0, t1 = mission.phases[1]
    assert name == "segment0:plan:window" and t1 - t0 == pytest.approx(planned.duration_s)
    times = np.linspace(0.0, planned.duration_s, 50)
    flown = mission.trajectory.flat_at(t0 + times)
    made = planned.flat_at(times)
    assert np.allclose(flown.p - made.p, [0.1, -0.05, 0.0], atol=1e-9)
    assert np.allclose(flown.yaw, made.yaw)
    with pytest.raises(ValueError, match="not planned"):
        build_mission(spec, ground)
    # a mission file may name a plan; the map is checked when it is planned
    assert load_mission_text("plan:pillars") == "plan:pillars"
    with pytest.raises(ConfigError, match="trajectory"):
        load_mission_text("plan:")


def load_mission_text(trajectory: str) -> str:
    """The trajectory a one-segment mission file naming ``trajectory`` loads with."""
    import tempfile
    from pathlib import Path

    from flightstack.mission.missions import load_mission

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "m.toml"
        path.write_text(f'[[segments]]\ntrajectory = "{trajectory}"\n')
        return load_mission(path).segments[0].trajectory


def test_fly_a_plan_in_lockstep_keeps_the_margin_and_records_the_obstacles(tmp_path):
    """Through the processes: the leader plans before it opens a socket, flies the plan from
    where the assembly stands, records the map's obstacles; the launcher judges the margin on
    the simulator's truth with the true footprint."""
    import json

    from flightstack.records.tables import read_series
    from tests.conftest import free_udp_base

    log = tmp_path / "flight.rrd"
    r = run_mars("fly", "2x1", "--trajectory", "plan:window", "--lockstep", "--base-port",
                 str(free_udp_base(170, lo=21000, hi=60000) + 20), "--log", str(log), "--json",
                 timeout_s=240)
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads(r.stdout)
    assert s["outcome"] == "completed"
    # lockstep, realistic plant (2026-12-18): 0.266 m closest, the plan's reference 0.274 m
    assert s["margin_m"] == 0.15 and s["min_clearance_m"] >= 0.15
    _, static = read_series([log])
    assert "/world/obstacles/boxes" in static


def test_fly_refuses_a_map_that_does_not_load(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("goal = [1, 0]\n")
    r = run_mars("fly", "2x1", "--trajectory", f"plan:{bad}", "--lockstep", timeout_s=60)
    assert r.returncode == 2 and "bounds_x_m" in r.stderr
