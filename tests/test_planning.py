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
