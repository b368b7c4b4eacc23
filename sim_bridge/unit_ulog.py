"""A simulated unit's PX4 log: the topics PX4 logs, with PX4 v1.15's topic and field names (the
fields this simulated PX4 has; PX4's messages have more), its parameters in the header and
every change, and its failsafe texts as logged messages.

At the telemetry rate (100 Hz): ``vehicle_attitude``, ``vehicle_angular_velocity``,
``vehicle_local_position`` (the unit's centre, NED), ``sensor_combined``, ``actuator_motors``
(the commands applied, normalised) and ``actuator_outputs`` (the same as PWM, 1000-2000 us),
and ``offboard_control_mode`` while the offboard signal is fresh; once a second and at every
change: ``vehicle_status`` (arming, navigation state, failsafe), ``vehicle_land_detected`` and
``failsafe_flags``. Timestamps are the simulator's clock (microseconds since its start).
"""

from __future__ import annotations

import math
from pathlib import Path

from flightstack.records.ulog import ULogWriter
from flightstack.wire.px4_msgs import ARMING_STATE_ARMED, ARMING_STATE_DISARMED
from sim_bridge.px4_params import INT32, PARAMETERS, ParameterSet

_TOPICS: dict[str, list[tuple[str, str]]] = {
    "vehicle_attitude": [("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"),
                         ("float[4]", "q"), ("float[4]", "delta_q_reset"),
                         ("uint8_t", "quat_reset_counter")],
    "vehicle_angular_velocity": [("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"),
                                 ("float[3]", "xyz"), ("float[3]", "xyz_derivative")],
    "vehicle_local_position": [
        ("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"), ("bool", "xy_valid"),
        ("bool", "z_valid"), ("bool", "v_xy_valid"), ("bool", "v_z_valid"), ("float", "x"),
        ("float", "y"), ("float", "z"), ("float", "vx"), ("float", "vy"), ("float", "vz"),
        ("float", "heading")],
    "sensor_combined": [("uint64_t", "timestamp"), ("float[3]", "gyro_rad"),
                        ("uint32_t", "gyro_integral_dt"),
                        ("int32_t", "accelerometer_timestamp_relative"),
                        ("float[3]", "accelerometer_m_s2"),
                        ("uint32_t", "accelerometer_integral_dt")],
    "actuator_motors": [("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"),
                        ("uint16_t", "reversible_flags"), ("float[12]", "control")],
    "actuator_outputs": [("uint64_t", "timestamp"), ("uint8_t", "noutputs"),
                         ("float[16]", "output")],
    "offboard_control_mode": [("uint64_t", "timestamp"), ("bool", "position"),
                              ("bool", "velocity"), ("bool", "acceleration"),
                              ("bool", "attitude"), ("bool", "body_rate"),
                              ("bool", "thrust_and_torque"), ("bool", "direct_actuator")],
    "vehicle_status": [("uint64_t", "timestamp"), ("uint64_t", "armed_time"),
                       ("uint8_t", "arming_state"), ("uint8_t", "nav_state"),
                       ("bool", "failsafe"), ("uint8_t", "system_id"),
                       ("uint8_t", "component_id")],
    "vehicle_land_detected": [("uint64_t", "timestamp"), ("bool", "freefall"),
                              ("bool", "ground_contact"), ("bool", "maybe_landed"),
                              ("bool", "landed")],
    "failsafe_flags": [("uint64_t", "timestamp"), ("bool", "offboard_control_signal_lost"),
                       ("bool", "manual_control_signal_lost"), ("bool", "gcs_connection_lost"),
                       ("bool", "fd_motor_failure")],
}
_NAN = math.nan
_NAN4 = (_NAN,) * 4
_NAN8 = (_NAN,) * 8
_NAN12 = (_NAN,) * 12


class UnitULog:
    """The ``.ulg`` of one simulated unit, written as it flies."""

    def __init__(self, path: str | Path, system_id: int, parameters: ParameterSet) -> None:
        self.path = Path(path)
        w = self._w = ULogWriter(self.path)
        self.system_id = system_id
        for name, fields in _TOPICS.items():
            w.add_format(name, fields)
        w.info("sys_name", "PX4")
        w.info("ver_hw", "MARS_SIM")
        w.info("sys_toolchain", "mars sim (a stand-in for PX4 SITL)")
        for p in PARAMETERS:
            v = parameters.value(p.name)
            w.parameter(p.name, int(v) if p.kind == INT32 else float(v))
        self._id = {name: w.subscribe(name) for name in _TOPICS}
        self._pack = {name: w.packer(name).pack for name in _TOPICS}
        self._status: tuple | None = None
        self._armed_time_us = 0

    def state(self, t_us: int, q: list[float], rates: list[float], pos: list[float],
              vel: list[float], heading_rad: float, accel: list[float],
              controls: tuple[float, ...], offboard_fresh: bool) -> None:
        """This telemetry period's state and commands (the unit's own frame and centre)."""
        w, i, pk = self._w, self._id, self._pack
        w.write(i["vehicle_attitude"], pk["vehicle_attitude"](t_us, t_us, *q, 0, 0, 0, 0, 0))
        w.write(i["vehicle_angular_velocity"], pk["vehicle_angular_velocity"](
            t_us, t_us, *rates, _NAN, _NAN, _NAN))
        w.write(i["vehicle_local_position"], pk["vehicle_local_position"](
            t_us, t_us, True, True, True, True, *pos, *vel, heading_rad))
        w.write(i["sensor_combined"], pk["sensor_combined"](t_us, *rates, 0, 0, *accel, 0))
        c = tuple(controls[:4])
        w.write(i["actuator_motors"], pk["actuator_motors"](t_us, t_us, 0, *c, *_NAN8))
        w.write(i["actuator_outputs"], pk["actuator_outputs"](
            t_us, 4, *(1000.0 + 1000.0 * x for x in c), *(0.0,) * 12))
        if offboard_fresh:
            w.write(i["offboard_control_mode"], pk["offboard_control_mode"](
                t_us, False, False, False, False, False, False, True))

    def status(self, t_us: int, armed: bool, nav_state: int, failsafe: bool,
               landed: bool, offboard_lost: bool, force: bool = False) -> None:
        """Arming, navigation state, failsafe and the land detector: logged when any changed
        (or ``force``, once a second)."""
        now = (armed, nav_state, failsafe, landed, offboard_lost)
        if now == self._status and not force:
            return
        if armed and not (self._status or (False,))[0]:
            self._armed_time_us = t_us
        self._status = now
        w, i, pk = self._w, self._id, self._pack
        w.write(i["vehicle_status"], pk["vehicle_status"](
            t_us, self._armed_time_us if armed else 0,
            ARMING_STATE_ARMED if armed else ARMING_STATE_DISARMED, nav_state, failsafe,
            self.system_id, 1))
        w.write(i["vehicle_land_detected"], pk["vehicle_land_detected"](
            t_us, False, landed, landed, landed))
        w.write(i["failsafe_flags"], pk["failsafe_flags"](t_us, offboard_lost, False, False,
                                                          False))

    def parameter_changed(self, name: str, value: float | int) -> None:
        self._w.parameter(name, value)

    def text(self, level: str, t_us: int, text: str) -> None:
        self._w.log(level, t_us, text)

    def close(self) -> None:
        self._w.close()
