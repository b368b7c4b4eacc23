"""The controller's model: CasADi and numpy implementations against each other and physics."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from flightstack.abstraction import equal_arm
from flightstack.config import GRAVITY_MPS2, load_config
from flightstack.control import model_params
from flightstack.dynamics import NU, NX, DiscreteModel, casadi_rhs, numpy_rhs, numpy_rk4


@pytest.fixture(scope="module")
def params():
    return model_params(equal_arm(load_config("L3")))


def _random_state(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return np.concatenate([rng.normal(size=3), q / np.linalg.norm(q), rng.normal(size=3),
                           rng.normal(size=3)])


def test_casadi_and_numpy_dynamics_agree(params) -> None:
    x = ca.SX.sym("x", NX)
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
        xv = _random_state(rng)
        uv = rng.uniform(0, 20, size=4)
        np.testing.assert_allclose(step(xv, uv, params.vector()), numpy_rk4(xv, uv, params, 0.01),
                                   rtol=1e-10, atol=1e-12)


def test_hover_is_an_equilibrium_and_free_fall_accelerates_at_g(params) -> None:
    x = np.zeros(13)
    x[3] = 1.0
    hover = params.mass_kg * GRAVITY_MPS2 / 4
    np.testing.assert_allclose(numpy_rhs(x, np.full(4, hover), params), 0.0, atol=1e-12)
    assert numpy_rhs(x, np.zeros(4), params)[9] == pytest.approx(GRAVITY_MPS2)


def test_tilted_thrust_accelerates_sideways_as_a_rotation_predicts(params) -> None:
    """Pitch nose down by 30 degrees (FRD): thrust gains a forward (north) component."""
    from flightstack.rotations import quat_from_euler

    x = np.zeros(13)
    x[3:7] = quat_from_euler(0.0, np.radians(-30.0), 0.0)
    hover = params.mass_kg * GRAVITY_MPS2 / 4
    acc = numpy_rhs(x, np.full(4, hover), params)[7:10]
    assert acc[0] == pytest.approx(GRAVITY_MPS2 * np.sin(np.radians(30.0)), rel=1e-12)
    assert acc[2] == pytest.approx(GRAVITY_MPS2 * (1 - np.cos(np.radians(30.0))), rel=1e-12)
