"""SITL-free integration tests: real processes (simulator, followers, leader) over UDP."""

from __future__ import annotations

import json
import os
import secrets
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from flightstack.records.tables import read_series
from flightstack.wire.protocol import MotorCommand, encode_motor_command, mavlink, new_encoder
from tests.conftest import REPO, Proc, free_udp_base, judge_real_time, run_mars

PY = sys.executable


def _base() -> int:
    """A base port whose whole plan (base-20 .. base+140) is free."""
    b = free_udp_base(170, lo=21000, hi=60000)
    return b + 20


@pytest.fixture(scope="module")
def lockstep_flight(tmp_path_factory):
    log = tmp_path_factory.mktemp("fly") / "flight.rrd"
    r = run_mars("fly", "2x1", "--lockstep", "--laps", "1", "--base-port", str(_base()),
                 "--log", str(log), "--json", timeout_s=240)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout), log


# measured on this machine: lockstep 1 lap on the realistic plant (the default; 2026-12-15) mean
# 4.75 mm on the simulator's truth; MAVSDK real time 0.25 lap on the ideal plant (2026-12-14)
# mean 1.76e-4 to 1.81e-4 m over three runs. Bounds are three times those.
LOCKSTEP_MEAN_M = 4.75e-3
MAVSDK_MEAN_M = 1.81e-4
# Tracking is judged only when the leader held its rate: 0.3-2.6 % of periods missed on
# 2026-12-14; on 2026-12-15 the same machine type missed 13-57 % in 6 of 9 flights, old code and
# new alike, and the assembly then strays by metres. What the backend owns (arming, offboard,
# every forwarded command applied by the vehicle) is checked in every flight.
REAL_TIME_HELD_PCT = 5.0


@pytest.mark.concurrent  # lockstep or in process: no wall-clock judgement
def test_lockstep_circle_tracks_within_three_times_the_measured_error(lockstep_flight) -> None:
    summary, log = lockstep_flight
    for key in ("mean_position_error_m", "max_position_error_m", "max_attitude_error_deg",
                "control_rate_hz", "deadline_misses", "link", "log"):
        assert key in summary
    assert summary["profile"] == "realistic"
    # judged on the simulator's truth (its recording against the leader's reference); the
    # leader's own account (its estimate) agrees within a millimetre (measured 0.02 mm apart)
    truth = summary["truth"]
    assert truth["mean_position_error_m"] <= 3 * LOCKSTEP_MEAN_M
    assert abs(truth["mean_position_error_m"] - summary["mean_position_error_m"]) < 1e-3
    assert truth["samples"] > 0.95 * 500 * 2 * 3.14159 * 1.5  # one lap at 1 m/s, 500 Hz
    # the take-off on the truth (spool-up, the thrust ramp, lift-off): 0.56 to 2.30 deg (median
    # 0.84) over 50 lockstep take-offs (2x1, 2x2, 3x1, L4, T4 x ten seeds, hover missions,
    # 2026-12-18), 0.86-2.43 deg over ten real-time ones; the bound is 5 deg. Over the whole
    # flight the circle's own bank (6.2 deg at 1 m/s on 1.5 m) comes on top
    assert truth["takeoff_max_tilt_deg"] <= 5.0
    assert truth["max_tilt_deg"] < 10.0
    # one step per simulator period, stamped on the simulator's clock in the recording; the
    # rate reported is the wall clock's (what the processes managed together), at least the
    # steps over the whole run's wall time, which is longer than the loop's
    stamps = next(x.time_s for x in read_series([log])[0] if x.entity == "/timing/apc_ms")
    np.testing.assert_allclose(np.diff(stamps), 0.002, atol=1e-6)
    assert len(stamps) / summary["wall_s"] <= summary["control_rate_hz"]
    link = summary["link"]
    assert link["sent"] > 0 and link["delivered"] > 0 and link["refused"] == 0
    # every command is accounted for; at most a few periods' worth are still in flight at the end
    in_flight = link["sent"] - link["delivered"] - link["superseded"] - link["dropped"]
    assert 0 <= in_flight <= 2 * 10  # 2 units x (12 ms max delay / 2 ms period + margin)
    assert 9.0 < link["mean_delay_ms"] < 11.0  # 10 ms delay, 2 ms jitter


def test_mavsdk_vehicle_backend_flies_in_real_time(tmp_path) -> None:
    """Followers reach their simulated units through MAVSDK 4.x (arm, offboard, 500 Hz setpoints).

    What counts is what the simulated vehicles applied (the simulator's own counters), not what
    the followers say they sent; and a backend that delivered a fraction of the setpoints could
    not hold the assembly within a fraction of a millimetre of a moving reference.
    """
    r = run_mars("fly", "2x1", "--vehicle", "mavsdk", "--laps", "0.25", "--profile", "ideal",
                 "--base-port", str(_base()), "--log", str(tmp_path / "f.rrd"), "--json",
                 timeout_s=240)
    assert r.returncode in (0, 1), r.stderr[-3000:]  # 1: flown to the end, not completed
    summary = json.loads(r.stdout)
    assert [f["vehicle"].split(":")[0] for f in summary["followers"]] == ["mavsdk", "mavsdk"]
    why = {k: summary.get(k) for k in ("outcome", "deadline_miss_pct", "silent_followers",
                                       "rotor_failures", "refused_by_leader", "sim")}
    if judge_real_time(summary, REAL_TIME_HELD_PCT):
        assert r.returncode == 0, why
        assert summary["mean_position_error_m"] <= 3 * MAVSDK_MEAN_M, why
        assert summary["max_attitude_error_deg"] < 3 * 0.215, why  # measured 0.213-0.214 deg
    assert len(summary["vehicles"]) == 2
    for f, v in zip(summary["followers"], summary["vehicles"], strict=True):
        assert f["arm_attempts"] >= 1 and f.get("vehicle_timeouts", 0) == 0
        assert f["forwarded"] > 1000  # 500 Hz for more than two seconds
        # every forwarded command reached and was applied by the vehicle (measured: all but the
        # last one or two in flight when the simulator stopped); refusals would show here
        assert v["commands_applied"] >= 0.99 * f["forwarded"]
        assert not any(k.startswith("refused_") and n for k, n in v.items())


@pytest.mark.concurrent  # lockstep or in process: no wall-clock judgement
def test_flight_log_verifies_and_holds_every_series(lockstep_flight) -> None:
    """Leader's and simulator's files verify, hold every control step (500 Hz) of the estimate,
    the commands and the truth, and stay small (30 MB for 30 s is the budget)."""
    from flightstack.records.tables import read_series

    summary, log = lockstep_flight
    truth = Path(summary["truth_log"])
    for f in (log, truth):
        verify = subprocess.run([str(Path(PY).parent / "rerun"), "rrd", "verify", str(f)],
                                capture_output=True, text=True, timeout=120)
        assert verify.returncode == 0, verify.stderr
    series, other = read_series([log, truth])
    by = {s.entity: s for s in series}
    flight_s = float(by["/attitude/roll"].time_s[-1] - by["/attitude/roll"].time_s[0])
    assert flight_s > 10.0
    needed = 0.95 * 500 * flight_s
    full_rate = [f"/{p}/{n}" for p in ("attitude", "attitude_ref", "truth/attitude")
                 for n in ("roll", "pitch", "yaw")]
    full_rate += [f"/units/{u}/rotor/{m}/force" for u in range(2) for m in range(1, 5)]
    full_rate += [f"/truth/units/{u}/rotor/{m}/thrust" for u in range(2) for m in range(1, 5)]
    full_rate += ["/world/mars", "/world/truth", "/truth/position/x", "/estimate/position/x",
                  "/position_error", "/virtual/F", "/timing/apc_ms", "/allocation/feasible",
                  "/allocation/achieved/F", "/reference/position/x"]
    for entity in full_rate:
        assert len(by[entity].time_s) >= needed, entity
    # estimate and truth on one clock: the estimate is within a fraction of a degree
    t_est, t_true = by["/attitude/roll"].time_s, by["/truth/attitude/roll"].time_s
    common, i_e, i_t = np.intersect1d(np.round(t_est, 6), np.round(t_true, 6),
                                      return_indices=True)
    assert len(common) >= needed
    err = by["/attitude/roll"].columns["value"][i_e] - by["/truth/attitude/roll"].columns[
        "value"][i_t]
    # deg: measured at most 1.06 deg, at take-off and touchdown (contact the model lacks);
    # motion-capture noise is 0.2 deg per sample
    assert np.abs(err).max() < 3.0
    for path in ("/world/reference", "/world/mars/units/0", "/world/truth/units/0"):
        assert path in other, path
    assert "/events" in by and "/world/trajectory" not in by
    assert summary["log_samples_dropped"] == 0  # the logging process kept up with 500 Hz
    megabytes = (log.stat().st_size + truth.stat().st_size) / 1e6
    assert megabytes / flight_s < 1.0  # measured about 0.58 MB per second of flight


@pytest.mark.concurrent  # lockstep or in process: no wall-clock judgement
def test_tlogs_hold_every_command_the_follower_received(lockstep_flight) -> None:
    """pymavlink reads each follower's .tlog; it holds every SET_ACTUATOR_CONTROL_TARGET the
    follower counted from the leader (accepted or refused), signed as sent, and once more each
    one it passed on to its vehicle unchanged (a relay's own frames are its system's)."""
    from pymavlink import mavutil

    summary, _ = lockstep_flight
    for i, f in enumerate(summary["followers"]):
        conn = mavutil.mavlink_connection(summary["tlogs"][f"follower{i}"])
        from_leader = signed = 0
        while (msg := conn.recv_match(type="SET_ACTUATOR_CONTROL_TARGET")) is not None:
            if msg.get_srcSystem() == 250:
                from_leader += 1
                signed += bool(msg.get_header().incompat_flags & 0x01)
        # refusals before a command counts as received (signature, target, values); a stale
        # command was received first and refused on delivery
        refused = sum(n for k, n in f.items() if k.startswith("refused_") and k != "refused_stale")
        assert from_leader == f["received"] + refused + f["relayed"] > 1000
        assert f["received"] > f["relayed"] > 0.9 * f["received"]
        assert signed == from_leader
    # the simulator's own .tlog: in lockstep one ODOMETRY a unit every 2 ms step (measured: the
    # steps plus 4, the ticks before the first), and the motion-capture feed's at 120 Hz less its
    # dropout bursts (0.1 a second of 50 ms: about 0.5 %)
    sim = mavutil.mavlink_connection(summary["tlogs"]["sim"])
    counts: dict[int, int] = {}
    while (msg := sim.recv_match(type="ODOMETRY")) is not None:
        counts[msg.get_srcSystem()] = counts.get(msg.get_srcSystem(), 0) + 1
    sim_s = summary["sim"]["sim_time_s"]
    for unit in (1, 2):
        assert abs(counts[unit] - sim_s / 0.002) <= 10, counts
    assert 0.97 * 120 * sim_s <= counts[200] <= 120 * sim_s + 2, counts


def _start(args: list[str], env: dict[str, str]) -> Proc:
    return Proc([PY, *args], env=env)


def test_killed_follower_is_reported_within_half_a_second(tmp_path) -> None:
    b = _base()
    env = dict(os.environ, MARS_SIGNING_KEY=secrets.token_hex(32))
    common = ["--base-port", str(b)]
    # the ideal plant and the leader on its exact state: this is about the watchdog
    procs = [_start(["-m", "flightstack.cli", "sim", "2x1", "--base-port", str(b),
                     "--sim-port", str(b + 40), "--mocap-port", str(b - 10),
                     "--profile", "ideal"], env)]
    try:
        procs += [_start(["-m", "follower", "2x1", "--unit", str(i), *common], env)
                  for i in range(2)]
        # the leader on a CPU of its own, as `mars fly` runs it
        leader = _start(["-m", "leader", "2x1", *common, "--trajectory", "hover", "--state",
                         "truth", "--cpu", str((os.cpu_count() or 1) - 1)], env)
        procs.append(leader)
        time.sleep(8.0)  # connected, armed, taking off
        assert leader.popen.poll() is None, leader.popen.stderr.read() if leader.popen.stderr \
            else ""
        procs[2].popen.kill()  # follower of unit 1 dies without a word
        leader.popen.wait(timeout=120)
        leader.stop()
        # the lost unit's vehicle holds its last command for COM_OF_LOSS_T, then its own PX4
        # lands it (docs/safety.md); the leader lands the other unit with it, over the spot its
        # PX4 holds: the mission did not fly to its end, exit 1
        summary = json.loads(leader.stdout.strip().splitlines()[-1])
        assert leader.popen.returncode == 1, leader.stderr[-2000:]
        assert summary["outcome"] == "landed early", summary["outcome"]
        assert "landing now: unit 1 lost (its PX4 lands on its own)" in leader.stderr
        silent = summary["silent_followers"]
        assert [s["unit"] for s in silent] == [1]
        assert silent[0]["reported_after_s"] <= 0.5
        assert "follower of unit 1 (system id 2) silent" in leader.stderr
    finally:
        for p in reversed(procs):
            p.stop()


def test_follower_refuses_unsigned_forged_and_replayed_commands() -> None:
    import socket

    b = _base()
    key = secrets.token_bytes(32)
    env = dict(os.environ, MARS_SIGNING_KEY=key.hex())
    sim = _start(["-m", "flightstack.cli", "sim", "1", "--base-port", str(b), "--sim-port",
                  str(b + 40), "--mocap-port", str(b - 10)], env)
    follower = _start(["-m", "follower", "1", "--unit", "0", "--base-port", str(b)], env)
    try:
        time.sleep(3.0)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        dest = ("127.0.0.1", b + 100)
        cmd = MotorCommand(1, 0, (0.1, 0.1, 0.1, 0.1))
        unsigned = encode_motor_command(new_encoder(250, 191), cmd)
        forged = encode_motor_command(new_encoder(250, 191, secrets.token_bytes(32)), cmd)
        good = encode_motor_command(new_encoder(250, 191, key), cmd)
        for packet in (unsigned, unsigned, forged, good, good, good):  # the 2nd good: a replay
            sock.sendto(packet, dest)
            time.sleep(0.05)
        sock.sendto(b"\xfd\x09garbage", dest)
        wrong_target = encode_motor_command(new_encoder(250, 191, key),
                                            MotorCommand(9, 0, (0.1,) * 4))
        sock.sendto(wrong_target, dest)
        nan = mavlink.MAVLink_set_actuator_control_target_message(
            0, 0, 1, 1, [float("nan"), 0.1, 0.1, 0.1, 0, 0, 0, 0])
        sock.sendto(nan.pack(new_encoder(250, 191, key)), dest)
        time.sleep(0.3)
        sock.close()
        follower.stop()
        summary = json.loads(follower.stdout.strip().splitlines()[-1])
        assert summary["refused_unsigned"] == 2
        assert summary["refused_bad_signature"] == 1
        assert summary["refused_replayed"] == 2
        assert summary["refused_malformed"] >= 1
        assert summary["refused_wrong_target"] == 1
        assert summary["refused_not_finite"] == 1
        assert summary["received"] == 1
    finally:
        follower.stop()
        sim.stop()


@pytest.mark.concurrent  # refused before anything starts: no clock
def test_leader_without_peers_fails_with_a_clear_message() -> None:
    env = dict(os.environ, MARS_SIGNING_KEY=secrets.token_hex(32))
    b = _base()
    r = subprocess.run([PY, "-m", "leader", "2x1", "--base-port", str(b), "--connect-timeout",
                        "2"], capture_output=True, text=True, timeout=120, cwd=REPO, env=env)
    assert r.returncode == 1
    assert "timed out" in r.stderr and "motion capture not seen" in r.stderr


@pytest.mark.concurrent  # refused before anything starts: no clock
def test_fly_refuses_contradictory_options_before_starting_anything() -> None:
    r = run_mars("fly", "2x1", "--vehicle", "mavsdk", "--lockstep")
    assert r.returncode == 2 and "real time only" in r.stderr and "mars fly:" not in r.stderr
    r = run_mars("leader", "2x1", "--cpu", "999")
    assert r.returncode == 2 and "--cpu" in r.stderr


@pytest.mark.concurrent  # refused before anything starts: no clock
def test_processes_refuse_a_missing_or_bad_key() -> None:
    env = {k: v for k, v in os.environ.items() if k != "MARS_SIGNING_KEY"}
    r = subprocess.run([PY, "-m", "leader", "2x1"], capture_output=True, text=True, timeout=60,
                       cwd=REPO, env=env)
    assert r.returncode == 2 and "signing key" in r.stderr
    r = subprocess.run([PY, "-m", "follower", "2x1", "--unit", "0"], capture_output=True,
                       text=True, timeout=60, cwd=REPO, env=dict(env, MARS_SIGNING_KEY="zz"))
    assert r.returncode == 2 and "64 hex digits" in r.stderr
    r = subprocess.run([PY, "-m", "follower", "2x1", "--unit", "5"], capture_output=True,
                       text=True, timeout=60, cwd=REPO,
                       env=dict(env, MARS_SIGNING_KEY=secrets.token_hex(32)))
    assert r.returncode == 2 and "--unit 5" in r.stderr


# -- faults, flown as real processes and judged on the simulator's truth --------------------

def _fly_with(tmp_path: Path, config: str, *extra: str) -> dict:
    log = tmp_path / "flight.rrd"
    r = run_mars("fly", config, "--lockstep", "--laps", "0.5", "--base-port", str(_base()),
                 "--log", str(log), "--json", *extra, timeout_s=240)
    assert r.stdout.strip(), r.stderr[-3000:]
    s = json.loads(r.stdout)
    s["exit"] = r.returncode
    return s


def test_forged_motion_capture_is_refused_and_the_flight_completes(tmp_path) -> None:
    s = _fly_with(tmp_path, "2x1", "--fault", "mocap-forge@8")
    assert s["exit"] == 0 and s["outcome"] == "completed"
    # every forged frame (unsigned, and signed with another key) refused by the leader
    refused = s["refused_by_leader"]
    assert refused.get("mocap_unsigned", 0) + refused.get("mocap_bad_signature", 0) == \
        s["sim"]["forged_sent"] > 0
    outcome = s["sim"]["outcome"]
    assert outcome["upright"] and outcome["on_ground"] and not outcome["armed_at_end"]
    assert s["truth"]["mean_position_error_m"] <= 3 * LOCKSTEP_MEAN_M


def test_standby_takes_over_a_killed_leader_without_a_jump(tmp_path) -> None:
    """In real time: the primary vanishes at 8 s; the standby, silent for ``takeover_s`` (50
    ms) of the primary's 500 Hz states, flies on from its own shadowing estimate and solver."""
    from flightstack.records.tables import truth_tracking

    log = tmp_path / "flight.rrd"
    # seven processes in real time (two leaders and their two logging processes) take about
    # 190 % of this 2-core VM with the realistic plant at full-rate logging, and after minutes
    # of other tests the real-time tasks hit the kernel's real-time budget
    # (docs/known-limits.md). Like the file's other real-time flights, this one flies the ideal
    # plant, and its leaders log at 100 Hz, which the judgement below (max error over 1 s and
    # 2 s windows) does not need more than.
    r = run_mars("fly", "2x1", "--laps", "0.5", "--profile", "ideal", "--base-port",
                 str(_base()), "--log", str(log), "--log-rate", "100", "--json", "--standby",
                 "--fault", "leader-kill@8", timeout_s=240)
    assert r.stdout.strip(), r.stderr[-3000:]
    s = json.loads(r.stdout)
    assert r.returncode == 0 and s["outcome"] == "completed", s["standby"]
    assert s["leader_exit"] == 3  # the primary vanished (fault injection)
    takeover = s["standby"]["takeover"]
    # 50 ms of silence (wall clock) after the primary's last state (one period before the kill
    # at 8 s, or later), seen on the simulator's clock to its 2 ms tick, and at most a period
    # or two of scheduling; the bound 0.1 s
    assert takeover["sim_time_s"] - takeover["primary_last_state_sim_s"] >= 0.05 - 0.002, \
        takeover
    assert takeover["sim_time_s"] - 8.0 <= 0.1, takeover
    for f in s["followers"]:
        assert f["leader_switches"][-1]["to"] == 251
        assert f["leader_switches"][-1]["stamp_s"] == pytest.approx(8.0, abs=0.1)
    # on the truth: the primary's reference before, the standby's after (issue: 0.05 m)
    before = truth_tracking([s["log"], s["truth_log"]], (7.0, 8.0))
    after = truth_tracking([s["standby"]["log"], s["truth_log"]], (8.0, 10.0))
    assert max(before["max_position_error_m"], after["max_position_error_m"]) <= 0.05
    assert s["sim"]["outcome"]["max_tilt_deg"] < 30.0


def test_a_dead_rotor_is_found_within_0_1_s_and_the_2x2_completes(tmp_path) -> None:
    s = _fly_with(tmp_path, "2x2", "--fault", "rotor@8:0,1")
    assert s["exit"] == 0 and s["outcome"] == "completed"
    failures = s["rotor_failures"]
    assert [(f["unit"], f["motor"]) for f in failures] == [(0, 1)]
    assert 0.0 < failures[0]["detected_sim_s"] - 8.0 <= 0.1
    assert s["truth"]["mean_position_error_m"] <= 0.03  # the bound
    assert s["sim"]["outcome"]["max_tilt_deg"] < 30.0


def test_a_2x2_survives_a_link_burst_and_a_link_stall(tmp_path) -> None:
    """A 0.3 s burst (every leader packet lost) at 6 s and a 0.2 s stall (every packet held
    until it ends) at 9 s, on every unit's link. Hand counts at 500 Hz: 150 packets lost and 100
    held per follower; of the held ones, those sent in the stall's first 0.1 s arrive older than
    the 0.1 s staleness limit and are refused (50). Measured (2026-12-17): mean truth error
    8.1 mm, max tilt 8.6 deg; the bounds are three times the error and a tilt well short of
    trouble."""
    s = _fly_with(tmp_path, "2x2", "--fault", "link-burst@6:0.3", "--fault", "link-stall@9:0.2")
    assert s["exit"] == 0 and s["outcome"] == "completed"
    for f in s["followers"]:  # +-1 for a packet at either edge
        assert abs(f["dropped_burst"] - 150) <= 1
        assert abs(f["held_by_stall"] - 100) <= 1
        assert abs(f["refused_stale"] - 50) <= 1
    assert s["link"]["superseded"] == 0  # the Wi-Fi link keeps the packets' order
    assert s["truth"]["mean_position_error_m"] <= 0.025
    outcome = s["sim"]["outcome"]
    assert outcome["upright"] and outcome["on_ground"] and not outcome["crashed"]
    assert outcome["max_tilt_deg"] < 20.0 and outcome["touchdown_speed_mps"] <= 0.3


def _fly_real_time(tmp_path: Path, *extra: str) -> dict:
    r = run_mars("fly", "2x1", "--laps", "0.25", "--profile", "ideal", "--base-port",
                 str(_base()), "--log", str(tmp_path / "f.rrd"), "--json", *extra,
                 timeout_s=240)
    assert r.stdout.strip(), r.stderr[-3000:]
    s = json.loads(r.stdout)
    s["exit"] = r.returncode
    return s


def test_an_overloaded_leader_refuses_take_off_and_lands_when_overloaded_in_the_air(
        tmp_path) -> None:
    """8 ms of extra work in every 2 ms period: about three periods in four missed, twice the
    budget (40 % of any second); judged on the simulator's truth, both end on the ground,
    upright and disarmed, and neither is a success. (2.5 ms flies on: measured 21 % missed and
    0.4 mm of error in the air; 4 ms lands.)"""
    # from the first period: a window not yet full counts as half full, so the budget is
    # crossed after about a quarter of a second of periods, still on the gear (measured 0.29
    # s twice on the flight's clock, 2026-12-25; the simulator's own clock also counts the
    # followers' start-up, 6 s on a cold start)
    s = _fly_real_time(tmp_path, "--fault", "leader-overload@0:8")
    assert s["exit"] == 1 and s["outcome"] == "take-off refused: control loop overloaded", s
    out = s["sim"]["outcome"]
    assert out["touchdowns"] == [] and out["on_ground"] and not out["armed_at_end"], out
    assert out["max_tilt_deg"] < 5.0, out
    assert s["overload"]["at_flight_s"] <= 1.0 and s["overload"]["action"] == "take-off refused"
    # in the air (2x1 climbing: lift-off at about 2.6 s, 1 m up at 5 s): a descent at 0.5 m/s
    # from there
    s = _fly_real_time(tmp_path, "--fault", "leader-overload@4:8")
    assert s["exit"] == 1 and s["outcome"] == "landed: control loop overloaded", s
    # measured 4.55 s (2026-12-21): 0.55 s at a quarter of the rate fills the window's budget
    assert 4.0 <= s["overload"]["at_sim_s"] <= 5.0, s["overload"]
    out = s["sim"]["outcome"]
    assert out["on_ground"] and out["upright"] and not out["armed_at_end"], out
    # the descent's 0.5 m/s, with the slower loop's sloppier tracking
    assert len(out["touchdowns"]) == 1 and out["touchdown_speed_mps"] < 0.75, out


def test_a_leader_stopped_shorter_than_the_units_hold_flies_on_a_longer_stop_lands(
        tmp_path) -> None:
    """The leader's whole process stopped (SIGSTOP, by the launcher) at 8 s: for 0.15 s the
    followers bridge the silence with the mean of the recent commands and the flight goes on,
    its truth within the calm flight's (flown here first) largest error plus what a hold
    carrying none of the circle's turn would drift; for 0.4 s, longer than their 0.3 s hold,
    the units flew their own descent meanwhile: the leader lands as soon as it runs again,
    exit 1, upright."""
    calm = _fly_real_time(tmp_path, "--laps", "0.5")
    assert calm["exit"] == 0, calm
    s = _fly_real_time(tmp_path, "--laps", "0.5", "--fault", "leader-stall@8:0.15")
    assert s["exit"] == 0 and s["outcome"] == "completed" and s["overload"] is None, s
    assert 0.15 <= s["leader_stopped_s"] < 0.2
    # the default circle (1 m/s on 1.5 m) turns at 0.67 m/s^2; a hold without it drifts
    # a t^2 / 2: 7.5 mm over 0.15 s. The mean of the recent commands carries most of the turn:
    # measured 0.28-1.8 mm of largest error over six stopped flights, 0.29 mm calm (2026-12-25)
    hold_drift_m = 0.5 * (1.0 ** 2 / 1.5) * s["leader_stopped_s"] ** 2
    assert s["truth"]["max_position_error_m"] <= \
        calm["truth"]["max_position_error_m"] + hold_drift_m, (s["truth"], calm["truth"])
    s = _fly_real_time(tmp_path, "--laps", "0.5", "--fault", "leader-stall@8:0.4")
    assert s["exit"] == 1 and s["outcome"] == "landed: control loop overloaded", s
    assert 0.4 <= s["overload"]["longest_stall_s"] < 0.45, s["overload"]
    assert 8.0 <= s["overload"]["at_sim_s"] <= 8.6, s["overload"]
    out = s["sim"]["outcome"]
    assert out["on_ground"] and out["upright"] and not out["crashed"], out
    assert out["max_tilt_deg"] < 10.0 and out["touchdown_speed_mps"] < 0.5, out
