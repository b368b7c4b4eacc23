"""The flight supervisor's decisions against hand-worked timelines: a mission flown to its end,
the failsafe landings (motion capture lost, the loop overloaded in the air and on the gear, a
rotor failure's landing, a lost unit's), the overtime disarm and the landing gear's contact cue."""

from __future__ import annotations

import numpy as np
import pytest

from flightstack.control.supervisor import (
    COMPLETED,
    DESCENT,
    DONE,
    MISSION,
    FlightSupervisor,
    SupervisorSettings,
)
from flightstack.mission.missions import MissionSpec, Segment, build_mission

GROUND_Z = -0.1  # the reference point's height on the gear (NED)
DT = 0.002


def _mission() -> FlightSupervisor:
    spec = MissionSpec(segments=(Segment("hover", duration_s=2.0),), altitude_m=1.0,
                       takeoff_s=2.0, hover_s=1.0, land_s=2.0)
    return FlightSupervisor(build_mission(spec, np.array([0.0, 0.0, GROUND_Z])), GROUND_Z)


def _state(z: float, vz: float = 0.0, vx: float = 0.0) -> np.ndarray:
    x = np.zeros(13)
    x[2], x[3], x[7], x[9] = z, 1.0, vx, vz
    return x


def test_a_mission_ends_completed_once_on_the_ground_past_its_end() -> None:
    sup = _mission()
    end_s = sup.mission.trajectory.duration_s  # 2 + 2 + 1 + 2 = 7 s
    assert end_s == pytest.approx(7.0)
    t = 0.0
    while t < end_s + 0.5 - 1e-9:  # on the ground all along: not over before its end + 0.5 s
        assert sup.step(t, _state(GROUND_Z)).end is None
        t += DT
    ends = []
    while not ends and t < end_s + 2.0:
        d = sup.step(t, _state(GROUND_Z))
        if d.end is not None:
            ends.append((t, d.end))
        t += DT
    (t_end, outcome), = ends
    assert outcome == COMPLETED and sup.mode == DONE
    # on the ground since t = 0, so the 0.3 s hold is long met: the first period past the end
    assert t_end == pytest.approx(end_s + 0.5, abs=1.5 * DT)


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
    # a second failsafe changes nothing; the ground, held 0.3 s, ends it
    assert not sup.land(3.1, x, "again")
    t, outcome = 3.1, None
    while outcome is None:
        outcome = sup.step(t, _state(GROUND_Z + 0.01, vz=0.02)).end
        t += DT
    assert outcome == "landed after state loss" and sup.landed
    assert (t - DT) - 3.1 == pytest.approx(0.3, abs=1.5 * DT)  # t of the ending period


def test_an_overloaded_loop_refuses_the_take_off_on_the_gear_and_lands_in_the_air() -> None:
    sup = _mission()
    d = sup.step(0.4, _state(GROUND_Z - 0.01), overload="control loop overloaded: 12 %")
    assert d.end == "take-off refused: control loop overloaded" and sup.mode == DONE
    assert sup.step(0.5, _state(GROUND_Z)).end == d.end  # over is over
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
    assert sup.land(4.0, _state(-1.1), "hovering now needs 80 % of a rotor's top force")
    assert sup.events[-1] == (4.0, "landing now: hovering now needs 80 % of a rotor's top force")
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


def test_the_gear_may_touch_only_taking_off_or_landing_near_the_ground() -> None:
    sup = _mission()
    assert sup.contact(0.5, GROUND_Z - 0.1)  # taking off, 10 cm up
    assert not sup.contact(0.5, GROUND_Z - 0.2)  # 20 cm up
    assert not sup.contact(3.0, GROUND_Z)  # the hover segment: not a phase with contact
    assert sup.contact(6.5, GROUND_Z - 0.05)  # the mission's landing
    sup.land(3.0, _state(-1.1), "test")
    assert sup.phase(3.5) == DESCENT and sup.contact(3.5, GROUND_Z - 0.1)


def test_the_failure_detector_ends_a_flight_tilted_past_60_deg_for_0_3_s() -> None:
    """PX4's FD_FAIL_R/P (60 deg) held for FD_FAIL_R_TTRI (0.3 s): a roll of 65 deg from 3 s on
    ends the flight at 3.3 s; a 65 deg roll for 0.2 s (an agile manoeuvre, a gust) does not."""
    from flightstack.model.rotations import quat_from_euler

    def rolled(deg: float) -> np.ndarray:
        x = _state(-1.1)
        x[3:7] = quat_from_euler(np.radians(deg), 0.0, 0.0)
        return x

    sup = _mission()
    t, outcome = 3.0, None
    while t < 3.2:
        assert sup.step(t, rolled(65.0)).end is None
        t += DT
    assert sup.step(t, rolled(10.0)).end is None  # back: the timer starts again
    t, outcome = 4.0, None
    while outcome is None:
        outcome = sup.step(t, rolled(65.0)).end
        t += DT
    assert outcome == "crashed: tilted beyond 60 deg for 0.3 s (failure detector)"
    assert (t - DT) - 4.0 == pytest.approx(0.3, abs=1.5 * DT)
    sup = _mission()
    assert all(sup.step(3.0 + k * DT, rolled(59.0)).end is None for k in range(500))
