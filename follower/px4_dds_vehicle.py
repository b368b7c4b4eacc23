"""A unit running PX4 v1.15 or later, reached over uXRCE-DDS with the cyclonedds binding (no ROS).

PX4's ``uxrce_dds_client`` talks to a Micro XRCE-DDS Agent, which puts PX4's topics on DDS
(types and names: `flightstack.wire.px4_msgs`). This vehicle streams ``OffboardControlMode`` with
only ``direct_actuator`` set at `HEARTBEAT_HZ` from the moment it exists, from a thread of its
own (PX4 needs the signal before it switches to offboard, and fails safe when it stops: a busy
forwarding loop must not stop it), stamped 0 so that PX4 stamps it on arrival, arms and
switches to offboard with ``VehicleCommand`` and checks each ``VehicleCommandAck``, and sends
every motor command as ``ActuatorMotors``: motors 0..3 the normalised *thrust* of the command
(PX4 applies its inverse ``THR_MDL_FAC`` model to it in direct mode as in any other), channels
4..11 NaN.

Telemetry arrives as ``VehicleOdometry`` (the unit's pose, velocity and rates), ``VehicleStatus``
(arming state, navigation state) and ``SensorCombined`` (the IMU); `receive` hands them on as
the MAVLink frames the follower already knows (``ODOMETRY``, ``ATTITUDE_QUATERNION``,
``LOCAL_POSITION_NED``, ``HEARTBEAT``, ``HIGHRES_IMU``), packed and signed with the follower's
own encoder (so that they go on to the leaders as they are), and the rest of the follower is
the same for every vehicle. PX4's default topic list has no ESC telemetry: the rotor monitor has
nothing to judge on this path. Real time only.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections import Counter

from cyclonedds.core import DDSException
from cyclonedds.domain import Domain, DomainParticipant
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic

from flightstack.model.thrust_curve import relative_thrust
from flightstack.wire.protocol import (
    PX4_MAIN_MODE_OFFBOARD,
    PX4_MAIN_MODE_POSCTL,
    Frame,
    MotorCommand,
    mavlink,
    new_encoder,
    px4_custom_mode,
)
from flightstack.wire.px4_msgs import (
    ARMING_STATE_ARMED,
    ARMING_STATE_DISARMED,
    FROM_PX4,
    NAVIGATION_STATE_AUTO_LAND,
    NAVIGATION_STATE_OFFBOARD,
    TO_PX4,
    VEHICLE_CMD_COMPONENT_ARM_DISARM,
    VEHICLE_CMD_DO_SET_MODE,
    VEHICLE_CMD_RESULT_ACCEPTED,
    ActuatorMotors,
    DdsTarget,
    OffboardControlMode,
    VehicleCommand,
    companion_reader_qos,
    companion_writer_qos,
    domain_config,
    motor_controls,
    take_samples,
    topic_name,
)
from flightstack.wire.tlog import NullTlog, Tlog
from follower.mavlink_vehicle import first_of_kind
from follower.vehicle import Latest

HEARTBEAT_HZ = 20.0  # OffboardControlMode; PX4 wants more than 2 Hz
OWN_SYSTEM_ID = 245  # as the MAVLink vehicles introduce themselves
OWN_COMPONENT_ID = 191
_PX4_MAIN_MODE_AUTO = 4
_PX4_SUB_MODE_AUTO_LAND = 6

_DOMAINS: dict[int, Domain] = {}


def open_participant(domain: int) -> DomainParticipant:
    """A participant on ``domain``, the domain opened with `domain_config` (once per process;
    a domain already open here is joined as it is)."""
    config = domain_config()
    if config is not None and domain not in _DOMAINS:
        with contextlib.suppress(DDSException):
            _DOMAINS[domain] = Domain(domain, config)  # lives as long as the process
    return DomainParticipant(domain)


class Px4DdsVehicle:
    """A `follower.vehicle.Vehicle` over PX4's uXRCE-DDS topics. ``encoder``: what its
    telemetry is packed and signed with (the follower's; default an unsigned one of the unit's
    system id)."""

    def __init__(self, system_id: int, unit: int, target: DdsTarget, thr_mdl_fac: float,
                 encoder: mavlink.MAVLink | None = None) -> None:
        self.system_id = system_id
        self._mav = encoder or new_encoder(system_id, mavlink.MAV_COMP_ID_ONBOARD_COMPUTER)
        self.signs_frames = bool(self._mav.signing.sign_outgoing)
        self.unchecked: frozenset[int] = frozenset()  # nothing to check: built here
        self.tlog: Tlog | NullTlog = NullTlog()  # not MAVLink: nothing of its own to log
        self.namespace = target.unit_namespace(unit, system_id)
        self.thr_mdl_fac = thr_mdl_fac  # must equal the unit's THR_MDL_FAC parameter
        self._dp = open_participant(target.domain)
        self._writers = {name: DataWriter(self._dp, Topic(
            self._dp, topic_name(self.namespace, name), kind), companion_writer_qos())
            for name, kind in TO_PX4.items()}
        self._readers = {name: DataReader(self._dp, Topic(
            self._dp, topic_name(self.namespace, name), kind), companion_reader_qos())
            for name, kind in FROM_PX4.items()}
        self.latest = Latest()
        self.counts: Counter = Counter()
        self.acks: list = []
        self._nav_state: int | None = None
        self._arming_state: int | None = None
        self._status_t_us = -1
        self._t_us = 0  # the vehicle's clock (PX4: microseconds since boot), from telemetry
        self._stop = threading.Event()
        self._beat = self._writers["offboard_control_mode"]
        self._heartbeat()
        self._beating = threading.Thread(target=self._heartbeats, name="offboard-heartbeat",
                                         daemon=True)
        self._beating.start()

    def close(self) -> None:
        self._stop.set()
        self._beating.join(timeout=1.0)
        self._readers.clear()
        self._writers.clear()
        self._dp = None

    def fileno(self) -> int:
        raise OSError("the DDS vehicle has no socket to wait on (real time only)")

    # -- the offboard heartbeat -------------------------------------------------------------

    def _heartbeat(self) -> None:
        # stamped 0: PX4 stamps it on arrival. A stamp of our own (the last telemetry's time)
        # would stop advancing whenever the forwarding loop stalls or telemetry stops, and PX4
        # would take the still-flowing heartbeats as stale and fail safe.
        self._beat.write(OffboardControlMode(0, False, False, False, False, False, False, True))
        self.counts["offboard_heartbeats"] += 1

    def _heartbeats(self) -> None:
        """The heartbeat thread: one every 1 / `HEARTBEAT_HZ` s until `close`."""
        while not self._stop.wait(1.0 / HEARTBEAT_HZ):
            with contextlib.suppress(DDSException):
                self._heartbeat()

    # -- receive ----------------------------------------------------------------------------

    def receive(self, timeout_s: float = 0.0) -> list[Frame]:
        """What has arrived, as MAVLink frames (waiting up to ``timeout_s`` for the first)."""
        deadline = time.monotonic() + max(0.0, timeout_s)
        while True:
            out = [self._store(m) for m in self._take()]
            if out or time.monotonic() >= deadline:
                return out
            time.sleep(min(0.005, max(0.0, deadline - time.monotonic())))

    def poll(self, timeout_s: float = 0.0) -> list[mavlink.MAVLink_message]:
        """What has arrived, as MAVLink messages."""
        return [f.msg for f in self.receive(timeout_s)]

    def _take(self) -> list[mavlink.MAVLink_message]:
        out: list[mavlink.MAVLink_message] = []
        for odo in take_samples(self._readers["vehicle_odometry"]):
            self.counts["vehicle_odometry"] += 1
            self._t_us = max(self._t_us, int(odo.timestamp))
            out.extend(self._odometry(odo))
        for st in take_samples(self._readers["vehicle_status"]):
            self.counts["vehicle_status"] += 1
            if st.system_id not in (0, self.system_id):
                self.counts["refused_wrong_system"] += 1
                continue
            if int(st.timestamp) >= self._status_t_us:  # not older than an ack's state
                self._status_t_us = int(st.timestamp)
                self._arming_state, self._nav_state = int(st.arming_state), int(st.nav_state)
            out.append(self._heartbeat_message())
        for imu in take_samples(self._readers["sensor_combined"]):
            self.counts["sensor_combined"] += 1
            g, a = imu.gyro_rad, imu.accelerometer_m_s2
            out.append(mavlink.MAVLink_highres_imu_message(
                int(imu.timestamp), *a, *g, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0x3F))
        for ack in take_samples(self._readers["vehicle_command_ack"]):
            self.counts["vehicle_command_ack"] += 1
            if ack.target_system in (0, OWN_SYSTEM_ID):
                self.acks.append(ack)
        return out

    def _store(self, msg: mavlink.MAVLink_message) -> Frame:
        frame = Frame.of(self._mav, msg)
        self.latest.put(frame)
        return frame

    def _odometry(self, o) -> list[mavlink.MAVLink_message]:
        """One VehicleOdometry as the follower's three MAVLink views of it."""
        t_us = int(o.timestamp_sample or o.timestamp)
        t_ms = t_us // 1000
        nan21 = [math.nan] + [0.0] * 20
        q, p, v, w = list(o.q), list(o.position), list(o.velocity), list(o.angular_velocity)
        return [
            mavlink.MAVLink_odometry_message(
                t_us, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_NED, *p, q, *v, *w,
                nan21, nan21, int(o.reset_counter), mavlink.MAV_ESTIMATOR_TYPE_UNKNOWN,
                max(0, int(o.quality))),
            mavlink.MAVLink_attitude_quaternion_message(t_ms, *q, *w, [0.0] * 4),
            mavlink.MAVLink_local_position_ned_message(t_ms, *p, *v)]

    def _heartbeat_message(self) -> mavlink.MAVLink_message:
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        main = self.main_mode
        sub = _PX4_SUB_MODE_AUTO_LAND if self._nav_state == NAVIGATION_STATE_AUTO_LAND else 0
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base,
            px4_custom_mode(main, sub), mavlink.MAV_STATE_ACTIVE, 3)

    def wait_for(self, kind: str, timeout_s: float) -> mavlink.MAVLink_message:
        msg = first_of_kind(self.poll, kind, timeout_s)
        if msg is not None:
            return msg
        raise TimeoutError(f"unit {self.system_id}: no {kind} on DDS (rt/{self.namespace}/fmu/"
                           f"out/...) within {timeout_s} s: is the agent running, the domain "
                           "and namespace right?")

    # -- send -------------------------------------------------------------------------------

    def send_motor_command(self, cmd: MotorCommand, frame: bytes | None = None) -> None:
        """Motors 0..3 as normalised thrust (the command through the unit's thrust curve)."""
        thrust = relative_thrust([float(c) for c in cmd.controls], self.thr_mdl_fac)
        self._writers["actuator_motors"].write(ActuatorMotors(
            self._t_us, int(cmd.time_usec), 0, motor_controls(list(thrust))))
        self.counts["actuator_motors"] += 1

    def command(self, command: int, params: tuple[float, ...], timeout_s: float = 2.0) -> int:
        """Send a VehicleCommand and wait for its VehicleCommandAck; returns the result."""
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        deadline = time.monotonic() + timeout_s
        attempt = 0
        self.acks.clear()
        while time.monotonic() < deadline:
            self._writers["vehicle_command"].write(VehicleCommand(
                self._t_us, p[0], p[1], p[2], p[3], p[4], p[5], p[6], command, self.system_id,
                1, OWN_SYSTEM_ID, OWN_COMPONENT_ID, min(attempt, 255), True))
            attempt += 1
            end = min(deadline, time.monotonic() + 0.3)
            while time.monotonic() < end:
                self.poll(0.01)
                for ack in self.acks:
                    if ack.command == command:
                        self._status_t_us = max(self._status_t_us, int(ack.timestamp))
                        return int(ack.result)
        raise TimeoutError(f"unit {self.system_id}: no VehicleCommandAck for command {command}")

    def arm(self, arm: bool = True, timeout_s: float = 2.0) -> bool:
        ok = self.command(VEHICLE_CMD_COMPONENT_ARM_DISARM, (1.0 if arm else 0.0,),
                          timeout_s) == VEHICLE_CMD_RESULT_ACCEPTED
        if ok:  # PX4 reports its new state before the ack; taken here in case it was missed
            self._arming_state = ARMING_STATE_ARMED if arm else ARMING_STATE_DISARMED
        return ok

    def set_offboard(self, timeout_s: float = 2.0) -> bool:
        ok = self.command(VEHICLE_CMD_DO_SET_MODE, (1.0, float(PX4_MAIN_MODE_OFFBOARD), 0.0),
                          timeout_s) == VEHICLE_CMD_RESULT_ACCEPTED
        if ok:
            self._nav_state = NAVIGATION_STATE_OFFBOARD
        return ok

    # -- state ------------------------------------------------------------------------------

    @property
    def armed(self) -> bool:
        return self._arming_state == ARMING_STATE_ARMED

    @property
    def main_mode(self) -> int | None:
        if self._nav_state is None:
            return None
        if self._nav_state == NAVIGATION_STATE_OFFBOARD:
            return PX4_MAIN_MODE_OFFBOARD
        if self._nav_state == NAVIGATION_STATE_AUTO_LAND:
            return _PX4_MAIN_MODE_AUTO
        return PX4_MAIN_MODE_POSCTL
