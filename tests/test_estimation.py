"""The state estimator against simulated truths with closed forms: a body under an unknown
constant force (its trajectory is a parabola), a body held still against a known moment, and
samples it must refuse."""

from __future__ import annotations

import numpy as np
import pytest

from flightstack.control.estimation import EstimatorSettings, StateEstimator
from flightstack.model.config import GRAVITY_MPS2, load_config
from flightstack.model.geometry import geometry
from sim_bridge.plant import MocapModel, MotionCapture

pytestmark = pytest.mark.concurrent  # judges nothing on the wall clock

PERIOD_S = 0.002
LEVEL = np.array([1.0, 0.0, 0.0, 0.0])


@pytest.fixture(scope="module")
def body():
    geo = geometry(load_config("2x1"))
    return geo.mass_kg, geo.inertia_kgm2


def _fly(est: StateEstimator, mc: MotionCapture, truth, seconds: float, wrench: np.ndarray,
         gyro=None) -> list[tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Run the estimator at the control rate on delayed samples of ``truth(t) -> (p, q)``;
    returns (t, estimated position, true position, estimated state, disturbance force and
    torque) at every step."""
    out = []
    for k in range(1, round(seconds / PERIOD_S) + 1):
        est.predict(wrench)
        t = k * PERIOD_S
        for sub in (0.001, 0.002):  # the simulator's 1 ms steps inside the period
            p, q = truth(t - PERIOD_S + sub)
            mc.observe(t - PERIOD_S + sub, p, q)
        for s in mc.deliver(t):
            est.correct_pose(s.t_s, s.position_m, s.quaternion)
        if gyro is not None:
            est.correct_gyro(gyro(t))
        x = est.state()
        out.append((t, x[0:3], truth(t)[0], x,
                    np.concatenate([est.disturbance_force_n, est.disturbance_torque_nm])))
    return out


def test_an_unknown_constant_force_is_found_and_the_latency_compensated(body) -> None:
    """Hover thrust cancels gravity; an unknown 1.2 N force remains, so the truth is the parabola
    p0 + v0 t + d t^2 / (2 m). Over the last 10 s of 20 the estimated force is within 3 % of it
    on average, and the present position (motion capture 8 ms late, 120 Hz, 0.5 mm noise) is
    within 1 mm on average (measured 0.56 mm), where the newest sample alone is 12 mm behind."""
    mass, inertia = body
    d = np.array([1.0, -0.5, 0.4])
    v0 = np.array([1.0, 0.0, 0.0])

    def truth(t: float):
        return v0 * t + 0.5 * d / mass * t * t + np.array([0.0, 0.0, -1.5]), LEVEL

    # the filter told the sensor's own noise (no inflation): its innovations are then
    # consistent with it (the NIS check below)
    est = StateEstimator(mass, inertia, PERIOD_S, EstimatorSettings(position_noise_inflation=1.0))
    est.initialise(0.0, *truth(0.0))
    est.lin[:, 1] = v0  # it starts knowing the speed, not the force
    mc = MotionCapture(MocapModel(dropouts_per_s=0.0), seed=1)
    hover = np.array([mass * GRAVITY_MPS2, 0.0, 0.0, 0.0])
    track = _fly(est, mc, truth, 20.0, hover)
    force = np.mean([dist[0:3] for t, *_, dist in track if t > 10.0], axis=0)
    np.testing.assert_allclose(force, d, atol=0.03 * np.linalg.norm(d))
    late = [np.linalg.norm(e - p) for t, e, p, *_ in track if t > 10.0]
    assert np.mean(late) < 1e-3
    speed = np.linalg.norm(v0 + d / mass * 15.0)
    assert speed * (0.008 + 0.5 / 120) > 0.012  # what the newest sample alone would be off by
    h = est.health()
    assert h.refused_gate == 0 and h.refused_time == 0 and h.accepted > 2300
    assert 1.5 < h.nis_mean < 6.0  # consistent: three axes of attitude and position, about 3


def test_a_torque_the_body_does_not_show_is_a_disturbance_and_the_gyro_bias_is_learnt(body
                                                                                     ) -> None:
    """The body stays level and still while the believed moment is M: the external torque is
    -M. The gyros read the true rates (zero) plus a bias: it is estimated from motion capture."""
    mass, inertia = body
    moment = np.array([0.2, -0.1, 0.05])
    bias = np.array([0.008, -0.005, 0.01])
    est = StateEstimator(mass, inertia, PERIOD_S)
    est.initialise(0.0, np.array([0.0, 0.0, -1.5]), LEVEL)
    mc = MotionCapture(MocapModel(dropouts_per_s=0.0), seed=2)
    rng = np.random.default_rng(3)
    track = _fly(est, mc, lambda t: (np.array([0.0, 0.0, -1.5]), LEVEL), 30.0,
                 np.array([mass * GRAVITY_MPS2, *moment]),
                 gyro=lambda t: bias + 0.004 * rng.standard_normal(3))
    last = [(x, dist) for t, _, _, x, dist in track if t > 20.0]
    torque = np.mean([dist[3:6] for _, dist in last], axis=0)
    np.testing.assert_allclose(torque, -moment, atol=0.1 * np.linalg.norm(moment))
    np.testing.assert_allclose(est.gyro_bias_rps, bias, atol=0.001)
    rates = np.mean([x[10:13] for x, _ in last], axis=0)
    assert np.abs(rates).max() < 0.001  # the bias is not taken for motion


def test_implausible_samples_are_refused_and_counted(body) -> None:
    mass, inertia = body
    est = StateEstimator(mass, inertia, PERIOD_S)
    p0 = np.array([0.0, 0.0, -1.5])
    est.initialise(0.0, p0, LEVEL)
    mc = MotionCapture(MocapModel(dropouts_per_s=0.0), seed=5)
    hover = np.array([mass * GRAVITY_MPS2, 0.0, 0.0, 0.0])
    _fly(est, mc, lambda t: (p0, LEVEL), 2.0, hover)
    before = est.state()
    t_now = est.t_s
    assert not est.correct_pose(t_now - 0.008, p0 + np.array([0.5, 0.0, 0.0]), LEVEL)  # jump
    assert not est.correct_pose(t_now + 1.0, p0, LEVEL)  # a second into the future
    assert not est.correct_pose(t_now - 0.008, np.array([np.nan, 0.0, 0.0]), LEVEL)
    h = est.health()
    assert (h.refused_gate, h.refused_time) == (2, 1)
    np.testing.assert_array_equal(est.state(), before)  # nothing refused moved the estimate
    for _ in range(150):  # 0.3 s without samples
        est.predict(hover)
    assert est.health().since_last_s == pytest.approx(0.3 + 0.008, abs=0.01)


def test_the_units_gyros_cut_the_rate_estimates_noise_against_the_truth(body) -> None:
    """A roll swing theta = 0.3 sin(pi t) about a principal axis (closed form: rates theta' and
    moment I theta'', no gyroscopic term) with the moment known. From motion capture alone (120
    Hz, 8 ms late) the body rates are a differentiated pose: measured 0.033 rad/s RMS error over
    the last 10 s of 20. With the two units' gyros fused one by one as the leader does (250 Hz,
    0.0054 rad/s noise each, a bias of a few mrad/s each): 0.0036 rad/s, about the averaged
    gyros' own white noise (0.0054 / sqrt 2 = 0.0038). Bounds: 5x apart, and with gyros within
    a third over that noise."""
    mass, inertia = body
    amp, omega = 0.3, np.pi

    def truth(t: float):
        th = amp * np.sin(omega * t)
        return np.array([0.0, 0.0, -1.5]), np.array([np.cos(th / 2), np.sin(th / 2), 0.0, 0.0])

    def rate(t: float) -> np.ndarray:
        return np.array([amp * omega * np.cos(omega * t), 0.0, 0.0])

    noise = 3.394e-4 * np.sqrt(250.0)  # the realistic plant's IMU, per unit and sample
    bias = np.array([[0.003, -0.002, 0.004], [-0.001, 0.003, 0.002]])
    rms = {}
    for with_gyros in (False, True):
        est = StateEstimator(mass, inertia, PERIOD_S)
        est.initialise(0.0, *truth(0.0))
        mc = MotionCapture(MocapModel(dropouts_per_s=0.0), seed=4)
        rng = np.random.default_rng(5)
        errors = []
        for k in range(1, 10001):
            t = k * PERIOD_S
            alpha = -amp * omega**2 * np.sin(omega * (t - PERIOD_S))
            est.predict(np.array([mass * GRAVITY_MPS2, inertia[0, 0] * alpha, 0.0, 0.0]))
            for sub in (0.001, 0.002):
                mc.observe(t - PERIOD_S + sub, *truth(t - PERIOD_S + sub))
            for s in mc.deliver(t):
                est.correct_pose(s.t_s, s.position_m, s.quaternion)
            if with_gyros and k % 2 == 0:  # 250 Hz
                for b in bias:
                    est.correct_gyro(rate(t) + b + noise * rng.standard_normal(3), noise)
            if t > 10.0:
                errors.append(est.state()[10:13] - rate(t))
        rms[with_gyros] = float(np.sqrt(np.mean(np.square(errors))))
    assert rms[False] > 0.02  # poses alone: 0.033 measured
    assert rms[True] < 1.33 * noise / np.sqrt(2)
    assert rms[False] > 5 * rms[True]
