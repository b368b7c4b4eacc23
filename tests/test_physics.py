"""Built-in physics against closed forms and conservation laws."""

from __future__ import annotations

import numpy as np
import pytest

from flightstack.model.config import GRAVITY_MPS2, PayloadSpec, load_config
from flightstack.model.geometry import effectiveness, geometry
from flightstack.model.rotations import euler_from_quat
from flightstack.model.thrust_curve import force_to_command
from sim_bridge.physics import AssemblyPhysics, RotorFault

pytestmark = pytest.mark.concurrent  # judges nothing on the wall clock


def airborne(name: str, **kw) -> AssemblyPhysics:
    cfg = load_config(name)
    ph = AssemblyPhysics(cfg, **kw)
    hover = cfg.total_mass_kg * GRAVITY_MPS2 / ph.n_rotors
    ph.reset((0.0, 0.0, -5.0), rotor_forces_n=np.full(ph.n_rotors, hover))
    ph.set_commands(ph.hover_commands())
    return ph


def forces_to_commands(ph: AssemblyPhysics, f: np.ndarray) -> np.ndarray:
    return force_to_command(f, ph.f_min, ph.f_max, ph.cfg.unit.thr_mdl_fac)


def test_first_principles_wrench_equals_effectiveness() -> None:
    """The simulator's per-rotor torques (cross products, spin axes) reproduce G_M."""
    for name in ("1", "2x1", "L3", "2x1-rigid", "irregular6"):
        ph = AssemblyPhysics(load_config(name))
        G = effectiveness(load_config(name))
        np.testing.assert_allclose(ph.wrench_matrix[3:6], G[1:4], atol=1e-15)
        np.testing.assert_allclose(ph.wrench_matrix[2], -G[0])


@pytest.mark.parametrize("name", ["1", "2x1", "L3"])
def test_hover_drifts_less_than_a_millimetre_in_ten_seconds(name: str) -> None:
    ph = airborne(name)
    start = ph.position
    ph.advance(10.0)
    assert np.linalg.norm(ph.position - start) < 1e-3
    assert np.linalg.norm(ph.velocity) < 1e-4


def test_excess_thrust_gives_the_expected_vertical_acceleration() -> None:
    ph = airborne("2x1")
    cfg = ph.cfg
    f = np.full(ph.n_rotors, 1.2 * cfg.total_mass_kg * GRAVITY_MPS2 / ph.n_rotors)
    ph.set_commands(forces_to_commands(ph, f))
    ph.advance(0.5)  # 16 motor time constants: the lag has settled to 1e-7
    v0, t0 = ph.velocity[2], ph.t_s
    ph.advance(1.0)
    measured = (ph.velocity[2] - v0) / (ph.t_s - t0)
    expected = -(f.sum() - cfg.total_mass_kg * GRAVITY_MPS2) / cfg.total_mass_kg  # NED: up is -z
    assert measured == pytest.approx(expected, rel=5e-3)
    assert measured == pytest.approx(-0.2 * GRAVITY_MPS2, rel=5e-3)


def test_motors_1_and_2_yaw_the_body_as_g_m_predicts() -> None:
    """Counter-clockwise motors 1 and 2 up, 3 and 4 down: same thrust, pure yaw torque."""
    ph = airborne("2x1")
    geo = geometry(ph.cfg)
    hover = ph.cfg.total_mass_kg * GRAVITY_MPS2 / ph.n_rotors
    delta = np.tile([0.5, 0.5, -0.5, -0.5], ph.cfg.n_units)
    f = hover + delta
    ph.reset((0.0, 0.0, -5.0), rotor_forces_n=f)
    ph.set_commands(forces_to_commands(ph, f))
    ph.advance(0.5)
    predicted = geo.G_M @ delta  # [0, 0, 0, Mz]
    np.testing.assert_allclose(predicted[:3], 0.0, atol=1e-12)
    assert predicted[3] > 0  # G_M: motors 1, 2 give positive yaw torque (FRD, z down)
    assert np.sign(ph.rates[2]) == np.sign(predicted[3])
    # ... and at the rate a pure torque gives: w_z = tau / J_zz * t
    assert ph.rates[2] == pytest.approx(predicted[3] / geo.inertia_kgm2[2, 2] * 0.5, rel=1e-6)
    assert euler_from_quat(ph.quaternion)[2] > 0  # yaw angle grows (clockwise seen from above)
    assert abs(ph.rates[0]) < 1e-9 and abs(ph.rates[1]) < 1e-9


def test_pure_roll_torque_uses_the_parallel_axis_inertia() -> None:
    ph = airborne("2x1")
    geo = geometry(ph.cfg)
    hover = ph.cfg.total_mass_kg * GRAVITY_MPS2 / ph.n_rotors
    rel_y = geo.rotor_rel_m[:, 1]
    delta = 0.2 * np.sign(-rel_y)  # left rotors up, right rotors down: positive roll torque
    ph.reset((0.0, 0.0, -5.0), rotor_forces_n=hover + delta)
    ph.set_commands(forces_to_commands(ph, hover + delta))
    ph.advance(0.2)
    torque = float(np.sum(-rel_y * delta))
    j_xx = 2 * 0.029 + 2 * 1.55 * 0.3**2  # parallel-axis theorem by hand: 0.337
    assert geo.inertia_kgm2[0, 0] == pytest.approx(j_xx)
    assert ph.rates[0] == pytest.approx(torque / j_xx * 0.2, rel=1e-6)
    assert abs(ph.rates[1]) < 1e-9 and abs(ph.rates[2]) < 1e-9


def test_suspended_payload_conserves_energy_while_swinging() -> None:
    cfg = load_config("2x1-suspended")
    ph = AssemblyPhysics(cfg)
    ph.reset((0.0, 0.0, -5.0))
    pl = cfg.payload
    assert pl is not None
    nr = ph.n_rotors
    k = pl.mass_kg * ph.params.cable_omega_rps**2
    stretch0 = pl.mass_kg * GRAVITY_MPS2 / k
    attach = ph.position + np.asarray(pl.position_m) - ph.geometry.centroid_m
    angle = np.radians(30.0)
    r = pl.cable_length_m + stretch0
    ph.set_state(slice(13 + nr, 16 + nr),
                 attach + r * np.array([np.sin(angle), 0.0, np.cos(angle)]))

    def energy() -> float:
        xl, vl = ph.payload_position, ph.payload_velocity
        stretch = max(0.0, np.linalg.norm(xl - attach) - pl.cable_length_m)
        return (0.5 * pl.mass_kg * vl @ vl - pl.mass_kg * GRAVITY_MPS2 * xl[2]
                + 0.5 * k * stretch**2)

    e0 = energy()
    swing = pl.mass_kg * GRAVITY_MPS2 * pl.cable_length_m * (1 - np.cos(angle))
    lowest_speed = 0.0
    for _ in range(100):
        ph.advance(0.1, hold_body=True)
        lowest_speed = max(lowest_speed, float(np.linalg.norm(ph.payload_velocity)))
    assert np.linalg.norm(ph.position - (0.0, 0.0, -5.0)) < 1e-12  # the body was held
    # 0.1 % of the swing energy (a stricter measure than of the total, which has a datum)
    assert abs(energy() - e0) < 1e-3 * swing
    # the swing really happened: v = sqrt(2 g L (1 - cos 30)) at the bottom
    assert lowest_speed == pytest.approx(np.sqrt(2 * swing / pl.mass_kg), rel=0.02)


def test_sloshing_payload_moves_as_the_linear_two_mass_model() -> None:
    """A sloshing payload under a held body: the liquid's mode (mass m_s on a spring of
    frequency w_s and damping ratio z from the container) is let go 1 cm off the container's
    centre. Small swings of the container (mass m_c) on its cable (length L, tension
    (m_c + m_s) g) and of the liquid in it are the linear system
    ``m_c x_c'' = -(m_c + m_s) g x_c / L + k (x_s - x_c) + c (v_s - v_c)``,
    ``m_s x_s'' = -k (x_s - x_c) - c (v_s - v_c)``, solved here by SciPy; the simulator's
    container and liquid follow it within 0.1 % of the release's offset over 4 s (measured
    0.011 %: the pendulum's cos terms and the cable's stretch are what is left)."""
    from scipy.integrate import solve_ivp

    cfg = load_config("2x1-sloshing")
    ph = AssemblyPhysics(cfg)
    ph.reset((0.0, 0.0, -5.0))
    pl = cfg.payload
    assert pl is not None
    nr = ph.n_rotors
    m_s, m_c = pl.mass_kg * pl.slosh_fraction, pl.mass_kg * (1 - pl.slosh_fraction)
    w_s = 2 * np.pi * pl.slosh_frequency_hz
    k, c = m_s * w_s**2, 2 * pl.slosh_damping * m_s * w_s
    hang = ph.payload_position.copy()
    length = float(np.linalg.norm(hang - (ph.position + np.asarray(pl.position_m)
                                          - ph.geometry.centroid_m)))
    x0 = 0.01
    ph.set_state(slice(19 + nr, 20 + nr), ph.state[19 + nr:20 + nr] + x0)

    def linear(_t, y):
        xc, xs, vc, vs = y
        spring = k * (xs - xc) + c * (vs - vc)
        return [vc, vs, (-(m_c + m_s) * GRAVITY_MPS2 * xc / length + spring) / m_c,
                -spring / m_s]

    times = np.arange(1, 201) * 0.02
    ref = solve_ivp(linear, (0.0, times[-1]), [0.0, x0, 0.0, 0.0], t_eval=times, rtol=1e-10,
                    atol=1e-12).y
    got = []
    for _ in times:
        ph.advance(0.02, hold_body=True)
        xc = ph.payload_position[0] - hang[0]
        got.append((xc, xc + ph.slosh_offset_m[0]))
    got = np.array(got).T
    assert np.max(np.abs(got - ref[0:2])) < 1e-3 * x0
    # and the mode really rang: the liquid's offset changed sign at the mode's frequency
    crossings = np.flatnonzero(np.diff(np.sign(got[1] - got[0])))
    assert len(crossings) >= 2 * 4 * pl.slosh_frequency_hz * 0.8


def test_a_sloshing_payload_on_the_ground_weighs_what_it_weighs() -> None:
    """On the ground (MuJoCo's step) the container is MuJoCo's body and the liquid's mode a mass
    of its own on its spring: at rest under a held body, the ground carries the whole payload,
    container and liquid, ``m g`` (MuJoCo's contact force, to 0.1 %)."""
    cfg = load_config("2x1-sloshing")
    ph = AssemblyPhysics(cfg)
    ph.reset((0.0, 0.0, -0.6))  # the 1 m cable slack, the payload on the ground
    assert not ph.clear_of_ground()
    ph.advance(1.0, hold_body=True)
    world = ph.world
    supported = world.normal_force_n(list(range(world.model.ngeom)))
    assert supported == pytest.approx(cfg.payload.mass_kg * GRAVITY_MPS2, rel=1e-3)
    assert np.linalg.norm(ph.slosh_offset_m[0:2]) < 1e-6  # the liquid at rest in it


def test_dragging_payload_slides_as_far_as_coulomb_friction_says() -> None:
    """A payload sliding on the ground at 2 m/s stops after ``v^2 / (2 mu g)`` (Coulomb). Measured
    within 1 % of it; it hops by a millimetre or so on MuJoCo's soft friction (1.3 mm measured at
    the start of the slide), bound 2 mm."""
    cfg = load_config("2x1-dragging")
    pl = cfg.payload
    assert pl is not None
    ph = AssemblyPhysics(cfg)
    ph.reset((0.0, 0.0, -0.5))  # payload rests on the ground, cable slack
    nr, radius = ph.n_rotors, ph.params.payload_radius_m
    assert ph.payload_position[2] == pytest.approx(-radius, abs=1e-4)  # on the ground
    ph.advance(0.3, hold_body=True)
    ph.set_state(16 + nr, 2.0)  # slide north at 2 m/s
    start, hop = ph.payload_position[0], 0.0
    while ph.payload_velocity[0] > 1e-4:
        ph.step(hold_body=True)
        hop = max(hop, -(ph.payload_position[2] + radius))
        assert ph.t_s < 2.0
    slid = ph.payload_position[0] - start
    assert slid == pytest.approx(2.0**2 / (2 * pl.friction * GRAVITY_MPS2), rel=0.01)
    assert hop < 2e-3


def test_take_off_and_landing_without_tunnelling() -> None:
    ph = AssemblyPhysics(load_config("2x1"))
    ground_z = ph.position[2]
    weight = ph.geometry.mass_kg * GRAVITY_MPS2
    ph.set_commands(forces_to_commands(ph, np.full(ph.n_rotors, 1.55 * weight / ph.n_rotors)))
    ph.advance(1.0)
    assert ph.position[2] < ground_z - 1.0  # climbed more than a metre
    ph.set_commands(np.zeros(ph.n_rotors))
    deepest = -np.inf
    for _ in range(3000):
        ph.step()
        deepest = max(deepest, ph.position[2])
    assert deepest < ground_z + 0.05  # a hard landing compresses the gear, never passes through
    assert abs(ph.position[2] - ground_z) < 1e-3 and np.linalg.norm(ph.velocity) < 1e-3


def test_lifted_payload_leaves_the_ground_when_tension_exceeds_weight() -> None:
    ph = AssemblyPhysics(load_config("2x1-suspended"))
    ph.set_commands(np.full(ph.n_rotors, 0.75))  # 48 N against 40.2 N with the payload
    ph.advance(3.0)
    assert ph.payload_position[2] < -0.2  # off the ground


def test_stuck_rotor_fault() -> None:
    fault = RotorFault(unit=1, motor=3, time_s=0.2, command=0.0)
    ph = airborne("2x1", faults=(fault,))
    ph.advance(0.15)
    assert ph.rotor_forces[4 + 2] > 1.0
    ph.advance(0.6)  # 18 motor time constants after the fault
    assert ph.rotor_forces[4 + 2] == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(ValueError, match=r"motor in 1\.\.4"):
        AssemblyPhysics(load_config("2x1"), faults=(RotorFault(0, 5, 0.0, 0.0),))


def test_rigid_payload_changes_mass_and_inertia_only() -> None:
    """The simulator's response to a thrust step and a torque step matches the mass and the
    parallel-axis inertia computed here by hand (units and payload as point masses plus their
    own inertia about the common centre of mass), and the body still hovers in place."""
    cfg = load_config("2x1").with_payload(PayloadSpec("rigid", 0.5, (0.0, 0.3, 0.1)))
    ph = AssemblyPhysics(cfg)
    hover = cfg.total_mass_kg * GRAVITY_MPS2 / 8
    ph.reset((0.0, 0.0, -5.0), rotor_forces_n=np.full(8, hover))
    ph.set_commands(ph.hover_commands())
    ph.advance(2.0)
    assert np.linalg.norm(ph.position - (0.0, 0.0, -5.0)) < 1e-6
    # by hand
    m = [cfg.unit.mass_kg] * 2 + [0.5]
    pts = np.array([[*cfg.units[0].position_m, 0.0], [*cfg.units[1].position_m, 0.0],
                    [0.0, 0.3, 0.1]])
    m_total = sum(m)
    c = (np.array(m)[:, None] * pts).sum(axis=0) / m_total
    inertia = 2 * np.diag(cfg.unit.inertia_kgm2)
    for mi, pi in zip(m, pts, strict=True):
        r = pi - c
        inertia = inertia + mi * (r @ r * np.eye(3) - np.outer(r, r))
    assert m_total == pytest.approx(2 * 1.55 + 0.5)
    # forces: unit 0 (two CCW and two CW rotors, all on one side of the centroid) +d, unit 1 -d,
    # all rotors +df: a pure roll torque and a thrust step, no yaw moment
    d, df = 0.4, 0.5
    f = np.full(8, hover + df)
    f[:4] += d
    f[4:] -= d
    rotors = np.array([np.array([*cfg.units[k // 4].position_m, 0.0]) + np.array([*r, 0.0])
                       for k, r in enumerate(list(cfg.unit.rotors_m) * 2)]) - c
    torque = sum(np.cross(r, [0.0, 0.0, -fk]) for r, fk in zip(rotors, f, strict=True))
    assert abs(torque[2]) < 1e-12 and torque[0] > 0.1
    ph.reset((0.0, 0.0, -5.0), rotor_forces_n=f)
    ph.set_commands(forces_to_commands(ph, f))
    dt = 0.01
    ph.advance(dt)
    alpha = np.linalg.solve(inertia, torque)
    np.testing.assert_allclose(ph.rates / dt, alpha, rtol=2e-3, atol=1e-6)
    # the thrust step: 8 df upwards on the total mass (tilt over 10 ms changes it by < 1e-4)
    assert -ph.velocity[2] / dt == pytest.approx(8 * df / m_total, rel=2e-3)

