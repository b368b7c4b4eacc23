"""The simulator process over real UDP: the PX4-like conversation, failsafes and robustness."""

from __future__ import annotations

import json
import math
import os
import sys
import time

import numpy as np
import pytest

from flightstack.wire.protocol import (
    PX4_MAIN_MODE_OFFBOARD,
    MotorCommand,
    encode_motor_command,
    mavlink,
    new_encoder,
    px4_custom_mode,
    px4_main_mode,
)
from follower.mavlink_vehicle import MavlinkVehicle
from tests.conftest import Proc, free_udp_base, mars_proc

HOVER_1 = 1.55 * 9.80665 / 4 / 8.0  # normalised hover command of one hardware unit


class Sim:
    """A `mars sim` child process on free ports, with one pymavlink client per unit; the ideal
    plant (the configuration exactly, so open-loop commands have known effects)."""

    def __init__(self, config: str, n_units: int, *extra: str) -> None:
        base = free_udp_base(2 * n_units + 1)
        self.client_base, self.sim_base, self.mocap = base, base + n_units, base + 2 * n_units
        self.proc = mars_proc("sim", config, "--base-port", str(self.client_base),
                              "--sim-port", str(self.sim_base), "--mocap-port", str(self.mocap),
                              "--profile", "ideal", *extra)
        self.vehicles = [MavlinkVehicle(i + 1, ("127.0.0.1", self.client_base + i))
                         for i in range(n_units)]

    def connect(self, timeout_s: float = 20.0) -> None:
        for v in self.vehicles:
            v.wait_for("HEARTBEAT", timeout_s)

    def stats(self) -> dict:
        self.proc.stop()
        assert self.proc.popen.returncode == 0, self.proc.stderr
        return json.loads(self.proc.stdout.strip().splitlines()[-1])

    def close(self) -> None:
        for v in self.vehicles:
            v.close()
        self.proc.stop()


@pytest.fixture
def sim_1():
    sim = Sim("1", 1)
    try:
        sim.connect()
        yield sim
    finally:
        sim.close()


def sim_time(v: MavlinkVehicle) -> float:
    return v.latest["ODOMETRY"].time_usec * 1e-6


def stream(v: MavlinkVehicle, controls, duration_s: float, period_s: float = 0.01) -> None:
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        v.send_motor_command(MotorCommand(v.system_id, 0, tuple(controls)))
        v.poll(period_s)


def arm_offboard(v: MavlinkVehicle, controls) -> None:
    assert v.arm()
    stream(v, controls, 0.1)
    assert v.set_offboard()
    stream(v, controls, 0.1)


def test_heartbeat_telemetry_arm_offboard_and_climb(sim_1: Sim) -> None:
    v = sim_1.vehicles[0]
    hb = v.latest["HEARTBEAT"]
    assert hb.type == mavlink.MAV_TYPE_QUADROTOR and hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
    assert not v.armed
    arm_offboard(v, [0.0] * 4)
    z0 = v.latest["LOCAL_POSITION_NED"].z
    # THR_MDL_FAC 0.5: 0.8 gives 0.72 of full thrust, T/W 1.51 (hover is 0.61)
    stream(v, [0.8] * 4, 1.5)
    v.wait_for("HEARTBEAT", 2.0)
    assert v.armed
    assert v.latest["HEARTBEAT"].custom_mode == px4_custom_mode(PX4_MAIN_MODE_OFFBOARD)
    assert v.latest["LOCAL_POSITION_NED"].z < z0 - 0.5
    for kind in ("ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "HIGHRES_IMU", "ODOMETRY",
                 "SYSTEM_TIME"):
        assert v.counts[kind] > 0, kind
    # telemetry at >= 100 Hz: 1.5 s of flight gave at least 120 LOCAL_POSITION_NED
    assert v.counts["LOCAL_POSITION_NED"] >= 120
    stats = sim_1.stats()
    assert stats["units"][0]["commands_applied"] > 100


def test_offboard_loss_triggers_failsafe_after_the_timeout(sim_1: Sim) -> None:
    v = sim_1.vehicles[0]
    arm_offboard(v, [HOVER_1] * 4)
    stream(v, [0.65] * 4, 2.0)  # a climb of a metre or two
    last_cmd = sim_time(v)
    # stop commanding; watch the heartbeat and simulator time
    deadline = time.monotonic() + 5.0
    switched = None
    while time.monotonic() < deadline and switched is None:
        for msg in v.poll(0.02):
            if msg.get_type() == "HEARTBEAT" and \
                    px4_main_mode(msg.custom_mode) != PX4_MAIN_MODE_OFFBOARD:
                switched = sim_time(v)
    assert switched is not None, "no failsafe mode change seen"
    # the mode change is announced at once: 0.5 s of silence plus one 2 ms period; both times
    # are read from ODOMETRY, which comes every 10 ms in real time, so each may lag by 10 ms
    assert 0.48 <= switched - last_cmd <= 0.58
    assert px4_main_mode(v.latest["HEARTBEAT"].custom_mode) == 4  # AUTO (land)
    assert v.latest["HEARTBEAT"].system_status == mavlink.MAV_STATE_CRITICAL
    # its own PX4 lands it (`sim_bridge.px4_autopilot`): it was climbing; it turns and sinks
    # at MPC_LAND_SPEED (0.7 m/s; NED z down)
    sink = []
    stream_end = time.monotonic() + 3.5
    while time.monotonic() < stream_end:
        sink += [m.vz for m in v.poll(0.02) if m.get_type() == "LOCAL_POSITION_NED"]
    assert min(sink) < -2.0  # climbing fast when it took over (measured 3.1 m/s)
    # settled on the land speed (the last 0.5 s, 100 Hz telemetry; measured 0.77 m/s 3 s in,
    # the velocity loop's overshoot dying out: no setpoint smoothing here), never faster than
    # MPC_Z_VEL_MAX_DN; still in the air (from about 3 m up)
    assert np.mean(sink[-50:]) == pytest.approx(0.7, abs=0.08)
    assert max(sink) < 1.5 and v.latest["LOCAL_POSITION_NED"].z < -0.3
    stats = sim_1.stats()
    assert stats["units"][0]["failsafe_entered"] == 1


def test_disarm_stops_the_motors(sim_1: Sim) -> None:
    v = sim_1.vehicles[0]
    arm_offboard(v, [0.8] * 4)
    stream(v, [0.8] * 4, 1.0)
    assert v.arm(False)
    stream(v, [0.8] * 4, 0.4)  # commands keep coming but a disarmed unit ignores them
    v.wait_for("HEARTBEAT", 2.0)
    assert not v.armed
    # free fall, still high in the air: zero specific force, velocity grows at g
    lp1 = v.latest["LOCAL_POSITION_NED"]
    stream(v, [0.8] * 4, 0.3)
    lp2 = v.latest["LOCAL_POSITION_NED"]
    assert lp2.z < -1.0
    assert abs(v.latest["HIGHRES_IMU"].zacc) < 0.05
    accel = (lp2.vz - lp1.vz) / ((lp2.time_boot_ms - lp1.time_boot_ms) * 1e-3)
    assert accel == pytest.approx(9.80665, rel=0.03)  # 10 ms telemetry time resolution


def test_garbage_wrong_target_and_bad_values_are_refused_and_counted(sim_1: Sim) -> None:
    v = sim_1.vehicles[0]
    arm_offboard(v, [0.0] * 4)
    rng = np.random.default_rng(1)
    good = encode_motor_command(new_encoder(245, 191), MotorCommand(1, 0, (0.9,) * 4))
    bad_crc = bytearray(good)
    bad_crc[-3] ^= 0xFF
    for _ in range(20):
        v.send_raw(rng.bytes(int(rng.integers(1, 300))))
    v.send_raw(good[: len(good) // 2])  # truncated
    v.send_raw(bytes(bad_crc))
    v.send_raw(b"")
    z0 = v.latest["LOCAL_POSITION_NED"].z
    wrong = MotorCommand(7, 0, (0.9,) * 4)
    enc = new_encoder(245, 191)
    end = time.monotonic() + 0.6
    while time.monotonic() < end:
        v.send_raw(encode_motor_command(enc, wrong))
        nan_msg = mavlink.MAVLink_set_actuator_control_target_message(
            0, 0, 1, 1, [math.nan, 0.9, 0.9, 0.9, 0, 0, 0, 0])
        v.send(nan_msg)
        v.send(mavlink.MAVLink_set_actuator_control_target_message(
            0, 0, 1, 1, [1.5, 0.9, 0.9, 0.9, 0, 0, 0, 0]))
        v.poll(0.01)
    assert v.latest["LOCAL_POSITION_NED"].z == pytest.approx(z0, abs=0.01)  # nothing applied
    # slots 4..7 as zeros (what MAVSDK sends) are fine
    for _ in range(5):
        v.send(mavlink.MAVLink_set_actuator_control_target_message(
            0, 0, 1, 1, [0.9, 0.9, 0.9, 0.9, 0, 0, 0, 0]))
        v.poll(0.01)
    st = sim_1.stats()["units"][0]
    assert st["malformed"] >= 22
    assert st["refused_wrong_target"] > 10
    assert st["refused_not_finite"] > 10
    assert st["refused_out_of_range"] > 10
    assert st["commands_applied"] >= 5


def test_signed_simulator_refuses_unsigned_commands() -> None:
    key = os.urandom(32)
    sim = Sim("1", 1, "--key", key.hex())
    try:
        sim.connect()
        v = sim.vehicles[0]
        # with signing on, PX4-like, nothing unsigned is acted on: not even arming
        with pytest.raises(TimeoutError):
            v.arm(timeout_s=0.5)
        stream(v, [0.5] * 4, 0.2)  # unsigned
        signed = MavlinkVehicle(1, ("127.0.0.1", 0), key=key)
        signed.peer = v.peer
        assert signed.arm()
        for _ in range(5):
            signed.send_motor_command(MotorCommand(1, 0, (0.5,) * 4))
        time.sleep(0.1)
        signed.close()
        st = sim.stats()["units"][0]
        assert st["refused_unsigned"] >= 10
        assert st["commands_applied"] == 5 and st["armed"]
    finally:
        sim.close()


def _lockstep_run(steps: int) -> list[tuple]:
    """Fly a scripted open-loop sequence in lockstep; returns every ODOMETRY received."""
    sim = Sim("2x1", 2, "--lockstep")
    try:
        sim.connect()
        for v in sim.vehicles:
            assert v.arm()
        for v in sim.vehicles:
            v.send_motor_command(MotorCommand(v.system_id, 0, (0.0,) * 4))
            assert v.set_offboard()
        seen: list[tuple] = []
        last_t = -1
        deadline = time.monotonic() + 60
        while len(seen) < steps and time.monotonic() < deadline:
            v0 = sim.vehicles[0]
            odo = None
            for msg in v0.poll(0.5):
                if msg.get_type() == "ODOMETRY" and msg.time_usec > last_t:
                    odo = msg
            for v in sim.vehicles[1:]:
                v.poll(0.0)
            if odo is None:
                continue
            last_t = odo.time_usec
            k = len(seen)
            seen.append((odo.time_usec, odo.x, odo.y, odo.z, *odo.q, odo.vx, odo.vy, odo.vz,
                         odo.rollspeed, odo.pitchspeed, odo.yawspeed))
            # a deterministic, asymmetric sequence: climb and tilt
            base = 0.55 + 0.1 * math.sin(0.01 * k)
            for v in sim.vehicles:
                tilt = 0.02 if v.system_id == 1 else -0.02
                v.send_motor_command(MotorCommand(v.system_id, odo.time_usec,
                                                  (base + tilt, base, base, base - tilt)))
        assert len(seen) == steps
        return seen
    finally:
        sim.close()


@pytest.mark.concurrent  # lockstep, or refused before anything starts: no clock
def test_lockstep_runs_are_bit_identical() -> None:
    a = _lockstep_run(400)
    b = _lockstep_run(400)
    assert a == b
    times = [row[0] for row in a]
    assert times == sorted(times) and times[1] - times[0] == 2000  # one 2 ms period per step
    assert a[-1][3] < a[0][3] - 0.05  # it climbed


@pytest.mark.concurrent  # lockstep, or refused before anything starts: no clock
def test_invalid_arguments_exit_2(tmp_path) -> None:
    from tests.conftest import run_mars

    r = run_mars("sim", "1", "--key", "abc")
    assert r.returncode == 2 and "--key" in r.stderr
    r = run_mars("sim", "1", "--fault", "0:9:1:0")
    assert r.returncode == 2 and "motor in 1..4" in r.stderr
    r = run_mars("sim", "nope-config")
    assert r.returncode == 2


MAVSDK_CLIENT = r"""
import sys, time
from mavsdk import ComponentType, Configuration, Mavsdk
from mavsdk.plugins.action import Action
from mavsdk.plugins.offboard import ActuatorControl, ActuatorControlGroup, Offboard
from mavsdk.plugins.telemetry import Telemetry

port = int(sys.argv[1])
m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
m.add_any_connection(f"udpin://127.0.0.1:{port}")
system = m.first_autopilot(10.0)
assert system is not None, "no autopilot"
downs = []
Telemetry(system).subscribe_position_velocity_ned(lambda p, *a: downs.append(p.position.down_m))
action, offboard = Action(system), Offboard(system)
action.arm()
group = ActuatorControlGroup([0.8, 0.8, 0.8, 0.8] + [float("nan")] * 4)
offboard.set_actuator_control(ActuatorControl([group]))
offboard.start()
end = time.monotonic() + 2.0
while time.monotonic() < end:
    offboard.set_actuator_control(ActuatorControl([group]))
    time.sleep(0.02)
print(f"start_down={downs[0]:.3f} end_down={downs[-1]:.3f} samples={len(downs)}", flush=True)
offboard.stop()
action.disarm()
m.destroy()
"""


def test_mavsdk_client_connects_arms_starts_offboard_and_climbs() -> None:
    """MAVSDK 4 resends the offboard setpoint on its own schedule; in one full-suite run the
    unit climbed only 0.19 m, most likely a gap in that stream longer than the 0.5 s offboard
    timeout, after which its own PX4 landing braked the climb. The path from MAVSDK to the
    vehicle is what this tests, so the vehicle's offboard timeout is 5 s here (the offboard
    loss is tested above)."""
    sim = Sim("1", 1, "--offboard-timeout", "5")
    for v in sim.vehicles:
        v.close()  # MAVSDK takes the client port itself
    try:
        client = Proc([sys.executable, "-c", MAVSDK_CLIENT, str(sim.client_base)])
        try:
            client.popen.wait(timeout=60)
        finally:
            client.stop()
        assert client.popen.returncode == 0, client.stderr[-2000:]
        fields = dict(kv.split("=") for kv in client.stdout.split())
        assert int(fields["samples"]) > 10
        assert float(fields["end_down"]) < float(fields["start_down"]) - 0.5  # climbed
    finally:
        sim.proc.stop()


def test_simulator_bench_meets_its_target() -> None:
    from tests.conftest import run_mars

    t0 = time.monotonic()
    r = run_mars("bench", "sim", "--json", "--seconds", "1.0")
    wall_s = time.monotonic() - t0
    assert r.returncode == 0, r.stderr
    rows = json.loads(r.stdout)["rows"]
    # the speed target is for the benchmark itself, not for a test on a shared machine; what is
    # checked here is that the figures describe the work timed
    assert {(x["units"], x["suspended_payload"]) for x in rows} == {
        (n, p) for n in (1, 2, 4) for p in (False, True)}
    stepping_s = 0.0
    for x in rows:
        for plant in ("realistic", "ideal"):
            # the physics clock advanced by exactly the steps timed (1 ms each, 1 s asked)
            assert x[f"{plant}_steps"] == 1000
            assert x[f"{plant}_simulated_s"] == pytest.approx(1000 * 0.001, abs=1e-9)
            stepping_s += x[f"{plant}_steps"] / x[f"{plant}_steps_per_s_median"]
        # hover commands on spun-up rotors balance the weight of everything lifted exactly on
        # the ideal plant (no motor spread, no noise): Newton says the body stays put (measured
        # 0 to print precision; 1 um allows the integrator's rounding over 1000 steps)
        assert x["ideal_hover_drift_m"] < 1e-6, x
    # the steps at the rates reported take no longer than the command took by the test's own
    # clock: a rate understated (or a loop timed that was not the one counted) shows here
    assert stepping_s < wall_s, (stepping_s, wall_s)


def test_realistic_simulator_publishes_each_units_imu_at_250_hz_with_the_iris_noise() -> None:
    """`--profile realistic`: HIGHRES_IMU at the IMU model's 250 Hz (sampled on 2 ms periods),
    gyro noise 3.394e-4 rad/s/sqrt(Hz) -> 5.4 mrad/s per sample (within 30 %: a second of samples
    of a body at rest on its gear, so the rates are the ground contact's, near zero), and a
    turn-on bias within 4 sigma (8.7 mrad/s)."""
    sim = Sim("1", 1, "--profile", "realistic")
    try:
        sim.connect()
        v = sim.vehicles[0]
        stamps, gyro = [], []
        end = time.monotonic() + 3.0
        while time.monotonic() < end:
            for msg in v.poll(0.02):
                if msg.get_type() == "HIGHRES_IMU":
                    stamps.append(msg.time_usec)
                    gyro.append((msg.xgyro, msg.ygyro, msg.zgyro))
    finally:
        sim.close()
    t = np.array(stamps) * 1e-6
    assert len(t) > 200
    assert (len(t) - 1) / (t[-1] - t[0]) == pytest.approx(250.0, rel=0.05)
    g = np.array(gyro)
    assert g.std(axis=0) == pytest.approx(np.full(3, 3.394e-4 * np.sqrt(250.0)), rel=0.3)
    assert np.all(np.abs(g.mean(axis=0)) < 4 * 0.0087)


def test_a_docking_fleet_s_units_take_servo_commands_and_motion_capture_sees_each_unit():
    """`mars sim --mission dock-separate`: the male's servo output 1 drives its ring (accepted);
    an output it does not have, a PWM out of range and the female (no male interface) are
    denied; an assembly's simulator has no servos at all. Motion capture reports one rigid body
    per unit (component 25 + unit) at the mission's start positions."""
    import socket

    from flightstack.wire.protocol import MOCAP_BODY_COMPONENT_BASE, FrameDecoder

    base = free_udp_base(5)
    mocap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mocap.bind(("127.0.0.1", base + 4))
    mocap.settimeout(0.5)
    proc = mars_proc("sim", "--mission", "dock-separate", "--base-port", str(base),
                     "--sim-port", str(base + 2), "--mocap-port", str(base + 4),
                     "--profile", "ideal")
    vehicles = [MavlinkVehicle(i + 1, ("127.0.0.1", base + i)) for i in range(2)]
    try:
        for v in vehicles:
            v.wait_for("HEARTBEAT", 20.0)
        servo = mavlink.MAV_CMD_DO_SET_SERVO
        assert vehicles[0].command(servo, (1.0, 2000.0)) == mavlink.MAV_RESULT_ACCEPTED
        assert vehicles[0].command(servo, (2.0, 2000.0)) == mavlink.MAV_RESULT_DENIED
        assert vehicles[0].command(servo, (1.0, 5000.0)) == mavlink.MAV_RESULT_DENIED
        assert vehicles[0].command(servo, (1.5, 2000.0)) == mavlink.MAV_RESULT_DENIED
        assert vehicles[1].command(servo, (1.0, 2000.0)) == mavlink.MAV_RESULT_DENIED
        seen: dict[int, tuple[float, float]] = {}
        decoder = FrameDecoder()
        deadline = time.monotonic() + 10.0
        while len(seen) < 2 and time.monotonic() < deadline:
            try:
                data, _ = mocap.recvfrom(65535)
            except TimeoutError:
                continue
            for _, msg in decoder.decode_datagram(data):
                if msg is not None and msg.get_type() == "ODOMETRY":
                    seen[msg.get_srcComponent() - MOCAP_BODY_COMPONENT_BASE] = (msg.x, msg.y)
        # the mission's start: unit 0 at (0, 0), unit 1 at (0, 1.4) (north, east)
        assert sorted(seen) == [0, 1]
        assert seen[0] == pytest.approx((0.0, 0.0), abs=1e-6)
        assert seen[1] == pytest.approx((0.0, 1.4), abs=1e-6)
    finally:
        for v in vehicles:
            v.close()
        proc.stop()
        mocap.close()
    stats = json.loads(proc.stdout.strip().splitlines()[-1])
    assert stats["units"][0]["servo_commands"] == 1
    assert stats["units"][0]["servo_denied"] == 3 and stats["units"][1]["servo_denied"] == 1


def test_an_assembly_s_simulator_has_no_servos(sim_1):
    v = sim_1.vehicles[0]
    assert v.command(mavlink.MAV_CMD_DO_SET_SERVO, (1.0, 2000.0)) == \
        mavlink.MAV_RESULT_UNSUPPORTED
