"""The realistic plant against closed forms: rotor speeds, lags, ground effect, drag; the drawn
true plant, turbulence and the motion-capture model against their definitions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightstack.model.config import GRAVITY_MPS2, load_config
from flightstack.model.geometry import geometry
from flightstack.model.thrust_curve import force_to_command
from sim_bridge.physics import AssemblyPhysics, PhysicsParams, Wind
from sim_bridge.plant import SPREAD, DrydenWind, MocapModel, MotionCapture, draw_plant, profile

pytestmark = pytest.mark.concurrent  # judges nothing on the wall clock

# the realistic rotor and aerodynamic models with the configuration's own values (no spread)
EXACT = profile("realistic", mismatch=0.0)


def _physics(name: str = "2x1", **profile_changes) -> AssemblyPhysics:
    return AssemblyPhysics(load_config(name), plant_profile=EXACT.with_(**profile_changes))


@pytest.mark.parametrize("fac", [0.0, 0.3, 0.5, 1.0])
def test_the_thr_mdl_fac_curve_is_inverted_exactly_down_to_zero_thrust(fac: float) -> None:
    """rel = fac u^2 + (1 - fac) u; its inverse must give back u everywhere, and 0 at zero
    thrust even for fac = 1 (where the closed-form root is 0 / 0)."""
    from flightstack.model.thrust_curve import command_to_force

    u = np.linspace(0.0, 1.0, 101)
    f = command_to_force(u, 0.5, 7.07, fac)
    np.testing.assert_allclose(f[[0, 50, 100]], [0.5, 0.5 + 6.57 * (fac / 4 + (1 - fac) / 2),
                                                 7.07], rtol=1e-12)
    np.testing.assert_allclose(force_to_command(f, 0.5, 7.07, fac), u, atol=1e-12)
    assert force_to_command(0.5, 0.5, 7.07, fac) == 0.0
    # the relay's plain-float form gives the same forces (and clips as the array form does)
    from flightstack.model.thrust_curve import commands_to_forces

    np.testing.assert_allclose(commands_to_forces([*u.tolist(), -0.5, 1.5], 0.5, 7.07, fac),
                               [*f, 0.5, 7.07], rtol=1e-12)


def test_hover_speed_is_the_square_root_of_the_weight_share_over_k_f() -> None:
    """w = sqrt(m g / (n k_f)), and the body then neither rises nor sinks (high above ground)."""
    ph = _physics()
    cfg = ph.cfg
    n = ph.n_rotors
    ph.reset((0.0, 0.0, -20.0))
    ph.set_commands(ph.hover_commands())
    ph.advance(1.0, hold_body=True)  # let the rotors settle
    w_hover = math.sqrt(cfg.total_mass_kg * GRAVITY_MPS2 / (n * cfg.unit.k_f))
    np.testing.assert_allclose(ph.rotor_speeds_rps, w_hover, rtol=1e-9)
    ph.advance(1.0)
    assert abs(ph.velocity[2]) < 1e-9


def test_rotors_spin_up_and_down_with_their_own_time_constants() -> None:
    """First order towards the ESC's speed: after one time constant 1 - 1/e of the step is done
    (RK4 at 1 ms on 12.5-25 ms lags: 1e-8 relative), spin-up and spin-down differently."""
    ph = _physics("1")
    u = ph.cfg.unit
    ph.reset((0.0, 0.0, -20.0), rotor_forces_n=np.full(4, 2.0))
    w0 = math.sqrt(2.0 / u.k_f)
    w1 = math.sqrt(6.0 / u.k_f)
    ph.set_commands(force_to_command(np.full(4, 6.0), u.f_min_n, u.f_max_n, u.thr_mdl_fac))
    ph.advance(u.tau_up_s, hold_body=True)
    np.testing.assert_allclose(ph.rotor_speeds_rps, w1 + (w0 - w1) / math.e, rtol=1e-6)
    ph.advance(1.0, hold_body=True)
    ph.set_commands(force_to_command(np.full(4, 2.0), u.f_min_n, u.f_max_n, u.thr_mdl_fac))
    ph.advance(u.tau_down_s, hold_body=True)
    np.testing.assert_allclose(ph.rotor_speeds_rps, w0 + (w1 - w0) / math.e, rtol=1e-6)
    assert u.tau_up_s != u.tau_down_s


def test_ground_effect_raises_thrust_as_cheeseman_and_bennett_say() -> None:
    """At rotor height z: T / T_inf = 1 / (1 - (R / 4z)^2) below two diameters, 1 above."""
    radius = load_config("2x1").unit.rotor_radius_m
    for z in (0.15, 0.3, 0.45):
        ph = _physics()
        share = ph.cfg.total_mass_kg * GRAVITY_MPS2 / ph.n_rotors
        ph.reset((0.0, 0.0, -z), rotor_forces_n=np.full(ph.n_rotors, share))
        ph.set_commands(ph.hover_commands())  # the speeds stay where they are
        ph.step(hold_body=True)
        ratio = ph.rotor_thrusts_n / ph.truth.k_f / ph.state[13:13 + ph.n_rotors] ** 2
        want = 1 / (1 - (radius / (4 * z)) ** 2) if z < 4 * radius else 1.0
        np.testing.assert_allclose(ratio, want, rtol=1e-6)


def test_free_fall_ends_at_the_terminal_velocity_of_the_body_drag() -> None:
    """Rotors stopped (no rotor drag): m g = c v^2, v_t = sqrt(m g / c) with c = n c_unit."""
    ph = _physics("2x1", ground_effect=False)
    cfg = ph.cfg
    ph.reset((0.0, 0.0, -5000.0), rotor_forces_n=np.zeros(ph.n_rotors))
    ph.set_commands(np.zeros(ph.n_rotors))
    v_t = math.sqrt(cfg.total_mass_kg * GRAVITY_MPS2 / (cfg.unit.body_drag * cfg.n_units))
    ph.advance(40.0)  # about 15 time constants v_t / g
    assert ph.velocity[2] == pytest.approx(v_t, rel=1e-4)


def test_rotor_drag_opposes_the_in_plane_airspeed_in_proportion_to_rotor_speed() -> None:
    """Level, rotors at hover speed, in a steady 2 m/s wind: the H-force of all rotors is
    k_d sum(w) v (plus the body drag c v^2), pushing the body downwind from rest."""
    ph = AssemblyPhysics(load_config("2x1"), PhysicsParams(), Wind((2.0, 0.0, 0.0)),
                         plant_profile=EXACT.with_(ground_effect=False))
    cfg = ph.cfg
    ph.reset((0.0, 0.0, -20.0))
    ph.set_commands(ph.hover_commands())
    ph.advance(1.0, hold_body=True)
    w = ph.rotor_speeds_rps
    v0 = ph.velocity[0]
    ph.advance(0.002)
    accel = (ph.velocity[0] - v0) / 0.002
    force = cfg.unit.rotor_drag * w.sum() * 2.0 + cfg.unit.body_drag * cfg.n_units * 2.0**2
    assert accel == pytest.approx(force / ph.truth.mass_kg, rel=2e-3)


def test_without_mismatch_the_true_plant_is_the_configuration() -> None:
    cfg = load_config("2x1-rigid")
    geo = geometry(cfg)
    tp = draw_plant(cfg, 0.0, seed=3)
    assert tp.mass_kg == pytest.approx(geo.mass_kg, rel=1e-12)
    np.testing.assert_allclose(tp.centroid_m, geo.centroid_m, atol=1e-12)
    np.testing.assert_allclose(tp.inertia_kgm2, geo.inertia_kgm2, atol=1e-12)
    np.testing.assert_allclose(tp.f_max_n, geo.f_max_n, rtol=1e-12)


def test_mismatch_draws_each_parameter_with_its_stated_spread() -> None:
    """Over 400 draws of a 2x1 at mismatch 1: the sample spread of each drawn factor is the
    stated one within 15 % (the standard error of a standard deviation from 800-3200 values is
    2.5 % or less; clipping at +-50 % is 10 sigma away)."""
    cfg = load_config("2x1")
    geo = geometry(cfg)
    k_f, c_z, tau, com = [], [], [], []
    for seed in range(400):
        tp = draw_plant(cfg, 1.0, seed)
        k_f.append(tp.k_f / cfg.unit.k_f - 1)
        c_z.append(tp.c_z_m / cfg.unit.c_z_m - 1)
        tau.append(tp.tau_up_s / cfg.unit.tau_up_s - 1)
        com.append(tp.centroid_m - geo.centroid_m)
    assert np.std(k_f) == pytest.approx(SPREAD["k_f"], rel=0.15)
    assert np.std(c_z) == pytest.approx(SPREAD["k_m"], rel=0.15)
    assert np.std(tau) == pytest.approx(SPREAD["tau"], rel=0.15)
    # two units' independent offsets, averaged by mass: the assembly's spread is 1 cm / sqrt 2
    assert np.std(np.array(com)[:, 0]) == pytest.approx(SPREAD["com_m"] / math.sqrt(2), rel=0.15)


def test_dryden_turbulence_has_the_requested_rms() -> None:
    """Each axis's shaping filter is scaled to its RMS: sampled over 2000 s (hundreds of the
    5.8 s longitudinal correlation times) the RMS is within 10 %."""
    wind = DrydenWind(intensity_mps=0.8, seed=2, dt_s=0.01)
    samples = np.array([wind.at(t) for t in np.arange(0.0, 2000.0, 0.05)])
    np.testing.assert_allclose(samples.std(axis=0), wind.sigma, rtol=0.10)
    assert wind.sigma[2] < wind.sigma[0]  # near the ground vertical gusts are weaker


def test_motion_capture_has_its_rate_latency_noise_and_dropouts() -> None:
    model = MocapModel(rate_hz=120.0, latency_s=0.008, position_noise_m=5e-4,
                       dropouts_per_s=0.5, dropout_mean_s=0.05)
    mc = MotionCapture(model, seed=4)
    truth = np.array([1.0, 2.0, -1.5])
    q = np.array([1.0, 0.0, 0.0, 0.0])
    got = []
    duration = 200.0
    for k in range(int(duration / 0.001)):
        t = k * 0.001
        mc.observe(t, truth, q)
        got.extend(mc.deliver(t))
    lat = np.array([s.arrival_s - s.t_s for s in got])
    assert np.allclose(lat, 0.008)
    taken = len(got) + mc.dropped
    assert taken == pytest.approx(120 * duration, rel=0.01)
    # expected loss: a burst every 2 s of 0.05 s (plus the sample that starts it), the
    # exponential cut at 0.15 s: mean 0.05 (1 - e^-3) = 0.0475 s
    lost = mc.dropped / taken
    assert lost == pytest.approx(0.5 * (0.05 * (1 - math.exp(-3)) + 1 / 120), rel=0.35)
    # no gap longer than the longest burst (0.15 s) plus the sample that starts it and the one
    # that ends it; over 100 bursts an uncut exponential would give ~5 beyond it (e^-3 each)
    gaps = np.diff([s.t_s for s in got])
    assert gaps.max() <= 0.15 + 2 / 120 + 1e-9
    assert (gaps > 0.1).sum() >= 5  # and long bursts do happen
    err = np.array([s.position_m - truth for s in got])
    assert err.std() == pytest.approx(5e-4, rel=0.05)
