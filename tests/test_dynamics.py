"""The controller's model: CasADi and numpy implementations against each other and physics."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from flightstack.control.controllers import model_params
from flightstack.model.abstraction import equal_arm
from flightstack.model.config import GRAVITY_MPS2, load_config
from flightstack.model.dynamics import NU, NXB, DiscreteModel, casadi_rhs, numpy_rhs, numpy_rk4

pytestmark = pytest.mark.concurrent  # judges nothing on the wall clock


@pytest.fixture(scope="module")
def params():
    """L3's virtual quadrotor with a motor lag and an external force and torque."""
    from dataclasses import replace

    return replace(model_params(equal_arm(load_config("L3")), motor_tau_s=0.03),
                   disturbance_force_n=np.array([0.3, -0.2, 1.0]),
                   disturbance_torque_nm=np.array([0.02, -0.01, 0.005]))


def _random_state(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return np.concatenate([rng.normal(size=3), q / np.linalg.norm(q), rng.normal(size=3),
                           rng.normal(size=3)])


def test_casadi_and_numpy_dynamics_agree(params) -> None:
    x = ca.SX.sym("x", NXB)
    u = ca.SX.sym("u", NU)
    p = ca.SX.sym("p", params.vector().size)
    f = ca.Function("f", [x, u, p], [casadi_rhs(x, u, p)])
    rng = np.random.default_rng(3)
    for _ in range(50):
        xv = _random_state(rng)
        uv = rng.uniform(0, 20, size=4)
        np.testing.assert_allclose(np.asarray(f(xv, uv, params.vector())).ravel(),
                                   numpy_rhs(xv, uv, params), rtol=1e-12, atol=1e-12)


def test_discrete_model_matches_numpy_rk4(params) -> None:
    step = DiscreteModel(0.01)
    rng = np.random.default_rng(4)
    for _ in range(20):
        xv = np.concatenate([_random_state(rng), rng.uniform(0, 20, size=4)])
        uv = rng.uniform(0, 20, size=4)
        np.testing.assert_allclose(step(xv, uv, params.vector()), numpy_rk4(xv, uv, params, 0.01),
                                   rtol=1e-10, atol=1e-12)


def test_rotor_forces_follow_the_command_with_the_exact_first_order_lag(params) -> None:
    """f(t) = u + (f0 - u) exp(-t / tau): after one step of any length, and stable for steps
    far longer than tau (an explicit integrator of the lag would blow up at dt > 2.8 tau)."""
    rng = np.random.default_rng(5)
    x = np.concatenate([_random_state(rng), [1.0, 2.0, 3.0, 4.0]])
    u = np.array([5.0, 0.0, 8.0, 2.0])
    for dt in (0.002, 0.025, 0.3):
        got = numpy_rk4(x, u, params, dt)[NXB:]
        np.testing.assert_allclose(got, u + (x[NXB:] - u) * np.exp(-dt / 0.03), rtol=1e-12)


def _calm(params):
    """The same model without the external force and torque."""
    from dataclasses import replace

    return replace(params, disturbance_force_n=np.zeros(3), disturbance_torque_nm=np.zeros(3))


def test_hover_is_an_equilibrium_and_free_fall_accelerates_at_g(params) -> None:
    params = _calm(params)
    x = np.zeros(13)
    x[3] = 1.0
    hover = params.mass_kg * GRAVITY_MPS2 / 4
    np.testing.assert_allclose(numpy_rhs(x, np.full(4, hover), params), 0.0, atol=1e-12)
    assert numpy_rhs(x, np.zeros(4), params)[9] == pytest.approx(GRAVITY_MPS2)


def test_external_force_and_torque_enter_as_newton_and_euler_say(params) -> None:
    """At rest and level under hover thrust, only the disturbance accelerates the body:
    ``a = d_F / m`` and ``w_dot = I^-1 d_M``."""
    x = np.zeros(13)
    x[3] = 1.0
    hover = params.mass_kg * GRAVITY_MPS2 / 4
    wrench_free = np.linalg.solve(params.G_V, [4 * hover, 0.0, 0.0, 0.0])
    d = numpy_rhs(x, wrench_free, params)
    np.testing.assert_allclose(d[7:10], params.disturbance_force_n / params.mass_kg, atol=1e-12)
    np.testing.assert_allclose(d[10:13], np.linalg.solve(params.inertia_kgm2,
                                                         params.disturbance_torque_nm),
                               atol=1e-12)


def test_tilted_thrust_accelerates_sideways_as_a_rotation_predicts(params) -> None:
    """Pitch nose down by 30 degrees (FRD): thrust gains a forward (north) component."""
    from flightstack.model.rotations import quat_from_euler

    params = _calm(params)
    x = np.zeros(13)
    x[3:7] = quat_from_euler(0.0, np.radians(-30.0), 0.0)
    hover = params.mass_kg * GRAVITY_MPS2 / 4
    acc = numpy_rhs(x, np.full(4, hover), params)[7:10]
    assert acc[0] == pytest.approx(GRAVITY_MPS2 * np.sin(np.radians(30.0)), rel=1e-12)
    assert acc[2] == pytest.approx(GRAVITY_MPS2 * (1 - np.cos(np.radians(30.0))), rel=1e-12)
