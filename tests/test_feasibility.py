"""What the rotors left can do at hover, against hand calculations and the flights."""

from __future__ import annotations

import pytest

from flightstack.control.failsafe import pinned_rotors
from flightstack.control.feasibility import hover_verdict
from flightstack.model.config import GRAVITY_MPS2, load_config

pytestmark = pytest.mark.concurrent


def test_a_lone_unit_by_hand() -> None:
    """Quad-X at (+-a, +-a), rotors 0..f_max (8 N), weight W = 1.55 kg g = 15.2 N.
    Intact: the most roll with the weight carried and no pitch puts W on the two rotors of one
    side (W/2 each, within 8 N): a W; the most yaw with roll and pitch balanced puts W on one
    spin pair: c_z W. Rotor 1 dead (0 N): roll and pitch balanced force rotor 2 to 0 too and
    rotors 3 and 4 to W/2, so no roll or pitch is left one way (margin 0: not flyable), and the
    yaw is c_z (0 + 0 - W/2 - W/2) = -c_z W, unbalanced. Rotor 1 stuck at W/4 hovers."""
    cfg = load_config("1")
    u = cfg.unit
    a, w = u.rotors_m[0][0], u.mass_kg * GRAVITY_MPS2
    intact = hover_verdict(cfg, {})
    assert intact.hover and intact.flyable
    assert intact.roll_pitch_margin_nm == pytest.approx(a * w, rel=1e-9)
    assert intact.yaw_margin_nm == pytest.approx(u.c_z_m * w, rel=1e-9)
    dead = hover_verdict(cfg, {0: 0.0})
    assert dead.level and not dead.hover and not dead.flyable
    assert dead.roll_pitch_margin_nm == pytest.approx(0.0, abs=1e-9)
    assert dead.yaw_margin_nm == pytest.approx(-u.c_z_m * w, rel=1e-9)
    assert "landing as softly as it can" in dead.text()
    assert hover_verdict(cfg, {0: w / 4}).hover


def test_a_weight_beyond_the_rotors_left_is_no_hover() -> None:
    """A lone unit with two rotors dead: the other two give at most 16 N against 15.2 N of
    weight, but not level (both on one diagonal spin pair: no yaw balance, and rotors 1 and 2
    dead leave 3 and 4 on the other diagonal: level, yaw -c_z W). Three dead: 8 N < W."""
    cfg = load_config("1")
    three = hover_verdict(cfg, {0: 0.0, 1: 0.0, 2: 0.0})
    assert not three.level and not three.flyable
    assert "cannot carry the weight level" in three.text()


@pytest.mark.parametrize("name", ["2x1", "3x1", "2x2", "L3", "L4", "T4"])
def test_every_lost_unit_of_the_library_assemblies_can_be_flown_down(name: str) -> None:
    """Every unit of these assemblies lost (its rotors at the failsafe thrust): the rest can
    hover level with roll and pitch to spare, as the lockstep flights that lose a follower at
    8 s show (every one landed, 6.9-13.4 deg of tilt at most, 2026-12-25)."""
    cfg = load_config(name)
    intact = hover_verdict(cfg, {})
    for unit in range(cfg.n_units):
        v = hover_verdict(cfg, pinned_rotors(cfg, {}, [unit]))
        assert v.flyable and v.hover, (unit, v)
        assert 0.0 < v.roll_pitch_margin_nm < intact.roll_pitch_margin_nm
        assert v.intact_roll_pitch_margin_nm == pytest.approx(intact.roll_pitch_margin_nm)
