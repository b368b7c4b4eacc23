"""One male/female docking interface pair in the simulator: magnets, funnel, latch and servo ring.

The magnets are the optimised arrangement's force map (`flightstack.magnets.exact.ForceMap`,
written by ``mars magnets --force-map``; packaged as ``sim_bridge/data/magnets-force-map.npz``):
the axial force on the male against the axial gap and the ring's turn about the axis, taken on
the axis (lateral offset 0; the map's off-axis cells at contact describe overlapping magnets, and
off the axis the funnel, not the magnets, does the guiding). The map covers turns of 0-15.5 deg;
one slot pitch (30 deg) reverses every facing pair, so a turn ``phi`` beyond half a slot acts as
``-f(30 deg - phi)``: at 30 deg the interface repels as hard as it attracted, at 15 deg it is
neutral (what separation without repulsion turns to). Separation turns the ring to
`SEPARATION_TURN_DEG`, 1 deg past neutral: 3.8 N at contact and 0.08 J over the magnets' 30 mm,
enough to open the gap and part the units (the paper: the repulsion "can open a small gap"; the
position controller then drives the units apart); a full reversal (30 deg: 46 N, 0.9 J) throws
them apart at 0.77 m/s each.

Mechanics, all as equal and opposite forces at the midpoint of the two ports (so the pair
conserves linear and angular momentum) and equal and opposite couples:

* ``apart``: magnets only. When the ports come within ``cone_length_m`` along the axis and
  within ``face_radius_m`` across it, the funnel's mouth judges the approach by the paper's
  tolerances (`flightstack.docking.interface.CaptureTolerance`): inside them it is
  ``captured``, outside a ``collision``: the magnets and the funnel's guidance let go, and the
  male's cone and face meet the female's face and the funnel's rim as MuJoCo's contacts
  (`sim_bridge.fleet` switches a male's shapes off while its funnel holds it: captured, seated,
  locked, separating). A cone that met the rim just off the mouth and slid past it into the
  funnel (its attitude and speed within the tolerances) is captured then.
* ``captured``: the cone guides the ports onto the axis and the attitudes together (springs and
  dampers), the magnets pull, an end stop holds full insertion; ``seated`` once fully in.
* seated for ``lock_delay_s`` (the paper measures 1.003 s): ``locked``; the fleet makes the two
  bodies one.
* a servo command turns the male's ring over ``servo_time_s``; at the end of the turn the latch
  is open (``separating``): the fleet splits the body and the magnets repel (or, turned to the
  neutral angle, do nothing and the bodies must be flown apart, still guided by the cone until
  they clear it). ``apart`` again once clear.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cache
from importlib import resources

import numpy as np

from flightstack.docking.interface import SEPARATION_TURN_DEG, CaptureTolerance, Misalignment
from flightstack.magnets.exact import ForceMap
from flightstack.model.rotations import (
    quat_conjugate,
    quat_multiply,
    rotation_matrix,
    rotvec_from_quat,
)
from flightstack.model.topology import Dock

SLOT_TURN_RAD = math.radians(30.0)  # one slot pitch of the 12-magnet rings: full reversal


@cache
def packaged_force_map() -> ForceMap:
    """The optimised interface's force map shipped with the simulator."""
    with resources.as_file(resources.files("sim_bridge") / "data" / "magnets-force-map.npz") as p:
        return ForceMap.load(p)


class AxialMagnets:
    """Axial attraction (N, positive pulls the ports together) against gap and ring turn."""

    def __init__(self, fmap: ForceMap | None = None, scale: float = 1.0) -> None:
        m = fmap or packaged_force_map()
        j0 = int(np.argmin(np.abs(m.lateral_m)))
        self.gaps_m = m.gap_m
        self.turns_rad = m.yaw_rad
        self.table_n = scale * m.force_n[:, j0, :, 2]  # (G, Y): +z pulls the male in
        self.range_m = float(m.gap_m[-1])

    def _at(self, gap_m: float, turn_rad: float) -> float:
        g = min(max(gap_m, self.gaps_m[0]), self.gaps_m[-1])
        per_turn = [float(np.interp(g, self.gaps_m, self.table_n[:, k]))
                    for k in range(len(self.turns_rad))]
        return float(np.interp(turn_rad, self.turns_rad, per_turn))

    def force_n(self, gap_m: float, turn_rad: float) -> float:
        if gap_m > self.range_m:
            return 0.0
        half = SLOT_TURN_RAD / 2
        turn = min(max(turn_rad, 0.0), SLOT_TURN_RAD)
        if turn <= half:
            return self._at(gap_m, min(turn, float(self.turns_rad[-1])))
        return -self._at(gap_m, min(SLOT_TURN_RAD - turn, float(self.turns_rad[-1])))


GENTLE_MAGNET_SCALE = 0.08


@dataclass(frozen=True)
class InterfaceModel:
    """Every choice of the interface model (the paper gives the tolerances and times only)."""

    tolerance: CaptureTolerance = field(default_factory=CaptureTolerance)
    cone_length_m: float = 0.030  # the cone's tip enters the funnel this far out
    face_radius_m: float = 0.08  # beyond this lateral offset the ports pass each other by
    guide_omega_rps: float = 20.0  # the funnel's lateral and angular guidance (reduced mass)
    stop_omega_rps: float = 150.0  # end stop at full insertion
    damping_ratio: float = 1.0
    # the interfaces' shapes for MuJoCo's contacts (`sim_bridge.world`): the male's cone (a
    # capsule out to ``cone_length_m``) and face, the female's face around the funnel's mouth
    # (a square hole: the cone passes it up to the lateral tolerance), ``face_radius_m`` across
    cone_radius_m: float = 0.006
    mouth_half_m: float = 0.041  # the tolerance's 35 mm and the cone's radius: beyond, the rim
    face_thickness_m: float = 0.002
    seat_gap_m: float = 0.001  # fully inserted within this gap
    seat_lateral_m: float = 0.002
    # seated this long: the passive lock closes. An input set to the paper's figure (its twist-lock
    # is not modelled), so every report labels it one
    lock_delay_s: float = 1.003
    servo_time_s: float = 0.10  # the ring's turn from lock to separation
    repulsion: bool = True  # separation turns the ring to repel, or to the neutral half slot
    repulsion_turn_deg: float = SEPARATION_TURN_DEG  # past 15 (neutral) they repel; 30: reversal
    # the magnets sized for a gentle capture: the optimised arrangement's force map scaled to a
    # peak pull of 4.7 N (3.0 m/s^2 on a 1.55 kg hardware unit; at full size 59 N and 0.92 J
    # over the cone's 30 mm, which snapped the units together at 1.5 m/s); the latch, not the
    # magnets, holds a docked pair. 0: no magnets at all
    magnet_scale: float = GENTLE_MAGNET_SCALE
    # the funnel's soft capture: axial damping of the closing motion while the cone is in it
    # (a one-way dashpot: it does not hold the ports together when they part), N per m/s
    capture_damping_nspm: float = 40.0

    def __post_init__(self) -> None:
        if not 15.0 < self.repulsion_turn_deg <= 30.0:
            raise ValueError(f"repulsion_turn_deg must be in (15, 30], got "
                             f"{self.repulsion_turn_deg}")

    @property
    def separation_turn_rad(self) -> float:
        return math.radians(self.repulsion_turn_deg) if self.repulsion else SLOT_TURN_RAD / 2


@dataclass
class PortKinematics:
    """One side's port: world position and velocity, the unit's attitude and body rates."""

    position: np.ndarray
    velocity: np.ndarray
    quaternion: np.ndarray
    rates_world: np.ndarray
    axis_world: np.ndarray  # the male's outward docking axis (male side only)


@dataclass
class PairEvent:
    t_s: float
    kind: str  # capture collision seated unseated locked servo released detached clear
    detail: dict[str, object]


class InterfacePair:
    """The state machine and the forces of one male/female pair."""

    def __init__(self, dock: Dock, model: InterfaceModel, magnets: AxialMagnets,
                 reduced_mass_kg: float, reduced_inertia_kgm2: float) -> None:
        self.dock = dock
        self.model = model
        self.magnets = magnets
        self.state = "apart"
        self.turn_rad = 0.0
        self.servo_target_rad = 0.0
        self.seated_since_s: float | None = None
        self.captured_at_s: float | None = None
        self.events: list[PairEvent] = []
        self.contact_impulse_ns = 0.0  # of a collision (the fleet adds MuJoCo's contacts)
        self.off_axis_only = False  # the collision's only reason: the lateral offset
        self.detached = False
        self.set_reduced(reduced_mass_kg, reduced_inertia_kgm2)

    def set_reduced(self, mass_kg: float, inertia_kgm2: float) -> None:
        m = self.model
        self.k_lat = mass_kg * m.guide_omega_rps**2
        self.c_lat = 2 * m.damping_ratio * mass_kg * m.guide_omega_rps
        self.k_rot = inertia_kgm2 * m.guide_omega_rps**2
        self.c_rot = 2 * m.damping_ratio * inertia_kgm2 * m.guide_omega_rps
        self.k_stop = mass_kg * m.stop_omega_rps**2
        self.c_stop = 2 * m.damping_ratio * mass_kg * m.stop_omega_rps

    def _event(self, t_s: float, kind: str, **detail: object) -> None:
        self.events.append(PairEvent(t_s, kind, detail))

    def command_servo(self, t_s: float, separate: bool) -> None:
        """The male's ring servo: to the separation turn, or back to the locking position."""
        self.servo_target_rad = self.model.separation_turn_rad if separate else 0.0
        self._event(t_s, "servo", separate=separate)

    def advance_servo(self, dt_s: float) -> None:
        rate = SLOT_TURN_RAD / self.model.servo_time_s
        step = max(-rate * dt_s, min(rate * dt_s, self.servo_target_rad - self.turn_rad))
        self.turn_rad += step

    def update(self, t_s: float, mis: Misalignment) -> str | None:
        """Advance the state machine on this step's misalignment; returns ``"lock"`` when the
        latch closes and ``"release"`` when it opens (the fleet merges or splits bodies)."""
        m = self.model
        if self.state == "locked":
            if abs(self.turn_rad - m.separation_turn_rad) < 1e-9 and self.servo_target_rad > 0:
                self.state = "separating"
                self.detached = False
                self._event(t_s, "released", turn_deg=math.degrees(self.turn_rad))
                return "release"
            return None
        if self.state == "apart":
            entering = mis.gap_m <= m.cone_length_m and mis.lateral_m <= m.face_radius_m
            if entering:
                bad = m.tolerance.violations(mis) if self.turn_rad == 0.0 else ["ring not locked"]
                if bad:
                    self.state = "collided"
                    self.contact_impulse_ns = 0.0
                    # off the axis only (attitude, speed and ring fine): the rim may yet let
                    # the cone slide into the funnel
                    self.off_axis_only = all(v.startswith("lateral_m") for v in bad)
                    self._event(t_s, "collision", why=bad, misalignment=mis.to_dict())
                else:
                    self.state = "captured"
                    self.captured_at_s = t_s
                    self._event(t_s, "capture", misalignment=mis.to_dict())
            return None
        if self.state == "collided":
            if mis.gap_m > m.cone_length_m + 0.005 or mis.lateral_m > m.face_radius_m:
                self.state = "apart"
                self._event(t_s, "clear", impulse_ns=self.contact_impulse_ns)
            elif self.off_axis_only and mis.gap_m < m.cone_length_m - 2 * m.face_thickness_m \
                    and not [v for v in m.tolerance.violations(mis)
                             if not v.startswith("lateral_m")]:
                # the cone met the rim off the axis and slid past it into the funnel (MuJoCo's
                # contacts judged the lateral offset): the funnel has it
                self.state = "captured"
                self.captured_at_s = t_s
                self._event(t_s, "capture", misalignment=mis.to_dict(), after="the rim")
            return None
        if self.state == "separating":
            if mis.gap_m > m.seat_gap_m and not self.detached:
                self.detached = True
                self._event(t_s, "detached", gap_m=mis.gap_m)
            if mis.gap_m > m.cone_length_m + 0.005:
                self.state = "apart"
                self.servo_target_rad = 0.0  # the ring goes back once the cone is clear
                self._event(t_s, "clear")
            return None
        # captured or seated
        if mis.gap_m > m.cone_length_m + 0.005:
            self.state = "apart"
            self.seated_since_s = None
            self._event(t_s, "pulled out", misalignment=mis.to_dict())
            return None
        seated = mis.gap_m <= m.seat_gap_m and mis.lateral_m <= m.seat_lateral_m
        if self.state == "captured" and seated:
            self.state = "seated"
            self.seated_since_s = t_s
            self._event(t_s, "seated")
        elif self.state == "seated" and not seated and mis.gap_m > 3 * m.seat_gap_m:
            self.state = "captured"
            self.seated_since_s = None
            self._event(t_s, "unseated", misalignment=mis.to_dict())
        if self.state == "seated" and self.seated_since_s is not None and \
                t_s - self.seated_since_s >= m.lock_delay_s - 1e-9:
            self.state = "locked"
            self._event(t_s, "locked", time_to_lock_s=t_s - (self.captured_at_s or t_s),
                        seated_to_lock_s=t_s - self.seated_since_s)
            return "lock"
        return None

    @property
    def holds(self) -> bool:
        """The funnel holds the male's cone (its shapes pass through the female's)."""
        return self.state in ("captured", "seated", "locked", "separating")

    def wrench_on_female(self, male: PortKinematics, female: PortKinematics
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(force on the female at the ports' midpoint, couple on the female, the midpoint),
        world axes; the male takes the opposite force at the same point and the opposite
        couple."""
        m = self.model
        a = male.axis_world
        d = female.position - male.position
        gap = float(d @ a)
        lat = d - gap * a
        v_rel = female.velocity - male.velocity
        v_ax = float(v_rel @ a)
        force = np.zeros(3)
        couple = np.zeros(3)
        # the magnets face each other only across the faces: a port beside or behind the other
        # (beyond the face's radius, or a cone's length past it) is out of their field
        facing = gap > -m.cone_length_m and float(lat @ lat) <= m.face_radius_m**2
        if self.state != "collided" and (facing or self.holds):
            force -= self.magnets.force_n(max(gap, 0.0), self.turn_rad) * a
        inside = self.state in ("captured", "seated", "separating") and gap < m.cone_length_m
        if inside:
            force += -self.k_lat * lat - self.c_lat * (v_rel - v_ax * a)
            if v_ax < 0.0 and self.state != "separating":
                force -= m.capture_damping_nspm * v_ax * a
            if gap < 0.0:
                force += max(0.0, -self.k_stop * gap - self.c_stop * v_ax) * a
            q_rel_world = _relative_rotvec(male.quaternion, female.quaternion)
            couple += -self.k_rot * q_rel_world - self.c_rot * (female.rates_world
                                                                - male.rates_world)
        mid = 0.5 * (male.position + female.position)
        return force, couple, mid


def _relative_rotvec(q_male: np.ndarray, q_female: np.ndarray) -> np.ndarray:
    """Rotation vector (world axes) that takes the male's attitude to the female's."""
    q_rel = quat_multiply(quat_conjugate(q_male), q_female)  # female in male axes
    return rotation_matrix(q_male) @ rotvec_from_quat(q_rel)
