"""Trajectories: flatness against numerical differentiation, waypoints, the agile pitch, and
the feasibility check."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightstack.mission.trajectories import (
    Circle,
    FigureEight,
    MinimumSnap,
    ReferenceTable,
    TrajectoryInfeasible,
    agile_dash,
    check_feasible,
    named,
    reference,
)
from flightstack.model.abstraction import equal_arm
from flightstack.model.config import GRAVITY_MPS2, load_config
from flightstack.model.rotations import (
    euler_from_quat,
    quat_conjugate,
    quat_multiply,
    rotation_matrix,
)

pytestmark = pytest.mark.concurrent  # judges nothing on the wall clock

MASS = 3.1


def numeric_rates(traj, t: float, h: float = 1e-6) -> np.ndarray:
    q = reference(traj.flat(t), MASS).q
    dq = (reference(traj.flat(t + h), MASS).q - reference(traj.flat(t - h), MASS).q) / (2 * h)
    return 2 * quat_multiply(quat_conjugate(q), dq)[1:]


@pytest.mark.parametrize("traj", [
    Circle([0, 0, -1.5], 1.5, 1.0, laps=1),
    FigureEight([0, 0, -1.5], 2.0, 1.5, yaw_mode="tangent"),
    agile_dash([0, 0, -2.0]),
    MinimumSnap([[0, 0, -1], [2, 1, -1.5], [4, 0, -1]], 1.0),
])
def test_flatness_matches_numerical_derivatives(traj) -> None:
    for t in np.linspace(0.1, traj.duration_s - 0.1, 7):
        flat = traj.flat(t)
        h = 1e-5
        np.testing.assert_allclose(flat.v, (traj.flat(t + h).p - traj.flat(t - h).p) / (2 * h),
                                   atol=1e-6)
        np.testing.assert_allclose(flat.a, (traj.flat(t + h).v - traj.flat(t - h).v) / (2 * h),
                                   atol=1e-5)
        ref = reference(flat, MASS)
        np.testing.assert_allclose(ref.w, numeric_rates(traj, t), atol=1e-5)
        # Newton: thrust along body -z plus gravity gives the reference acceleration
        acc = rotation_matrix(ref.q) @ np.array([0, 0, -ref.thrust_n / MASS]) \
            + np.array([0, 0, GRAVITY_MPS2])
        np.testing.assert_allclose(acc, flat.a, atol=1e-9)
        assert euler_from_quat(ref.q)[2] == pytest.approx(flat.yaw, abs=1e-9)


def test_circle_speed_radius_and_closure() -> None:
    c = Circle([1.0, 2.0, -1.5], radius_m=1.5, speed_mps=1.0, laps=2)
    mid = c.duration_s / 2
    assert np.linalg.norm(c.flat(mid).v) == pytest.approx(1.0, rel=1e-9)
    centre = np.array([1.0 - 1.5, 2.0, -1.5])
    for t in np.linspace(0, c.duration_s, 50):
        assert np.linalg.norm(c.flat(t).p - centre) == pytest.approx(1.5, abs=1e-9)
    np.testing.assert_allclose(c.flat(c.duration_s).p, [1.0, 2.0, -1.5], atol=1e-9)
    np.testing.assert_allclose(c.flat(0.0).v, 0.0, atol=1e-12)  # smooth start from hover
    # 2 laps of 2 pi 1.5 m at 1 m/s, plus half of each 2 s ramp
    assert c.duration_s == pytest.approx(2 * 2 * math.pi * 1.5 / 1.0 + 2.0)


def test_minimum_snap_passes_its_waypoints_at_rest_ends_and_is_smooth() -> None:
    w = [[0, 0, -1], [2, 1, -1.5], [4, 0, -1], [5, 2, -2]]
    ms = MinimumSnap(w, 1.2)
    for k, t in enumerate([*ms.t_start, ms.duration_s]):
        np.testing.assert_allclose(ms.flat(t).p, w[k], atol=1e-8)
    for t in (0.0, ms.duration_s):
        f = ms.flat(t)
        np.testing.assert_allclose(np.concatenate([f.v, f.a, f.j]), 0.0, atol=1e-8)
    for t in ms.t_start[1:]:
        a, b = ms.flat(t - 1e-9), ms.flat(t + 1e-9)
        np.testing.assert_allclose(a.a, b.a, atol=1e-6)
        np.testing.assert_allclose(a.j, b.j, atol=1e-5)


def test_rest_to_rest_minimum_snap_is_the_closed_form_septic_and_beats_a_nonic() -> None:
    """Two waypoints at rest (v = a = j = 0 at both ends): the optimum is known in closed form,
    ``D (35 x^4 - 84 x^5 + 70 x^6 - 20 x^7)``; a nonic smoothstep meeting the same conditions
    must have more snap."""
    dist, dur = 3.0, 2.0
    ms = MinimumSnap([[0, 0, 0], [dist, 0, 0]], durations_s=[dur])
    xs = np.linspace(0, 1, 2001)
    ours = np.array([ms.flat(x * dur).p[0] for x in xs])
    septic = dist * (35 * xs**4 - 84 * xs**5 + 70 * xs**6 - 20 * xs**7)
    np.testing.assert_allclose(ours, septic, atol=1e-9)

    def snap_energy(coeffs: np.ndarray) -> float:  # integral of (d4/dt4)^2 for p(x), x = t/T
        snap = np.polyval(np.polyder(coeffs[::-1], 4), xs) * dist / dur**4
        return float(np.trapezoid(snap**2, xs * dur))

    septic_c = np.array([0, 0, 0, 0, 35, -84, 70, -20], dtype=float)
    nonic_c = np.array([0, 0, 0, 0, 0, 126, -420, 540, -315, 70], dtype=float)
    assert snap_energy(septic_c) < snap_energy(nonic_c)


def test_agile_dash_reaches_the_target_pitch_at_the_peak_speed() -> None:
    dash = agile_dash([0, 0, -2.0], peak_speed_mps=4.0, target_pitch_deg=40.0)
    ts = np.linspace(0, dash.duration_s, 3001)
    pitches = [math.degrees(euler_from_quat(reference(dash.flat(t), MASS).q)[1]) for t in ts]
    speeds = [np.linalg.norm(dash.flat(t).v) for t in ts]
    assert min(pitches) == pytest.approx(-40.0, abs=0.05)  # nose down to accelerate (FRD)
    assert max(pitches) == pytest.approx(40.0, abs=0.05)  # nose up to brake
    assert max(speeds) == pytest.approx(4.0, rel=1e-3)


def test_infeasible_trajectory_is_refused_with_time_and_reason() -> None:
    vq = equal_arm(load_config("2x1"))
    fast = Circle([0, 0, -1.5], radius_m=0.5, speed_mps=6.0, laps=1)  # 72 m/s^2 centripetal
    with pytest.raises(TrajectoryInfeasible, match=r"at t = .* s the trajectory needs thrust"):
        check_feasible(fast, vq.mass_kg, vq.inertia_virtual_kgm2, vq.G_V, vq.f_rotor_min_n,
                       vq.f_rotor_max_n)
    check_feasible(named("circle", [0, 0, -1.5]), vq.mass_kg, vq.inertia_virtual_kgm2, vq.G_V,
                   vq.f_rotor_min_n, vq.f_rotor_max_n)


def test_reference_table_interpolates_the_reference() -> None:
    c = Circle([0, 0, -1.5], 1.5, 1.0)
    table = ReferenceTable(c, MASS)
    times = np.array([0.0, 1.234, 5.0, c.duration_s])
    got = table.at(times)
    for t, row in zip(times, got, strict=True):
        exact = reference(c.flat(t), MASS).state()
        np.testing.assert_allclose(row[0:3], exact[0:3], atol=1e-5)  # 5 ms grid, 1 m/s
        assert abs(abs(row[3:7] @ exact[3:7]) - 1.0) < 1e-8


def test_reference_table_filled_piece_by_piece_keeps_one_quaternion_hemisphere() -> None:
    """The yaw of a tangent-yaw circle turns through +-180 deg twice; the table, filled in
    uneven pieces as a control loop fills it, holds each row's attitude (to its sign) and never
    flips between neighbours, so interpolating between two rows is meaningful."""
    c = Circle([0, 0, -1.5], 1.0, 1.5, laps=2, yaw_mode="tangent")
    table = ReferenceTable(c, MASS)
    t = 0.0
    while t < c.duration_s:
        table.fill_to(t)
        t += 0.037 if t < 3.0 else 0.61  # rows one at a time, then many at once
    table.fill_to(c.duration_s)
    q = table.states[:table.filled, 3:7]
    assert np.all(np.einsum("ij,ij->i", q[1:], q[:-1]) > 0.99)  # 5 ms apart: nearly equal
    for i in range(0, table.filled - 2, 97):
        exact = reference(c.flat(table.times[i]), MASS).state()
        assert abs(abs(q[i] @ exact[3:7]) - 1.0) < 1e-12
        np.testing.assert_allclose(table.states[i, 0:3], exact[0:3], atol=1e-12)
    yaw = np.unwrap([c.flat(x).yaw for x in np.linspace(0.0, c.duration_s, 400)])
    assert yaw.max() - yaw.min() > 3 * np.pi  # the case is the one described: yaw wraps
