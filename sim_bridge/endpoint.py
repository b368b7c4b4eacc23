"""One MAVLink endpoint per unit, behaving like a PX4 SITL instance at the level this stack uses.

Unit ``i`` sends from UDP port ``sim_base + i`` to ``client_base + i`` (PX4 SITL: 14580+i to
14540+i) and thereafter answers whoever last talked to it. It heartbeats as a PX4 quadrotor,
ACKs arming and mode changes (offboard is PX4 main mode 6, reported as ``6 << 16`` in the
heartbeat's ``custom_mode``), takes ``SET_ACTUATOR_CONTROL_TARGET`` for its four motors and
refuses, counts and survives anything malformed. ``MAV_CMD_DO_SET_SERVO`` (param1 the output,
param2 the pulse width in us) drives the unit's docking-interface servos where the simulator has
them (``servo``: denied when the output or width is wrong), else it is unsupported.

What a ground station asks on connect is answered as PX4 answers it: the parameter protocol
(`sim_bridge.px4_params`: ``PARAM_REQUEST_LIST``, ``PARAM_REQUEST_READ``, ``PARAM_SET``, a set
value in force from the next period), an empty mission list (``MISSION_COUNT`` 0 of every
type), ``AUTOPILOT_VERSION``, and once a second ``SYS_STATUS``, ``EXTENDED_SYS_STATE`` (the
landed state) and ``BATTERY_STATUS`` (`sim_bridge.battery`) beside the heartbeat. A unit may
have a second link for a ground station (`GroundLink`, PX4 SITL's GCS instance): its own socket
and peer, unsigned as PX4's USB link is with signing on, the same answers, the attitude and
position at 10 Hz; motor commands on it are refused, so a ground station watches the flight
without disturbing the follower.
"""

from __future__ import annotations

import math
import socket
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

from flightstack.wire.protocol import (
    MSG_ID_SET_ACTUATOR_CONTROL_TARGET,
    PX4_MAIN_MODE_OFFBOARD,
    PX4_MAIN_MODE_POSCTL,
    CommandRejected,
    Frame,
    SignatureVerifier,
    Verdict,
    frames_in,
    mavlink,
    new_encoder,
    pack,
    px4_custom_mode,
    read_motor_command,
)
from flightstack.wire.px4_msgs import (
    NAVIGATION_STATE_AUTO_LAND,
    NAVIGATION_STATE_OFFBOARD,
    NAVIGATION_STATE_POSCTL,
)
from flightstack.wire.tlog import NullTlog, Tlog
from sim_bridge.battery import Battery
from sim_bridge.px4_params import BY_NAME, INT32, ParameterSet
from sim_bridge.unit_ulog import UnitULog

PX4_MAIN_MODE_AUTO = 4
PX4_SUB_MODE_AUTO_LAND = 6
_FORCE_MAGIC = 21196


@dataclass
class UnitStatus:
    """What a unit's autopilot knows about itself (simulator side)."""

    armed: bool = False
    main_mode: int = PX4_MAIN_MODE_POSCTL
    sub_mode: int = 0
    controls: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    last_command_sim_s: float = -math.inf
    offboard_since_s: float = -math.inf
    commands_this_step: int = 0
    failsafe: bool = False
    failsafe_since_s: float = -math.inf
    counters: Counter = field(default_factory=Counter)

    @property
    def offboard(self) -> bool:
        return self.main_mode == PX4_MAIN_MODE_OFFBOARD

    @property
    def custom_mode(self) -> int:
        return px4_custom_mode(self.main_mode, self.sub_mode)

    @property
    def nav_state(self) -> int:
        """PX4's ``vehicle_status.nav_state`` for the mode."""
        return NAVIGATION_STATE_OFFBOARD if self.offboard else \
            NAVIGATION_STATE_AUTO_LAND if self.main_mode == PX4_MAIN_MODE_AUTO else \
            NAVIGATION_STATE_POSCTL

    def autopilot(self, now_s: float, timeout_s: float, own: OwnFlight) -> str | None:
        """PX4's offboard-loss logic, one step. Armed in offboard with the offboard signal
        (``last_command_sim_s``: a motor command over MAVLink, the OffboardControlMode heartbeat
        over DDS) silent for longer than ``timeout_s`` (``COM_OF_LOSS_T``): failsafe, flown by
        the unit's own controllers (``own``: `sim_bridge.px4_autopilot`) until the signal comes
        back (offboard re-entry), its land detector disarms the unit, or a new offboard request.
        Returns ``"failsafe_entered"``, ``"failsafe_left"``, ``"landed_disarmed"`` or None."""
        if not self.armed:
            return None
        if self.failsafe and self.last_command_sim_s > self.failsafe_since_s:
            self.failsafe = False  # the signal is back: offboard again
            self.main_mode, self.sub_mode = PX4_MAIN_MODE_OFFBOARD, 0
            self.offboard_since_s = now_s
            self.counters["failsafe_left"] += 1
            return "failsafe_left"
        if self.failsafe and own.disarm:
            self.armed = self.failsafe = False
            self.counters["failsafe_landed_disarmed"] += 1
            return "landed_disarmed"
        last = max(self.last_command_sim_s, self.offboard_since_s)
        if self.offboard and now_s - last > timeout_s:
            self.failsafe = True
            self.failsafe_since_s = now_s
            self.main_mode, self.sub_mode = PX4_MAIN_MODE_AUTO, PX4_SUB_MODE_AUTO_LAND
            self.counters["failsafe_entered"] += 1
            own.start(now_s)
            return "failsafe_entered"
        return None

    def outputs(self, now_s: float, own: OwnFlight) -> tuple[float, ...]:
        """The motors now: disarmed off; in failsafe what the unit's own controllers command;
        offboard the last command; any other mode idle."""
        if not self.armed:
            return (0.0, 0.0, 0.0, 0.0)
        if self.failsafe:
            return own.commands(now_s)
        if self.offboard:
            return self.controls
        return (0.0, 0.0, 0.0, 0.0)


class OwnFlight(Protocol):
    """A unit's own flight in failsafe (`sim_bridge.px4_autopilot.Px4Autopilot`)."""

    disarm: bool  # its land detector's verdict

    def start(self, t_s: float) -> None: ...

    def commands(self, t_s: float) -> tuple[float, float, float, float]: ...


DATAGRAM_BYTES = 1200  # frames are sent together up to this much (below any Ethernet MTU)
AUTOPILOT_COMPONENTS = (0, mavlink.MAV_COMP_ID_AUTOPILOT1)  # a request's target component
# what the simulated PX4 has and uses, as SYS_STATUS reports it
_SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | mavlink.MAV_SYS_STATUS_SENSOR_VISION_POSITION
            | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
            | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
            | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY)


class GroundLink:
    """A unit's link for a ground station: a socket of its own (an ephemeral port, as PX4
    SITL's GCS instance has its own), sending to ``peer`` (QGroundControl listens on 14550)
    until someone else talks to it, then to whoever last did. Unsigned: a ground station need
    not hold the flight's key."""

    def __init__(self, system_id: int, host: str, peer: tuple[str, int]) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((host, 0))
        except OSError as exc:
            self.sock.close()
            raise OSError(f"ground-station link: cannot bind UDP {host}: {exc}") from exc
        self.sock.setblocking(False)
        self.peer = peer
        self.mav = new_encoder(system_id, mavlink.MAV_COMP_ID_AUTOPILOT1, None)
        self.tlog: Tlog | NullTlog = NullTlog()
        self._out: list[bytes] = []
        self.send_errors = 0

    def send(self, msg: mavlink.MAVLink_message) -> None:
        self._out.append(pack(self.mav, msg))
        if sum(map(len, self._out)) > DATAGRAM_BYTES:
            self.flush()

    def flush(self) -> None:
        if not self._out:
            return
        self.tlog.write_all(self._out)
        data = b"".join(self._out)
        self._out.clear()
        try:
            self.sock.sendto(data, self.peer)
        except OSError:
            self.send_errors += 1

    def close(self) -> None:
        self.sock.close()


class UnitEndpoint:
    """The UDP socket, MAVLink codec and autopilot state of one simulated unit."""

    def __init__(self, index: int, system_id: int, bind: tuple[str, int],
                 default_peer: tuple[str, int], offboard_timeout_s: float,
                 key: bytes | None = None, refuse_unsigned: bool = True,
                 parameters: ParameterSet | None = None,
                 gcs_peer: tuple[str, int] | None = None) -> None:
        self.index = index
        self.system_id = system_id
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.sock.bind(bind)
        except OSError as exc:
            self.sock.close()
            raise OSError(f"unit {index}: cannot bind UDP {bind[0]}:{bind[1]}: {exc}") from exc
        self.sock.setblocking(False)
        self.peer = default_peer
        self.mav = new_encoder(system_id, mavlink.MAV_COMP_ID_AUTOPILOT1, key)  # signs, keyed
        self.verifier = SignatureVerifier(key) if key is not None and refuse_unsigned else None
        self.parameters = parameters or ParameterSet(offboard_timeout_s, "land")
        # told of every parameter set (the unit's own flight controllers take them)
        self.on_parameters: Callable[[ParameterSet], None] | None = None
        self.battery = Battery()
        self.landed_state = mavlink.MAV_LANDED_STATE_ON_GROUND  # as the simulator sees it
        self.ulog: UnitULog | None = None  # the unit's PX4 log, when one is written
        self.outputs: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)  # the motors, as last applied
        self.status = UnitStatus()
        self.tlog: Tlog | NullTlog = NullTlog()  # every frame sent and received, when set
        # the unit's docking servos: (output, PWM us); raises ValueError on a wrong request
        self.servo: Callable[[int, float], None] | None = None
        self.servo_error = ""  # why the last servo request was denied
        self._out: list[bytes] = []  # frames queued for the next datagram
        self._out_bytes = 0
        self.gcs: GroundLink | None = None
        if gcs_peer is not None:
            try:
                self.gcs = GroundLink(system_id, bind[0], gcs_peer)
            except OSError:
                self.sock.close()
                raise

    @property
    def timeout_s(self) -> float:
        """PX4's ``COM_OF_LOSS_T`` in force."""
        return self.parameters.offboard_timeout_s

    def close(self) -> None:
        self.sock.close()
        if self.gcs is not None:
            self.gcs.close()

    # -- sending ----------------------------------------------------------------------------

    def send(self, msg: mavlink.MAVLink_message) -> None:
        """Queue one message; `flush` sends what is queued in as few datagrams as fit (one
        system call and one wake-up of the receiver per period, not one per message)."""
        frame = pack(self.mav, msg)
        self._out.append(frame)
        self._out_bytes += len(frame)
        if self._out_bytes > DATAGRAM_BYTES:
            self.flush()

    def announce(self, msg: mavlink.MAVLink_message) -> None:
        """One message on every link (a new arming state, a failsafe, a parameter set)."""
        self.send(msg)
        if self.gcs is not None:
            self.gcs.send(msg)

    def flush(self) -> None:
        if self.gcs is not None:
            self.gcs.flush()
        if not self._out:
            return
        self.tlog.write_all(self._out)
        data = b"".join(self._out)
        self._out.clear()
        self._out_bytes = 0
        try:
            self.sock.sendto(data, self.peer)
        except OSError:
            self.status.counters["send_errors"] += 1

    def heartbeat(self) -> mavlink.MAVLink_message:
        st = self.status
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if st.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        state = mavlink.MAV_STATE_ACTIVE if st.armed else mavlink.MAV_STATE_STANDBY
        if st.failsafe:
            state = mavlink.MAV_STATE_CRITICAL
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base, st.custom_mode, state, 3)

    def status_messages(self) -> list[mavlink.MAVLink_message]:
        """What PX4 reports of itself once a second beside the heartbeat: its sensors and
        battery, its landed state, the battery in full."""
        b = self.battery
        cv = round(b.current_a * 100)  # cA
        remaining = round(100 * b.remaining)
        mv = round(b.voltage_v * 1000)
        cells = [round(b.voltage_v * 1000 / b.m.cells)] * b.m.cells + [65535] * (10 - b.m.cells)
        return [
            mavlink.MAVLink_sys_status_message(_SENSORS, _SENSORS, _SENSORS, 0, mv, cv,
                                               remaining, 0, 0, 0, 0, 0, 0, 0, 0, 0),
            mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_MC,
                                                       self.landed_state),
            mavlink.MAVLink_battery_status_message(
                0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 32767,
                cells, cv, round(b.used_mah), -1, remaining, 0,
                mavlink.MAV_BATTERY_CHARGE_STATE_OK, [0, 0, 0, 0], 0, 0),
        ]

    def _ack(self, msg: mavlink.MAVLink_message, result: int,
             reply: Callable[[mavlink.MAVLink_message], None]) -> None:
        reply(mavlink.MAVLink_command_ack_message(
            msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))

    # -- receiving --------------------------------------------------------------------------

    def _datagrams(self, sock: socket.socket, errors_key: str):
        """Every datagram waiting on ``sock``: its sender and its frames (logged)."""
        while True:
            try:
                data, addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self.status.counters[errors_key] += 1
                return
            frames = frames_in(data)
            self.tlog.write_all([f.data for f in frames])
            yield addr, frames

    def receive(self, sim_time_s: float) -> None:
        """Drain the socket and act on every valid message."""
        for addr, frames in self._datagrams(self.sock, "receive_errors"):
            self.peer = addr  # answer whoever talks to us, as PX4 does
            if not frames:
                self.status.counters["malformed"] += 1
            for frame in frames:
                self._handle(frame, sim_time_s, self.send)

    def receive_gcs(self, sim_time_s: float) -> None:
        """Drain the ground-station link and answer on it."""
        gcs = self.gcs
        if gcs is None:
            return
        for addr, frames in self._datagrams(gcs.sock, "gcs_receive_errors"):
            gcs.peer = addr
            for frame in frames:
                self._handle(frame, sim_time_s, gcs.send, ground=True)

    def _handle(self, frame: Frame, now_s: float, reply: Callable[[mavlink.MAVLink_message],
                None], ground: bool = False) -> None:
        st = self.status
        if self.verifier is not None and not ground:
            # with signing on, PX4 acts on signed messages only (the ground station's link
            # is unsigned, as PX4's USB link is)
            verdict = self.verifier.check(frame.data)
            if verdict is not Verdict.ACCEPTED:
                st.counters[f"refused_{verdict.value}"] += 1
                return
        if frame.msg_id == MSG_ID_SET_ACTUATOR_CONTROL_TARGET:  # every period: read directly
            if ground:
                st.counters["refused_gcs_motor_command"] += 1
                return
            st.counters["rx_SET_ACTUATOR_CONTROL_TARGET"] += 1
            try:
                cmd = read_motor_command(frame, self.system_id)
            except CommandRejected as exc:
                st.counters[f"refused_{exc.reason}"] += 1
                return
            st.controls = cmd.controls
            st.last_command_sim_s = now_s
            st.commands_this_step += 1
            st.counters["commands_applied"] += 1
            return
        msg = frame.msg
        if msg is None:
            st.counters["malformed"] += 1
            return
        kind = msg.get_type()
        st.counters[f"rx_{kind}"] += 1
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            if msg.target_system not in (0, self.system_id):
                st.counters["refused_wrong_target"] += 1
                return
            self._command(msg, now_s, reply)
        elif kind in _PARAMETER_MESSAGES or kind == "MISSION_REQUEST_LIST":
            if msg.target_system not in (0, self.system_id) or \
                    msg.target_component not in AUTOPILOT_COMPONENTS:
                st.counters["refused_wrong_target"] += 1
                return
            if kind == "MISSION_REQUEST_LIST":  # no mission, fence or rally points
                reply(mavlink.MAVLink_mission_count_message(
                    msg.get_srcSystem(), msg.get_srcComponent(), 0, msg.mission_type))
            else:
                self._parameter(kind, msg, reply)

    def _parameter(self, kind: str, msg: mavlink.MAVLink_message,
                   reply: Callable[[mavlink.MAVLink_message], None]) -> None:
        """The parameter protocol: the whole list, one by name or index, or a set (the value
        in force sent back; to every link when it changed)."""
        params, st = self.parameters, self.status
        if kind == "PARAM_REQUEST_LIST":
            for i in range(len(params)):
                reply(params.message(i))
            return
        name = _param_name(msg.param_id)
        if kind == "PARAM_REQUEST_READ":
            index = msg.param_index if 0 <= msg.param_index < len(params) else \
                params.index(name) if msg.param_index == -1 else None
            if index is None:
                st.counters["param_unknown"] += 1
                return
            reply(params.message(index))
            return
        index = params.index(name)
        if index is None:
            st.counters["param_unknown"] += 1
            return
        if not params.set(name, msg.param_value, msg.param_type):
            st.counters["param_refused"] += 1
            reply(params.message(index))
            return
        st.counters["param_set"] += 1
        if self.ulog is not None:
            v = params.value(name)
            self.ulog.parameter_changed(name, int(v) if BY_NAME[name].kind == INT32 else v)
        if self.on_parameters is not None:
            self.on_parameters(params)
        self.announce(params.message(index))

    def _command(self, msg: mavlink.MAVLink_message, now_s: float,
                 reply: Callable[[mavlink.MAVLink_message], None]) -> None:
        st = self.status
        cmd = msg.command
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            arm = msg.param1 >= 0.5
            st.armed = arm
            if not arm:
                st.failsafe = False
                st.main_mode, st.sub_mode = PX4_MAIN_MODE_POSCTL, 0
            self._ack(msg, mavlink.MAV_RESULT_ACCEPTED, reply)
            self.announce(self.heartbeat())  # report the new arming state at once
        elif cmd == mavlink.MAV_CMD_DO_SET_MODE:
            main = round(msg.param2) if math.isfinite(msg.param2) else -1
            sub = round(msg.param3) if math.isfinite(msg.param3) else 0
            if main not in (PX4_MAIN_MODE_POSCTL, PX4_MAIN_MODE_AUTO, PX4_MAIN_MODE_OFFBOARD):
                self._ack(msg, mavlink.MAV_RESULT_UNSUPPORTED, reply)
                return
            # Unlike PX4 we accept offboard before the first setpoint (MAVSDK may send the mode
            # request first); the offboard-loss timeout then runs from the switch.
            st.offboard_since_s = now_s
            st.main_mode, st.sub_mode = main, sub
            st.failsafe = False
            self._ack(msg, mavlink.MAV_RESULT_ACCEPTED, reply)
            self.announce(self.heartbeat())
        elif (cmd == mavlink.MAV_CMD_REQUEST_MESSAGE and msg.param1 == 148) or \
                cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(msg, mavlink.MAV_RESULT_ACCEPTED, reply)
            reply(self.autopilot_version())
        elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            self._ack(msg, mavlink.MAV_RESULT_ACCEPTED, reply)
        elif cmd == mavlink.MAV_CMD_DO_SET_SERVO and self.servo is not None:
            output = msg.param1
            try:
                if not (math.isfinite(output) and output == round(output)):
                    raise ValueError(f"servo output {output!r} is not a whole number")
                self.servo(int(output), float(msg.param2))
            except ValueError as exc:
                st.counters["servo_denied"] += 1
                self.servo_error = str(exc)
                self._ack(msg, mavlink.MAV_RESULT_DENIED, reply)
                return
            st.counters["servo_commands"] += 1
            self._ack(msg, mavlink.MAV_RESULT_ACCEPTED, reply)
        else:
            self._ack(msg, mavlink.MAV_RESULT_UNSUPPORTED, reply)

    def autopilot_version(self) -> mavlink.MAVLink_message:
        caps = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)
        zeros8 = [0] * 8
        return mavlink.MAVLink_autopilot_version_message(
            caps, 0, 0, 0, 0, zeros8, zeros8, zeros8, 0, 0, self.system_id, [0] * 18)

    # -- autopilot logic --------------------------------------------------------------------

    def motor_commands(self, now_s: float, own: OwnFlight) -> tuple[float, ...]:
        """What this unit's motors do now (normalised), with PX4-like offboard-loss handling
        (`UnitStatus.autopilot`); a failsafe's start and end are announced at once."""
        st = self.status
        event = st.autopilot(now_s, self.timeout_s, own)
        if event is not None:
            self.announce(self.heartbeat())
        text = _EVENT_TEXTS.get(event) if event is not None else None
        if text is not None:
            severity, line = text
            self.announce(mavlink.MAVLink_statustext_message(severity, line.encode(), 0, 0))
            if self.ulog is not None:
                self.ulog.text("critical" if severity == mavlink.MAV_SEVERITY_CRITICAL
                               else "info", round(now_s * 1e6), line)
        self.outputs = st.outputs(now_s, own)
        return self.outputs


_PARAMETER_MESSAGES = ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET")


def _param_name(field: str | bytes) -> str:
    """A ``param_id`` as pymavlink gives it (text or bytes, NUL-padded to 16) as a name."""
    if isinstance(field, bytes):
        field = field.decode("ascii", "replace")
    return field.split("\0", 1)[0]

# what PX4 says of a failsafe's course (STATUSTEXT, and the unit's log)
_EVENT_TEXTS = {
    "failsafe_entered": (mavlink.MAV_SEVERITY_CRITICAL, "Failsafe: offboard lost, landing"),
    "landed_disarmed": (mavlink.MAV_SEVERITY_INFO, "Landing detected, disarmed"),
}
