"""Safety pieces one by one, each against a hand calculation: signing's new-stream rule, the ESC
message, rotor-failure detection, the degraded virtual quadrotor, the rule allocator with pinned
rotors, the unit's own descent, the descent and braking references, fault parsing, the
touchdown monitor and the simulated vehicle's offboard re-entry."""

from __future__ import annotations

import math
import socket
import struct
import time

import numpy as np
import pytest

from flightstack.control.allocation import BalancedAllocator, RuleAllocator
from flightstack.control.descent import UnitDescent
from flightstack.control.flight import ControlSpec, make_flight_controller
from flightstack.control.rotor_health import RotorHealthSettings, RotorMonitor
from flightstack.mission.faults import parse_fault, process_arguments
from flightstack.mission.missions import PEAK_OVER_MEAN_SPEED, descent
from flightstack.mission.trajectories import Braking, Circle
from flightstack.model.abstraction import AbstractionError, equal_arm, torque_profile
from flightstack.model.config import GRAVITY_MPS2, load_config
from flightstack.model.geometry import geometry
from flightstack.model.rotations import quat_from_euler
from flightstack.wire.protocol import (
    ControllerState,
    EscStatus,
    FrameDecoder,
    SignatureVerifier,
    Verdict,
    encode_controller_state,
    key_from_passphrase,
    mavlink,
    new_encoder,
    pack,
)
from sim_bridge.endpoint import UnitEndpoint
from sim_bridge.outcome import TouchdownMonitor
from tests.conftest import FixedOwnFlight

pytestmark = pytest.mark.concurrent  # judges nothing on the wall clock

KEY = key_from_passphrase("safety")

OWN = FixedOwnFlight(0.3)  # every motor at 0.3 in failsafe


def test_a_new_stream_must_start_within_a_minute_of_local_time() -> None:
    frame = pack(new_encoder(1, 1, KEY), mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3))
    now = time.time()
    assert SignatureVerifier(KEY, clock=lambda: now).check(frame) is Verdict.ACCEPTED
    # the same recording replayed two minutes later (a restarted receiver) is refused
    assert SignatureVerifier(KEY, clock=lambda: now + 120).check(frame) is Verdict.STALE_STREAM
    assert SignatureVerifier(KEY, clock=lambda: now + 50).check(frame) is Verdict.ACCEPTED
    v = SignatureVerifier(KEY, clock=lambda: now)
    v.check(frame)
    assert v.check(frame) is Verdict.REPLAYED


def test_esc_status_has_the_mavlink_layout_and_round_trips() -> None:
    mav = new_encoder(3, 1)
    msg = EscStatus(4, 123456789, [1000, 2000, -3000, 4000], [16.0, 16.1, 16.2, 16.3],
                    [1.0, 2.0, 3.0, 4.0])
    frame = pack(mav, msg)
    assert frame[7] | frame[8] << 8 | frame[9] << 16 == 291  # message id (MAVLink 2 header)
    payload = frame[10:10 + frame[1]]
    # MAVLink order: time_usec, rpm[4], voltage[4], current[4], index (57 bytes; trailing
    # zeros may be trimmed, here the index is not zero)
    expected = struct.pack("<Q4i4f4fB", 123456789, 1000, 2000, -3000, 4000, 16.0, 16.1, 16.2,
                           16.3, 1.0, 2.0, 3.0, 4.0, 4)
    assert len(expected) == 57 and payload == expected
    back = FrameDecoder().decode(frame)
    assert back is not None and back.get_type() == "ESC_STATUS"
    assert list(back.rpm) == [1000, 2000, -3000, 4000] and back.index == 4
    bad = bytearray(frame)
    bad[12] ^= 0xFF  # a payload byte: the CRC (with extra 10) no longer matches
    assert FrameDecoder().decode(bytes(bad)) is None


def test_controller_state_round_trips_and_non_finite_is_refused() -> None:
    from flightstack.wire.protocol import parse_controller_state

    st = ControllerState(42, 3.5, (1.0, 2.0, -0.1, 0.3), (30.0, 0.1, -0.2, 0.01),
                         tuple(float(i) for i in range(13)), (0.0,) * 6, 1)
    dec = FrameDecoder()
    back = parse_controller_state(dec.decode(encode_controller_state(new_encoder(250, 1), st)))
    assert back is not None and back.time_usec == 42 and back.mode == 1
    # DEBUG_FLOAT_ARRAY carries float32: about 7 significant digits
    for a, b in [(back.start, st.start), (back.wrench, st.wrench), (back.state, st.state)]:
        assert a == pytest.approx(b, rel=1e-6, abs=1e-7)
    nan_state = ControllerState(42, math.nan, st.start, st.wrench, st.state, st.disturbance, 0)
    frame = encode_controller_state(new_encoder(250, 1), nan_state)
    assert parse_controller_state(dec.decode(frame)) is None


def _rpm(speed_rps: np.ndarray) -> np.ndarray:
    return speed_rps * 60.0 / (2 * math.pi)


def test_rotor_monitor_flags_a_stuck_rotor_after_three_reports_and_no_healthy_one() -> None:
    k_f, w_max, period = 8.0 / 1000.0**2, 1000.0, 0.002
    mon = RotorMonitor(4, k_f, w_max, delay_s=0.01, tau_s=0.03, period_s=period,
                       initial_force_n=4.0, settings=RotorHealthSettings(0.2, 3, 0.05, 0.01))
    # a step of every command from 4 N to 6 N; the healthy rotors follow the same delay and
    # lag (the closed form u + (f0 - u) exp(-t / tau) after the delay), rotor 2 stays stopped
    t = 0.0
    failures = []
    for k in range(200):
        t = (k + 1) * period
        mon.commanded(t, np.full(4, 6.0))
        if (k + 1) % 5 == 0:  # an ESC report at 100 Hz
            age = max(0.0, t - 0.01)
            f = 6.0 + (4.0 - 6.0) * math.exp(-age / 0.03)
            speeds = np.sqrt(np.full(4, f) / k_f)
            speeds[2] = 0.0
            failures += mon.observe(0, _rpm(speeds), t)
    assert [f.rotor for f in failures] == [2]
    # found at the third report (30 ms): the band's lowest expected speed is at least
    # sqrt(4 N / k_f) = 707 rad/s, so a stopped rotor is 0.7 of top speed below it
    assert failures[0].time_s == pytest.approx(0.03, abs=1e-9)
    # a report far from any command is not judged
    assert mon.observe(0, _rpm(np.zeros(4)), 10.0) == []
    assert failures[0].force_n == pytest.approx(0.0)


def test_degraded_virtual_quadrotor_is_that_of_the_working_rotors() -> None:
    cfg = load_config("2x2")
    geo = geometry(cfg)
    full = equal_arm(cfg)
    assert pytest.approx(full.G_V) == equal_arm(cfg, fixed={}).G_V
    stuck = {0: 1.5, 5: 0.0}
    vq = equal_arm(cfg, fixed=stuck)
    healthy = [i for i in range(geo.n_rotors) if i not in stuck]
    # force bounds: the working rotors' bounds summed, plus the pinned forces, over four
    assert vq.f_rotor_max_n == pytest.approx((geo.f_max_n[healthy].sum() + 1.5) / 4)
    assert vq.f_rotor_min_n == pytest.approx((geo.f_min_n[healthy].sum() + 1.5) / 4)
    # the virtual rotors reproduce the working rotors' one-sided torque sums (equal forces)
    prof = torque_profile(geo.rotor_rel_m[healthy], np.ones(len(healthy)), vq.theta_z_rad)
    q = len(healthy) / 4
    virtual = torque_profile(vq.rotors_m, np.full(4, q), 0.0)
    assert virtual.x_plus == pytest.approx(prof.x_plus)
    assert virtual.y_minus == pytest.approx(prof.y_minus)
    with pytest.raises(AbstractionError):
        equal_arm(load_config("1"), fixed={0: 0.0})


def test_hover_load_is_the_weight_share_and_rises_when_a_rotor_is_pinned_at_zero() -> None:
    """Hand count: a lone unit hovers on four equal rotors, m g / 4 each. With one rotor dead
    (pinned at 0 N) no torque balance is possible about the centroid: infeasible."""

    cfg = load_config("1")
    geo = geometry(cfg)
    fc = make_flight_controller(cfg, ControlSpec(state="truth"))
    feasible, load = fc.hover_load(geo.mass_kg, geo.f_max_n)
    share = geo.mass_kg * GRAVITY_MPS2 / 4
    assert feasible and load == pytest.approx(share / float(geo.f_max_n[0]), rel=1e-6)
    fc.allocator.override_rotor(0, 0.0, 0.0)
    assert fc.hover_load(geo.mass_kg, geo.f_max_n)[0] is False
    # 2x2 with one rotor dead: feasible, and the busiest rotor carries more than a share
    cfg4 = load_config("2x2")
    geo4 = geometry(cfg4)
    fc4 = make_flight_controller(cfg4, ControlSpec(state="truth"))
    fc4.set_fixed_rotors(cfg4, {0: 0.0})
    feasible4, load4 = fc4.hover_load(geo4.mass_kg, geo4.f_max_n)
    assert feasible4 and load4 > geo4.mass_kg * GRAVITY_MPS2 / 16 / float(geo4.f_max_n[0])


def test_rule_allocator_keeps_pinned_rotors_and_spreads_the_rest() -> None:
    geo = geometry(load_config("2x2"))
    rule = RuleAllocator(geo.G_M, geo.f_min_n, geo.f_max_n)
    rule.override_rotor(3, 2.0, 2.0)
    u = np.array([50.0, 0.0, 0.0, 0.0])
    r = rule.solve(u)
    assert r.f[3] == 2.0
    # the rest of the collective on the 15 others (their roll and pitch shares only move
    # force between them)
    assert np.delete(r.f, 3).sum() == pytest.approx(48.0)
    rule.clear_overrides()
    assert rule.solve(u).f == pytest.approx(np.full(16, 50.0 / 16))
    # the balanced allocator with the same pin meets the wrench exactly (reference)
    bal = BalancedAllocator(geo.G_M, geo.f_min_n, geo.f_max_n)
    bal.override_rotor(3, 2.0, 2.0)
    rb = bal.solve(np.array([50.0, 0.3, -0.2, 0.05]))
    assert rb.feasible and rb.f[3] == pytest.approx(2.0)


def test_unit_descent_holds_its_weight_share_and_opposes_tilt() -> None:
    cfg = load_config("2x1")
    d = UnitDescent(cfg, 0)
    level = np.array([1.0, 0.0, 0.0, 0.0])
    f = d.forces(level, np.zeros(3), vz_mps=d.s.descent_mps)
    # sinking at the wanted speed, level: its share of the weight, equally on four rotors
    assert f.sum() == pytest.approx(geometry(cfg).mass_kg * GRAVITY_MPS2 / 2)
    assert np.ptp(f) == pytest.approx(0.0, abs=1e-9)
    rolled = quat_from_euler(math.radians(10), 0.0, 0.0)
    torque = d._g_unit @ d.forces(rolled, np.zeros(3), d.s.descent_mps)
    assert torque[1] < 0  # rolled right: a torque to the left
    # too slow a sink: less thrust; too fast: more
    assert d.forces(level, np.zeros(3), 0.0).sum() < f.sum() < \
        d.forces(level, np.zeros(3), 1.0).sum()
    # landed: having sunk, then still for landed_s
    t = 0.0
    d.commands(t, level, np.zeros(3), 0.5)
    while t < 0.6:
        t += 0.01
        out = d.commands(t, level, np.zeros(3), 0.0)
    assert d.landed and out == (0.0, 0.0, 0.0, 0.0)


def test_descent_reference_brakes_then_sinks_no_faster_than_asked() -> None:
    traj = descent(np.array([1.0, 2.0, -1.5]), -0.1, 0.3, speed_mps=0.5,
                   velocity=np.array([1.0, 0.0, 0.2]))
    start = traj.flat(0.0)
    assert start.p == pytest.approx([1.0, 2.0, -1.5])
    assert start.v[:2] == pytest.approx([1.0, 0.0])  # no jump in the horizontal velocity
    ts = np.linspace(0, traj.duration_s, 2000)
    vz = np.array([traj.flat(t).v[2] for t in ts])
    assert vz.max() == pytest.approx(0.5, rel=1e-3)  # the minimum-snap peak is 35/16 the mean
    end = traj.flat(traj.duration_s)
    assert end.p[2] == pytest.approx(-0.1 + 0.03)
    # braked to rest after 2.5 s, half the initial speed times the braking time further on
    assert end.p[0] == pytest.approx(1.0 + 1.0 * 2.5 / 2)
    assert PEAK_OVER_MEAN_SPEED == 35 / 16
    b = Braking([0, 0, 0], [2.0, 0, 0], 1.0)
    assert b.flat(0.0).a == pytest.approx(np.zeros(3))
    assert b.flat(1.0).v == pytest.approx(np.zeros(3))


def test_fault_specs_are_checked_and_routed_to_the_process_that_injects_them() -> None:
    f = parse_fault("rotor@8:0,1", 2)
    assert (f.kind, f.time_s, f.args) == ("rotor", 8.0, (0.0, 1.0))
    for bad, word in [("spin@3", "unknown kind"), ("rotor@8:2,1", "unit must be"),
                      ("rotor@8:0,5", "motor must be"), ("leader-kill", "time"),
                      ("mocap-loss@1:-2", "positive"), ("rotor@8:0,1,2", "fraction")]:
        with pytest.raises(ValueError, match=word):
            parse_fault(bad, 2)
    args = process_arguments([parse_fault(s, 2) for s in (
        "rotor@8:1,3,0.5", "leader-kill@9", "follower-kill@4:1", "mocap-loss@5:2",
        "link-burst@6:0.5,0", "link-stall@7:0.2")], 2)
    assert args["sim"] == ["--fault", "1:3:8:0.5", "--mocap-loss", "5,2"]
    assert args["leader"] == ["--exit-at", "9"]
    assert args["follower0"] == ["--link-burst", "6,0.5", "--link-stall", "7,0.2"]
    assert args["follower1"] == ["--exit-at", "4", "--link-stall", "7,0.2"]


def test_touchdown_speed_is_the_mean_over_the_last_tenth_of_a_second() -> None:
    mon = TouchdownMonitor(ground_z_m=0.0)
    q = np.array([1.0, 0.0, 0.0, 0.0])
    t, z = 0.0, -1.0
    while not mon.touchdowns:
        mon.observe(t, np.array([0.3 * t, 0.0, z]), q, True)
        t += 0.002
        z += 0.6 * 0.002  # sinking at 0.6 m/s, drifting at 0.3 m/s
    td = mon.touchdowns[0]
    assert td["vertical_mps"] == pytest.approx(0.6, rel=1e-6)
    assert td["speed_mps"] == pytest.approx(math.hypot(0.6, 0.3), rel=1e-6)


def test_the_truths_crash_judge_flip_and_impact_but_not_a_landing() -> None:
    """A landing at 0.6 m/s is no crash; a body dropped from 0.5 m (free fall: sqrt(2 g h) =
    3.13 m/s at the ground) is, at its touchdown; a roll past 90 deg is, at the first sample
    beyond it."""
    level = np.array([1.0, 0.0, 0.0, 0.0])

    def descend(mon: TouchdownMonitor, z0: float, speed_of) -> None:
        t, z = 0.0, z0
        while not mon.touchdowns:
            mon.observe(t, np.array([0.0, 0.0, z]), level, True)
            t += 0.002
            z += speed_of(t) * 0.002

    landing = TouchdownMonitor(ground_z_m=0.0)
    descend(landing, -1.0, lambda t: 0.6)
    assert not landing.report()["crashed"] and landing.crash == ""
    drop = TouchdownMonitor(ground_z_m=0.0)
    descend(drop, -0.5, lambda t: 9.80665 * t)
    assert drop.touchdowns[0]["speed_mps"] > 2.0  # the mean over the last 0.1 s: ~2.6 m/s
    assert drop.report()["crashed"] and drop.crash.startswith("hit the ground at ")
    roll = TouchdownMonitor(ground_z_m=0.0)
    for k in range(100):  # 2 deg per sample at 1.5 m
        roll.observe(k * 0.002, np.array([0.0, 0.0, -1.5]), quat_from_euler(
            math.radians(2.0 * k), 0.0, 0.0), True)
    assert roll.crash == f"flipped over at t = {46 * 0.002:.2f} s"  # 92 deg is the first > 90


def test_simulated_vehicle_returns_from_failsafe_when_commands_come_back() -> None:
    ep = UnitEndpoint(0, 1, ("127.0.0.1", 0), ("127.0.0.1", 9), 0.5)
    try:
        st = ep.status
        st.armed, st.main_mode = True, 6
        st.controls, st.last_command_sim_s, st.offboard_since_s = (0.5,) * 4, 0.0, 0.0
        assert ep.motor_commands(0.4, OWN) == (0.5,) * 4
        assert ep.motor_commands(0.6, OWN) == (0.3,) * 4 and st.failsafe
        st.controls, st.last_command_sim_s = (0.6,) * 4, 1.0  # a valid command again
        assert ep.motor_commands(1.0, OWN) == (0.6,) * 4
        assert not st.failsafe and st.offboard and st.counters["failsafe_left"] == 1
    finally:
        ep.close()


def test_mocap_bridge_sends_signed_ned_poses_from_the_mock_system() -> None:
    from flightstack.wire.protocol import FrameDecoder as Decoder
    from mocap.bridge import BridgeOptions, flu_to_ned, run_bridge

    # z up to NED: (x, y, z) -> (x, -y, -z); a yaw of +30 deg (left, z up) is -30 deg in NED
    c, s = math.cos(math.radians(15)), math.sin(math.radians(15))
    p, q = flu_to_ned(np.array([1.0, 2.0, 3.0]), np.array([c, 0.0, 0.0, s]))
    assert p == pytest.approx([1.0, -2.0, -3.0]) and q == pytest.approx([c, 0.0, 0.0, -s])
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx:
        rx.bind(("127.0.0.1", 0))
        rx.settimeout(2.0)
        counts = run_bridge(BridgeOptions(
            "mock", "body", KEY, peers=(("127.0.0.1", rx.getsockname()[1]),),
            mock_bodies="body(1,2,3,1,0,0,0)", duration_s=0.3))
        assert counts["sent"] > 0 and counts["missing_body"] == 0
        data = rx.recv(65535)
    msg = Decoder().decode(data)
    assert msg.get_type() == "ODOMETRY" and msg.get_srcSystem() == 200
    assert (msg.x, msg.y, msg.z) == pytest.approx((1.0, -2.0, -3.0))
    assert math.isnan(msg.vx)  # pose only, as the simulator's motion capture
    assert SignatureVerifier(KEY).check(data) is Verdict.ACCEPTED


def test_a_new_virtual_quadrotor_carries_the_last_command_over_as_the_same_wrench() -> None:
    """3x1 losing the four rotors of an end unit: the virtual quadrotor of the other eight is
    turned by 35 deg and has another `G_V`. The solver's last command (and its iterate) are
    re-expressed in the new virtual rotors so that they are the same wrench (hand check:
    ``blockdiag(1, Rz) G_V f`` plus the pinned rotors' part beyond their credited thrust,
    before and after); read unchanged in the new rotors they would be another wrench (the
    check that this test can fail)."""
    cfg = load_config("3x1")
    fc = make_flight_controller(cfg, ControlSpec(state="truth"))
    ctrl = fc.controller
    traj = Circle([0.0, 0.0, -1.5], 1.5, 1.0, laps=1)
    x = np.r_[1.5, 0.1, -1.45, 1.0, 0.0, 0.0, 0.0, 0.3, 0.9, 0.0, 0.0, 0.0, 0.0]
    for k in range(5):
        ctrl.update(0.5 + 0.002 * k, x, traj)

    def wrench_of(forces: np.ndarray) -> np.ndarray:
        c, s = math.cos(ctrl.vq.theta_z_rad), math.sin(ctrl.vq.theta_z_rad)
        turn = np.eye(4)
        turn[1:3, 1:3] = [[c, -s], [s, c]]
        return turn @ ctrl.params.G_V @ forces + ctrl.vq.fixed_wrench

    last = ctrl.apc.last_forces
    before = wrench_of(last)
    us_before = np.array([wrench_of(u) for u in ctrl.apc.us.T])
    vq = fc.set_fixed_rotors(cfg, dict.fromkeys(range(4), 3.4))
    assert math.degrees(vq.theta_z_rad) == pytest.approx(34.6, abs=0.5)  # measured 34.63
    assert np.allclose(wrench_of(ctrl.apc.last_forces), before, atol=1e-9)
    assert np.allclose([wrench_of(u) for u in ctrl.apc.us.T], us_before, atol=1e-9)
    assert not np.allclose(wrench_of(last), before, atol=0.1)  # the old forces in new rotors
