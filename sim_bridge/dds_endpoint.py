"""One unit's PX4 v1.15 as a companion computer sees it through the Micro XRCE-DDS Agent.

Takes ``fmu/in/offboard_control_mode`` (the offboard heartbeat; only ``direct_actuator`` is
simulated), ``fmu/in/vehicle_command`` (arm/disarm, set mode; each answered on
``fmu/out/vehicle_command_ack``) and ``fmu/in/actuator_motors`` (normalised thrust of motors
0..3, turned into motor commands as PX4's output stage does: `px4_motor_outputs`, the inverse
``THR_MDL_FAC`` model and its NaN rule). The heartbeat is judged by its stamp, as PX4 does: a
stamp of 0 is stamped on arrival, an old stamp keeps nothing alive. Publishes
``fmu/out/vehicle_odometry`` at the simulator's telemetry rate, ``sensor_combined`` at the IMU's
rate up to 100 Hz (a DDS write costs about four UDP sends here) and ``vehicle_status`` once a
second and at every change.

As in PX4, only the OffboardControlMode heartbeat keeps offboard alive: motor commands that stop
while the heartbeat goes on leave the motors at the last command (the follower's watchdog must
act); a silent heartbeat for longer than the offboard timeout is the failsafe (AUTO.LAND, here
the simulator's open-loop descent). Switching to offboard is refused until a heartbeat has
arrived. The simulator speaks MAVLink inside: this endpoint translates what it is handed
(``send``) into the PX4 topics, as PX4's uORB bridge would publish them. Real time only.
"""

from __future__ import annotations

import contextlib
import math

import numpy as np
from cyclonedds.core import DDSException
from cyclonedds.domain import Domain, DomainParticipant
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic

from flightstack.model.thrust_curve import force_to_command
from flightstack.wire.protocol import PX4_MAIN_MODE_OFFBOARD, PX4_MAIN_MODE_POSCTL, mavlink
from flightstack.wire.px4_msgs import (
    ARMING_STATE_ARMED,
    ARMING_STATE_DISARMED,
    FROM_PX4,
    POSE_FRAME_NED,
    TO_PX4,
    VEHICLE_CMD_COMPONENT_ARM_DISARM,
    VEHICLE_CMD_DO_SET_MODE,
    VEHICLE_CMD_RESULT_ACCEPTED,
    VEHICLE_CMD_RESULT_DENIED,
    VEHICLE_CMD_RESULT_TEMPORARILY_REJECTED,
    VEHICLE_CMD_RESULT_UNSUPPORTED,
    VEHICLE_TYPE_ROTARY_WING,
    VELOCITY_FRAME_NED,
    DdsTarget,
    SensorCombined,
    VehicleCommand,
    VehicleCommandAck,
    VehicleOdometry,
    VehicleStatus,
    domain_config,
    px4_reader_qos,
    px4_writer_qos,
    take_samples,
    topic_name,
)
from flightstack.wire.tlog import NullTlog
from sim_bridge.endpoint import OwnFlight, UnitStatus

_NAN3 = [math.nan] * 3


def px4_motor_outputs(thrust: np.ndarray, thr_mdl_fac: float) -> np.ndarray:
    """PX4 v1.15's output stage for motors that are not reversible (``FunctionMotors``): the
    normalised thrusts of ``actuator_motors`` in, each motor's command in [0, 1] out, NaN where
    the motor is stopped (its disarmed value).

    With ``THR_MDL_FAC`` = f > 0 the thrust model rel = f u^2 + (1 - f) u is inverted first,
    and there a NaN thrust compares neither above nor below zero: it becomes u = 0, the armed
    minimum output, not a stop. A negative thrust is a stop; with f = 0 a NaN stays NaN (a stop)
    too. Above 1 is clipped to full output.
    """
    c = np.asarray(thrust, dtype=float)
    with np.errstate(invalid="ignore"):
        positive = c > 0
        # PX4's inverse thrust model (the same root as the follower's); above 1: full output
        u = np.where(positive, force_to_command(np.where(positive, c, 0.0), 0.0, 1.0,
                                                thr_mdl_fac), 0.0)
        u = np.where(c < 0, np.nan, u)  # a negative thrust: a stop
    if not thr_mdl_fac > 0.0:
        u = np.where(np.isnan(c), np.nan, u)  # no thrust model: NaN passes on, a stop
    return u
SENSOR_COMBINED_PERIOD_US = 10_000  # at most 100 Hz, as PX4's vehicle_odometry
SIM_HISTORY = 256  # samples each input topic's reader keeps (0.5 s of commands at 500 Hz)
_MAV_TYPE_QUADROTOR = 2

_DOMAINS: dict[int, Domain] = {}


def open_participant(domain: int) -> DomainParticipant:
    """A participant on ``domain``, the domain opened with `domain_config` (once per process;
    a domain already open here is joined as it is)."""
    config = domain_config()
    if config is not None and domain not in _DOMAINS:
        with contextlib.suppress(DDSException):
            _DOMAINS[domain] = Domain(domain, config)  # lives as long as the process
    return DomainParticipant(domain)


class DdsUnitEndpoint:
    """The PX4 topics of one simulated unit, in the namespace the target gives it."""

    sock = None  # nothing to select on: `receive` is called at every period
    gcs = None  # no ground-station link: PX4's DDS bridge carries no MAVLink
    battery = None  # no battery topic bridged
    ulog = None  # no PX4 log written for a DDS unit

    def __init__(self, index: int, system_id: int, participant: DomainParticipant,
                 target: DdsTarget, offboard_timeout_s: float, thr_mdl_fac: float) -> None:
        self.index = index
        self.system_id = system_id
        self.namespace = target.unit_namespace(index, system_id)
        self.timeout_s = offboard_timeout_s
        self.thr_mdl_fac = thr_mdl_fac  # the unit's THR_MDL_FAC parameter
        self.status = UnitStatus()
        self.tlog = NullTlog()  # DDS samples are not MAVLink frames: no .tlog of this side
        self.heartbeat_s = -math.inf  # the last OffboardControlMode with direct_actuator
        # PX4's subscribers keep a few samples; the stand-in keeps half a second of them, so that
        # a simulator the machine left unscheduled for a while still counts (and applies, the
        # newest last) every command that reached it (a history of 32 lost 6 % once in CI)
        self._readers = {name: DataReader(participant, Topic(
            participant, topic_name(self.namespace, name), kind), px4_reader_qos(SIM_HISTORY))
            for name, kind in TO_PX4.items()}
        self._writers = {name: DataWriter(participant, Topic(
            participant, topic_name(self.namespace, name), kind), px4_writer_qos())
            for name, kind in FROM_PX4.items()}
        self._t_us = 0
        self._next_imu_us = 0
        self._attitude: mavlink.MAVLink_attitude_quaternion_message | None = None
        self._armed_at_us = 0
        self._reported: tuple[bool, int, bool] | None = None

    def close(self) -> None:
        self._readers.clear()
        self._writers.clear()

    # -- from the simulator -----------------------------------------------------------------

    def heartbeat(self) -> mavlink.MAVLink_message:
        st = self.status
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if st.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        return mavlink.MAVLink_heartbeat_message(
            _MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base, st.custom_mode,
            mavlink.MAV_STATE_ACTIVE, 3)

    def send(self, msg: mavlink.MAVLink_message) -> None:
        """What the simulator hands a unit, published as PX4 publishes it on DDS."""
        kind = msg.get_type()
        if kind == "ODOMETRY":
            self._t_us = int(msg.time_usec)
        elif kind == "ATTITUDE_QUATERNION":
            self._attitude = msg
        elif kind == "LOCAL_POSITION_NED" and self._attitude is not None:
            a = self._attitude
            self._write("vehicle_odometry", VehicleOdometry(
                self._t_us, self._t_us, POSE_FRAME_NED, [msg.x, msg.y, msg.z],
                [a.q1, a.q2, a.q3, a.q4], VELOCITY_FRAME_NED, [msg.vx, msg.vy, msg.vz],
                [a.rollspeed, a.pitchspeed, a.yawspeed], _NAN3, _NAN3, _NAN3, 0, 0))
        elif kind == "HIGHRES_IMU" and msg.time_usec >= self._next_imu_us:
            self._next_imu_us = int(msg.time_usec) + SENSOR_COMBINED_PERIOD_US
            self._write("sensor_combined", SensorCombined(
                int(msg.time_usec), [msg.xgyro, msg.ygyro, msg.zgyro], 0, 0,
                [msg.xacc, msg.yacc, msg.zacc], 0, 0, 0, 0, 0))
        elif kind == "HEARTBEAT":
            self._publish_status()
        elif kind != "HIGHRES_IMU":  # ESC_STATUS, SYSTEM_TIME, STATUSTEXT: no PX4 DDS topic
            self.status.counters[f"not_on_dds_{kind}"] += 1

    def flush(self) -> None:
        """Nothing is queued: each DDS sample is written as it is made."""

    def _write(self, name: str, sample: object) -> None:
        self._writers[name].write(sample)
        self.status.counters[f"tx_{name}"] += 1

    def _publish_status(self) -> None:
        st = self.status
        nav = st.nav_state
        t = self._t_us
        self._write("vehicle_status", VehicleStatus(
            t, self._armed_at_us if st.armed else 0, 0,
            ARMING_STATE_ARMED if st.armed else ARMING_STATE_DISARMED, 0, 0, t, nav, nav, 0,
            0, 0, 0, 0, VEHICLE_TYPE_ROTARY_WING, st.failsafe, False, 0, False, 0, False, False,
            False, False, False, _MAV_TYPE_QUADROTOR, self.system_id, 1, False, True, True,
            False, False, False, False, False, False, False, False, False, True))
        self._reported = (st.armed, st.main_mode, st.failsafe)

    # -- from the companion -----------------------------------------------------------------

    def receive(self, sim_time_s: float) -> None:
        """Take what has arrived on the three input topics and act on it."""
        st = self.status
        for sample in take_samples(self._readers["offboard_control_mode"], SIM_HISTORY):
            st.counters["rx_offboard_control_mode"] += 1
            if not sample.direct_actuator:
                st.counters["refused_not_direct_actuator"] += 1
                continue
            # PX4 judges the heartbeat by its stamp (the vehicle's clock, us); a stamp of 0 is
            # stamped on arrival. A stale stamp refreshes nothing: the offboard signal ages.
            stamp_us = int(sample.timestamp)
            at_s = sim_time_s if stamp_us == 0 else stamp_us * 1e-6
            if sim_time_s - at_s > self.timeout_s:
                st.counters["stale_heartbeats"] += 1
            self.heartbeat_s = max(self.heartbeat_s, at_s)
            # the offboard signal, as PX4 counts it
            st.last_command_sim_s = max(st.last_command_sim_s, at_s)
        for sample in take_samples(self._readers["vehicle_command"], SIM_HISTORY):
            st.counters["rx_vehicle_command"] += 1
            if sample.target_system not in (0, self.system_id):
                st.counters["refused_wrong_target"] += 1
                continue
            self._command(sample, sim_time_s)
        for sample in take_samples(self._readers["actuator_motors"], SIM_HISTORY):
            st.counters["rx_actuator_motors"] += 1
            self._motors(sample)
        if self._reported != (st.armed, st.main_mode, st.failsafe):
            self._publish_status()

    def _motors(self, sample) -> None:
        st = self.status
        thrust = np.asarray(sample.control[:4], dtype=float)
        if any(math.isfinite(c) for c in sample.control[4:]):
            st.counters["unused_channels_not_nan"] += 1
        u = px4_motor_outputs(thrust, self.thr_mdl_fac)
        stopped = np.isnan(u)
        st.counters["motors_stopped"] += int(stopped.sum())
        st.counters["motors_at_minimum"] += int((np.isnan(thrust) & ~stopped).sum())
        st.controls = tuple(float(x) for x in np.where(stopped, 0.0, u))
        st.commands_this_step += 1
        st.counters["commands_applied"] += 1

    def _command(self, cmd: VehicleCommand, now_s: float) -> None:
        st = self.status
        if cmd.command == VEHICLE_CMD_COMPONENT_ARM_DISARM:
            arm = cmd.param1 >= 0.5
            if arm and not st.armed:
                self._armed_at_us = self._t_us
            st.armed = arm
            if not arm:
                st.failsafe = False
                st.main_mode, st.sub_mode = PX4_MAIN_MODE_POSCTL, 0
            self._publish_status()  # the new state before the ack, as PX4's commander does
            self._ack(cmd, VEHICLE_CMD_RESULT_ACCEPTED)
        elif cmd.command == VEHICLE_CMD_DO_SET_MODE:
            main = round(cmd.param2) if math.isfinite(cmd.param2) else -1
            if main == PX4_MAIN_MODE_OFFBOARD:
                if now_s - self.heartbeat_s > self.timeout_s:
                    # PX4: offboard is not available without the offboard signal
                    st.counters["refused_offboard_without_heartbeat"] += 1
                    self._ack(cmd, VEHICLE_CMD_RESULT_TEMPORARILY_REJECTED)
                    return
            elif main != PX4_MAIN_MODE_POSCTL:
                self._ack(cmd, VEHICLE_CMD_RESULT_DENIED)
                return
            st.offboard_since_s = now_s
            st.main_mode, st.sub_mode = main, 0
            st.failsafe = False
            self._publish_status()
            self._ack(cmd, VEHICLE_CMD_RESULT_ACCEPTED)
        else:
            self._ack(cmd, VEHICLE_CMD_RESULT_UNSUPPORTED)

    def _ack(self, cmd: VehicleCommand, result: int) -> None:
        self.status.counters[f"ack_{cmd.command}_{result}"] += 1
        self._write("vehicle_command_ack", VehicleCommandAck(
            self._t_us, cmd.command, result, 0, 0, cmd.source_system, cmd.source_component,
            False))

    # -- autopilot logic --------------------------------------------------------------------

    def motor_commands(self, now_s: float, own: OwnFlight) -> tuple[float, ...]:
        """The motors now, with PX4's offboard-loss handling on the heartbeat."""
        st = self.status
        if st.autopilot(now_s, self.timeout_s, own) is not None:
            self._publish_status()
        return st.outputs(now_s, own)
