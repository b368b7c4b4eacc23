"""A unit's own controlled descent, for when no leader commands it: brake, level the assembly and
sink at a fixed speed on the unit's own attitude, rates and velocity (its PX4 estimate).

Every unit of a docked assembly runs the same law on the same (rigid-body) attitude, so their
torques add up: each unit supplies its share ``1/n`` of the assembly inertia times the wanted
angular acceleration, through its own four rotors about its own centre. The collective of each
unit is its share of the weight, corrected by the vertical speed error; a horizontal velocity
is braked by tilting against it. What one unit cannot do: hold position (it has no position
without motion capture) nor yaw (it only damps the yaw rate); brake without a velocity estimate
of its own (PX4 needs optical flow or vision for that indoors); and when a unit is missing, the
others' shares fall short by that unit's part.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flightstack.control.failsafe import hover_share_n
from flightstack.model.config import GRAVITY_MPS2, QUAD_X_SPIN, MarsConfig
from flightstack.model.geometry import effectiveness_matrix, geometry
from flightstack.model.rotations import euler_from_quat
from flightstack.model.thrust_curve import force_to_command


@dataclass(frozen=True)
class DescentSettings:
    descent_mps: float = 0.5  # sink rate (down, m/s)
    bandwidth_rps: float = 5.0  # attitude loop natural frequency
    damping: float = 0.8
    yaw_damping_rps: float = 2.0  # yaw rate -> yaw angular acceleration gain, 1/s
    integral_hz: float = 1.0  # attitude integral (a constant disturbance torque), 1/s
    speed_gain_hz: float = 2.0  # vertical speed error -> vertical acceleration, 1/s
    brake_gain_hz: float = 1.0  # horizontal velocity -> braking acceleration, 1/s
    max_brake_tilt_rad: float = math.radians(12.0)
    max_tilt_rad: float = math.radians(35.0)  # beyond this the correction saturates
    landed_speed_mps: float = 0.15  # landed: after sinking, vertical speed below this ...
    landed_s: float = 0.5  # ... for this long


class UnitDescent:
    """The descent law of one unit: attitude, rates and vertical speed in, four motor commands
    (normalised, through the thrust curve) out."""

    def __init__(self, cfg: MarsConfig, unit: int, settings: DescentSettings | None = None
                 ) -> None:
        if not 0 <= unit < cfg.n_units:
            raise ValueError(f"unit {unit}: the configuration has units 0..{cfg.n_units - 1}")
        self.s = settings or DescentSettings()
        geo = geometry(cfg)
        n = cfg.n_units
        self.inertia_share = geo.inertia_kgm2 / n
        self.mass_share = geo.mass_kg / n
        spin = np.asarray(QUAD_X_SPIN, dtype=float)
        g_unit = effectiveness_matrix(np.asarray(cfg.unit.rotors_m, dtype=float),
                                      spin * cfg.unit.c_z_m)
        self._g_unit = g_unit
        self._mix = np.linalg.inv(g_unit)
        self.hover_n = 4 * hover_share_n(cfg)
        self.unit = cfg.unit
        self._quiet_since: float | None = None
        self._sunk = False  # has sunk at more than half the descent speed
        self._torque_i = np.zeros(3)  # integral torque, N m (about the unit's centre)
        self._last_t: float | None = None
        self.landed = False

    def start(self, last_forces_n: np.ndarray) -> None:
        """Begin from the last commanded rotor forces: their torque is what held the attitude
        against whatever disturbs it, so the integral starts there (no jump at the switch)."""
        self._torque_i = (self._g_unit @ np.asarray(last_forces_n, dtype=float))[1:4].copy()
        self._torque_i[2] = 0.0

    def _tilt_error(self, quaternion: np.ndarray, velocity_mps: np.ndarray | None
                    ) -> tuple[np.ndarray, float, float]:
        """Roll and pitch errors against the braking tilt; and roll, pitch."""
        s = self.s
        roll, pitch, yaw = euler_from_quat(np.asarray(quaternion, dtype=float))
        ref = np.zeros(2)
        if velocity_mps is not None:
            a = -s.brake_gain_hz * np.asarray(velocity_mps[:2], dtype=float)
            limit = GRAVITY_MPS2 * math.tan(s.max_brake_tilt_rad)
            norm = float(np.linalg.norm(a))
            if norm > limit:
                a *= limit / norm
            cy, sy = math.cos(yaw), math.sin(yaw)
            ax, ay = cy * a[0] + sy * a[1], -sy * a[0] + cy * a[1]
            ref = np.array([ay / GRAVITY_MPS2, -ax / GRAVITY_MPS2])
        return np.array([roll, pitch]) - ref, roll, pitch

    def forces(self, quaternion: np.ndarray, rates_rps: np.ndarray, vz_mps: float | None,
               velocity_mps: np.ndarray | None = None) -> np.ndarray:
        """Rotor forces (N) of motors 1..4 for this moment."""
        s = self.s
        err, roll, pitch = self._tilt_error(quaternion, velocity_mps)
        w = np.asarray(rates_rps, dtype=float)
        kp = s.bandwidth_rps ** 2
        kd = 2 * s.damping * s.bandwidth_rps
        ang = np.clip(err, -s.max_tilt_rad, s.max_tilt_rad)
        alpha = np.array([-kp * ang[0] - kd * w[0], -kp * ang[1] - kd * w[1],
                          -s.yaw_damping_rps * w[2]])
        torque = self.inertia_share @ alpha + self._torque_i
        a_down = 0.0 if vz_mps is None else s.speed_gain_hz * (s.descent_mps - vz_mps)
        tilt_cos = max(0.5, math.cos(roll) * math.cos(pitch))
        collective = self.mass_share * (GRAVITY_MPS2 - a_down) / tilt_cos
        collective = float(np.clip(collective, 0.3 * self.hover_n, 1.5 * self.hover_n))
        f = self._mix @ np.array([collective, *torque])
        return np.asarray(f, dtype=float).clip(self.unit.f_min_n, self.unit.f_max_n)

    def commands(self, t_s: float, quaternion: np.ndarray, rates_rps: np.ndarray,
                 vz_mps: float | None, velocity_mps: np.ndarray | None = None
                 ) -> tuple[float, float, float, float]:
        """Normalised motor commands; zeros once landed (see `landed`)."""
        if self.landed:
            return (0.0, 0.0, 0.0, 0.0)
        s = self.s
        dt = 0.0 if self._last_t is None else min(max(t_s - self._last_t, 0.0), 0.1)
        self._last_t = t_s
        err, _, _ = self._tilt_error(quaternion, velocity_mps)
        ki = s.integral_hz * s.bandwidth_rps ** 2
        self._torque_i[:2] -= (self.inertia_share[:2, :2] @ err) * ki * dt
        f = self.forces(quaternion, rates_rps, vz_mps, velocity_mps)
        if vz_mps is not None and vz_mps > 0.5 * s.descent_mps:
            self._sunk = True
        quiet = self._sunk and vz_mps is not None and abs(vz_mps) < s.landed_speed_mps
        if not quiet:
            self._quiet_since = None
        elif self._quiet_since is None:
            self._quiet_since = t_s
        elif t_s - self._quiet_since >= s.landed_s:
            self.landed = True
            return (0.0, 0.0, 0.0, 0.0)
        u = force_to_command(f, self.unit.f_min_n, self.unit.f_max_n, self.unit.thr_mdl_fac)
        return tuple(float(c) for c in u)  # type: ignore[return-value]
