"""MuJoCo's rigid bodies and contacts (`sim_bridge.world`) against closed forms: the soft contact's
rest penetration and rebound as MuJoCo documents its model, Coulomb friction, and the assembly on
its gear and on its back."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from flightstack.model.config import GRAVITY_MPS2, load_config
from sim_bridge.physics import AssemblyPhysics, PhysicsParams
from sim_bridge.world import ContactSettings, RigidBody, RigidWorld, Shape

pytestmark = pytest.mark.concurrent  # judges nothing on the wall clock

G = GRAVITY_MPS2
RADIUS_M = 0.02


def ball_world(settings: ContactSettings, mass_kg: float = 0.5) -> RigidWorld:
    """A free sphere (it may roll) of ``RADIUS_M`` above the ground."""
    inertia = np.eye(3) * 0.4 * mass_kg * RADIUS_M**2
    ball = RigidBody("ball", mass_kg, inertia, (Shape("sphere", (RADIUS_M,), (0, 0, 0), 0.5),))
    return RigidWorld((ball,), settings, 1e-3, G)


def drop(world: RigidWorld, height_m: float, seconds: float) -> np.ndarray:
    """The sphere's lowest point's height over time, dropped from rest ``height_m`` up."""
    x = np.zeros((1, 13))
    x[0, 2], x[0, 3] = -(height_m + RADIUS_M), 1.0
    heights = []
    for _ in range(round(seconds / 1e-3)):
        world.step(x, np.zeros((1, 6)), [False])
        heights.append(-(x[0, 2] + RADIUS_M))
    return np.array(heights)


def documented_contact(settings: ContactSettings, height_m: float, seconds: float) -> np.ndarray:
    """MuJoCo's contact model as its documentation states it, solved by SciPy: a body falls from
    ``height_m``; in contact its distance ``x`` (negative in penetration) follows
    ``a = -d (b v + k x) + (1 - d) a0`` with ``a0 = -g``, unless that would pull (``a < -g``)."""
    d, k, b = settings.impedance, settings.stiffness_per_kg, settings.damping_per_kg

    def rhs(_t: float, y: np.ndarray) -> list[float]:
        x, v = y
        a = -G
        if x < 0:
            a = max(-d * (b * v + k * x) - (1 - d) * G, -G)
        return [v, a]

    sol = solve_ivp(rhs, (0, seconds), [height_m, 0.0], max_step=2e-5, rtol=1e-10, atol=1e-13)
    return sol.y[0]


def test_a_body_at_rest_sinks_as_the_soft_contact_model_says() -> None:
    """At rest on one contact: ``(1 - d) g tau^2 zeta^2``, by hand 0.05 x 9.81 x 0.01^2 x 1^2 =
    4.905e-5 m at the defaults (d 0.95, tau 0.01 s, zeta 1), and the same for tau 0.02 s, zeta
    0.5 (0.02^2 x 0.5^2 = 1e-4). The equilibrium is exact in MuJoCo's model; measured 1e-12
    relative."""
    for settings in (ContactSettings(), ContactSettings(timeconst_s=0.02, damping_ratio=0.5)):
        heights = drop(ball_world(settings), 0.01, 1.0)
        by_hand = 0.05 * 9.81 * 1e-4
        assert settings.rest_penetration_m(G) == pytest.approx(by_hand, rel=1e-3)  # g 9.81
        assert -heights[-1] == pytest.approx(settings.rest_penetration_m(G), rel=1e-6)


def test_a_dropped_body_rebounds_as_the_soft_contact_model_says() -> None:
    """Dropped from 5 cm at damping ratio 0.3: the rebound's height against the documented model
    solved by SciPy. The contact lasts about ten steps of MuJoCo's semi-implicit Euler and its
    start falls inside one: measured 7.1 % low (3.6 % on the coefficient of restitution), bound
    10 %. Critically damped (the default), neither rebounds."""
    bouncy = ContactSettings(damping_ratio=0.3)
    ours, theirs = drop(ball_world(bouncy), 0.05, 0.5), documented_contact(bouncy, 0.05, 0.5)
    rebound = ours[np.argmax(ours < 0):].max()
    expected = theirs[np.argmax(theirs < 0):].max()
    assert expected > 0.005  # it does rebound: 9.4 mm
    assert rebound == pytest.approx(expected, rel=0.10)
    # deepest penetration (the impact at 0.99 m/s): measured 6.3 % short
    assert -ours.min() == pytest.approx(-theirs.min(), rel=0.10)
    calm = ContactSettings()
    ours, theirs = drop(ball_world(calm), 0.05, 0.5), documented_contact(calm, 0.05, 0.5)
    assert ours[np.argmax(ours < 0):].max() < 1e-4
    assert theirs[np.argmax(theirs < 0):].max() < 1e-4


def test_an_assembly_on_its_gear_carries_its_weight_and_slides_as_coulomb_says() -> None:
    """Standing on its gear, an assembly stays put and its IMU reads the ground's push, -g along
    body z. Pushed at 1 m/s, it slides ``v^2 / (2 mu g)`` (the gear's 0.8): measured 0.6 %
    short, bound 2 % (the feet are below the centre of mass, so friction pitches the body and
    shifts the load between its feet)."""
    ph = AssemblyPhysics(load_config("2x1"))
    start = ph.position.copy()
    ph.advance(0.5)
    assert np.linalg.norm(ph.position - start) < 1e-4
    assert ph.specific_force_body == pytest.approx([0.0, 0.0, -G], abs=1e-3)
    ph.set_state(7, 1.0)  # north at 1 m/s
    x0 = ph.position[0]
    while abs(ph.velocity[0]) > 1e-4:
        ph.step()
        assert ph.t_s < 2.0
    slid = ph.position[0] - x0
    mu = ph.params.ground_friction
    assert slid == pytest.approx(1.0 / (2 * mu * G), rel=0.02)


def test_an_assembly_on_its_back_rests_on_its_frames() -> None:
    """Upside down on the ground, the frames (boxes of ``frame_thickness_m``) carry it: its rotor
    plane rests half a frame's thickness up, not through the ground."""
    params = PhysicsParams()
    ph = AssemblyPhysics(load_config("2x1"), params)
    ph.reset((0.0, 0.0, -0.3))
    ph.set_state(slice(3, 7), [0.0, 1.0, 0.0, 0.0])  # rolled over
    ph.advance(1.5)
    rotor_plane_z = ph.unit_states[:, 2]
    assert rotor_plane_z == pytest.approx(-params.frame_thickness_m / 2, abs=2e-4)
    assert np.linalg.norm(ph.velocity) < 1e-3
