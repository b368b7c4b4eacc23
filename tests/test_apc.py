"""APC against IPOPT on the same problem, the compiled step against the reference implementation,
and their run-time parameters.

Both implementations (`APC`, compiled; `ReferenceAPC`, numpy and proxsuite) are held to the
same independent answers: IPOPT's optimum of the full nonlinear problem, the forces that cancel a
known disturbance in hover (a hand calculation), and each other on a recorded flight.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from flightstack.control.apc import (
    APC,
    APCSettings,
    FullNLP,
    build_linearisation,
    compiled_linearisation,
    steady_forces,
)
from flightstack.control.apc_reference import ReferenceAPC
from flightstack.control.controllers import APCController, make_apc, model_params
from flightstack.control.flight import make_flight_controller
from flightstack.mission.trajectories import Circle, ReferenceTable
from flightstack.model.abstraction import equal_arm, unequal_arm
from flightstack.model.config import load_config
from flightstack.model.dynamics import ModelParams
from flightstack.model.rotations import euler_from_quat, quat_from_euler
from sim_bridge.closed_loop import RunSpec, run

pytestmark = pytest.mark.concurrent  # judges nothing on the wall clock

IMPLEMENTATIONS = ("compiled", "reference")


def _with_disturbance(params, force_n, torque_nm):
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


def _apc(params: ModelParams, s: APCSettings, implementation: str):
    apc = make_apc(params, replace(s, implementation=implementation))
    apc.set_disturbance(params.disturbance_force_n, params.disturbance_torque_nm)
    return apc


@pytest.mark.parametrize("implementation", IMPLEMENTATIONS)
@pytest.mark.parametrize(("r_rate", "r_step"), [(0.0, 0.0), (20.0, 0.0), (20.0, 100.0)])
def test_iterated_rti_converges_to_the_ipopt_optimum(problem, implementation, r_rate, r_step
                                                     ) -> None:
    """With and without the input-change costs (node to node; and from the last command, which
    at RTI's fixed point is the first input itself). The step cost holds back each iteration's
    move of the first input: with r_step = 100 the plan is 2.5e-3 N from the optimum after 30
    iterations, 1e-5 N after 60 (measured, both implementations): 60 are run."""
    params, s, x0, refs = problem
    s = replace(s, r_rate=r_rate, r_step=r_step)
    apc = _apc(params, s, implementation)
    for _ in range(60 if r_step else 30):
        u = apc.solve(x0, refs)
    xs_ref, us_ref = FullNLP(params, s).solve(x0, refs, apc.last_forces)
    # the same optimum: inputs to 1 mN of 8 N, predicted states to 0.1 mm
    np.testing.assert_allclose(apc.us, us_ref, atol=1e-3)
    np.testing.assert_allclose(apc.xs[0:3], xs_ref[0:3], atol=1e-4)
    np.testing.assert_allclose(u, us_ref[:, 0], atol=1e-3)
    assert np.all(u >= params.f_min_n - 1e-9) and np.all(u <= params.f_max_n + 1e-9)


def test_an_input_change_cost_smooths_the_plan(problem) -> None:
    """The plan's node-to-node change shrinks when its cost is raised: at RTI's fixed point
    (which is IPOPT's optimum, above) with r_rate = 50 the summed change measured 0.57 times
    the plan's without it; bound 0.75."""
    params, s, x0, refs = problem
    spread = []
    for r_rate in (0.0, 50.0):
        apc = _apc(params, replace(s, r_rate=r_rate), "compiled")
        for _ in range(30):
            apc.solve(x0, refs)
        spread.append(float(np.abs(np.diff(apc.us, axis=1)).sum()))
    assert spread[1] < 0.75 * spread[0]


@pytest.mark.parametrize("implementation", IMPLEMENTATIONS)
def test_quaternion_sign_does_not_change_the_answer(problem, implementation) -> None:
    params, s, x0, refs = problem
    a, b = _apc(params, s, implementation), _apc(params, s, implementation)
    flipped = x0.copy()
    flipped[3:7] *= -1
    for _ in range(5):
        ua = a.solve(x0, refs)
        ub = b.solve(flipped, refs)
    np.testing.assert_allclose(ua, ub, atol=1e-9)


@pytest.mark.parametrize("implementation", IMPLEMENTATIONS)
def test_new_parameters_need_no_rebuild(implementation) -> None:
    """Another configuration's mass, inertia and G_V go into the same compiled code (without
    the input-step cost, which would spread the answer over several solves)."""
    s = APCSettings(implementation=implementation, r_step=0.0)
    small = model_params(equal_arm(load_config("1")))
    big = model_params(unequal_arm(load_config("L4")))
    apc = make_apc(small, s)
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
    # the unequal-arm G_V of L4 is not symmetric: hover needs unequal virtual rotor forces
    np.testing.assert_allclose(big.G_V @ u_big, [big.mass_kg * 9.80665, 0, 0, 0], atol=1e-6)


@pytest.mark.parametrize("implementation", IMPLEMENTATIONS)
def test_a_known_disturbance_is_cancelled_in_hover(implementation) -> None:
    """Offset-free: with the external force and torque given, hover at the reference needs the
    forces that cancel them, ``G_V u = [m g + d_Fz, -d_M]`` (NED: +z pushes down), and APC
    finds them with the cost's input target at that steady state (no residual offset). Without
    the input-step cost, which pulls the first input towards the last command (hover) and
    spreads the answer over many solves. The reference's QP solved to 1e-10 (at its default
    1e-6 the yaw weight of 200 leaves 2e-6 N after five solves)."""
    s = APCSettings(implementation=implementation, r_step=0.0, reference_qp_eps=1e-10)
    params = model_params(equal_arm(load_config("2x1")), motor_tau_s=0.03)
    d_f, d_m = np.array([0.0, 0.0, 2.0]), np.array([0.1, -0.05, 0.01])
    apc = make_apc(params, s)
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


@pytest.mark.parametrize(("r_rate", "r_step"), [(0.0, 0.0), (20.0, 100.0)])
def test_the_compiled_step_agrees_with_the_reference_over_a_recorded_flight(r_rate, r_step
                                                                            ) -> None:
    """A realistic flight (2x1, half a lap of the circle, the estimator's states) flown with the
    compiled step; every 10th period is replayed into the reference implementation from the same
    warm start, parameters and inputs: the first rotor forces agree within 1e-6 N (the reference
    solves its QP to 1e-10 here)."""
    cfg = load_config("2x1")
    s = APCSettings(r_rate=r_rate, r_step=r_step, reference_qp_eps=1e-10)
    spec = RunSpec(cfg, Circle([0.0, 0.0, -1.5], 1.5, 1.0, 0.5), apc=s)
    fc = make_flight_controller(cfg, spec.control)
    fc.compiled = None  # step by parts, so that each solve passes `control` (the whole step in
    # one call flies as the parts do: tests/test_compiled_step.py)
    apc = fc.controller.apc
    assert isinstance(apc, APC)
    recorded = []
    original = apc.control

    def recording(t, x, w_now, pending, table):
        before = (apc.xs.copy(), apc.us.copy(), apc.last_forces, apc.params_vector)
        out = original(t, x, w_now, pending, table)
        if apc.stats.iterations % 10 == 5:
            recorded.append((*before, apc.xs[:, 0].copy(), apc._refs.T.copy(), out[1]))
        return out

    apc.control = recording
    result = run(spec, fc)
    assert not result.crashed and len(recorded) > 100
    ref = ReferenceAPC(apc.params, s)
    sl = ModelParams.disturbance_slice()
    worst = 0.0
    for xs, us, last, p, x0, refs, u in recorded:
        ref.set_warm_start(xs, us, last)
        ref.set_disturbance(p[sl][:3], p[sl][3:])
        worst = max(worst, float(np.abs(ref.solve(x0, refs) - u).max()))
    assert worst <= 1e-6


def test_the_controller_step_predicts_and_samples_as_the_reference_does() -> None:
    """`control` (frame change, forward prediction over the pending commands, reference at the
    nodes, RTI) gives the same wrench in both implementations from the same start."""
    cfg = load_config("4x1")  # theta* = 45 deg: the frame change matters
    vq = equal_arm(cfg)
    params = model_params(vq, 0.03)
    table = ReferenceTable(Circle([0.0, 0.0, -1.5], 1.5, 1.0), vq.mass_kg)
    s = APCSettings(reference_qp_eps=1e-10)
    out = []
    for implementation in IMPLEMENTATIONS:
        apc = make_apc(params, replace(s, implementation=implementation))
        apc.set_frame(vq.theta_z_rad)
        apc.set_disturbance(np.array([0.3, -0.2, 1.0]), np.array([0.02, -0.01, 0.0]))
        x = table.at(np.array([2.0]))[0].copy()
        x[0:3] += [0.05, -0.03, 0.02]
        x[10:13] = [0.1, -0.2, 0.05]
        hover = np.array([vq.mass_kg * 9.80665, 0.0, 0.0, 0.0])
        pending = np.array([hover + np.array([k, 0.1 * k, -0.1, 0.05]) for k in range(5)])
        for _ in range(3):
            wrench, f_v = apc.control(2.0, x, hover + np.array([1.0, 0.05, 0, 0]), pending,
                                        table)
        out.append((wrench, f_v, apc.xs[:, 0].copy()))
    np.testing.assert_allclose(out[0][2], out[1][2], atol=1e-9)  # the same predicted x0
    np.testing.assert_allclose(out[0][1], out[1][1], atol=1e-6)
    np.testing.assert_allclose(out[0][0], out[1][0], atol=1e-6)
    # the wrench is the virtual forces' wrench turned back into the assembly frame
    w_v = vq.G_V @ out[0][1]
    np.testing.assert_allclose(out[0][0], vq.wrench_to_assembly(w_v), atol=1e-9)


def test_the_input_target_is_the_steady_hover_against_the_disturbance() -> None:
    params = model_params(equal_arm(load_config("2x1")))
    d = np.array([0.5, 0.0, 3.0, 0.02, -0.01, 0.0])
    f = steady_forces(params, d)
    np.testing.assert_allclose(params.G_V @ f, [params.mass_kg * 9.80665 + 3.0, -0.02, 0.01, 0],
                               atol=1e-9)


def test_compiled_linearisation_is_cached_per_machine(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    s = APCSettings(horizon=1, dt_s=0.05)  # the smallest, so that the first compile is quick
    fn = compiled_linearisation(s.horizon, s.dt_s)
    libs = list((tmp_path / "mars-flightstack").glob("apc_lin_*.so"))
    assert len(libs) == 1
    mtime = libs[0].stat().st_mtime_ns
    compiled_linearisation(s.horizon, s.dt_s)
    assert libs[0].stat().st_mtime_ns == mtime  # loaded, not rebuilt
    assert not list(tmp_path.glob("*.c"))  # nothing written beside the cache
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
    assert euler_from_quat(xv[3:7])[2] == pytest.approx(vq.theta_z_rad)
