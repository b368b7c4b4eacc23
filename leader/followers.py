"""The leader's followers: one view of each, kept from its heartbeats, and the signed frames the
leader sends them (rotor commands, commands, disarm) on its link socket. Both leaders (an
assembly's, `leader.app`, and a docking mission's, `leader.docking_app`) hold one."""

from __future__ import annotations

import math
import socket
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from flightstack.wire.mavlink_codec import field_index
from flightstack.wire.ports import PortPlan
from flightstack.wire.protocol import (
    PX4_MAIN_MODE_OFFBOARD,
    Frame,
    MotorCommand,
    encode_motor_command,
    mavlink,
    pack,
    px4_main_mode,
)

_HB = field_index(mavlink.MAVLINK_MSG_ID_HEARTBEAT)


@dataclass
class FollowerView:
    index: int
    system_id: int
    last_seen_wall: float = -math.inf
    armed: bool = False
    offboard: bool = False
    silent: bool = False
    silent_reported_after_s: float = 0.0
    obeying: bool = True  # its heartbeat says it applies our commands (not a gap or failsafe)


class Followers:
    """Every follower's view (unit order) and the link to them: frames signed by ``mav``, sent
    from ``link`` to each follower's port of ``ports``."""

    def __init__(self, system_ids: Sequence[int], link: socket.socket, mav,
                 ports: PortPlan) -> None:
        self.views = [FollowerView(i, s) for i, s in enumerate(system_ids)]
        self._by_sysid = {f.system_id: f for f in self.views}
        self.link = link
        self.mav = mav
        self.ports = ports
        self.sent = 0  # rotor commands handed to the socket

    def sender(self, frame: Frame) -> FollowerView | None:
        """The follower a frame came from (by its system id), or None for a stranger."""
        return self._by_sysid.get(frame.system)

    # -- what they say ---------------------------------------------------------------------------

    def heartbeat(self, f: FollowerView, fields: tuple) -> bool:
        """Take ``f``'s HEARTBEAT (its fields: seen now, armed, in offboard); True when it had
        been silent and is back."""
        f.last_seen_wall = time.monotonic()
        f.armed = bool(fields[_HB["base_mode"]] & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        f.offboard = px4_main_mode(fields[_HB["custom_mode"]]) == PX4_MAIN_MODE_OFFBOARD
        back, f.silent = f.silent, False
        return back

    def newly_silent(self, timeout_s: float, read_wall: float) -> list[tuple[FollowerView, float]]:
        """Followers heard before and quiet for more than ``timeout_s`` up to ``read_wall``
        (the monotonic time the link was last read dry: a leader stopped between reading and
        judging must not blame the followers for its own pause), marked silent now, with how
        long they had been quiet (s)."""
        now = read_wall
        out = []
        for f in self.views:
            quiet = now - f.last_seen_wall
            if not f.silent and math.isfinite(f.last_seen_wall) and quiet > timeout_s:
                f.silent = True
                f.silent_reported_after_s = quiet
                out.append((f, quiet))
        return out

    def all_heard(self) -> bool:
        return all(math.isfinite(f.last_seen_wall) for f in self.views)

    def all_ready(self) -> bool:
        """Every follower armed and in offboard."""
        return all(f.armed and f.offboard for f in self.views)

    def not_ready(self) -> list[int]:
        """Units whose follower has not been heard, or is not armed in offboard."""
        return [f.index for f in self.views
                if not (math.isfinite(f.last_seen_wall) and f.armed and f.offboard)]

    def silent_units(self) -> list[int]:
        """Units whose follower fell silent at some time of the flight."""
        return [f.index for f in self.views if f.silent_reported_after_s > 0]

    # -- what they are sent ----------------------------------------------------------------------

    def _send(self, unit: int, frame: bytes) -> bool:
        """True when the socket took the frame (a full or refused socket is not an error)."""
        try:
            self.link.sendto(frame, (self.ports.host, self.ports.follower(unit)))
        except OSError:
            return False
        return True

    def send_controls(self, t_us: int, controls: np.ndarray) -> None:
        """One rotor command to each follower: row ``i`` of ``controls`` (units x 4, the
        throttles of motors 1..4) to unit ``i``, stamped ``t_us``."""
        rows = controls.tolist()
        for f in self.views:
            cmd = MotorCommand(f.system_id, t_us, tuple(rows[f.index]))
            if self._send(f.index, encode_motor_command(self.mav, cmd)):
                self.sent += 1

    def send_command(self, unit: int, command: int, *params: float) -> None:
        """A COMMAND_LONG (up to seven parameters, the rest 0) to unit ``unit``'s autopilot."""
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        f = self.views[unit]
        self._send(unit, pack(self.mav, mavlink.MAVLink_command_long_message(
            f.system_id, 1, command, 0, *p)))

    def send_disarm(self) -> None:
        for f in self.views:
            self.send_command(f.index, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0)

    def announce(self) -> None:
        """A signed heartbeat to every follower: a standby's "I am here" (the followers then
        send it their units' telemetry too)."""
        for f in self.views:
            self._send(f.index, pack(self.mav, mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                mavlink.MAV_STATE_STANDBY, 3)))
