"""On the landing gear: spool-up, the take-off ramp and lift-off; touchdown and spool-down.

A flight controller does not hand a quadrotor standing on its gear to its position controller:
PX4 spins the motors at idle for ``COM_SPOOLUP_TIME``, then raises the thrust over
``MPC_TKO_RAMP_T`` with the attitude held level until its land detector sees the vehicle lift
off, and only then flies the position setpoints from where the vehicle is. Landing, its land
detector sees ground contact, lowers the thrust ("maybe landed") and disarms once landed. This
module holds those settings, the wrench flown on the gear and one body's watch of its gear
(`GearWatch`: standing, lift-off, ground contact, the spool-down), which the flight's supervisor
(`flightstack.control.supervisor`) and the docking pilot (`flightstack.docking.pilot`) keep; the
estimator is told that the body is grounded (`StateEstimator.grounded`), and the position
controller takes over at lift-off with the wrench then applied as its last command
(`FlightController.take_over`).

Why: a position controller started on the gear at idle asks for its hover thrust at once; the
gear springs back, the body hops a centimetre or two off the ground and back, and the
disturbance estimate has learnt the ground's push and the gear's torque before the body flies.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flightstack.mission.trajectories import Trajectory
from flightstack.model.config import GRAVITY_MPS2

SPOOL_UP, RAMP, SPOOL_DOWN = "spool-up", "ramp", "spool-down"


@dataclass(frozen=True)
class GroundSettings:
    """The take-off and touchdown settings (PX4's parameter each stands for in brackets)."""

    spoolup_s: float = 1.0  # rotors at idle after arming [COM_SPOOLUP_TIME, 1 s]
    ramp_s: float = 2.0  # the thrust from idle to `top_ratio` of the hover thrust [MPC_TKO_RAMP_T]
    top_ratio: float = 1.3  # the ramp's end, over the believed hover thrust
    top_hold_s: float = 1.0  # at the top this long and still on the gear: take-off refused
    liftoff_height_m: float = 0.015  # risen this far above where it stood: airborne
    liftoff_climb_mps: float = 0.15  # or climbing this fast
    # landing: within `contact_band_m` of the height it stood at, sinking slower than
    # `contact_speed_mps`, for `contact_hold_s`, is ground contact
    contact_band_m: float = 0.05
    contact_speed_mps: float = 0.1
    contact_hold_s: float = 0.1
    spooldown_s: float = 0.5  # then the thrust from `touchdown_ratio` of hover to idle
    touchdown_ratio: float = 0.9
    # the attitude held level on the gear: a PD loop on the body's tilt (its inertia known)
    level_omega_rps: float = 20.0
    level_damping: float = 0.9

    def __post_init__(self) -> None:
        for name in ("spoolup_s", "ramp_s", "top_hold_s", "liftoff_height_m",
                     "liftoff_climb_mps", "contact_band_m", "contact_speed_mps", "spooldown_s",
                     "level_omega_rps", "level_damping"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"GroundSettings.{name} must be positive, got {value!r}")
        if not 1.0 < self.top_ratio < 3.0:
            raise ValueError(f"GroundSettings.top_ratio must be in (1, 3), got {self.top_ratio}")

    @property
    def refuse_after_s(self) -> float:
        """Since arming: the ramp at its top for `top_hold_s` and no lift-off."""
        return self.spoolup_s + self.ramp_s + self.top_hold_s


@dataclass(frozen=True)
class GroundThrust:
    """The collective thrust flown on the gear, from what the controller believes: ``idle_n``
    (every rotor at its minimum force) and ``hover_n`` (the believed weight)."""

    idle_n: float
    hover_n: float
    settings: GroundSettings = GroundSettings()

    @classmethod
    def of(cls, f_min_n: np.ndarray, mass_kg: float,
           settings: GroundSettings | None = None) -> GroundThrust:
        """From the believed rotors' minimum forces (every rotor thrusts along the body's z,
        so idle is their sum) and the believed mass."""
        return cls(float(np.sum(f_min_n)), mass_kg * GRAVITY_MPS2,
                   settings or GroundSettings())

    def takeoff_n(self, since_arm_s: float) -> float:
        """Idle through the spool-up, then a straight ramp to `top_ratio` of hover, held."""
        s = self.settings
        share = min(1.0, max(0.0, (since_arm_s - s.spoolup_s) / s.ramp_s))
        return self.idle_n + share * (s.top_ratio * self.hover_n - self.idle_n)

    def touchdown_n(self, since_contact_s: float) -> float:
        """From `touchdown_ratio` of hover down to idle over `spooldown_s`, then idle."""
        s = self.settings
        start = max(self.idle_n, s.touchdown_ratio * self.hover_n)
        share = min(1.0, max(0.0, since_contact_s / s.spooldown_s))
        return start + share * (self.idle_n - start)


@dataclass
class GearWatch:
    """One body's landing gear on the caller's clock: standing (``airborne`` False) from
    ``armed_s`` until lift-off is seen; landing, from ground contact (``touchdown_s``) through
    the spool-down. The thrust to fly on the gear is `thrust_n` (None while flying). Fed the
    body's 13-state (NED position, quaternion, velocity, rates) through `lifted_off` and
    `touched_down`."""

    thrust: GroundThrust
    ground_z_m: float  # the body's reference point's height standing on the gear (NED)
    airborne: bool = True
    armed_s: float = 0.0
    lifted_s: float | None = None  # when lift-off was seen
    touchdown_s: float | None = None  # when ground contact was seen
    _contact_since_s: float | None = None

    @property
    def settings(self) -> GroundSettings:
        return self.thrust.settings

    def grounded(self) -> bool:
        """Standing on the gear: before lift-off, and from ground contact."""
        return not self.airborne or self.touchdown_s is not None

    def phase(self, t_s: float) -> str | None:
        """``spool-up``, ``ramp``, ``spool-down``, or None while flying."""
        if not self.airborne:
            return SPOOL_UP if t_s - self.armed_s < self.settings.spoolup_s else RAMP
        return SPOOL_DOWN if self.touchdown_s is not None else None

    def thrust_n(self, t_s: float) -> float | None:
        """The collective thrust to fly on the gear now, or None: the position controller."""
        if not self.airborne:
            return self.thrust.takeoff_n(t_s - self.armed_s)
        if self.touchdown_s is not None:
            return self.thrust.touchdown_n(t_s - self.touchdown_s)
        return None

    def lifted_off(self, t_s: float, x: np.ndarray) -> bool:
        """Standing, and risen `GroundSettings.liftoff_height_m` or climbing faster than
        ``liftoff_climb_mps``: airborne from now (True once)."""
        s = self.settings
        if self.airborne or not (float(x[2]) < self.ground_z_m - s.liftoff_height_m
                                 or float(x[9]) < -s.liftoff_climb_mps):
            return False
        self.airborne, self.lifted_s = True, t_s
        return True

    def refused(self, t_s: float) -> bool:
        """Still standing with the ramp at its top for `GroundSettings.top_hold_s`."""
        return not self.airborne and t_s - self.armed_s >= self.settings.refuse_after_s

    def touched_down(self, t_s: float, x: np.ndarray) -> bool:
        """Landing (call it only then): low and still for `GroundSettings.contact_hold_s` is
        ground contact, and the spool-down begins (True once)."""
        s = self.settings
        if self.touchdown_s is not None or not self.airborne:
            return False
        if x[2] > self.ground_z_m - s.contact_band_m and abs(x[9]) < s.contact_speed_mps:
            if self._contact_since_s is None:
                self._contact_since_s = t_s
            if t_s - self._contact_since_s >= s.contact_hold_s:
                self.touchdown_s = t_s
                return True
            return False
        self._contact_since_s = None
        return False

    def spooled_down(self, t_s: float) -> bool:
        """Ground contact and the spool-down's `GroundSettings.spooldown_s` since."""
        return self.touchdown_s is not None and \
            t_s - self.touchdown_s >= self.settings.spooldown_s


def join_climb_s(traj: Trajectory, start_s: float, end_s: float, climb_mps: float) -> float:
    """Where a body lifting off at ``climb_mps`` joins a take-off flown from ``start_s`` to
    ``end_s`` on ``traj``: the first time in its accelerating half at which the reference
    climbs as fast (``start_s`` for a body not climbing). The reference starting at rest
    instead would brake a body that already climbs: the thrust fell from 106 % to 31 % of the
    hover thrust in 80 ms at lift-off, and the allocation's moments with it."""
    if climb_mps <= 0.0:
        return start_s
    times = np.linspace(start_s, 0.5 * (start_s + end_s), 201)
    climbs = -traj.flat_at(times).v[:, 2]
    reached = np.nonzero(climbs >= climb_mps)[0]
    return float(times[reached[0] if len(reached) else -1])


def level_wrench(thrust_n: float, x: np.ndarray, inertia_kgm2: np.ndarray,
                 settings: GroundSettings, out: np.ndarray) -> np.ndarray:
    """The wrench ``[F, Mx, My, Mz]`` (assembly frame) flown on the gear: the collective
    ``thrust_n`` and the moments of a PD loop that holds the body level (its tilt to zero, its
    rates to zero; yaw only damped). ``x`` is the 13-state (NED position, quaternion
    body-to-world, velocity, body rates); written into ``out``."""
    qw, qx, qy, qz = (float(v) for v in x[3:7])
    # world down in the body frame (the third row of R): the body's z axis is turned onto it
    # about e_z x down = (-down_y, down_x, 0), of size sin(tilt)
    down_x = 2.0 * (qx * qz - qw * qy)
    down_y = 2.0 * (qy * qz + qw * qx)
    wx, wy, wz = (float(v) for v in x[10:13])
    kp = settings.level_omega_rps ** 2
    kd = 2.0 * settings.level_damping * settings.level_omega_rps
    ax, ay, az = -kp * down_y - kd * wx, kp * down_x - kd * wy, -kd * wz
    j = inertia_kgm2
    out[0] = thrust_n
    for i in range(3):
        out[1 + i] = j[i, 0] * ax + j[i, 1] * ay + j[i, 2] * az
    return out
