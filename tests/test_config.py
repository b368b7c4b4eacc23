"""Configuration loading and validation; every rule is checked through the CLI (exit 2, message)."""

from __future__ import annotations

import pytest

from flightstack.model.config import (
    GRAVITY_MPS2,
    ConfigError,
    builtin_names,
    load_config,
    parse_config,
)
from flightstack.model.presets import HARDWARE, IRIS
from tests.conftest import run_mars

pytestmark = pytest.mark.concurrent  # judges nothing on the wall clock

REQUIRED_LIBRARY = ["1", "2x1", "3x1", "4x1", "2x2", "L3", "L4", "T4", "P5", "L5", "2x3",
                    "irregular6", "2x1-rigid", "2x1-suspended", "3x1-suspended", "2x1-dragging",
                    "3x1-dragging", "2x1-sloshing"]

GOOD_UNIT = """
[unit]
mass = 1.55
inertia = [0.029, 0.029, 0.055]
size = 0.6
rotor_offset = 0.134
f_min = 0.0
f_max = 8.0
c_z = 0.016
motor_tau = 0.03
"""

TWO_UNITS = """
[[units]]
position = [0.0, 0.0]
[[units]]
position = [0.0, 0.6]
"""


def doc(unit: str = GOOD_UNIT, units: str = TWO_UNITS, extra: str = "", head: str = 'name = "t"'
        ) -> str:
    return f"{head}\n{extra}\n{unit}\n{units}\n"


def test_library_is_complete_and_loads_cleanly() -> None:
    names = builtin_names()
    for name in REQUIRED_LIBRARY:
        assert name in names
        cfg = load_config(name)
        assert cfg.name == name
        assert cfg.warnings == ()
        assert cfg.description, f"{name} has no description"


def test_presets_fill_defaults_and_fields_override() -> None:
    cfg = parse_config({"name": "x", "unit": {"preset": "iris", "f_max": 9.0},
                        "units": [{"position": [0.0, 0.0]}]})
    assert cfg.unit.mass_kg == IRIS["mass"]
    assert cfg.unit.f_max_n == 9.0
    assert cfg.unit.rotors_m[0] == (0.13, 0.22)
    hw = parse_config({"name": "x", "unit": {"preset": "hardware", "rotors": [
        [0.1, 0.1], [-0.1, -0.1], [0.1, -0.1], [-0.1, 0.1]]}, "units": [{"position": [0, 0]}]})
    assert hw.unit.rotors_m[1] == (-0.1, -0.1)
    assert hw.unit.mass_kg == HARDWARE["mass"]
    # 380 mm wheelbase: the motor-to-motor diagonal of the hardware preset
    a = HARDWARE["rotor_offset"]
    assert abs(2 * (2 * a * a) ** 0.5 - 0.38) < 1e-3


def test_load_by_path_equals_load_by_name(write_toml) -> None:
    from importlib import resources

    text = (resources.files("flightstack.model") / "configs" / "L4.toml").read_text()
    path = write_toml(text, "L4.toml")
    by_path = load_config(path)
    by_name = load_config("L4")
    assert by_path.units == by_name.units and by_path.unit == by_name.unit


def test_thrust_to_weight() -> None:
    cfg = load_config("2x1-suspended")
    expected = 8 * 8.0 / ((2 * 1.55 + 1.0) * GRAVITY_MPS2)
    assert cfg.thrust_to_weight == pytest.approx(expected, rel=1e-12)


# Each case: (document, field named in the message, words of the problem).
INVALID = {
    "unknown top-level field": (doc(extra='colour = "red"'), "colour", "unknown field"),
    "unknown unit field": (doc(unit=GOOD_UNIT + "wings = 2\n"), "unit.wings", "unknown field"),
    "unknown units field": (doc(units=TWO_UNITS + "yaw = 0.1\n"), "units[1].yaw", "unknown"),
    "missing name": (doc(head=""), "name", "missing"),
    "missing unit mass": (doc(unit=GOOD_UNIT.replace("mass = 1.55\n", "")), "unit.mass",
                          "missing"),
    "missing units": (doc(units=""), "units", "missing"),
    "missing position": (doc(units="[[units]]\nsystem_id = 3\n"), "units[0].position", "missing"),
    "wrong type mass": (doc(unit=GOOD_UNIT.replace("mass = 1.55", 'mass = "heavy"')),
                        "unit.mass", "must be a number"),
    "wrong type position": (doc(units='[[units]]\nposition = [0.0, "a"]\n'),
                            "units[0].position[1]", "must be a number"),
    "wrong type system id": (doc(units="[[units]]\nposition = [0.0, 0.0]\nsystem_id = 1.5\n"),
                             "units[0].system_id", "must be an integer"),
    "boolean is not a number": (doc(unit=GOOD_UNIT.replace("f_max = 8.0", "f_max = true")),
                                "unit.f_max", "must be a number"),
    "zero mass": (doc(unit=GOOD_UNIT.replace("mass = 1.55", "mass = 0.0")), "unit.mass",
                  "must be positive"),
    "negative inertia": (doc(unit=GOOD_UNIT.replace("[0.029, 0.029, 0.055]",
                                                    "[0.029, -0.029, 0.055]")),
                         "unit.inertia[1]", "must be positive"),
    "f_min >= f_max": (doc(unit=GOOD_UNIT.replace("f_min = 0.0", "f_min = 8.0")), "unit.f_min",
                       "must be below f_max"),
    "overlapping units": (doc(units="[[units]]\nposition = [0.0, 0.0]\n"
                              "[[units]]\nposition = [0.0, 0.3]\n"),
                          "units[1].position", "overlaps units[0]"),
    "disconnected units": (doc(units="[[units]]\nposition = [0.0, 0.0]\n"
                               "[[units]]\nposition = [0.0, 1.2]\n"),
                           "units[1].position", "not connected"),
    "corner contact only": (doc(units="[[units]]\nposition = [0.0, 0.0]\n"
                                "[[units]]\nposition = [0.6, 0.6]\n"),
                            "units[1].position", "not connected"),
    "cannot hover": (doc(unit=GOOD_UNIT.replace("f_max = 8.0", "f_max = 3.5")), "unit.f_max",
                     "cannot hover"),
    "thrust model factor above one": (doc(unit=GOOD_UNIT + "thr_mdl_fac = 1.5\n"),
                                      "unit.thr_mdl_fac", "must be in [0, 1]"),
    "zero rotor speed": (doc(unit=GOOD_UNIT + "rotor_speed_max = 0.0\n"),
                         "unit.rotor_speed_max", "must be positive"),
    "negative rotor drag": (doc(unit=GOOD_UNIT + "rotor_drag = -1e-5\n"), "unit.rotor_drag",
                            "must not be negative"),
    "payload too heavy": (doc(extra='[payload]\nkind = "suspended"\nmass = 20.0\n'
                              'position = [0.0, 0.3, 0.0]\ncable_length = 1.0\n'),
                          "unit.f_max", "cannot hover"),
    "duplicate system ids": (doc(units="[[units]]\nposition = [0.0, 0.0]\nsystem_id = 7\n"
                                 "[[units]]\nposition = [0.0, 0.6]\nsystem_id = 7\n"),
                             "units[1].system_id", "duplicate system id 7"),
    "system id out of range": (doc(units="[[units]]\nposition = [0.0, 0.0]\nsystem_id = 0\n"),
                               "units[0].system_id", "1..255"),
    "unknown preset": (doc(unit='[unit]\npreset = "bumblebee"\n'), "unit.preset",
                       "unknown preset"),
    "rotor in wrong quadrant": (doc(unit='[unit]\npreset = "hardware"\nrotors = [[0.1, 0.1], '
                                    '[0.1, -0.1], [-0.1, -0.1], [-0.1, 0.1]]\n'),
                                "unit.rotors[1]", "motor 2 must be rear-left"),
    "rotors and rotor_offset": (doc(unit=GOOD_UNIT + "rotors = [[0.1, 0.1], [-0.1, -0.1], "
                                    "[0.1, -0.1], [-0.1, 0.1]]\n"), "unit.rotors",
                                "not both"),
    "rotor outside footprint": (doc(unit=GOOD_UNIT.replace("rotor_offset = 0.134",
                                                           "rotor_offset = 0.4")),
                                "unit.rotor_offset", "outside the unit footprint"),
    "unknown payload kind": (doc(extra='[payload]\nkind = "towed"\nmass = 1.0\n'
                                 'position = [0.0, 0.3, 0.0]\n'), "payload.kind",
                             "must be one of"),
    "cable payload without cable": (doc(extra='[payload]\nkind = "suspended"\nmass = 1.0\n'
                                        'position = [0.0, 0.3, 0.0]\n'),
                                    "payload.cable_length", "missing"),
    "rigid payload off balance": (doc(extra='[payload]\nkind = "rigid"\nmass = 2.0\n'
                                      'position = [0.0, 3.0, 0.0]\n'),
                                  "payload.position", "outside the rotors"),
    "slosh fields on a suspended payload": (
        doc(extra='[payload]\nkind = "suspended"\nmass = 1.0\nposition = [0.0, 0.3, 0.0]\n'
                  'cable_length = 1.0\nslosh_fraction = 0.2\n'),
        "payload.slosh_fraction", "only for sloshing"),
    "sloshing payload without its mode": (
        doc(extra='[payload]\nkind = "sloshing"\nmass = 0.5\nposition = [0.0, 0.3, 0.0]\n'
                  'cable_length = 1.0\nslosh_fraction = 0.2\nslosh_damping = 0.01\n'),
        "payload.slosh_frequency_hz", "missing"),
    "all of the liquid sloshing": (
        doc(extra='[payload]\nkind = "sloshing"\nmass = 0.5\nposition = [0.0, 0.3, 0.0]\n'
                  'cable_length = 1.0\nslosh_fraction = 1.0\nslosh_frequency_hz = 2.0\n'
                  'slosh_damping = 0.01\n'),
        "payload.slosh_fraction", "must be below 1"),
    "not TOML": ("name = \n[unit", "file", "not valid TOML"),
}


@pytest.mark.parametrize("case", sorted(INVALID))
def test_invalid_configuration_is_refused_by_the_cli(case: str, write_toml) -> None:
    text, field_name, words = INVALID[case]
    path = write_toml(text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert info.value.field == field_name
    result = run_mars("abstraction", str(path), "--json")
    assert result.returncode == 2, result.stderr
    assert result.stdout == ""  # nothing else started, nothing half printed
    message = result.stderr
    assert str(path) in message
    assert f": {field_name}:" in message
    assert words in message


def test_unknown_builtin_name_is_refused() -> None:
    result = run_mars("abstraction", "9x9")
    assert result.returncode == 2
    assert "9x9" in result.stderr and "built-in" in result.stderr


def test_missing_file_is_refused(tmp_path) -> None:
    result = run_mars("abstraction", str(tmp_path / "nope.toml"))
    assert result.returncode == 2
    assert "no such file" in result.stderr


def test_low_thrust_to_weight_warns_but_runs(write_toml) -> None:
    # 8 rotors x 4.2 N = 33.6 N against 3.1 kg x g = 30.4 N: ratio 1.105 (printed 1.11),
    # flyable but below 1.3
    path = write_toml(doc(unit=GOOD_UNIT.replace("f_max = 8.0", "f_max = 4.2")))
    result = run_mars("abstraction", str(path), "--json")
    assert result.returncode == 0, result.stderr
    assert "warning:" in result.stderr and "thrust-to-weight ratio 1.11" in result.stderr
    assert result.stdout.strip().startswith("{")


def test_the_balance_checks_hull_margin_is_scipys() -> None:
    """The centre-of-mass check's convex hull and margin against scipy.spatial's (Qhull) on
    random rotor layouts and points inside and outside them."""
    import numpy as np
    from scipy.spatial import ConvexHull

    from flightstack.model.config import _convex_hull, _inside_margin_m

    rng = np.random.default_rng(7)
    for _ in range(200):
        pts = [tuple(p) for p in rng.uniform(-1.0, 1.0, (int(rng.integers(3, 25)), 2))]
        ref = ConvexHull(np.array(pts))
        x, y = rng.uniform(-1.2, 1.2, 2)
        expected = -float(np.max(ref.equations[:, :2] @ (x, y) + ref.equations[:, 2]))
        assert _inside_margin_m(_convex_hull(pts), x, y) == pytest.approx(expected, abs=1e-12)
