"""The flight supervisor's decisions against hand-worked timelines: the take-off on the gear
(spool-up, the thrust ramp, lift-off and where the mission is joined, a take-off refused), a
mission flown to its end, the land detector (ground contact, spool-down, disarm), the failsafe
landings (motion capture lost, the loop overloaded in the air and on the gear, a rotor
failure's landing, a lost unit's) and the overtime disarm."""

from __future__ import annotations

import numpy as np
import pytest

from flightstack.control.ground import GroundSettings, GroundThrust
from flightstack.control.supervisor import (
    COMPLETED,
    DESCENT,
    DONE,
    MISSION,
    FlightSupervisor,
    SupervisorSettings,
)
from flightstack.mission.missions import MissionSpec, Segment, build_mission

pytestmark = pytest.mark.concurrent  # judges nothing on the wall clock

GROUND_Z = -0.1  # the reference point's height on the gear (NED)
DT = 0.002
IDLE_N, HOVER_N = 1.0, 20.0
G = GroundSettings()  # spool-up 1 s, ramp 2 s to 130 %, held 1 s; contact 0.1 s, spool-down 0.5 s


def _mission(on_gear: bool = False) -> FlightSupervisor:
    """Take-off 0-2 s, the hover segment 2-4 s, hover 4-5 s, land 5-7 s (mission time)."""
    spec = MissionSpec(segments=(Segment("hover", duration_s=2.0),), altitude_m=1.0,
                       takeoff_s=2.0, hover_s=1.0, land_s=2.0)
    return FlightSupervisor(build_mission(spec, np.array([0.0, 0.0, GROUND_Z])), GROUND_Z,
                            GroundThrust(IDLE_N, HOVER_N, G), starts_on_gear=on_gear)


def _state(z: float, vz: float = 0.0, vx: float = 0.0) -> np.ndarray:
    x = np.zeros(13)
    x[2], x[3], x[7], x[9] = z, 1.0, vx, vz
    return x


def test_on_the_gear_the_thrust_spools_up_ramps_and_lift_off_starts_the_mission() -> None:
    sup = _mission(on_gear=True)
    assert sup.phase(0.0) == "spool-up" and sup.grounded()
    assert sup.ground_thrust_n(0.5) == pytest.approx(IDLE_N)  # idle through the spool-up
    # the ramp: from idle at 1 s to 130 % of hover (26 N) at 3 s; halfway 13.5 N
    assert sup.ground_thrust_n(2.0) == pytest.approx(IDLE_N + 0.5 * (1.3 * HOVER_N - IDLE_N))
    assert sup.ground_thrust_n(3.5) == pytest.approx(1.3 * HOVER_N)
    # held where it stands: the reference is the ground point until lift-off
    np.testing.assert_allclose(sup.trajectory.flat(2.0).p, [0.0, 0.0, GROUND_Z])
    t = 0.0
    while t < 2.5:
        d = sup.step(t, _state(GROUND_Z - 0.01, vz=-0.1))  # 1 cm up, climbing 0.1 m/s: not yet
        assert d.end is None and not d.new_reference
        t += DT
    assert sup.phase(t) == "ramp"
    climb = 0.3
    d = sup.step(t, _state(GROUND_Z - 0.016, vz=-climb))  # 1.6 cm up: airborne
    assert d.new_reference and d.lifted_off and sup.airborne and not sup.grounded()
    assert sup.ground_thrust_n(t) is None  # the position controller flies from here
    # the mission joined where its take-off climbs as fast as the body: the minimum-snap
    # climb 35 u^4 - 84 u^5 + 70 u^6 - 20 u^7 of 1 m in 2 s, its speed 0.5 (140 u^3 - 420 u^4
    # + 420 u^5 - 140 u^6) m/s, is 0.3 m/s at u = 0.2040 (by bisection), 0.408 s in
    joined_s = t - sup.mission_t0_s
    assert joined_s == pytest.approx(0.408, abs=0.006)  # the grid of 201 points: 5 ms
    assert sup.trajectory is sup.mission.trajectory and sup.ref_t0_s == sup.mission_t0_s
    assert -sup.trajectory.flat(joined_s).v[2] == pytest.approx(climb, abs=0.01)
    assert sup.phase(t) == "takeoff"
    # the ramp at 2.5 s: 1 + 0.75 (26 - 1) = 19.75 N of the 20 N hover thrust
    assert sup.events[-2][1] == "lift-off at 99% of the believed hover thrust"
    assert sup.events[-1] == (t, "phase: takeoff")
    # the mission's clock: its segment 2 s after its take-off began
    assert sup.phase(sup.mission_t0_s + 2.0 + DT) == "segment0:hover"


def test_no_lift_off_at_the_ramp_s_top_refuses_the_take_off() -> None:
    sup = _mission(on_gear=True)
    t, outcome = 0.0, None
    while outcome is None:
        outcome = sup.step(t, _state(GROUND_Z)).end
        t += DT
    assert outcome == "take-off refused: no lift-off at 130% of the believed hover thrust"
    assert t - DT == pytest.approx(G.spoolup_s + G.ramp_s + G.top_hold_s, abs=1.5 * DT)
    # motion capture lost on the gear: no landing to fly, the take-off is refused
    sup = _mission(on_gear=True)
    d = sup.step(1.5, _state(GROUND_Z), state_lost=True)
    assert d.end == "take-off refused: motion capture silent for more than 0.20 s"


def _run_to_end(sup: FlightSupervisor, t0: float, x: np.ndarray) -> tuple[float, str]:
    """Periods from ``t0`` on ``x`` until the flight ends: the ending period's time, the
    outcome (times on the period grid, k DT, as a control loop counts them)."""
    k, outcome = round(t0 / DT), None
    while outcome is None:
        outcome = sup.step(k * DT, x).end
        k += 1
    return (k - 1) * DT, outcome


def test_a_mission_ends_completed_after_ground_contact_and_spool_down() -> None:
    sup = _mission()
    end_s = sup.mission.trajectory.duration_s  # 2 + 2 + 1 + 2 = 7 s
    assert end_s == pytest.approx(7.0)
    for k in range(round(5.0 / DT)):  # on the ground until the landing: no contact looked for
        assert sup.step(k * DT, _state(GROUND_Z)).end is None and sup.touchdown_s is None
    # landing from 5 s: ground contact after its 0.1 s hold, then the spool-down's 0.5 s
    t_end, outcome = _run_to_end(sup, 5.0, _state(GROUND_Z))
    assert outcome == COMPLETED and sup.mode == DONE
    assert sup.touchdown_s == pytest.approx(5.0 + G.contact_hold_s, abs=1.5 * DT)
    assert t_end == pytest.approx(5.0 + G.contact_hold_s + G.spooldown_s, abs=1.5 * DT)
    assert ("phase: spool-down" in [e for _, e in sup.events]) and sup.grounded()
    # the spool-down: from 90 % of hover (18 N) to idle over 0.5 s; halfway 9.5 N
    assert sup.ground.touchdown_n(0.25) == pytest.approx(0.5 * (0.9 * HOVER_N + IDLE_N))
    assert sup.ground.touchdown_n(0.6) == pytest.approx(IDLE_N)


def test_lost_motion_capture_lands_from_where_the_body_is() -> None:
    sup = _mission()
    x = _state(-1.1, vx=0.8)
    x[0:2] = (0.3, -0.2)
    assert sup.step(3.0, x).end is None and sup.mode == MISSION
    d = sup.step(3.002, x, state_lost=True)
    assert d.new_reference and sup.mode == DESCENT and sup.state_lost_at_s == 3.002
    assert sup.ref_t0_s == 3.002
    traj = sup.trajectory
    np.testing.assert_allclose(traj.flat(0.0).p, x[0:3], atol=1e-12)
    times = np.arange(0.0, traj.duration_s, 0.01)
    flat = traj.flat_at(times)
    # never sinks faster than the descent rate; the horizontal speed is braked away
    assert np.max(flat.v[:, 2]) <= SupervisorSettings().descent_mps + 1e-9
    assert np.linalg.norm(flat.v[-1]) < 1e-9
    assert flat.p[-1, 2] == pytest.approx(GROUND_Z + 0.03)  # just below the gear: contact
    # a second failsafe changes nothing; ground contact (0.1 s) and the spool-down end it
    assert not sup.land(3.1, x, "again")
    t_end, outcome = _run_to_end(sup, 3.1, _state(GROUND_Z + 0.01, vz=0.02))
    assert outcome == "landed after state loss" and sup.landed
    assert t_end - 3.1 == pytest.approx(G.contact_hold_s + G.spooldown_s, abs=1.5 * DT)


def test_an_overloaded_loop_refuses_the_take_off_on_the_gear_and_lands_in_the_air() -> None:
    sup = _mission(on_gear=True)
    d = sup.step(0.4, _state(GROUND_Z - 0.01), overload="control loop overloaded: 12 %")
    assert d.end == "take-off refused: control loop overloaded" and sup.mode == DONE
    assert sup.step(0.5, _state(GROUND_Z)).end == d.end  # over is over
    sup = _mission()  # in the air: taking off 10 cm up, still within the gear's band
    d = sup.step(0.4, _state(GROUND_Z - 0.1), overload="control loop overloaded: 12 %")
    assert d.end == "take-off refused: control loop overloaded"
    sup = _mission()
    d = sup.step(2.5, _state(-1.1), overload="control loop overloaded: 12 %")
    assert d.new_reference and d.end is None and sup.mode == DESCENT
    t, outcome = 2.6, None
    while outcome is None:
        outcome = sup.step(t, _state(GROUND_Z)).end
        t += DT
    assert outcome == "landed: control loop overloaded"


def test_a_rotor_failure_landing_is_landed_early_and_overtime_disarms() -> None:
    sup = _mission()
    # the rotors left hold a hover at 60 % of a rotor's top force: within the 70 % margin
    assert not sup.rotors_failed(3.9, _state(-1.1), True, 0.6) and sup.mode == MISSION
    assert sup.rotors_failed(4.0, _state(-1.1), True, 0.8)  # 80 %: beyond it
    assert sup.events[-1] == (4.0, "landing now: hovering now needs 80 % of a rotor's top "
                                   "force (limit 70 %)")
    assert not sup.rotors_failed(4.1, _state(-1.1), False, 1.0)  # landing already
    t, outcome = 4.0, None
    while outcome is None:
        outcome = sup.step(t, _state(GROUND_Z)).end
        t += DT
    assert outcome == "landed early"
    # a mission that never gets down: 10 s past its end (7 + 0.5 s) it is disarmed anyway
    sup = _mission()
    t, outcome = 0.0, None
    while outcome is None:
        outcome = sup.step(t, _state(-1.1)).end
        t += DT
    assert outcome.startswith("mission over but not on the ground")
    assert t - DT == pytest.approx(7.5 + 10.0, abs=1.5 * DT)


def test_a_lost_units_landing_goes_back_over_the_spot_its_px4_holds_and_sinks_at_once() -> None:
    """Moving at 1 m/s along x when the follower was found silent 0.3 s ago: the unit's PX4
    takes over 0.2 s later (COM_OF_LOSS_T 0.5 s after its last command) and lands where the
    body is then, 0.2 m on. The descent brakes (2.5 s at 1 m/s carry it 1.25 m on: a quintic's
    half of v T), comes back over that spot and holds it, and sinks from the first period, as
    the unit's PX4 does (by hand)."""
    sup = _mission()
    assert sup.unit_lost(4.0, _state(-1.1, vx=1.0), 1, silent_s=0.3)
    traj = sup.trajectory
    assert traj.flat(2.5).p[0] == pytest.approx(1.25, abs=1e-9)  # braked to rest
    end = traj.flat(traj.duration_s).p
    assert end[0] == pytest.approx(0.2, abs=1e-9) and end[1] == pytest.approx(0.0, abs=1e-12)
    assert end[2] == pytest.approx(GROUND_Z + 0.03, abs=1e-9)  # down to contact
    assert traj.flat(0.5).p[2] > -1.1 + 1e-4  # sinking already


def test_a_lost_unit_lands_the_rest_once_and_ends_landed_early() -> None:
    """A unit's follower silent mid-mission: a landing from where the body is (its PX4 lands
    it on its own), said once; a second report during the descent starts nothing new."""
    sup = _mission()
    assert sup.unit_lost(4.0, _state(-1.1), 1)
    assert sup.mode == DESCENT
    assert sup.events[-1] == (4.0, "landing now: unit 1 lost (its PX4 lands on its own)")
    assert not sup.unit_lost(4.5, _state(-1.0), 2)  # already landing
    t, outcome = 4.5, None
    while outcome is None:
        outcome = sup.step(t, _state(GROUND_Z)).end
        t += DT
    assert outcome == "landed early"
