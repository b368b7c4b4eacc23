"""What a simulated unit's PX4 flies on its own when offboard control is lost: a lone quadrotor's
cascade (position -> velocity -> attitude -> rate -> mixer) on the unit's own state, mass and
rotors, as PX4's multicopter controllers do it, with PX4's parameter names and defaults.

PX4 knows nothing of the assembly: its hover thrust (``MPC_THR_HOVER``) is the lone unit's, its
mixer the unit's own Quad-X, and its state the unit's own (position and velocity of the unit's
centre, the shared attitude and rates). Docked, its corrections act on the whole assembly's mass
and inertia, so they are weak, and it pursues its own setpoint (hold where it was, or descend at
``MPC_LAND_SPEED``) whatever the other units do.

The actions are those of ``COM_OBL_RC_ACT`` a lab flying without a radio can use: ``land`` (4:
hold the horizontal position where the loss was detected and descend at ``MPC_LAND_SPEED``;
PX4's land detector disarms on the ground), ``hold`` (5: hold position and height; also what
PX4's default, Position mode, does with no sticks), ``terminate`` (6: motors off at once).
The simulator gives PX4 the unit's exact state: a real PX4 indoors holds position only as well
as its estimator does once the companion (which relayed motion capture) is gone.

Simplifications, stated: every loop runs at the simulator's control rate (PX4: rates at the
gyro rate, position at the estimator's); no setpoint smoothing (jerk-limited trajectory), no
hover-thrust estimator (the lone unit's hover thrust, as tuned when flown alone), airmode off.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from flightstack.control.failsafe import OFFBOARD_LOSS_ACTIONS
from flightstack.model.config import GRAVITY_MPS2, QUAD_X_SPIN, MarsConfig
from flightstack.model.geometry import effectiveness_matrix
from flightstack.model.rotations import (
    euler_from_quat,
    quat_conjugate,
    quat_from_euler,
    quat_multiply,
)
from flightstack.model.thrust_curve import force_to_command


@dataclass(frozen=True)
class Px4Params:
    """PX4 v1.15's multicopter defaults (units in the names; PX4's own names beside)."""

    land_speed_mps: float = 0.7  # MPC_LAND_SPEED
    xy_p: float = 0.95  # MPC_XY_P, 1/s
    z_p: float = 1.0  # MPC_Z_P, 1/s
    xy_vel_p: float = 1.8  # MPC_XY_VEL_P_ACC, 1/s
    xy_vel_i: float = 0.4  # MPC_XY_VEL_I_ACC, 1/s^2
    xy_vel_d: float = 0.2  # MPC_XY_VEL_D_ACC
    z_vel_p: float = 4.0  # MPC_Z_VEL_P_ACC, 1/s
    z_vel_i: float = 2.0  # MPC_Z_VEL_I_ACC, 1/s^2
    xy_vel_max_mps: float = 12.0  # MPC_XY_VEL_MAX
    z_vel_max_dn_mps: float = 1.5  # MPC_Z_VEL_MAX_DN
    z_vel_max_up_mps: float = 3.0  # MPC_Z_VEL_MAX_UP
    tilt_max_deg: float = 45.0  # MPC_TILTMAX_AIR
    thr_min: float = 0.12  # MPC_THR_MIN (normalised thrust)
    thr_max: float = 1.0  # MPC_THR_MAX
    roll_p: float = 6.5  # MC_ROLL_P, 1/s
    pitch_p: float = 6.5  # MC_PITCH_P, 1/s
    yaw_p: float = 2.8  # MC_YAW_P, 1/s
    yaw_weight: float = 0.4  # MC_YAW_WEIGHT
    rollrate_max_dps: float = 220.0  # MC_ROLLRATE_MAX
    pitchrate_max_dps: float = 220.0  # MC_PITCHRATE_MAX
    yawrate_max_dps: float = 200.0  # MC_YAWRATE_MAX
    rate_p: tuple[float, float, float] = (0.15, 0.15, 0.2)  # MC_ROLLRATE_P, _PITCH_, _YAW_
    rate_i: tuple[float, float, float] = (0.2, 0.2, 0.1)  # MC_*RATE_I
    rate_d: tuple[float, float, float] = (0.003, 0.003, 0.0)  # MC_*RATE_D
    rate_int_lim: tuple[float, float, float] = (0.3, 0.3, 0.3)  # MC_*R_INT_LIM
    # land detector (LNDMC_*): on the ground when the thrust is low and nothing moves, for
    # LNDMC_TRIG_TIME; then disarmed after COM_DISARM_LAND
    land_z_vel_max_mps: float = 0.25  # LNDMC_Z_VEL_MAX
    land_xy_vel_max_mps: float = 1.5  # LNDMC_XY_VEL_MAX
    land_rot_max_dps: float = 20.0  # LNDMC_ROT_MAX
    land_trig_time_s: float = 1.0  # LNDMC_TRIG_TIME
    disarm_land_s: float = 2.0  # COM_DISARM_LAND


def px4_mixer(cfg: MarsConfig) -> np.ndarray:
    """(4, 4) map from PX4's normalised ``[roll, pitch, yaw, thrust]`` to the four rotors'
    normalised thrust, as PX4's pseudo-inverse allocation normalises it for this airframe: roll
    and pitch so that the rotors' entries have an RMS of 1/sqrt(2) over the half that acts, yaw
    so that its largest entry is 1, thrust so that 1 is full thrust on every rotor."""
    b = effectiveness_matrix(np.asarray(cfg.unit.rotors_m, dtype=float),
                             np.asarray(QUAD_X_SPIN, dtype=float) * cfg.unit.c_z_m)
    mix = np.linalg.pinv(b[[1, 2, 3, 0]])  # columns: Mx, My, Mz, F
    scale = np.empty(4)
    rp = [math.sqrt(float(mix[:, k] @ mix[:, k]) / (np.count_nonzero(
        np.abs(mix[:, k]) > 1e-9) / 2.0)) for k in (0, 1)]
    scale[0] = scale[1] = max(rp)
    scale[2] = float(np.abs(mix[:, 2]).max())
    scale[3] = float(mix[:, 3].max())
    return mix / scale


class Px4Autopilot:
    """One unit's PX4 flying its offboard-loss action. ``state_of()`` gives the unit's
    ``[p, q, v, w]`` (NED position and velocity of its centre, attitude, body rates)."""

    def __init__(self, cfg: MarsConfig, state_of: Callable[[], np.ndarray], action: str = "land",
                 params: Px4Params | None = None) -> None:
        self.unit = cfg.unit
        self._state_of = state_of
        self._mix = px4_mixer(cfg)
        self.configure(params or Px4Params(), action)
        # what PX4 would have learnt flying this unit alone: its normalised hover thrust
        self.hover_thrust = (cfg.unit.mass_kg * GRAVITY_MPS2 / 4 - cfg.unit.f_min_n) / (
            cfg.unit.f_max_n - cfg.unit.f_min_n)
        self._reset(0.0, np.zeros(3), 0.0)

    def configure(self, params: Px4Params, action: str) -> None:
        """New parameters (a ground station's ``PARAM_SET``), in force from the next command;
        the controllers' integrators and setpoints are kept."""
        if action not in OFFBOARD_LOSS_ACTIONS:
            raise ValueError(f"offboard-loss action must be one of "
                             f"{', '.join(OFFBOARD_LOSS_ACTIONS)}, got {action!r}")
        self.p = params
        self.action = action
        p = params  # the gains as vectors, once
        self._vel_p = np.array([p.xy_vel_p, p.xy_vel_p, p.z_vel_p])
        self._vel_i = np.array([p.xy_vel_i, p.xy_vel_i, p.z_vel_i])
        self._vel_i_sat = self._vel_i * (1.0, 1.0, 0.0)  # the vertical integral held
        self._vel_d = np.array([p.xy_vel_d, p.xy_vel_d, 0.0])
        self._att_p = np.array([p.roll_p, p.pitch_p, p.yaw_p * p.yaw_weight])
        self._rate_max = np.radians([p.rollrate_max_dps, p.pitchrate_max_dps,
                                     p.yawrate_max_dps])
        self._rate_p, self._rate_i, self._rate_d = (np.asarray(g, dtype=float) for g in (
            p.rate_p, p.rate_i, p.rate_d))
        self._rate_int_lim = np.asarray(p.rate_int_lim, dtype=float)

    def _reset(self, t_s: float, position_m: np.ndarray, yaw_rad: float) -> None:
        self._t_s = t_s
        self._pos_sp = position_m.copy()
        self._yaw_sp = yaw_rad
        self._vel_int = np.zeros(3)
        self._rate_int = np.zeros(3)
        self._last_rates: np.ndarray | None = None
        self._last_vel: np.ndarray | None = None
        self._ground_since: float | None = None
        self.landed = False  # the land detector's verdicts: on the ground ...
        self.disarm = False  # ... and disarm now
        self.thrust = self.hover_thrust

    def start(self, t_s: float) -> None:
        """The failsafe begins: hold (or land from) where the unit is now, its heading kept.
        The velocity integral starts at zero and the collective at the lone unit's hover."""
        x = self._state_of()
        self._reset(t_s, np.asarray(x[0:3], dtype=float), euler_from_quat(x[3:7])[2])

    def commands(self, t_s: float) -> tuple[float, float, float, float]:
        """The four motor commands (normalised, through ``THR_MDL_FAC``) now."""
        p = self.p
        if self.action == "terminate" or self.disarm:
            return (0.0, 0.0, 0.0, 0.0)
        x = np.asarray(self._state_of(), dtype=float)
        dt = max(1e-4, min(0.02, t_s - self._t_s)) if t_s > self._t_s else 2e-3
        self._t_s = t_s
        pos, q, vel, rates = x[0:3], x[3:7], x[7:10], x[10:13]
        # position -> velocity setpoint (land: the vertical one is the land speed)
        vel_sp = np.empty(3)
        vel_sp[:2] = p.xy_p * (self._pos_sp[:2] - pos[:2])
        speed = float(np.hypot(*vel_sp[:2]))
        if speed > p.xy_vel_max_mps:
            vel_sp[:2] *= p.xy_vel_max_mps / speed
        vel_sp[2] = p.land_speed_mps if self.action == "land" else \
            p.z_p * (self._pos_sp[2] - pos[2])
        vel_sp[2] = min(max(vel_sp[2], -p.z_vel_max_up_mps), p.z_vel_max_dn_mps)
        # velocity -> acceleration (PID, derivative on the measured velocity)
        err = vel_sp - vel
        d_vel = np.zeros(3) if self._last_vel is None else (vel - self._last_vel) / dt
        self._last_vel = vel.copy()
        acc = self._vel_p * err + self._vel_int - self._vel_d * d_vel
        # acceleration -> thrust vector: the body's z axis from the horizontal demand, the tilt
        # limited; the collective from the vertical one through the hover thrust
        body_z = np.array([-acc[0], -acc[1], GRAVITY_MPS2])  # the body's z axis (NED)
        body_z /= np.linalg.norm(body_z)
        tilt_max = math.radians(p.tilt_max_deg)
        if math.acos(min(1.0, body_z[2])) > tilt_max:
            horiz = math.hypot(body_z[0], body_z[1])
            body_z[:2] *= math.sin(tilt_max) / horiz
            body_z[2] = math.cos(tilt_max)
        collective = (self.hover_thrust - acc[2] * self.hover_thrust / GRAVITY_MPS2) / body_z[2]
        thrust = min(max(collective, p.thr_min), p.thr_max)
        # anti-windup: the vertical integral stops when the collective is saturated its way
        saturated = (collective >= p.thr_max and err[2] < 0) or \
            (collective <= p.thr_min and err[2] > 0)
        self._vel_int += (self._vel_i_sat if saturated else self._vel_i) * err * dt
        self.thrust = thrust
        # thrust vector and heading -> attitude setpoint (zyx: the heading, then the tilt)
        q_sp = _attitude_from_body_z(body_z, self._yaw_sp)
        # attitude -> rates (roll and pitch first, yaw weighted as MC_YAW_WEIGHT does)
        qe = quat_multiply(quat_conjugate(q), q_sp)
        e = 2.0 * math.copysign(1.0, qe[0]) * qe[1:4]
        rate_sp = np.clip(self._att_p * e, -self._rate_max, self._rate_max)
        # rates -> normalised torque (PID, derivative on the measured rates)
        rerr = rate_sp - rates
        d_rates = np.zeros(3) if self._last_rates is None else (rates - self._last_rates) / dt
        self._last_rates = rates.copy()
        torque = self._rate_p * rerr + self._rate_int - self._rate_d * d_rates
        if thrust > p.thr_min:  # PX4 integrates the rates only when in the air
            self._rate_int = np.clip(self._rate_int + self._rate_i * rerr * dt,
                                     -self._rate_int_lim, self._rate_int_lim)
        torque = np.clip(torque, -1.0, 1.0)
        self._land_detector(t_s, vel, rates)
        return self._motors(torque, thrust)

    def _motors(self, torque: np.ndarray, thrust: float) -> tuple[float, float, float, float]:
        """Mix, desaturate as PX4 does with airmode off (thrust gives way to roll and pitch,
        yaw is dropped first), then through the unit's thrust curve."""
        u = self.unit
        rp = self._mix[:, :2] @ torque[:2]
        yaw = self._mix[:, 2] * torque[2]
        t = rp + yaw + thrust * self._mix[:, 3]
        if t.max() > 1.0 or t.min() < 0.0:
            t = rp + thrust * self._mix[:, 3]  # yaw gives way first
            if t.max() > 1.0:
                t -= t.max() - 1.0
            if t.min() < 0.0:
                t -= t.min()
        rel = np.clip(t, 0.0, 1.0)
        force = u.f_min_n + rel * (u.f_max_n - u.f_min_n)
        c = force_to_command(force, u.f_min_n, u.f_max_n, u.thr_mdl_fac)
        return (float(c[0]), float(c[1]), float(c[2]), float(c[3]))

    def _land_detector(self, t_s: float, vel: np.ndarray, rates: np.ndarray) -> None:
        """PX4's multicopter land detector, in short: low thrust, no vertical or horizontal
        speed and no rotation for LNDMC_TRIG_TIME: landed; COM_DISARM_LAND later: disarm."""
        p = self.p
        low_thrust = self.thrust <= p.thr_min + 0.3 * (self.hover_thrust - p.thr_min)
        still = abs(vel[2]) < p.land_z_vel_max_mps and \
            math.hypot(vel[0], vel[1]) < p.land_xy_vel_max_mps and \
            float(np.linalg.norm(rates)) < math.radians(p.land_rot_max_dps)
        if self.action != "land" or not (low_thrust and still):
            self._ground_since = None
            return
        if self._ground_since is None:
            self._ground_since = t_s
        held = t_s - self._ground_since
        self.landed = held >= p.land_trig_time_s
        self.disarm = held >= p.land_trig_time_s + p.disarm_land_s


def _attitude_from_body_z(body_z: np.ndarray, yaw_rad: float) -> np.ndarray:
    """The attitude (zyx: heading, pitch, roll) whose body z axis is ``body_z`` (NED unit
    vector) at heading ``yaw_rad``: in the heading's frame the z axis is
    ``(cos(roll) sin(pitch), -sin(roll), cos(roll) cos(pitch))``."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    bx = c * body_z[0] + s * body_z[1]
    by = -s * body_z[0] + c * body_z[1]
    roll = -math.asin(max(-1.0, min(1.0, by)))
    pitch = math.atan2(bx, body_z[2])
    return quat_from_euler(roll, pitch, yaw_rad)
