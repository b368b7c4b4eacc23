"""PX4 v1.15's uXRCE-DDS interface as the Micro XRCE-DDS Agent puts it on DDS (pure: types, names).

The seven ``px4_msgs`` messages a follower uses, declared field by field in the order and with the
sizes of PX4 v1.15's ``msg/OffboardControlMode.msg``, ``msg/ActuatorMotors.msg``,
``msg/VehicleCommand.msg``, ``msg/VehicleCommandAck.msg``, ``msg/VehicleOdometry.msg``,
``msg/VehicleStatus.msg`` and ``msg/SensorCombined.msg`` (constants are not on the wire and only
those used here are named). DDS type names are ROS 2's: ``px4_msgs::msg::dds_::<Name>_``.
Topic names come from ``src/modules/uxrce_dds_client/dds_topics.yaml`` with ROS 2's ``rt/``
prefix and the client's namespace (``uxrce_dds_client start -n NS``): ``rt/NS/fmu/in/...`` and
``rt/NS/fmu/out/...``. QoS as the client creates its entities (PX4 docs, *uXRCE-DDS*, "PX4 ROS 2
QoS settings"): PX4's publishers best effort, transient local, keep last; its subscribers best
effort, volatile, keep last. PX4 v1.16 renamed some of these (``vehicle_status_v1``) and
changed ``VehicleStatus``: this module is the v1.15 interface.
"""

# no `from __future__ import annotations`: cyclonedds reads the field types at run time
import math
import os
import re
from dataclasses import dataclass

from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import array, float32, float64, int8, int32, uint8, uint16, uint32, uint64
from cyclonedds.internal import InvalidSample
from cyclonedds.qos import Policy, Qos

TYPE_PREFIX = "px4_msgs::msg::dds_::"
N_MOTOR_CHANNELS = 12  # ActuatorMotors.NUM_CONTROLS

# VehicleCommand.command (MAVLink's MAV_CMD numbers)
VEHICLE_CMD_DO_SET_MODE = 176
VEHICLE_CMD_COMPONENT_ARM_DISARM = 400
# VehicleCommandAck.result
VEHICLE_CMD_RESULT_ACCEPTED = 0
VEHICLE_CMD_RESULT_TEMPORARILY_REJECTED = 1
VEHICLE_CMD_RESULT_DENIED = 2
VEHICLE_CMD_RESULT_UNSUPPORTED = 3
# VehicleStatus
ARMING_STATE_DISARMED = 1
ARMING_STATE_ARMED = 2
NAVIGATION_STATE_POSCTL = 2
NAVIGATION_STATE_OFFBOARD = 14
NAVIGATION_STATE_AUTO_LAND = 18
VEHICLE_TYPE_ROTARY_WING = 1
# VehicleOdometry frames
POSE_FRAME_NED = 1
VELOCITY_FRAME_NED = 1


@dataclass
class OffboardControlMode(IdlStruct, typename=TYPE_PREFIX + "OffboardControlMode_"):
    """The offboard heartbeat: which setpoints the companion sends (here: direct actuators)."""

    timestamp: uint64
    position: bool
    velocity: bool
    acceleration: bool
    attitude: bool
    body_rate: bool
    thrust_and_torque: bool
    direct_actuator: bool


@dataclass
class ActuatorMotors(IdlStruct, typename=TYPE_PREFIX + "ActuatorMotors_"):
    """Normalised thrust per motor in [-1, 1] (PX4 applies THR_MDL_FAC after); NaN: stopped."""

    timestamp: uint64
    timestamp_sample: uint64
    reversible_flags: uint16
    control: array[float32, 12]


@dataclass
class VehicleCommand(IdlStruct, typename=TYPE_PREFIX + "VehicleCommand_"):
    timestamp: uint64
    param1: float32
    param2: float32
    param3: float32
    param4: float32
    param5: float64
    param6: float64
    param7: float32
    command: uint32
    target_system: uint8
    target_component: uint8
    source_system: uint8
    source_component: uint16
    confirmation: uint8
    from_external: bool


@dataclass
class VehicleCommandAck(IdlStruct, typename=TYPE_PREFIX + "VehicleCommandAck_"):
    timestamp: uint64
    command: uint32
    result: uint8
    result_param1: uint8
    result_param2: int32
    target_system: uint8
    target_component: uint16
    from_external: bool


@dataclass
class VehicleOdometry(IdlStruct, typename=TYPE_PREFIX + "VehicleOdometry_"):
    """The unit's own estimate: position and velocity NED (m, m/s), attitude, body rates."""

    timestamp: uint64
    timestamp_sample: uint64
    pose_frame: uint8
    position: array[float32, 3]
    q: array[float32, 4]
    velocity_frame: uint8
    velocity: array[float32, 3]
    angular_velocity: array[float32, 3]
    position_variance: array[float32, 3]
    orientation_variance: array[float32, 3]
    velocity_variance: array[float32, 3]
    reset_counter: uint8
    quality: int8


@dataclass
class VehicleStatus(IdlStruct, typename=TYPE_PREFIX + "VehicleStatus_"):
    timestamp: uint64
    armed_time: uint64
    takeoff_time: uint64
    arming_state: uint8
    latest_arming_reason: uint8
    latest_disarming_reason: uint8
    nav_state_timestamp: uint64
    nav_state_user_intention: uint8
    nav_state: uint8
    executor_in_charge: uint8
    valid_nav_states_mask: uint32
    can_set_nav_states_mask: uint32
    failure_detector_status: uint16
    hil_state: uint8
    vehicle_type: uint8
    failsafe: bool
    failsafe_and_user_took_over: bool
    failsafe_defer_state: uint8
    gcs_connection_lost: bool
    gcs_connection_lost_counter: uint8
    high_latency_data_link_lost: bool
    is_vtol: bool
    is_vtol_tailsitter: bool
    in_transition_mode: bool
    in_transition_to_fw: bool
    system_type: uint8
    system_id: uint8
    component_id: uint8
    safety_button_available: bool
    safety_off: bool
    power_input_valid: bool
    usb_connected: bool
    open_drone_id_system_present: bool
    open_drone_id_system_healthy: bool
    parachute_system_present: bool
    parachute_system_healthy: bool
    avoidance_system_required: bool
    avoidance_system_valid: bool
    rc_calibration_in_progress: bool
    calibration_enabled: bool
    pre_flight_checks_pass: bool


@dataclass
class SensorCombined(IdlStruct, typename=TYPE_PREFIX + "SensorCombined_"):
    """The IMU: gyro (rad/s) and accelerometer (specific force, m/s^2), body FRD."""

    timestamp: uint64
    gyro_rad: array[float32, 3]
    gyro_integral_dt: uint32
    accelerometer_timestamp_relative: int32
    accelerometer_m_s2: array[float32, 3]
    accelerometer_integral_dt: uint32
    accelerometer_clipping: uint8
    gyro_clipping: uint8
    accel_calibration_count: uint8
    gyro_calibration_count: uint8


# topic -> type, as dds_topics.yaml pairs them (direction as seen from PX4)
TO_PX4 = {"offboard_control_mode": OffboardControlMode, "actuator_motors": ActuatorMotors,
          "vehicle_command": VehicleCommand}
FROM_PX4 = {"vehicle_odometry": VehicleOdometry, "vehicle_status": VehicleStatus,
            "sensor_combined": SensorCombined, "vehicle_command_ack": VehicleCommandAck}


def topic_name(namespace: str, topic: str) -> str:
    """The DDS topic of one PX4 topic: ``rt/NS/fmu/in/NAME`` (or ``out``), no NS: ``rt/fmu/..``."""
    if topic in TO_PX4:
        direction = "in"
    elif topic in FROM_PX4:
        direction = "out"
    else:
        raise ValueError(f"{topic!r} is not one of the PX4 topics this stack uses")
    prefix = f"rt/{namespace}/" if namespace else "rt/"
    return f"{prefix}fmu/{direction}/{topic}"


def px4_writer_qos() -> Qos:
    """What PX4's own publishers use (fmu/out): best effort, transient local, keep last."""
    return Qos(Policy.Reliability.BestEffort, Policy.Durability.TransientLocal,
               Policy.History.KeepLast(1), Policy.DataRepresentation(use_cdrv0_representation=True))


def px4_reader_qos(depth: int = 32) -> Qos:
    """What PX4's own subscribers use (fmu/in): best effort, volatile, keep last ``depth``."""
    return Qos(Policy.Reliability.BestEffort, Policy.Durability.Volatile,
               Policy.History.KeepLast(depth),
               Policy.DataRepresentation(use_cdrv0_representation=True))


def companion_writer_qos() -> Qos:
    """A companion's publisher to fmu/in (matches PX4's best-effort, volatile subscriber)."""
    return px4_reader_qos(1)


def companion_reader_qos(depth: int = 32) -> Qos:
    """A companion's subscriber to fmu/out (volatile, best effort: matches PX4's publisher)."""
    return px4_reader_qos(depth)


# -- naming the units on DDS ----------------------------------------------------------------

DEFAULT_NAMESPACE = "unit{unit}"
_NAMESPACE = re.compile(r"^[A-Za-z0-9_{}/]*$")
MAX_DOMAIN_ID = 232  # DDS: domains 0..232 over UDP


@dataclass(frozen=True)
class DdsTarget:
    """Where a fleet's PX4 units are on DDS: a namespace per unit (a template with ``{unit}``,
    the 0-based unit index, or ``{sysid}``, its MAVLink system id) and the domain id."""

    namespace: str = DEFAULT_NAMESPACE
    domain: int = 0

    def unit_namespace(self, unit: int, system_id: int) -> str:
        return self.namespace.format(unit=unit, sysid=system_id)

    def spec(self) -> str:
        """The text `parse_dds_target` reads back (``NS@DOMAIN``)."""
        return f"{self.namespace}@{self.domain}"


def parse_dds_target(text: str, what: str = "--vehicle px4-dds") -> DdsTarget:
    """``[NAMESPACE][@DOMAIN]`` (the part after ``px4-dds:``); a clear error names the part."""
    ns, _, domain_text = text.partition("@")
    ns = ns or DEFAULT_NAMESPACE
    if not _NAMESPACE.match(ns) or ns.startswith("/") or ns.endswith("/") or "//" in ns:
        raise ValueError(f"{what}: namespace {ns!r}: letters, digits, '_' and inner '/' only "
                         "(placeholders {unit} and {sysid})")
    try:
        DdsTarget(ns).unit_namespace(0, 1)
    except (KeyError, IndexError, ValueError) as exc:
        raise ValueError(f"{what}: namespace {ns!r}: only the placeholders {{unit}} and "
                         f"{{sysid}} are known ({exc})") from None
    domain = 0
    if domain_text:
        try:
            domain = int(domain_text)
        except ValueError:
            raise ValueError(f"{what}: domain {domain_text!r} is not an integer") from None
        if not 0 <= domain <= MAX_DOMAIN_ID:
            raise ValueError(f"{what}: domain {domain} outside 0..{MAX_DOMAIN_ID}")
    return DdsTarget(ns, domain)


# multicast for discovery only: data goes unicast to the participants that read it, instead of
# reaching (and waking) every participant of the domain on the host
DDS_CONFIG = ("<CycloneDDS><Domain><General><AllowMulticast>spdp</AllowMulticast></General>"
              "</Domain></CycloneDDS>")


def domain_config(environ: dict[str, str] | None = None) -> str | None:
    """The cyclonedds configuration a process opens its domain with: `DDS_CONFIG`, or None
    when ``CYCLONEDDS_URI`` holds a configuration of the lab's own (interfaces, peers)."""
    env = os.environ if environ is None else environ
    return None if env.get("CYCLONEDDS_URI") else DDS_CONFIG


def take_samples(reader, n: int = 64) -> list:
    """Up to ``n`` data samples from a cyclonedds reader, without the sample-less notices
    (a writer that left, an instance disposed) that ``take`` also returns."""
    return [s for s in reader.take(N=n) if not isinstance(s, InvalidSample)]


def motor_controls(thrust: tuple[float, ...] | list[float]) -> list[float]:
    """The 12 ActuatorMotors channels for a unit's four motors: 0..3 the thrusts, the rest NaN."""
    if len(thrust) != 4:
        raise ValueError(f"ActuatorMotors: expected 4 motor thrusts, got {len(thrust)}")
    return [float(x) for x in thrust] + [math.nan] * (N_MOTOR_CHANNELS - 4)
