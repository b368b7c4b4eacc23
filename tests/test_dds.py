"""PX4 v1.15+ over uXRCE-DDS: the wire types, the simulated PX4 endpoint, the follower's vehicle,
and a whole flight watched by a plain cyclonedds subscriber whose types are declared here.

Each test uses a DDS domain of its own (random in 100..199), so parallel runs do not meet.
"""

# no `from __future__ import annotations`: cyclonedds reads the field types at run time

import contextlib
import json
import math
import random
import threading
import time
from dataclasses import dataclass

import numpy as np
import pytest
from cyclonedds.builtin import BuiltinDataReader, BuiltinTopicDcpsPublication
from cyclonedds.core import DDSException
from cyclonedds.domain import Domain, DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.idl import types as t
from cyclonedds.pub import DataWriter
from cyclonedds.qos import Policy, Qos
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic

from flightstack.model.config import load_config
from flightstack.model.thrust_curve import relative_thrust
from flightstack.wire import px4_msgs
from flightstack.wire.protocol import PX4_MAIN_MODE_OFFBOARD, MotorCommand, mavlink
from flightstack.wire.px4_msgs import DdsTarget, parse_dds_target
from tests.conftest import FixedOwnFlight, free_udp_base, judge_real_time, run_mars

OWN = FixedOwnFlight(0.3)  # every motor at 0.3 in failsafe


def _domain() -> int:
    return random.randrange(100, 200)


# -- the wire layout against a hand count of XCDR1 ------------------------------------------
# 4 bytes of encapsulation header, then each field aligned to its own size. Counted from the
# v1.15 .msg files, field by field (see the comments): a field out of order or of the wrong
# width changes the padding and the size.
HAND_SIZES = {
    # u64 | 7 bool
    "OffboardControlMode": 4 + 8 + 7,
    # u64 u64 | u16 + 2 pad | 12 f32
    "ActuatorMotors": 4 + 8 + 8 + 2 + 2 + 48,
    # u64 | 4 f32 | f64 f64 | f32 | u32 | u8 u8 u8 + 1 pad | u16 | u8 | bool
    "VehicleCommand": 4 + 8 + 16 + 16 + 4 + 4 + 3 + 1 + 2 + 1 + 1,
    # u64 | u32 | u8 u8 + 2 pad | i32 | u8 + 1 pad | u16 | bool
    "VehicleCommandAck": 4 + 8 + 4 + 2 + 2 + 4 + 1 + 1 + 2 + 1,
    # u64 u64 | u8 + 3 pad | 3 f32 | 4 f32 | u8 + 3 pad | 3 f32 x 5 | u8 i8
    "VehicleOdometry": 4 + 16 + 1 + 3 + 12 + 16 + 1 + 3 + 60 + 2,
    # 3 u64 | 3 u8 + 5 pad | u64 | 3 u8 + 1 pad | 2 u32 | u16 | 2 u8 | 10 (bool/u8) | 3 u8 |
    # 13 bool
    "VehicleStatus": 4 + 24 + 3 + 5 + 8 + 3 + 1 + 8 + 2 + 2 + 10 + 3 + 13,
    # u64 | 3 f32 | u32 | i32 | 3 f32 | u32 | 4 u8
    "SensorCombined": 4 + 8 + 12 + 4 + 4 + 12 + 4 + 4,
}


def _zero(kind):
    """An instance with every field zero (arrays of the declared length)."""
    import dataclasses
    import typing

    hints = typing.get_type_hints(kind, include_extras=True)
    values = {}
    for f in dataclasses.fields(kind):
        meta = getattr(hints[f.name], "__metadata__", ())
        length = next((m.length for m in meta if hasattr(m, "length")), None)
        values[f.name] = [0.0] * length if length else (False if hints[f.name] is bool else 0)
    return kind(**values)


@pytest.mark.concurrent  # no clock, no network
@pytest.mark.parametrize("name", sorted(HAND_SIZES))
def test_each_px4_type_serialises_to_the_hand_counted_size(name) -> None:
    kind = getattr(px4_msgs, name)
    data = _zero(kind).serialize()
    assert data[:2] == b"\x00\x01"  # XCDR1 little endian, as ROS 2 and the agent use
    assert len(data) == HAND_SIZES[name]
    assert kind.__idl_typename__ == f"px4_msgs::msg::dds_::{name}_"


@pytest.mark.concurrent  # no clock, no network
def test_topic_names_follow_the_agents_ros_2_naming() -> None:
    assert px4_msgs.topic_name("uav_1", "actuator_motors") == "rt/uav_1/fmu/in/actuator_motors"
    assert px4_msgs.topic_name("", "vehicle_odometry") == "rt/fmu/out/vehicle_odometry"
    assert px4_msgs.topic_name("a/b", "vehicle_command_ack") == \
        "rt/a/b/fmu/out/vehicle_command_ack"
    with pytest.raises(ValueError, match="trajectory_setpoint"):
        px4_msgs.topic_name("x", "trajectory_setpoint")


@pytest.mark.concurrent  # no clock, no network
def test_dds_targets_parse_and_bad_ones_name_the_part() -> None:
    assert parse_dds_target("") == DdsTarget("unit{unit}", 0)
    tgt = parse_dds_target("px4_{sysid}@42")
    assert (tgt.domain, tgt.unit_namespace(2, 3)) == (42, "px4_3")
    assert parse_dds_target(tgt.spec()) == tgt
    for text, part in (("uav-1", "namespace"), ("x@abc", "domain"), ("x@233", "domain"),
                       ("u{name}", "placeholders"), ("/abs", "namespace")):
        with pytest.raises(ValueError, match=part):
            parse_dds_target(text)


@pytest.mark.concurrent  # no clock, no network
def test_a_labs_own_cyclonedds_configuration_is_left_alone() -> None:
    assert "<AllowMulticast>spdp</AllowMulticast>" in px4_msgs.domain_config({})
    assert px4_msgs.domain_config({"CYCLONEDDS_URI": "file:///etc/lab.xml"}) is None


@pytest.mark.concurrent  # no clock, no network
def test_motor_channels_are_four_thrusts_then_nan() -> None:
    c = px4_msgs.motor_controls([0.1, 0.2, 0.3, 0.4])
    assert c[:4] == [0.1, 0.2, 0.3, 0.4] and len(c) == 12
    assert all(math.isnan(x) for x in c[4:])
    with pytest.raises(ValueError, match="4 motor thrusts"):
        px4_msgs.motor_controls([0.5] * 3)


# -- the simulated PX4 endpoint, stepped by hand ----------------------------------------------

class _Companion:
    """What a companion computer writes, on the endpoint's own participant (delivered at once)."""

    def __init__(self, dp: DomainParticipant, ns: str) -> None:
        self.w = {name: DataWriter(dp, Topic(dp, px4_msgs.topic_name(ns, name), kind),
                                   px4_msgs.companion_writer_qos())
                  for name, kind in px4_msgs.TO_PX4.items()}
        self.acks = DataReader(dp, Topic(dp, px4_msgs.topic_name(ns, "vehicle_command_ack"),
                                         px4_msgs.VehicleCommandAck),
                               px4_msgs.companion_reader_qos())

    def heartbeat(self, direct: bool = True, stamp_us: int = 0) -> None:
        self.w["offboard_control_mode"].write(px4_msgs.OffboardControlMode(
            stamp_us, not direct, False, False, False, False, False, direct))

    def command(self, command: int, p1: float = 0.0, p2: float = 0.0, target: int = 1) -> None:
        self.w["vehicle_command"].write(px4_msgs.VehicleCommand(
            0, p1, p2, 0.0, 0.0, 0.0, 0.0, 0.0, command, target, 1, 245, 191, 0, True))

    def motors(self, thrust) -> None:
        self.w["actuator_motors"].write(px4_msgs.ActuatorMotors(
            0, 0, 0, px4_msgs.motor_controls(list(thrust))))

    def fly_offboard(self, thrust: list[float]) -> None:
        """The heartbeat, arm, offboard and a motor command, as a companion starts a flight."""
        self.heartbeat()
        self.command(px4_msgs.VEHICLE_CMD_COMPONENT_ARM_DISARM, 1.0)
        self.command(px4_msgs.VEHICLE_CMD_DO_SET_MODE, 1.0, float(PX4_MAIN_MODE_OFFBOARD))
        self.motors(thrust)

    def results(self) -> list[tuple[int, int]]:
        return [(a.command, a.result) for a in px4_msgs.take_samples(self.acks)]


@pytest.fixture
def endpoint():
    from sim_bridge.dds_endpoint import DdsUnitEndpoint, open_participant

    dp = open_participant(_domain())
    target = DdsTarget("ep{unit}", dp.domain_id)
    ep = DdsUnitEndpoint(0, 1, dp, target, offboard_timeout_s=0.5, thr_mdl_fac=0.5)
    yield ep, _Companion(dp, "ep0")
    ep.close()


def _clock(ep, t_s: float) -> None:
    """The simulator's clock tick to a unit (its ODOMETRY; only the time is read)."""
    nan21 = [math.nan] + [0.0] * 20
    ep.send(mavlink.MAVLink_odometry_message(round(t_s * 1e6), 1, 8, 0, 0, 0, [1, 0, 0, 0],
                                             0, 0, 0, 0, 0, 0, nan21, nan21, 0, 0, 100))


def test_offboard_needs_the_heartbeat_and_motors_get_the_inverse_thrust_model(endpoint) -> None:
    ep, c = endpoint
    c.command(px4_msgs.VEHICLE_CMD_COMPONENT_ARM_DISARM, 1.0)
    c.command(px4_msgs.VEHICLE_CMD_DO_SET_MODE, 1.0, float(PX4_MAIN_MODE_OFFBOARD))
    ep.receive(1.0)
    assert c.results() == [(400, px4_msgs.VEHICLE_CMD_RESULT_ACCEPTED),
                           (176, px4_msgs.VEHICLE_CMD_RESULT_TEMPORARILY_REJECTED)]
    assert ep.status.armed and not ep.status.offboard
    c.heartbeat(direct=False)  # a position-control heartbeat is not the direct-actuator signal
    c.command(px4_msgs.VEHICLE_CMD_DO_SET_MODE, 1.0, float(PX4_MAIN_MODE_OFFBOARD))
    ep.receive(1.1)
    assert c.results() == [(176, px4_msgs.VEHICLE_CMD_RESULT_TEMPORARILY_REJECTED)]
    c.heartbeat()
    c.command(px4_msgs.VEHICLE_CMD_DO_SET_MODE, 1.0, float(PX4_MAIN_MODE_OFFBOARD))
    ep.receive(1.2)
    assert c.results() == [(176, px4_msgs.VEHICLE_CMD_RESULT_ACCEPTED)]
    # normalised thrust 0.375 with THR_MDL_FAC 0.5: 0.5 u^2 + 0.5 u = 0.375 at u = 0.5 (by
    # hand); with a thrust model NaN is the armed minimum (PX4), a negative thrust a stop
    c.motors([0.375, 0.0, math.nan, -0.2])
    ep.receive(1.21)
    assert ep.motor_commands(1.21, OWN) == pytest.approx((0.5, 0.0, 0.0, 0.0), abs=1e-7)
    assert ep.status.counters["motors_stopped"] == 1
    assert ep.status.counters["motors_at_minimum"] == 1
    # a wrong target is refused
    c.command(px4_msgs.VEHICLE_CMD_COMPONENT_ARM_DISARM, 0.0, target=7)
    ep.receive(1.22)
    assert ep.status.counters["refused_wrong_target"] == 1 and ep.status.armed


def test_only_the_heartbeat_keeps_offboard_alive(endpoint) -> None:
    """PX4 fails safe on a silent OffboardControlMode, not on silent actuator setpoints."""
    ep, c = endpoint
    c.fly_offboard([0.5] * 4)
    ep.receive(0.0)
    u_half = float(np.sqrt(1.25) - 0.5)  # 0.5 u^2 + 0.5 u = 0.5
    # motor commands stop, the heartbeat goes on for 2 s: the last command is held
    for k in range(1, 41):
        c.heartbeat()
        ep.receive(0.05 * k)
        assert ep.motor_commands(0.05 * k, OWN) == pytest.approx((u_half,) * 4)
    assert not ep.status.failsafe
    # the heartbeat stops: failsafe once the 0.5 s timeout has passed, not before
    assert ep.motor_commands(2.0 + 0.49, OWN) == pytest.approx((u_half,) * 4)
    assert ep.motor_commands(2.0 + 0.51, OWN) == (0.3,) * 4
    assert ep.status.failsafe and ep.status.counters["failsafe_entered"] == 1
    # the heartbeat comes back: offboard again, the held command applies
    c.heartbeat()
    ep.receive(2.6)
    assert ep.motor_commands(2.6, OWN) == pytest.approx((u_half,) * 4)
    assert ep.status.offboard and ep.status.counters["failsafe_left"] == 1


@pytest.mark.concurrent  # no clock, no network
def test_px4s_output_stage_by_hand() -> None:
    """PX4 v1.15's FunctionMotors for motors that are not reversible, worked by hand:
    u = -b/2a + sqrt(b^2/4a^2 + rel/a) with a = THR_MDL_FAC, b = 1 - a; a NaN thrust compares
    neither above nor below zero, so with a > 0 it is u = 0 (the armed minimum) and with a = 0
    it stays NaN (the disarmed value: stopped); a negative thrust is NaN (stopped); above 1 the
    output saturates."""
    from sim_bridge.dds_endpoint import px4_motor_outputs

    thrust = np.array([0.375, 0.25, 0.0, math.nan, -0.2, math.inf, -math.inf, 1.7])
    # a = 0.5: 0.375 -> -0.5 + sqrt(0.25 + 0.75) = 0.5; 0.25 -> -0.5 + sqrt(0.75) = 0.3660254
    expected = [0.5, math.sqrt(0.75) - 0.5, 0.0, 0.0, math.nan, 1.0, math.nan, 1.0]
    np.testing.assert_allclose(px4_motor_outputs(thrust, 0.5), expected, atol=1e-12)
    # a = 0: the thrust is the command; NaN stays NaN
    expected = [0.375, 0.25, 0.0, math.nan, math.nan, 1.0, math.nan, 1.0]
    np.testing.assert_allclose(px4_motor_outputs(thrust, 0.0), expected, atol=1e-12)
    # a = 1 (b = 0): u = sqrt(rel)
    np.testing.assert_allclose(px4_motor_outputs(np.array([0.25, 0.81, math.nan]), 1.0),
                               [0.5, 0.9, 0.0], atol=1e-12)


def test_the_heartbeat_is_judged_by_its_stamp(endpoint) -> None:
    """A heartbeat stamped 0 is stamped on arrival; one stamped with the vehicle's time counts
    from that time, so heartbeats that keep flowing with an old stamp let offboard time out."""
    ep, c = endpoint
    c.fly_offboard([0.5] * 4)
    ep.receive(10.0)
    assert ep.status.offboard
    # stamped with the vehicle's time at every beat: fresh
    for k in range(1, 21):
        c.heartbeat(stamp_us=round((10.0 + 0.05 * k) * 1e6))
        ep.receive(10.0 + 0.05 * k)
        ep.motor_commands(10.0 + 0.05 * k, OWN)
    assert not ep.status.failsafe and ep.status.counters["stale_heartbeats"] == 0
    # the stamp stops advancing (a stalled companion's last telemetry time), the beats go on:
    # failsafe once that stamp is older than the 0.5 s timeout, though beats still arrive
    for k in range(1, 21):
        t = 11.0 + 0.05 * k
        c.heartbeat(stamp_us=11_000_000)
        ep.receive(t)
        ep.motor_commands(t, OWN)
        assert ep.status.failsafe == (t - 11.0 > 0.5 + 1e-9), t
    assert ep.status.counters["stale_heartbeats"] >= 9  # the beats after 11.5 s
    # stamped 0 again: stamped on arrival, fresh, offboard again
    c.heartbeat()
    ep.receive(12.05)
    ep.motor_commands(12.05, OWN)
    assert ep.status.offboard and not ep.status.failsafe


# -- the follower's vehicle against the endpoint ---------------------------------------------

def test_dds_vehicle_arms_switches_and_sends_thrust(endpoint) -> None:
    from follower.px4_dds_vehicle import Px4DdsVehicle

    ep, c = endpoint
    stop = threading.Event()

    def autopilot() -> None:  # the simulated PX4 at 500 Hz on its own clock
        k = 0
        while not stop.is_set():
            k += 1
            _clock(ep, k * 0.002)
            ep.receive(k * 0.002)
            if k % 50 == 0:
                ep.send(ep.heartbeat())  # VehicleStatus
            time.sleep(0.002)

    th = threading.Thread(target=autopilot, daemon=True)
    vehicle = None
    try:
        th.start()
        t0 = time.monotonic()
        vehicle = Px4DdsVehicle(1, 0, DdsTarget("ep{unit}", c.acks.participant.domain_id),
                                thr_mdl_fac=0.5)
        vehicle.wait_for("HEARTBEAT", 5.0)
        assert not vehicle.armed
        assert vehicle.arm(True) and vehicle.armed
        assert vehicle.set_offboard() and vehicle.main_mode == PX4_MAIN_MODE_OFFBOARD
        vehicle.send_motor_command(MotorCommand(1, 123, (0.5, 0.5, 0.0, 1.0)))
        deadline = time.monotonic() + 2.0
        while ep.status.counters["commands_applied"] == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        # the follower's command is a throttle u; on the wire the thrust 0.5 u^2 + 0.5 u, which
        # PX4's inverse model turns back into u
        assert ep.status.controls == pytest.approx((0.5, 0.5, 0.0, 1.0), abs=1e-6)
        # the offboard heartbeat beats on its own thread at HEARTBEAT_HZ by the test's clock:
        # one at once, then one per 1/20 s wait at most (an Event's wait never returns early),
        # and not below half the rate on a busy machine; the simulated PX4 (its own thread) took no
        # more than were written (the first may go before the endpoint's reader is matched)
        from follower.px4_dds_vehicle import HEARTBEAT_HZ

        sent = vehicle.counts["offboard_heartbeats"]
        elapsed_s = time.monotonic() - t0
        assert 1 + 0.5 * HEARTBEAT_HZ * (elapsed_s - 0.2) <= sent <= 2 + HEARTBEAT_HZ * elapsed_s
        assert 0 < ep.status.counters["rx_offboard_control_mode"] <= sent
    finally:
        stop.set()
        th.join(2.0)
        if vehicle is not None:
            vehicle.close()


def test_a_stalled_follower_keeps_offboard_only_while_its_heartbeat_is_fresh(endpoint) -> None:
    """The follower's loop stalls (nothing polled: its telemetry time stands still) for over three
    times COM_OF_LOSS_T (0.5 s here) while its heartbeat thread beats on: the heartbeats are
    stamped on arrival, so the simulated PX4 stays in offboard. The heartbeat stops: failsafe
    within the timeout (and the simulator's period) of the last beat."""
    from follower.px4_dds_vehicle import Px4DdsVehicle

    ep, c = endpoint
    stop = threading.Event()
    clock = {"t": 0.0}

    def autopilot() -> None:  # the simulated PX4 on the wall clock, every 2 ms
        t0 = time.monotonic()
        k = 0
        while not stop.is_set():
            k += 1
            t = time.monotonic() - t0
            clock["t"] = t
            _clock(ep, t)
            ep.receive(t)
            ep.motor_commands(t, OWN)
            if k % 5 == 0:  # VehicleOdometry at 100 Hz: the follower's clock, while it polls
                ms = int(t * 1e3)
                ep.send(mavlink.MAVLink_attitude_quaternion_message(ms, 1, 0, 0, 0, 0, 0, 0,
                                                                    [0.0] * 4))
                ep.send(mavlink.MAVLink_local_position_ned_message(ms, 0, 0, -1, 0, 0, 0))
            if k % 50 == 0:
                ep.send(ep.heartbeat())
            time.sleep(0.002)

    th = threading.Thread(target=autopilot, daemon=True)
    vehicle = None
    try:
        th.start()
        vehicle = Px4DdsVehicle(1, 0, DdsTarget("ep{unit}", c.acks.participant.domain_id),
                                thr_mdl_fac=0.5)
        vehicle.wait_for("HEARTBEAT", 5.0)
        assert vehicle.arm(True) and vehicle.set_offboard()
        vehicle.send_motor_command(MotorCommand(1, 123, (0.5, 0.5, 0.5, 0.5)))
        vehicle.poll(0.05)
        assert vehicle._t_us > 0  # it has the vehicle's time: a stamp of its own would be that
        stalled_at = clock["t"]
        time.sleep(1.6)  # the stall: no poll, no command, only the heartbeat thread
        assert clock["t"] - stalled_at > 3 * ep.timeout_s
        assert ep.status.offboard and not ep.status.failsafe
        assert ep.status.counters["failsafe_entered"] == 0
        assert ep.status.counters["stale_heartbeats"] == 0
        vehicle.close()  # the heartbeat thread ends
        last_beat = ep.heartbeat_s
        deadline = time.monotonic() + 3.0
        while not ep.status.failsafe and time.monotonic() < deadline:
            time.sleep(0.01)
        assert ep.status.failsafe
        # entered one timeout after the last beat (the simulated PX4 looks every 2 ms; on a
        # busy machine its thread may be late by tens of ms)
        assert ep.status.failsafe_since_s - last_beat == pytest.approx(ep.timeout_s, abs=0.1)
        vehicle = None
    finally:
        stop.set()
        th.join(2.0)
        if vehicle is not None:
            vehicle.close()


# -- a whole flight, watched from outside ------------------------------------------------------
# The subscriber's types are declared here, from PX4 v1.15's msg files, not imported.

@dataclass
class OffboardControlMode_(IdlStruct, typename="px4_msgs::msg::dds_::OffboardControlMode_"):
    timestamp: t.uint64
    position: bool
    velocity: bool
    acceleration: bool
    attitude: bool
    body_rate: bool
    thrust_and_torque: bool
    direct_actuator: bool


@dataclass
class ActuatorMotors_(IdlStruct, typename="px4_msgs::msg::dds_::ActuatorMotors_"):
    timestamp: t.uint64
    timestamp_sample: t.uint64
    reversible_flags: t.uint16
    control: t.array[t.float32, 12]


@dataclass
class VehicleCommand_(IdlStruct, typename="px4_msgs::msg::dds_::VehicleCommand_"):
    timestamp: t.uint64
    param1: t.float32
    param2: t.float32
    param3: t.float32
    param4: t.float32
    param5: t.float64
    param6: t.float64
    param7: t.float32
    command: t.uint32
    target_system: t.uint8
    target_component: t.uint8
    source_system: t.uint8
    source_component: t.uint16
    confirmation: t.uint8
    from_external: bool


def _leader_commands(tlog: str) -> dict[int, tuple[float, ...]]:
    """Every leader command a follower received: time_usec -> motors 1..4."""
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(tlog)
    out = {}
    while (msg := conn.recv_match(type="SET_ACTUATOR_CONTROL_TARGET")) is not None:
        if msg.get_srcSystem() == 250:
            out[msg.time_usec] = tuple(msg.controls[:4])
    return out


# The watcher's socket may buffer 4 MiB (the kernel allows it here; cyclonedds asks 1 MiB by
# default): best effort drops whatever arrives while the receive buffer is full
WATCHER_DDS_CONFIG = ("<CycloneDDS><Domain><General><AllowMulticast>spdp</AllowMulticast>"
                      "</General><Internal><SocketReceiveBufferSize max='4MiB'/></Internal>"
                      "</Domain></CycloneDDS>")


class _Watcher:
    """A plain subscriber in this process: every sample with its arrival time, in a thread.

    Its readers keep every sample until taken, so a watcher thread that the busy machine leaves
    unscheduled for a while loses nothing (a history of 256 was 0.5 s at 500 Hz: one CI run lost
    1.2 % of the commands that way, or in the socket)."""

    def __init__(self, domain: int, namespaces: list[str]) -> None:
        with contextlib.suppress(DDSException):  # a domain this process already opened is joined
            self.domain = Domain(domain, WATCHER_DDS_CONFIG)
        self.dp = DomainParticipant(domain)
        qos = Qos(Policy.Reliability.BestEffort, Policy.Durability.Volatile, Policy.History.KeepAll)
        self.readers = {}
        for ns in namespaces:
            for name, kind in (("offboard_control_mode", OffboardControlMode_),
                               ("actuator_motors", ActuatorMotors_),
                               ("vehicle_command", VehicleCommand_)):
                topic = f"rt/{ns}/fmu/in/{name}"
                self.readers[(ns, name)] = DataReader(self.dp, Topic(self.dp, topic, kind), qos)
        self.pubs = BuiltinDataReader(self.dp, BuiltinTopicDcpsPublication)
        self.samples: dict[tuple[str, str], list[tuple[float, object]]] = {
            k: [] for k in self.readers}
        self.endpoints: dict[str, str] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            now = time.monotonic()
            for key, r in self.readers.items():
                self.samples[key].extend((now, s) for s in r.take(N=256)
                                         if hasattr(s, "timestamp"))
            for p in self.pubs.take(N=64):
                if hasattr(p, "topic_name"):
                    self.endpoints[p.topic_name] = p.type_name
            time.sleep(0.001)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)


# measured on this machine: 0.25 lap, ideal plant, real time, through DDS: 7.0e-5 to 8.3e-5 m
# over five runs on 2026-12-15; 1.31e-4 to 1.47e-4 m over four on 2026-12-17 (1.31e-4 also on
# the code before that day's DDS changes: a change in between moved it, not traced); bounded
# like the MAVSDK flight (three times the largest).
# One run of eight that day reached 1.6e-3 m with the loop held: not understood
# (docs/known-limits.md).
DDS_MEAN_M = 1.47e-4
REAL_TIME_HELD_PCT = 5.0


def test_a_flight_through_dds_puts_every_command_on_the_wire_as_px4_takes_it(tmp_path) -> None:
    domain = _domain()
    base = free_udp_base(170, lo=21000, hi=60000) + 20
    watcher = _Watcher(domain, ["fly0", "fly1"])
    try:
        time.sleep(0.5)
        r = run_mars("fly", "2x1", "--vehicle", f"px4-dds:fly{{unit}}@{domain}", "--laps",
                     "0.25", "--profile", "ideal", "--base-port", str(base), "--log",
                     str(tmp_path / "f.rrd"), "--json", timeout_s=240)
        time.sleep(0.2)
    finally:
        watcher.stop()
    assert r.returncode in (0, 1), r.stderr[-3000:]  # 1: flown to the end, not completed
    summary = json.loads(r.stdout)
    # a real-time flight may fail only where the machine cannot hold the leader's periods; the
    # wire is judged all the same
    assert r.returncode == 0 or summary["deadline_miss_pct"] > REAL_TIME_HELD_PCT, summary
    cfg = load_config("2x1")
    rates: list[float] = []
    agreements: list[float] = []
    # type and topic names as the agent would declare them, seen in DDS discovery
    for ns in ("fly0", "fly1"):
        for name, kind in (("offboard_control_mode", "OffboardControlMode_"),
                           ("actuator_motors", "ActuatorMotors_"),
                           ("vehicle_command", "VehicleCommand_")):
            assert watcher.endpoints.get(f"rt/{ns}/fmu/in/{name}") == \
                f"px4_msgs::msg::dds_::{kind}"
    for unit, (f, v) in enumerate(zip(summary["followers"], summary["vehicles"], strict=True)):
        ns = f"fly{unit}"
        sysid = cfg.units[unit].system_id
        motors = watcher.samples[(ns, "actuator_motors")]
        written = f["vehicle_io"]["actuator_motors"]
        # every command the follower forwarded went out as one ActuatorMotors; best effort on
        # loopback loses none here (measured), a few per thousand are allowed
        assert written == f["forwarded"] + f["arm_attempts"]
        assert len(motors) >= 0.995 * written
        assert v["commands_applied"] >= 0.99 * written
        for _, m in motors:
            assert len(m.control) == 12 and m.reversible_flags == 0
            assert all(math.isnan(c) for c in m.control[4:])
            assert all(0.0 <= c <= 1.0 for c in m.control[:4])
        # at the control rate (the follower's own 2 ms pacer), counted at this end
        arrivals = [a for a, _ in motors]
        rates.append(len(motors) / (arrivals[-1] - arrivals[0]))
        # the thrust on the wire is the leader's command (as the follower's .tlog holds it)
        # through the unit's thrust curve
        # (stamp 0: motors off, before the first command and after the leader's disarm)
        stamps = [m.timestamp_sample for _, m in motors if m.timestamp_sample]
        assert stamps == sorted(stamps)
        # (a follower bridging a gap sends the mean of recent commands instead: rare)
        leader = _leader_commands(summary["tlogs"][f"follower{unit}"])
        window = motors[len(motors) // 4: len(motors) // 2]  # in flight
        agree = sum(np.allclose(m.control[:4], relative_thrust(
            np.asarray(leader[m.timestamp_sample]), cfg.unit.thr_mdl_fac), atol=1e-6)
            for _, m in window if m.timestamp_sample in leader)  # float32 on the wire
        agreements.append(agree / len(window))
        # the offboard heartbeat: direct actuators only, sent above 2 Hz all along (20 Hz
        # sent). Timed by the writer's own stamps (DDS source timestamps): what the follower
        # sent when, not when this watcher thread, sharing two cores with the flight, got
        # round to taking it
        beats = watcher.samples[(ns, "offboard_control_mode")]
        assert all(b.direct_actuator and not (b.position or b.velocity or b.acceleration or
                                              b.attitude or b.body_rate or b.thrust_and_torque)
                   for _, b in beats)
        times = sorted(b.sample_info.source_timestamp * 1e-9 for _, b in beats)
        assert max(np.diff(times)) < 0.5
        assert len(beats) / (times[-1] - times[0]) > 10.0
        # arming and offboard as VehicleCommand to this unit, from outside
        cmds = [(c.command, c.param1, c.param2, c.target_system, c.from_external)
                for _, c in watcher.samples[(ns, "vehicle_command")]]
        assert (400, 1.0, 0.0, sysid, True) in cmds
        assert (176, 1.0, float(PX4_MAIN_MODE_OFFBOARD), sysid, True) in cmds
        assert not any(k.startswith("refused_") and n for k, n in v.items())
    print(json.dumps({k: summary.get(k) for k in ("mean_position_error_m", "deadline_miss_pct",
                                                   "outcome")} | {"rates_hz": rates}))
    if judge_real_time(summary, REAL_TIME_HELD_PCT):
        assert summary["outcome"] == "completed"
        assert summary["mean_position_error_m"] <= 3 * DDS_MEAN_M
    # the followers' own 500 Hz pacer shares a CPU with the simulator: measured 474-478 Hz at the
    # subscriber in calm runs, 259-418 Hz in busy ones (8 flights, 2026-12-15), 449-454 Hz over
    # the whole span (the motors-off beats before the first command count in it; 2026-12-25);
    # never more than the control rate, and far above what a backend that lost commands would show
    assert all(200.0 < rate < 510.0 for rate in rates), rates
    # the wire carries the leader's own commands: measured 100 % of the in-flight window in every
    # flight (a bridged gap sends the mean of recent commands instead: rare)
    assert all(a > 0.9 for a in agreements), agreements


@pytest.mark.concurrent  # no clock, no network
def test_fly_refuses_dds_in_lockstep_and_bad_targets() -> None:
    for extra, what in ((["--vehicle", "px4-dds", "--lockstep"], "real time only"),
                        (["--vehicle", "px4-dds:bad-name"], "namespace"),
                        (["--vehicle", "px4-dds:x@999"], "domain"),
                        (["--vehicle", "dds"], "--vehicle")):
        r = run_mars("fly", "2x1", *extra, timeout_s=60)
        assert r.returncode == 2 and what in r.stderr, (extra, r.stderr)


@pytest.mark.concurrent  # no clock, no network
def test_thrust_curve_round_trip_used_by_both_ends() -> None:
    """The follower sends thrust(u) and the endpoint inverts it: the identity over [0, 1]."""
    from flightstack.model.thrust_curve import force_to_command

    u = np.linspace(0.0, 1.0, 101)
    for fac in (0.0, 0.3, 1.0):
        back = force_to_command(relative_thrust(u, fac), 0.0, 1.0, fac)
        assert np.allclose(back, u, atol=1e-9)

