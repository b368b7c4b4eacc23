"""A unit's vehicle through MAVSDK 4.x (the ctypes binding, no mavsdk_server): real PX4 units.

Offers the same small interface as `MavlinkVehicle` (``wait_for``, ``arm``, ``set_offboard``,
``send_motor_command``, ``poll``, ``armed``, ``main_mode``, ``latest``). Motor commands go out
through ``Offboard.set_actuator_control`` (group 0, motors 1..4; MAVSDK sends the NaN slots as
zeros). PX4 v1.14 and later ignore SET_ACTUATOR_CONTROL_TARGET: see the README.
Real time only: lockstep needs the simulator's step tick, which this path does not forward.
"""

from __future__ import annotations

import math
import threading
from types import SimpleNamespace

from flightstack.protocol import PX4_MAIN_MODE_OFFBOARD, MotorCommand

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
        self.latest: dict[str, SimpleNamespace] = {}
        self._armed = False
        self._flight_mode = 0
        self._system = None

    def wait_for(self, kind: str, timeout_s: float) -> SimpleNamespace:
        from mavsdk.plugins.action import Action
        from mavsdk.plugins.offboard import Offboard
        from mavsdk.plugins.telemetry import Telemetry

        if self._system is None:
            system = self._m.first_autopilot(timeout_s)
            if system is None:
                raise TimeoutError(f"MAVSDK: no autopilot on {self.url} within {timeout_s} s")
            self._system = system
            self.action = Action(system)
            self.offboard = Offboard(system)
            self.telemetry = Telemetry(system)
            self.telemetry.subscribe_odometry(self._on_odometry)
            self.telemetry.subscribe_armed(self._on_armed)
            self.telemetry.subscribe_flight_mode(self._on_mode)
        return SimpleNamespace(kind=kind)

    def _on_odometry(self, odo, *_: object) -> None:
        with self._lock:
            self.latest["ODOMETRY"] = SimpleNamespace(time_usec=int(odo.time_usec))

    def _on_armed(self, armed, *_: object) -> None:
        self._armed = bool(armed)

    def _on_mode(self, mode, *_: object) -> None:
        self._flight_mode = int(mode)

    def poll(self, timeout_s: float = 0.0) -> list:
        return []  # MAVSDK delivers telemetry through callbacks

    def arm(self, arm: bool = True, timeout_s: float = 2.0) -> bool:
        try:
            (self.action.arm if arm else self.action.disarm)()
        except Exception as exc:  # MAVSDK raises its own ActionError
            raise TimeoutError(f"MAVSDK {'arm' if arm else 'disarm'} failed: {exc}") from exc
        self._armed = arm
        return True

    def set_offboard(self, timeout_s: float = 2.0) -> bool:
        try:
            self.offboard.start()
        except Exception as exc:
            raise TimeoutError(f"MAVSDK offboard start failed: {exc}") from exc
        self._flight_mode = _OFFBOARD_FLIGHT_MODE
        return True

    def send_motor_command(self, cmd: MotorCommand) -> None:
        from mavsdk.plugins.offboard import ActuatorControl, ActuatorControlGroup

        group = ActuatorControlGroup(list(cmd.controls) + [math.nan] * 4)
        self.offboard.set_actuator_control(ActuatorControl([group]))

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
