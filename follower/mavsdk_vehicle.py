"""A unit's vehicle through MAVSDK 4.x (the ctypes binding, no mavsdk_server): real PX4 units.

Offers the same small interface as `MavlinkVehicle` (``wait_for``, ``arm``, ``set_offboard``,
``send_motor_command``, ``poll``, ``armed``, ``main_mode``, ``latest``). Arming goes through the
Action plugin, telemetry through Telemetry; the offboard mode switch (MAV_CMD_DO_SET_MODE) and the
motor commands (SET_ACTUATOR_CONTROL_TARGET, group 0, motors 1..4) go through MavlinkDirect.
``Offboard.set_actuator_control`` is not used: in MAVSDK 4.1 a call made less than one resend
period after the previous one does not reach the wire (measured: 7 of 947 calls at 500 Hz),
while MavlinkDirect sends every message (879 of 879). PX4 v1.14 and later ignore
SET_ACTUATOR_CONTROL_TARGET: see docs/processes-and-ports.md.
Real time only: lockstep needs the simulator's step tick, which this path does not forward.
"""

from __future__ import annotations

import json
import threading
from collections import Counter
from types import SimpleNamespace

from flightstack.wire.protocol import (
    PX4_MAIN_MODE_OFFBOARD,
    Frame,
    MotorCommand,
    mavlink,
    new_encoder,
)
from flightstack.wire.tlog import NullTlog, Tlog
from follower.vehicle import Latest

_MAV_CMD_DO_SET_MODE = 176
_MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1

_OFFBOARD_FLIGHT_MODE = 7  # mavsdk.plugins.telemetry.FlightMode.OFFBOARD


class MavsdkVehicle:
    def __init__(self, system_id: int, url: str) -> None:
        from mavsdk import ComponentType, Configuration, Mavsdk

        self.system_id = system_id
        self.url = url
        self._m = Mavsdk(Configuration.create_with_component_type(
            ComponentType.COMPANION_COMPUTER))
        result = self._m.add_any_connection(url)
        if int(result) != 0:
            raise OSError(f"MAVSDK cannot open {url!r}: {result!r}")
        self._lock = threading.Lock()
        self.latest = Latest()
        self.counts: Counter = Counter()
        self.tlog: Tlog | NullTlog = NullTlog()  # MAVSDK does its own I/O
        self.unchecked: frozenset[int] = frozenset()
        self.signs_frames = False  # what it hands over is built here, unsigned
        self._mav = new_encoder(system_id, mavlink.MAV_COMP_ID_ONBOARD_COMPUTER)
        self._odometry_us: int | None = None  # the newest odometry's time, not yet handed over
        self._armed = False
        self._flight_mode = 0
        self._system = None

    def wait_for(self, kind: str, timeout_s: float) -> SimpleNamespace:
        from mavsdk.plugins.action import Action
        from mavsdk.plugins.mavlink_direct import MavlinkDirect, MavlinkMessage
        from mavsdk.plugins.telemetry import Telemetry

        if self._system is None:
            system = self._m.first_autopilot(timeout_s)
            if system is None:
                raise TimeoutError(f"MAVSDK: no autopilot on {self.url} within {timeout_s} s")
            self._system = system
            self.action = Action(system)
            self.direct = MavlinkDirect(system)
            self._message = MavlinkMessage
            self.telemetry = Telemetry(system)
            self.telemetry.subscribe_odometry(self._on_odometry)
            self.telemetry.subscribe_armed(self._on_armed)
            self.telemetry.subscribe_flight_mode(self._on_mode)
        return SimpleNamespace(kind=kind)

    def _on_odometry(self, odo, *_: object) -> None:
        with self._lock:
            self._odometry_us = int(odo.time_usec)

    def _on_armed(self, armed, *_: object) -> None:
        self._armed = bool(armed)

    def _on_mode(self, mode, *_: object) -> None:
        self._flight_mode = int(mode)

    def receive(self, timeout_s: float = 0.0) -> list[Frame]:
        """MAVSDK delivers telemetry through callbacks: the vehicle's clock (its newest
        odometry's time) as an ODOMETRY frame, when it moved."""
        with self._lock:
            t_us, self._odometry_us = self._odometry_us, None
        if t_us is None:
            return []
        nan21 = [float("nan")] + [0.0] * 20
        frame = Frame.of(self._mav, mavlink.MAVLink_odometry_message(
            t_us, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD, 0.0, 0.0, 0.0,
            [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, nan21, nan21, 0,
            mavlink.MAV_ESTIMATOR_TYPE_UNKNOWN, 0))
        self.latest.put(frame)
        self.counts["ODOMETRY"] += 1
        return [frame]

    def poll(self, timeout_s: float = 0.0) -> list:
        return [f.msg for f in self.receive(timeout_s)]

    def arm(self, arm: bool = True, timeout_s: float = 2.0) -> bool:
        try:
            (self.action.arm if arm else self.action.disarm)()
        except Exception as exc:  # MAVSDK raises its own ActionError
            raise TimeoutError(f"MAVSDK {'arm' if arm else 'disarm'} failed: {exc}") from exc
        self._armed = arm
        return True

    def set_offboard(self, timeout_s: float = 2.0) -> bool:
        """PX4 main mode OFFBOARD; the caller has already streamed a setpoint, as PX4 requires."""
        fields = {"target_system": self.system_id, "target_component": 1,
                  "command": _MAV_CMD_DO_SET_MODE, "confirmation": 0,
                  "param1": float(_MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
                  "param2": float(PX4_MAIN_MODE_OFFBOARD), "param3": 0.0, "param4": 0.0,
                  "param5": 0.0, "param6": 0.0, "param7": 0.0}
        try:
            self.direct.send_command(self._message(
                message_name="COMMAND_LONG", target_system_id=self.system_id,
                target_component_id=1, fields_json=json.dumps(fields)))
        except Exception as exc:  # MavlinkDirectError: denied or no COMMAND_ACK
            raise TimeoutError(f"MAVSDK offboard mode switch failed: {exc}") from exc
        self._flight_mode = _OFFBOARD_FLIGHT_MODE
        return True

    def send_motor_command(self, cmd: MotorCommand, frame: bytes | None = None) -> None:
        fields = {"time_usec": int(cmd.time_usec), "group_mlx": 0,
                  "target_system": self.system_id, "target_component": 1,
                  "controls": [float(c) for c in cmd.controls] + [0.0] * 4}
        self.direct.send_message(self._message(
            message_name="SET_ACTUATOR_CONTROL_TARGET", target_system_id=self.system_id,
            target_component_id=1, fields_json=json.dumps(fields)))

    @property
    def armed(self) -> bool:
        return self._armed

    @property
    def main_mode(self) -> int:
        return PX4_MAIN_MODE_OFFBOARD if self._flight_mode == _OFFBOARD_FLIGHT_MODE else 0

    def fileno(self) -> int:
        raise OSError("the MAVSDK vehicle has no socket to wait on (real time only)")

    def close(self) -> None:
        self._m.destroy()
