"""Independent check of the built-in integrator: the same open-loop flight through JSBSim.

JSBSim flies on a rotating WGS84 Earth; at latitude 0 its effective gravity is about
9.780 m/s^2 (gravitation less the centrifugal term). We measure it with one second of free fall
and give the built-in model the same value, so that the comparison is about the rigid body, the
rotor wrenches and the inertia (signs of the products of inertia included), not the Earth model.
"""

from __future__ import annotations

import numpy as np
import pytest

from flightstack.model.config import load_config
from flightstack.model.rotations import attitude_error_angle
from sim_bridge.jsbsim_backend import JSBSimPhysics
from sim_bridge.physics import AssemblyPhysics, PhysicsParams

pytestmark = pytest.mark.concurrent  # judges nothing on the wall clock


def effective_gravity(cfg) -> float:
    j = JSBSimPhysics(cfg)
    j.reset((0.0, 0.0, -100.0))
    z0 = j.position[2]
    j.advance(1.0)
    return 2.0 * (j.position[2] - z0) / 1.0**2


@pytest.mark.parametrize("name", ["1", "L3", "2x1-rigid"])
def test_builtin_and_jsbsim_agree_over_three_seconds(name: str) -> None:
    cfg = load_config(name)
    g = effective_gravity(cfg)
    assert g == pytest.approx(9.780, abs=0.002)
    jsb = JSBSimPhysics(cfg)
    builtin = AssemblyPhysics(cfg, PhysicsParams(gravity_mps2=g))
    nr = builtin.n_rotors
    hover = cfg.total_mass_kg * g / nr
    for ph in (jsb, builtin):
        ph.reset((0.0, 0.0, -50.0), rotor_forces_n=np.full(nr, hover))
    u0 = (hover - builtin.f_min) / (builtin.f_max - builtin.f_min)
    worst_pos = worst_att = 0.0
    for k in range(3000):  # 3 s at 1 kHz, every rotor on its own sinusoid: tumbles and drifts
        u = u0 * (1.0 + 0.04 * np.sin(2 * np.pi * 0.7 * k * 1e-3 + np.arange(nr)))
        for ph in (jsb, builtin):
            ph.set_commands(u)
            ph.step()
        worst_pos = max(worst_pos, float(np.linalg.norm(jsb.position - builtin.position)))
        worst_att = max(worst_att, attitude_error_angle(jsb.quaternion, builtin.quaternion))
    travelled = np.linalg.norm(builtin.position - np.array([0.0, 0.0, -50.0]))
    assert travelled > 0.3  # the flight went somewhere
    assert worst_pos < 0.05
    assert np.degrees(worst_att) < 1.0


def test_jsbsim_yaw_and_roll_rates_match_the_builtin_model() -> None:
    cfg = load_config("1")
    g = 9.78
    jsb = JSBSimPhysics(cfg)
    builtin = AssemblyPhysics(cfg, PhysicsParams(gravity_mps2=g))
    hover = cfg.total_mass_kg * g / 4
    for delta in ([0.3, 0.3, -0.3, -0.3], [-0.3, 0.3, 0.3, -0.3]):  # pure yaw, pure roll
        f = hover + np.array(delta)
        for ph in (jsb, builtin):
            ph.reset((0.0, 0.0, -50.0), rotor_forces_n=f)
            ph.set_commands((f - ph.f_min) / (ph.f_max - ph.f_min))
            ph.advance(0.5)
        np.testing.assert_allclose(jsb.rates, builtin.rates,
                                   atol=0.01 * np.abs(builtin.rates).max())


def test_jsbsim_refuses_cable_payloads() -> None:
    with pytest.raises(ValueError, match="cable payloads"):
        JSBSimPhysics(load_config("2x1-suspended"))
