"""Geometry against hand calculations and against the cross product of each rotor's thrust."""

from __future__ import annotations

import numpy as np
import pytest

from flightstack.model.config import load_config
from flightstack.model.geometry import effectiveness, geometry

pytestmark = pytest.mark.concurrent  # judges nothing on the wall clock


def test_single_unit_effectiveness_by_hand() -> None:
    cfg = load_config("1")
    a, c = cfg.unit.rotors_m[0][0], cfg.unit.c_z_m
    expected = np.array([
        [1, 1, 1, 1],
        [-a, a, a, -a],   # tau_x = -y f: motors 1 (y=+a), 2 (-a), 3 (-a), 4 (+a)
        [a, -a, a, -a],   # tau_y = x f: motors 1 (x=+a), 2 (-a), 3 (+a), 4 (-a)
        [c, c, -c, -c],   # motors 1, 2 counter-clockwise: positive yaw reaction in FRD
    ])
    np.testing.assert_allclose(effectiveness(cfg), expected, atol=1e-15)


@pytest.mark.parametrize("name", ["2x1", "L3", "2x1-rigid", "irregular6"])
def test_effectiveness_equals_cross_product(name: str) -> None:
    """Roll and pitch rows are (r x F) for thrust F = (0, 0, -f) at r from the centroid."""
    geo = geometry(load_config(name))
    for k, (x, y) in enumerate(geo.rotor_xy_m):
        r = np.array([x, y, 0.0]) - geo.centroid_m
        moment = np.cross(r, np.array([0.0, 0.0, -1.0]))
        np.testing.assert_allclose(geo.G_M[1:3, k], moment[:2], atol=1e-15)
        assert geo.G_M[0, k] == 1.0


def test_2x1_mass_properties_by_hand() -> None:
    # units of 1.55 kg at y = 0 and y = 0.6: centroid y = 0.3, each unit 0.3 m off in y
    geo = geometry(load_config("2x1"))
    assert geo.mass_kg == pytest.approx(3.10)
    np.testing.assert_allclose(geo.centroid_m, [0.0, 0.3, 0.0], atol=1e-15)
    ixx = 2 * 0.029 + 2 * 1.55 * 0.3**2  # 0.337
    iyy = 2 * 0.029  # 0.058
    izz = 2 * 0.055 + 2 * 1.55 * 0.3**2  # 0.389
    np.testing.assert_allclose(geo.inertia_kgm2, np.diag([ixx, iyy, izz]), atol=1e-12)
    np.testing.assert_allclose(np.diag(geo.inertia_kgm2), [0.337, 0.058, 0.389], atol=1e-12)


def test_l3_mass_properties_by_hand() -> None:
    # units at (0,0), (0,0.6), (0.6,0): centroid (0.2, 0.2); offsets (-.2,-.2), (-.2,.4), (.4,-.2)
    geo = geometry(load_config("L3"))
    np.testing.assert_allclose(geo.centroid_m, [0.2, 0.2, 0.0], atol=1e-15)
    ixx = 3 * 0.029 + 1.55 * (0.04 + 0.16 + 0.04)  # 0.459
    izz = 3 * 0.055 + 1.55 * 0.48  # 0.909
    ixy = -1.55 * (0.04 - 0.08 - 0.08)  # -m sum(dx dy) = 0.186
    expected = np.array([[ixx, ixy, 0.0], [ixy, ixx, 0.0], [0.0, 0.0, izz]])
    np.testing.assert_allclose(geo.inertia_kgm2, expected, atol=1e-12)
    np.testing.assert_allclose(expected, [[0.459, 0.186, 0], [0.186, 0.459, 0], [0, 0, 0.909]],
                               atol=1e-12)


def test_rigid_payload_inertia_through_the_origin() -> None:
    """Inertia about the origin, shifted to the centroid, equals the direct computation."""
    cfg = load_config("2x1-rigid")
    geo = geometry(cfg)
    p = cfg.payload
    assert p is not None
    bodies = [(cfg.unit.mass_kg, np.array([*u.position_m, 0.0]), np.diag(cfg.unit.inertia_kgm2))
              for u in cfg.units]
    bodies.append((p.mass_kg, np.array(p.position_m), np.diag(p.inertia_kgm2)))
    total = sum(m for m, _, _ in bodies)
    about_origin = sum(j + m * (r @ r * np.eye(3) - np.outer(r, r)) for m, r, j in bodies)
    c = sum(m * r for m, r, _ in bodies) / total
    about_c = about_origin - total * (c @ c * np.eye(3) - np.outer(c, c))
    assert geo.mass_kg == pytest.approx(3.6)
    np.testing.assert_allclose(geo.centroid_m, [0.0, 0.3, 0.1 / 3.6], atol=1e-15)
    np.testing.assert_allclose(geo.inertia_kgm2, about_c, atol=1e-12)


def test_cable_payloads_are_not_part_of_the_rigid_body() -> None:
    plain = geometry(load_config("2x1"))
    for name in ("2x1-suspended", "2x1-dragging"):
        geo = geometry(load_config(name))
        assert geo.mass_kg == plain.mass_kg
        np.testing.assert_array_equal(geo.inertia_kgm2, plain.inertia_kgm2)
