"""The flight's supervisor: which reference the controller flies and when the flight ends, with
every failsafe's decision, in one place for every way a flight is flown (the leader process,
its hot standby and `mars run`).

Pure: no I/O and no clock of its own. Each control period the caller hands in the mission time,
the state it flies on and what its watchdogs saw (motion capture silent, the loop overloaded);
rotor failures and a landing primary arrive through `land`, a unit whose follower fell silent
through `unit_lost`. The supervisor answers with a
`Decision`: carry on, a new reference from now (a landing from where the body is: the caller
prepares its controller for it), or the end of the flight with its outcome.

The phases: on the gear first when the flight starts there (``spool-up``, ``ramp``: the
thrust flown by `flightstack.control.ground`, until lift-off is seen; the mission's clock then
starts where its take-off climbs as fast as the body does), the mission's own (``takeoff``,
``segment<k>:<name>``, ``hover``, ``land``, from `flightstack.mission.missions.Mission`) while it
is flown, ``descent`` once a failsafe has taken over, ``spool-down`` from ground contact, and
``done``; each change is one of `FlightSupervisor.events` (``phase: NAME``, ``lift-off``, a
landing's ``landing now: WHY``, the end's ``flight over: OUTCOME``), on the caller's clock.

The gear is watched by `flightstack.control.ground.GearWatch` (PX4's land detector, in short):
landing, within `GroundSettings.contact_band_m` of the take-off height and sinking slower than
``contact_speed_mps`` for ``contact_hold_s`` is ground contact; the thrust then falls to idle
over ``spooldown_s`` (the estimator grounded) and the units are disarmed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from flightstack.control.estimation import StateEstimator
from flightstack.control.failsafe import LANDING_LOAD_LIMIT
from flightstack.control.ground import GearWatch, GroundThrust, join_climb_s
from flightstack.mission.missions import Mission, descent
from flightstack.mission.trajectories import Hover, Trajectory
from flightstack.model.rotations import euler_from_quat

MISSION, DESCENT, DONE = "mission", "descent", "done"

# outcomes (the flight's summary says which)
COMPLETED = "completed"
TAKEOFF_REFUSED = "take-off refused"


@dataclass(frozen=True)
class SupervisorSettings:
    state_loss_s: float = 0.2  # no motion capture this long: land from here
    descent_mps: float = 0.5  # a failsafe's sink rate
    brake_s: float = 2.5  # a failsafe landing brakes the horizontal velocity over this long
    # the units' PX4 COM_OF_LOSS_T: a lost unit's own Land begins this long after the last
    # command it had, and holds the spot where it began
    unit_offboard_loss_s: float = 0.5
    landing_margin: float = LANDING_LOAD_LIMIT  # after a rotor failure (see failsafe.py)
    overtime_s: float = 10.0  # past the mission's end and still not on the ground: disarm
    contact_band_m: float = 0.15  # taking off this close to the ground: still on the gear
    # the failure detector (PX4's FD_FAIL_R / FD_FAIL_P, 60 deg, held FD_FAIL_R_TTRI, 0.3 s):
    # tilted beyond this for this long, the flight is over: every unit disarmed
    attitude_limit_deg: float = 60.0
    attitude_trigger_s: float = 0.3


@dataclass(frozen=True)
class Decision:
    """What this period must do: ``new_reference`` (the mission from lift-off, or a landing:
    fly `FlightSupervisor.trajectory` from `FlightSupervisor.ref_t0_s`; ``lifted_off`` tells
    which), ``end`` (the outcome; the flight is over and the units are disarmed)."""

    new_reference: bool = False
    end: str | None = None
    lifted_off: bool = False


CARRY_ON = Decision()


@dataclass
class FlightSupervisor:
    """One flight's phases and failsafes (see the module's docstring). ``starts_on_gear``: the
    flight starts standing on the gear (spool-up, the ramp, lift-off; the mission from there);
    otherwise in the air (``mission`` flown from time 0)."""

    mission: Mission
    ground_z_m: float
    ground: GroundThrust
    settings: SupervisorSettings = field(default_factory=SupervisorSettings)
    starts_on_gear: bool = False
    mode: str = MISSION
    trajectory: Trajectory | None = None  # the reference flown now (the mission's at first)
    ref_t0_s: float = 0.0  # mission time at which `trajectory` starts
    landing_reason: str | None = None  # why a failsafe landing began
    state_lost_at_s: float | None = None  # mission time motion capture was lost
    overloaded: str | None = None  # TAKEOFF_REFUSED or "landed", once the loop overloaded
    landed: bool = False  # a failsafe landing reached the ground
    outcome: str | None = None
    mission_t0_s: float = 0.0  # when the mission's clock started (lift-off)
    events: list[tuple[float, str]] = field(default_factory=list)
    _tilted_since_s: float | None = None
    _phase: str | None = None  # the phase of the last period (its changes are events)

    def __post_init__(self) -> None:
        self.gear = GearWatch(self.ground, self.ground_z_m, airborne=not self.starts_on_gear)
        if self.starts_on_gear:  # held where it stands until lift-off
            start = self.mission.trajectory.flat(0.0)
            self.trajectory = Hover(start.p, self.ground.settings.refuse_after_s, start.yaw)
        if self.trajectory is None:
            self.trajectory = self.mission.trajectory
        self._cos_limit = math.cos(math.radians(self.settings.attitude_limit_deg))

    # -- what the caller asks -------------------------------------------------------------

    def phase(self, t_s: float) -> str:
        """The phase at time ``t_s`` (the mission's own while it is flown)."""
        if self.mode == DONE:
            return DONE
        on_gear = self.gear.phase(t_s)
        if on_gear is not None:
            return on_gear
        if self.mode == MISSION:
            return self.mission.phase_at(t_s - self.mission_t0_s)
        return self.mode

    @property
    def airborne(self) -> bool:
        return self.gear.airborne

    @property
    def touchdown_s(self) -> float | None:
        """When ground contact was seen, landing."""
        return self.gear.touchdown_s

    def mission_time(self, t_s: float) -> float:
        """The mission's own clock at ``t_s``: 0 until lift-off (the mission waits at its
        start), then the time since its start (what a standby is handed)."""
        return t_s - self.mission_t0_s if self.airborne else 0.0

    def grounded(self) -> bool:
        """Standing on the gear: before lift-off, and from ground contact (the estimator's
        cue: `StateEstimator.grounded`)."""
        return self.gear.grounded()

    def ground_thrust_n(self, t_s: float) -> float | None:
        """The collective thrust to fly on the gear now (`flightstack.control.ground`), or
        None: the position controller flies."""
        return self.gear.thrust_n(t_s)

    def on_the_gear(self, t_s: float, z_m: float) -> bool:
        """Not yet flying: before lift-off, or taking off within the contact band."""
        return not self.airborne or (self.phase(t_s) == "takeoff" and
                                     z_m > self.ground_z_m - self.settings.contact_band_m)

    # -- the period -----------------------------------------------------------------------

    def step(self, t_s: float, x: np.ndarray, *, state_lost: bool = False,
             overload: str | None = None) -> Decision:
        """The decision of the period at time ``t_s`` on state ``x`` (13: position,
        quaternion, velocity, rates; NED). ``state_lost``: motion capture silent for longer
        than `SupervisorSettings.state_loss_s`; ``overload``: the loop's watchdog fired (its
        reason), once."""
        if self.mode == DONE:
            return Decision(end=self.outcome)
        self._note_phase(t_s)
        if self._failed(t_s, x):
            s = self.settings
            return self._end(t_s, f"crashed: tilted beyond {s.attitude_limit_deg:g} deg for "
                                  f"{s.attitude_trigger_s:g} s (failure detector)")
        if not self.airborne:
            return self._on_the_gear(t_s, x, state_lost, overload)
        new = False
        if state_lost and self.mode == MISSION:
            self.state_lost_at_s = t_s
            new = self.land(t_s, x, f"motion capture silent for more than "
                                    f"{self.settings.state_loss_s:.2f} s")
        if overload is not None and self.overloaded is None and self.mode == MISSION:
            if self.on_the_gear(t_s, float(x[2])):
                self.overloaded = TAKEOFF_REFUSED
                self.events.append((t_s, f"{overload}: {TAKEOFF_REFUSED}, motors off"))
                return self._end(t_s, f"{TAKEOFF_REFUSED}: control loop overloaded")
            self.overloaded = "landed"
            new = self.land(t_s, x, overload) or new
        mission_s = t_s - self.mission_t0_s
        end_s = self.mission.trajectory.duration_s + 0.5
        if (self.mode == DESCENT or mission_s > end_s or self.phase(t_s) == "land") \
                and not new and self.gear.touched_down(t_s, x):
            self._note_phase(t_s)
        if self.gear.spooled_down(t_s):
            if self.mode == DESCENT:
                self.landed = True
                return self._end(t_s, self.landed_outcome())
            return self._end(t_s, COMPLETED)
        if self.mode == MISSION and self.touchdown_s is None and \
                mission_s > end_s + self.settings.overtime_s:
            return self._end(t_s, "mission over but not on the ground after "
                                  f"{self.settings.overtime_s:g} s: disarmed anyway")
        return Decision(new_reference=True) if new else CARRY_ON

    def overload(self, t_s: float, x: np.ndarray, report: dict[str, object],
                 sim_time_s: float) -> dict[str, object]:
        """The loop is over its budget (`runtime.pacing.OverloadMonitor`: a stall the units
        felt, or too slow for too long): what `step` will do with the reason it is handed (on
        the gear at take-off, refuse the take-off; in the air, land from here: what PX4 does
        when its rate controller cannot keep up is no better, it trusts nothing it computes),
        with the watchdog's ``report`` and when (the simulator's time; the flight's, from the
        leader's first period)."""
        action = TAKEOFF_REFUSED if self.on_the_gear(t_s, float(x[2])) else "landed"
        return {"action": action, "at_sim_s": sim_time_s, "at_flight_s": t_s, **report}

    def takeoff_window(self) -> tuple[float, float]:
        """The take-off on the flight's clock: from arming (the spool-up) to the mission's
        first segment."""
        t0 = self.mission_t0_s
        return next(((0.0, t0 + b) for name, _, b in self.mission.phases if name == "takeoff"),
                    (0.0, t0))

    def _on_the_gear(self, t_s: float, x: np.ndarray, state_lost: bool,
                     overload: str | None) -> Decision:
        """Before lift-off: lift-off seen (`GearWatch.lifted_off`) starts the mission's clock
        where its take-off climbs as the body does (`join_climb_s`); a watchdog, or the ramp at
        its top for ``top_hold_s`` without lift-off, refuses the take-off (the motors stop
        where they stand)."""
        g = self.ground.settings
        if state_lost:
            return self._end(t_s, f"{TAKEOFF_REFUSED}: motion capture silent for more than "
                                  f"{self.settings.state_loss_s:.2f} s")
        if overload is not None:
            self.overloaded = TAKEOFF_REFUSED
            self.events.append((t_s, f"{overload}: {TAKEOFF_REFUSED}, motors off"))
            return self._end(t_s, f"{TAKEOFF_REFUSED}: control loop overloaded")
        if self.gear.lifted_off(t_s, x):
            self.trajectory = self.mission.trajectory
            takeoff = next((p for p in self.mission.phases if p[0] == "takeoff"), None)
            join = 0.0 if takeoff is None else join_climb_s(
                self.trajectory, takeoff[1], takeoff[2], -float(x[9]))
            self.ref_t0_s = self.mission_t0_s = t_s - join
            share = self.ground.takeoff_n(t_s) / self.ground.hover_n
            self.events.append((t_s, f"lift-off at {share:.0%} of the believed hover thrust"))
            self._note_phase(t_s)
            return Decision(new_reference=True, lifted_off=True)
        if self.gear.refused(t_s):
            return self._end(t_s, f"{TAKEOFF_REFUSED}: no lift-off at {g.top_ratio:.0%} of the "
                                  "believed hover thrust")
        return CARRY_ON

    def _note_phase(self, t_s: float) -> None:
        phase = self.phase(t_s)
        if phase != self._phase:
            self._phase = phase
            self.events.append((t_s, f"phase: {phase}"))

    def land(self, t_s: float, x: np.ndarray, reason: str,
             over_xy: np.ndarray | None = None) -> bool:
        """A failsafe's landing from where the body is (``x``), braking its horizontal
        velocity first; True when it began now (False when one is flown already or the
        flight is over)."""
        if self.mode != MISSION or self.touchdown_s is not None:
            return False  # a landing flown already, the flight over, or on the ground
        if not self.airborne:
            self._end(t_s, f"{TAKEOFF_REFUSED}: {reason}")
            return False
        yaw = float(euler_from_quat(x[3:7])[2])
        self.trajectory = descent(x[0:3], self.ground_z_m, yaw, self.settings.descent_mps,
                                  x[7:10], self.settings.brake_s, over_xy)
        self.ref_t0_s = t_s
        self.mode = DESCENT
        self._phase = DESCENT
        self.landing_reason = reason
        self.events.append((t_s, f"landing now: {reason}"))
        return True

    def rotors_failed(self, t_s: float, x: np.ndarray, feasible: bool, load: float) -> bool:
        """Rotors failed and the virtual quadrotor was re-derived from the rest: whether they
        can still hold a hover (``feasible``) with the largest rotor at ``load`` of its top
        force (`FlightController.hover_load`); beyond `SupervisorSettings.landing_margin` a
        landing from where the body is (``x``). True when the landing began now."""
        margin = self.settings.landing_margin
        if feasible and load <= margin:
            return False
        return self.land(t_s, x, f"hovering now needs {100 * load:.0f} % of a rotor's top "
                                 f"force (limit {100 * margin:.0f} %)")

    def unit_lost(self, t_s: float, x: np.ndarray, unit: int, silent_s: float = 0.0,
                  verdict: str = "") -> bool:
        """A unit's follower fell silent ``silent_s`` ago: once offboard is lost its own PX4
        lands it (``COM_OBL_RC_ACT``) where it was then, so the rest land with it there: braked
        from where the body is (``x``), back over the spot the body reaches when the unit's
        PX4 takes over (on at its velocity until then), down; ``verdict`` (what the rest can
        do, `flightstack.control.feasibility`) goes with the reason. True when the landing
        began now."""
        ahead_s = max(0.0, self.settings.unit_offboard_loss_s - silent_s)
        spot = np.asarray(x[0:2], dtype=float) + ahead_s * np.asarray(x[7:9], dtype=float)
        why = f"unit {unit} lost (its PX4 lands on its own)" + (f"; {verdict}" if verdict else "")
        return self.land(t_s, x, why, spot)

    def landed_outcome(self) -> str:
        if self.overloaded == "landed":
            return "landed: control loop overloaded"
        if self.state_lost_at_s is not None:
            return "landed after state loss"
        return "landed early"

    def _end(self, t_s: float, outcome: str) -> Decision:
        self.mode = DONE
        self._phase = DONE
        self.outcome = outcome
        self.events.append((t_s, f"flight over: {outcome}"))
        return Decision(end=outcome)

    def _failed(self, t_s: float, x: np.ndarray) -> bool:
        """Tilted beyond the attitude limit for the trigger time (PX4's failure detector)."""
        qw, qx, qy, qz = (float(v) for v in x[3:7])
        # cos(tilt) = 1 - 2 (qx^2 + qy^2) for a unit quaternion
        cos_tilt = 1.0 - 2.0 * (qx * qx + qy * qy) / (qw * qw + qx * qx + qy * qy + qz * qz)
        if cos_tilt < self._cos_limit:
            if self._tilted_since_s is None:
                self._tilted_since_s = t_s
            return t_s - self._tilted_since_s >= self.settings.attitude_trigger_s
        self._tilted_since_s = None
        return False


def blind_state(estimator: StateEstimator | None, x: np.ndarray, quaternion: np.ndarray | None,
                rates_rps: np.ndarray | None, z_m: float | None,
                vz_mps: float | None) -> np.ndarray:
    """What a failsafe landing flies on without motion capture: the estimate ``x`` with the
    units' own attitude and rates and their height and sink rate (their autopilots' estimates,
    each None when none is fresh); the attitude is also fused into ``estimator``."""
    x = x.copy()
    if quaternion is not None:
        q = np.asarray(quaternion, dtype=float) / np.linalg.norm(quaternion)
        if estimator is not None:
            estimator.correct_attitude(q)
        x[3:7] = q
    if rates_rps is not None:
        x[10:13] = rates_rps
    if z_m is not None:
        x[2] = z_m
    if vz_mps is not None:
        x[9] = vz_mps
    return x
