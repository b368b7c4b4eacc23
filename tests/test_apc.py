"""APC against IPOPT on the same problem, and its run-time parameters."""

from __future__ import annotations

import numpy as np
import pytest

from flightstack.abstraction import equal_arm, unequal_arm
from flightstack.apc import APC, APCSettings, FullNLP, build_linearisation, compiled_linearisation
from flightstack.config import load_config
from flightstack.control import APCController, model_params
from flightstack.rotations import quat_from_euler
from flightstack.trajectory import Circle, ReferenceTable


def _with_disturbance(params, force_n, torque_nm):
    from dataclasses import replace

    return replace(params, disturbance_force_n=np.asarray(force_n, dtype=float),
                   disturbance_torque_nm=np.asarray(torque_nm, dtype=float))


@pytest.fixture(scope="module")
def problem():
    """A perturbed state on the circle, rotors lagging (tau = 30 ms, not yet at hover), with an
    external force and torque: every part of the model that APC's RTI linearises."""
    vq = equal_arm(load_config("2x1"))
    params = _with_disturbance(model_params(vq, motor_tau_s=0.03), [0.4, -0.3, 1.5],
                               [0.05, -0.08, 0.02])
    traj = Circle([0.0, 0.0, -1.5], 1.5, 1.0)
    table = ReferenceTable(traj, vq.mass_kg)
    s = APCSettings(control_period_s=0.0)  # no warm-start shift: iterate at a fixed state
    refs = table.at(3.0 + np.arange(s.horizon + 1) * s.dt_s).T
    x0 = refs[:, 0].copy()
    x0[0:3] += [0.3, -0.2, 0.15]
    x0[3:7] = quat_from_euler(0.1, -0.05, 0.2)
    x0[7:10] += [0.2, 0.1, -0.1]
    x0 = np.concatenate([x0, vq.mass_kg * 9.80665 / 4 * np.array([0.8, 1.1, 0.9, 1.2])])
    return params, s, x0, refs


def test_iterated_rti_converges_to_the_ipopt_optimum(problem) -> None:
    params, s, x0, refs = problem
    apc = APC(params, s)
    for _ in range(30):
        u = apc.solve(x0, refs)
    xs_ref, us_ref = FullNLP(params, s).solve(x0, refs)
    # the same optimum: inputs to 1 mN of 8 N, predicted states to 0.1 mm
    np.testing.assert_allclose(apc.us, us_ref, atol=1e-3)
    np.testing.assert_allclose(apc.xs[0:3], xs_ref[0:3], atol=1e-4)
    np.testing.assert_allclose(u, us_ref[:, 0], atol=1e-3)
    assert np.all(u >= params.f_min_n - 1e-9) and np.all(u <= params.f_max_n + 1e-9)


def test_quaternion_sign_does_not_change_the_answer(problem) -> None:
    params, s, x0, refs = problem
    a, b = APC(params, s), APC(params, s)
    flipped = x0.copy()
    flipped[3:7] *= -1
    for _ in range(5):
        ua = a.solve(x0, refs)
        ub = b.solve(flipped, refs)
    np.testing.assert_allclose(ua, ub, atol=1e-9)


def test_new_parameters_need_no_rebuild() -> None:
    """Another configuration's mass, inertia and G_V go into the same compiled function."""
    s = APCSettings()
    lin = compiled_linearisation(s.horizon, s.dt_s)
    small = model_params(equal_arm(load_config("1")))
    big = model_params(unequal_arm(load_config("L4")))
    apc = APC(small, s, lin)
    x = np.zeros(13)
    x[3] = 1.0
    x[2] = -1.0
    refs = np.tile(x[:, None], (1, s.horizon + 1))
    x = np.concatenate([x, np.full(4, small.mass_kg * 9.80665 / 4)])  # rotors at hover
    u_small = apc.solve(x, refs)
    assert u_small == pytest.approx(np.full(4, small.mass_kg * 9.80665 / 4), rel=1e-6)
    apc.set_params(big)
    apc.reset()
    x[13:] = big.mass_kg * 9.80665 / 4
    u_big = apc.solve(x, refs)
    assert apc.lin is lin
    # the unequal-arm G_V of L4 is not symmetric: hover needs unequal virtual rotor forces
    np.testing.assert_allclose(big.G_V @ u_big, [big.mass_kg * 9.80665, 0, 0, 0], atol=1e-6)


def test_a_known_disturbance_is_cancelled_in_hover() -> None:
    """Offset-free: with the external force and torque given, hover at the reference needs the
    forces that cancel them, ``G_V u = [m g + d_Fz, -d_M]`` (NED: +z pushes down), and APC
    finds them with the cost's input target at that steady state (no residual offset)."""
    s = APCSettings()
    params = model_params(equal_arm(load_config("2x1")), motor_tau_s=0.03)
    d_f, d_m = np.array([0.0, 0.0, 2.0]), np.array([0.1, -0.05, 0.01])
    apc = APC(params, s)
    apc.set_disturbance(d_f, d_m)
    x = np.zeros(13)
    x[3] = 1.0
    x[2] = -1.0
    refs = np.tile(x[:, None], (1, s.horizon + 1))
    want = np.linalg.solve(params.G_V, [params.mass_kg * 9.80665 + 2.0, -0.1, 0.05, -0.01])
    x = np.concatenate([x, want])  # rotors already there
    for _ in range(5):
        u = apc.solve(x, refs)
    np.testing.assert_allclose(u, want, atol=1e-6)


def test_compiled_linearisation_is_cached_per_machine(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    s = APCSettings(horizon=4, dt_s=0.05)  # a small one so the first compile is quick
    fn = compiled_linearisation(s.horizon, s.dt_s)
    libs = list((tmp_path / "mars-flightstack").glob("apc_lin_*.so"))
    assert len(libs) == 1
    mtime = libs[0].stat().st_mtime_ns
    compiled_linearisation(s.horizon, s.dt_s)
    assert libs[0].stat().st_mtime_ns == mtime  # loaded, not rebuilt
    # the compiled library computes what the CasADi graph does
    ref = build_linearisation(s.horizon, s.dt_s)
    rng = np.random.default_rng(3)
    args = [rng.normal(size=ref.size_in(i)) for i in range(ref.n_in())]
    for i in (0, 3, 4):  # states: unit quaternions
        a = args[i].reshape(ref.size_in(i), order="F")
        a[3:7] /= np.linalg.norm(a[3:7], axis=0)
        args[i] = a
    for got, want in zip(fn(*args), ref(*args), strict=True):
        np.testing.assert_allclose(np.array(got), np.array(want), rtol=1e-9, atol=1e-9)


def test_controller_rotates_into_and_out_of_the_virtual_frame() -> None:
    vq = equal_arm(load_config("4x1"))  # theta* = 45 degrees
    ctl = APCController(vq)
    x = np.zeros(13)
    x[3] = 1.0
    x[10:13] = [0.1, 0.0, 0.0]  # rolling in the assembly frame
    xv = ctl.to_virtual(x)
    c = np.cos(vq.theta_z_rad)
    np.testing.assert_allclose(xv[10:13], [0.1 * c, -0.1 * np.sin(vq.theta_z_rad), 0.0])
    from flightstack.rotations import euler_from_quat

    assert euler_from_quat(xv[3:7])[2] == pytest.approx(vq.theta_z_rad)
