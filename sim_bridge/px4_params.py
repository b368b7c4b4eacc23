"""A simulated unit's PX4 parameters: PX4's names, types and units for every parameter the
simulated PX4 honours, served by the MAVLink parameter protocol (`sim_bridge.endpoint`).

Only parameters that change what the simulated unit does are listed: the offboard-loss failsafe
(``COM_OF_LOSS_T``, ``COM_OBL_RC_ACT``), the multicopter cascade it flies then (``MPC_*``,
``MC_*``), its land detector (``LNDMC_*``) and the disarm after landing (``COM_DISARM_LAND``).
A ground station that sets one changes the unit's behaviour from the next period on.

Integers travel as PX4 sends them, byte-wise in the float field of ``PARAM_VALUE`` and
``PARAM_SET`` (``MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE``, announced in the unit's
``AUTOPILOT_VERSION``). A value outside a parameter's range, or of the wrong type, is not taken:
the reply carries the value in force, as the parameter protocol prescribes.
"""

from __future__ import annotations

import dataclasses
import math
import struct
from dataclasses import dataclass

from flightstack.control.failsafe import OFFBOARD_LOSS_ACTIONS
from flightstack.wire.protocol import mavlink
from sim_bridge.px4_autopilot import Px4Params

REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
INT32 = mavlink.MAV_PARAM_TYPE_INT32
# COM_OBL_RC_ACT's values for the actions the simulated PX4 flies (PX4 v1.15's enumeration:
# 0 Position, 1 Altitude, 2 Manual, 3 Return, 4 Land, 5 Hold, 6 Terminate, 7 Disarm)
ACTION_CODES = {"land": 4, "hold": 5, "terminate": 6}
ACTIONS_BY_CODE = {v: k for k, v in ACTION_CODES.items()}
assert set(ACTION_CODES) == set(OFFBOARD_LOSS_ACTIONS)


@dataclass(frozen=True)
class Px4Parameter:
    """One parameter: PX4's name, its MAVLink type, unit, range, and where it acts (a field of
    `Px4Params`, with the index of a per-axis tuple, or one of the endpoint's own)."""

    name: str
    kind: int  # REAL32 or INT32
    unit: str
    low: float
    high: float
    target: str  # a Px4Params field, or "offboard_timeout_s" / "offboard_loss_action"
    axis: int | None = None  # the entry of a per-axis Px4Params tuple


def _p(name: str, unit: str, low: float, high: float, target: str,
       axis: int | None = None) -> Px4Parameter:
    return Px4Parameter(name, REAL32, unit, low, high, target, axis)


# PX4 v1.15's names and ranges (its parameter reference), in the order a ground station lists them
PARAMETERS: tuple[Px4Parameter, ...] = (
    _p("COM_DISARM_LAND", "s", 0.0, 20.0, "disarm_land_s"),  # PX4's -1 (never): not flown
    _p("COM_OF_LOSS_T", "s", 0.0, 60.0, "offboard_timeout_s"),
    Px4Parameter("COM_OBL_RC_ACT", INT32, "", 0, 7, "offboard_loss_action"),
    _p("LNDMC_ROT_MAX", "deg/s", 0.1, 100.0, "land_rot_max_dps"),
    _p("LNDMC_TRIG_TIME", "s", 0.1, 10.0, "land_trig_time_s"),
    _p("LNDMC_XY_VEL_MAX", "m/s", 0.0, 10.0, "land_xy_vel_max_mps"),
    _p("LNDMC_Z_VEL_MAX", "m/s", 0.0, 10.0, "land_z_vel_max_mps"),
    _p("MC_PITCHRATE_D", "", 0.0, 0.1, "rate_d", 1),
    _p("MC_PITCHRATE_I", "", 0.0, 10.0, "rate_i", 1),
    _p("MC_PITCHRATE_MAX", "deg/s", 0.0, 1800.0, "pitchrate_max_dps"),
    _p("MC_PITCHRATE_P", "", 0.01, 0.6, "rate_p", 1),
    _p("MC_PITCH_P", "1/s", 0.0, 12.0, "pitch_p"),
    _p("MC_PR_INT_LIM", "", 0.0, 1.0, "rate_int_lim", 1),
    _p("MC_ROLLRATE_D", "", 0.0, 0.01, "rate_d", 0),
    _p("MC_ROLLRATE_I", "", 0.0, 10.0, "rate_i", 0),
    _p("MC_ROLLRATE_MAX", "deg/s", 0.0, 1800.0, "rollrate_max_dps"),
    _p("MC_ROLLRATE_P", "", 0.01, 0.5, "rate_p", 0),
    _p("MC_ROLL_P", "1/s", 0.0, 12.0, "roll_p"),
    _p("MC_RR_INT_LIM", "", 0.0, 1.0, "rate_int_lim", 0),
    _p("MC_YAWRATE_D", "", 0.0, 0.1, "rate_d", 2),
    _p("MC_YAWRATE_I", "", 0.0, 10.0, "rate_i", 2),
    _p("MC_YAWRATE_MAX", "deg/s", 0.0, 1800.0, "yawrate_max_dps"),
    _p("MC_YAWRATE_P", "", 0.0, 0.6, "rate_p", 2),
    _p("MC_YAW_P", "1/s", 0.0, 5.0, "yaw_p"),
    _p("MC_YAW_WEIGHT", "", 0.0, 1.0, "yaw_weight"),
    _p("MC_YR_INT_LIM", "", 0.0, 1.0, "rate_int_lim", 2),
    _p("MPC_LAND_SPEED", "m/s", 0.6, 10.0, "land_speed_mps"),
    _p("MPC_THR_MAX", "", 0.0, 1.0, "thr_max"),
    _p("MPC_THR_MIN", "", 0.05, 1.0, "thr_min"),
    _p("MPC_TILTMAX_AIR", "deg", 20.0, 89.0, "tilt_max_deg"),
    _p("MPC_XY_P", "1/s", 0.0, 2.0, "xy_p"),
    _p("MPC_XY_VEL_D_ACC", "", 0.0, 2.0, "xy_vel_d"),
    _p("MPC_XY_VEL_I_ACC", "1/s^2", 0.0, 60.0, "xy_vel_i"),
    _p("MPC_XY_VEL_MAX", "m/s", 0.0, 20.0, "xy_vel_max_mps"),
    _p("MPC_XY_VEL_P_ACC", "1/s", 1.2, 5.0, "xy_vel_p"),
    _p("MPC_Z_P", "1/s", 0.0, 1.5, "z_p"),
    _p("MPC_Z_VEL_I_ACC", "1/s^2", 0.2, 3.0, "z_vel_i"),
    _p("MPC_Z_VEL_MAX_DN", "m/s", 0.5, 4.0, "z_vel_max_dn_mps"),
    _p("MPC_Z_VEL_MAX_UP", "m/s", 0.5, 8.0, "z_vel_max_up_mps"),
    _p("MPC_Z_VEL_P_ACC", "1/s", 2.0, 15.0, "z_vel_p"),
)
BY_NAME = {p.name: p for p in PARAMETERS}
assert len(BY_NAME) == len(PARAMETERS) and all(len(p.name) <= 16 for p in PARAMETERS)


def float_bits(value: int) -> float:
    """An int32 as PX4 carries it in a float field: its four bytes, reinterpreted."""
    return struct.unpack("<f", struct.pack("<i", int(value)))[0]


def int_from_bits(value: float) -> int:
    """The int32 whose bytes a float field carries (`float_bits` inverted)."""
    return struct.unpack("<i", struct.pack("<f", value))[0]


class ParameterSet:
    """One unit's parameters: the values in force, read by name or index, set with a check.

    ``px4`` is the `Px4Params` the unit's own flight controllers fly on, ``offboard_timeout_s``
    and ``offboard_loss_action`` what its failsafe uses; a successful `set` replaces them."""

    def __init__(self, offboard_timeout_s: float, offboard_loss_action: str,
                 px4: Px4Params | None = None) -> None:
        if offboard_loss_action not in ACTION_CODES:
            raise ValueError(f"offboard-loss action must be one of {', '.join(ACTION_CODES)}, "
                             f"got {offboard_loss_action!r}")
        self.px4 = px4 or Px4Params()
        self.offboard_timeout_s = float(offboard_timeout_s)
        self.offboard_loss_action = offboard_loss_action
        self.changes = 0  # parameters set to a new value

    def __len__(self) -> int:
        return len(PARAMETERS)

    def value(self, name: str) -> float | int:
        """The value in force (an int for INT32 parameters)."""
        p = BY_NAME[name]
        if p.target == "offboard_timeout_s":
            return self.offboard_timeout_s
        if p.target == "offboard_loss_action":
            return ACTION_CODES[self.offboard_loss_action]
        v = getattr(self.px4, p.target)
        return float(v if p.axis is None else v[p.axis])

    def message(self, index: int) -> mavlink.MAVLink_message:
        """``PARAM_VALUE`` for the parameter at ``index``."""
        p = PARAMETERS[index]
        v = self.value(p.name)
        wire = float_bits(int(v)) if p.kind == INT32 else float(v)
        return mavlink.MAVLink_param_value_message(p.name.encode(), wire, p.kind,
                                                   len(PARAMETERS), index)

    def index(self, name: str) -> int | None:
        for i, p in enumerate(PARAMETERS):
            if p.name == name:
                return i
        return None

    def set(self, name: str, wire_value: float, kind: int) -> bool:
        """Take ``PARAM_SET``'s value (its float field, an int32 byte-wise); False, and nothing
        changed, when the name is unknown, the type wrong or the value out of range."""
        p = BY_NAME.get(name)
        if p is None or kind != p.kind:
            return False
        value: float = int_from_bits(wire_value) if p.kind == INT32 else float(wire_value)
        if not (math.isfinite(value) and p.low <= value <= p.high):
            return False
        if p.target == "offboard_loss_action":
            if int(value) not in ACTIONS_BY_CODE:
                return False  # an action PX4 has but this simulated PX4 does not fly
            new_action = ACTIONS_BY_CODE[int(value)]
            self.changes += new_action != self.offboard_loss_action
            self.offboard_loss_action = new_action
            return True
        if p.target == "offboard_timeout_s":
            self.changes += value != self.offboard_timeout_s
            self.offboard_timeout_s = value
            return True
        old = getattr(self.px4, p.target)
        if p.axis is not None:
            new = list(old)
            new[p.axis] = value
            value_field: object = tuple(new)
        else:
            value_field = value
        self.changes += value_field != old
        self.px4 = dataclasses.replace(self.px4, **{p.target: value_field})
        return True
