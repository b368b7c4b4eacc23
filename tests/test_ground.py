"""On the landing gear: the level-holding wrench against a hand calculation, and the
estimator's grounded model (the ground pushes, never pulls; nothing learnt on the gear) against
simulated truths with closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightstack.control.estimation import StateEstimator
from flightstack.control.ground import GroundSettings, level_wrench
from flightstack.model.config import GRAVITY_MPS2, load_config
from flightstack.model.geometry import geometry
from sim_bridge.plant import MocapModel, MotionCapture
from tests.test_estimation import LEVEL, PERIOD_S, _fly

pytestmark = pytest.mark.concurrent  # judges nothing on the wall clock


def test_the_level_wrench_turns_the_body_upright_and_damps_its_rates() -> None:
    """Rolled 2 deg with rates (0.1, -0.2, 0.3) rad/s: alpha = -kp sin(roll) - kd w about x,
    -kd w about y and z, kp = 20^2 = 400, kd = 2 0.9 20 = 36; times a diagonal inertia."""
    s = GroundSettings()
    roll = math.radians(2.0)
    x = np.zeros(13)
    x[3:7] = (math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0)
    x[10:13] = (0.1, -0.2, 0.3)
    inertia = np.diag([0.1, 0.2, 0.3])
    out = level_wrench(25.0, x, inertia, s, np.zeros(4))
    np.testing.assert_allclose(out, [25.0, 0.1 * (-400 * math.sin(roll) - 36 * 0.1),
                                     0.2 * (36 * 0.2), 0.3 * (-36 * 0.3)], rtol=1e-12)
    # pitched nose up 3 deg, still: a pitch-down moment, -J_yy kp sin(pitch)
    pitch = math.radians(3.0)
    x[3:7] = (math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0)
    x[10:13] = 0.0
    out = level_wrench(25.0, x, inertia, s, np.zeros(4))
    np.testing.assert_allclose(out[1:4], [0.0, -0.2 * 400 * math.sin(pitch), 0.0], atol=1e-12)


@pytest.fixture(scope="module")
def body():
    geo = geometry(load_config("2x1"))
    return geo.mass_kg, geo.inertia_kgm2


def test_on_the_gear_nothing_is_learnt_that_the_ground_holds(body) -> None:
    """Standing still on the gear at half the hover thrust and a moment the stance holds: the
    grounded estimate stays where the body is with its disturbances near zero; flown as free
    (the model told nothing of the ground), the same samples teach it the ground's push, half
    the weight upward, and the gear's torque, -M."""
    mass, inertia = body
    ground = np.array([0.0, 0.0, -0.1])
    moment = np.array([0.2, -0.1, 0.05])
    wrench = np.array([0.5 * mass * GRAVITY_MPS2, *moment])
    learnt = {}
    for grounded in (True, False):
        est = StateEstimator(mass, inertia, PERIOD_S)
        est.initialise(0.0, ground, LEVEL)
        est.grounded = grounded
        mc = MotionCapture(MocapModel(dropouts_per_s=0.0), seed=4)
        track = _fly(est, mc, lambda t: (ground, LEVEL), 5.0, wrench)
        late = [(x, dist) for t, _, _, x, dist in track if t > 3.0]
        learnt[grounded] = np.mean([dist for _, dist in late], axis=0)
        if grounded:
            err = max(np.linalg.norm(x[0:3] - ground) for x, _ in late)
            assert err < 2e-3  # the sensor's 0.5 mm noise, filtered: measured at most 0.92 mm
    weight_half = 0.5 * mass * GRAVITY_MPS2
    # grounded: what a correction puts into the disturbances is forgotten at the next period
    # (measured 4e-6 N and 1e-5 N m on average); free: the ground's push and torque (measured
    # 15.199 of 15.200 N, and -M to 1 %)
    assert np.linalg.norm(learnt[True][0:3]) < 0.01 * weight_half
    assert np.linalg.norm(learnt[True][3:6]) < 0.01 * np.linalg.norm(moment)
    np.testing.assert_allclose(learnt[False][0:3], [0.0, 0.0, -weight_half],
                               atol=0.05 * weight_half)
    np.testing.assert_allclose(learnt[False][3:6], -moment, atol=0.05 * np.linalg.norm(moment))


def test_on_the_gear_a_thrust_above_the_weight_still_lifts_the_estimate(body) -> None:
    """The ground pushes, never pulls: at 1.2 times the hover thrust the grounded model
    predicts the climb the truth flies, z = z0 - a t^2 / 2 with a = 0.2 g (no sample is needed
    for it), so lift-off is seen as it happens; its speed after 1 s is a t = 1.96 m/s."""
    mass, inertia = body
    a = 0.2 * GRAVITY_MPS2
    z0 = np.array([0.0, 0.0, -0.1])
    est = StateEstimator(mass, inertia, PERIOD_S)
    est.initialise(0.0, z0, LEVEL)
    est.grounded = True
    mc = MotionCapture(MocapModel(dropouts_per_s=0.0), seed=5)
    track = _fly(est, mc, lambda t: (z0 - np.array([0.0, 0.0, 0.5 * a * t * t]), LEVEL), 1.0,
                 np.array([1.2 * mass * GRAVITY_MPS2, 0.0, 0.0, 0.0]))
    t, e, p, x, _ = track[-1]
    assert t == pytest.approx(1.0)
    assert -x[9] == pytest.approx(a * t, rel=0.01)
    assert np.linalg.norm(e - p) < 1e-3
