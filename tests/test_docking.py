"""Docking: topology to configuration, capture tolerances, the interface physics (momentum through a
dock, collisions, separation with and without repulsion) and whole docking flights.

Physics tests fly two bare units in zero gravity with their rotors stopped (ideal plant: no drag),
so that the docking interface is the only force between them and the closed forms are exact:
the total linear and angular momentum may change only by the integrator's round-off.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightstack.control.ground import GroundSettings
from flightstack.docking.interface import CaptureTolerance, DockDetector, Misalignment, misalignment
from flightstack.docking.missions import load_docking_mission, parse_docking_mission
from flightstack.model.abstraction import virtual_quadrotor
from flightstack.model.config import ConfigError, load_config
from flightstack.model.rotations import quat_from_euler, quat_from_yaw, rotation_matrix
from flightstack.model.topology import Dock, Ports, Topology, body_config
from sim_bridge.fleet import FleetPhysics, FleetStart
from sim_bridge.interface import GENTLE_MAGNET_SCALE, AxialMagnets, InterfaceModel
from sim_bridge.physics import PhysicsParams
from sim_bridge.plant import profile
from tests.conftest import machine_keeps_time

UNIT = load_config("1").unit
SIZE = UNIT.size_m
PAIR = Ports(({"right": "male"}, {"left": "female"}))


def free_pair(offset_m: float = 0.06, lateral_m: float = 0.0, closing_mps: float = 0.1,
              attitude: tuple[float, float, float] = (0.0, 0.0, 0.0),
              interface: InterfaceModel | None = None) -> FleetPhysics:
    """Unit 0 at rest; unit 1 ``offset_m`` beyond the docked pose (east), shifted ``lateral_m``
    north, turned by (roll, pitch, yaw), closing at ``closing_mps``; zero gravity, no rotors."""
    fleet = FleetPhysics(UNIT, PAIR, FleetStart(((0.0, 0.0, -3.0),
                                                 (lateral_m, SIZE + offset_m, -3.0))),
                         PhysicsParams(gravity_mps2=0.0), profile("ideal"), interface=interface)
    b1 = fleet.bodies[1].physics
    b1.set_state(slice(3, 7), quat_from_euler(*attitude))
    b1.set_state(8, -closing_mps)
    return fleet


def kinds(fleet: FleetPhysics) -> list[str]:
    return [str(e["kind"]) for e in fleet.events]


# -- topology ---------------------------------------------------------------------------------


@pytest.mark.concurrent
def test_a_topology_of_docks_is_the_l3_configuration_file():
    topo = Topology(3)
    ports = Ports(({"right": "male", "front": "male"}, {"left": "female"}, {"back": "female"}))
    topo = topo.with_dock(Dock(0, "right", 1), ports, SIZE)
    topo = topo.with_dock(Dock(0, "front", 2), ports, SIZE)
    assert topo.bodies() == [(0, 1, 2)]
    cfg = body_config(UNIT, topo, (0, 1, 2))
    l3 = load_config("L3")
    assert [u.position_m for u in cfg.units] == [u.position_m for u in l3.units]
    vq, vq_file = virtual_quadrotor(cfg, "equal"), virtual_quadrotor(l3, "equal")
    np.testing.assert_allclose(vq.G_V, vq_file.G_V, atol=1e-12)
    assert vq.theta_z_rad == pytest.approx(vq_file.theta_z_rad, abs=1e-12)
    # separation takes the dock away again
    assert topo.without_dock(0, 2).bodies() == [(0, 1), (2,)]


@pytest.mark.concurrent
def test_topology_refuses_a_taken_port_an_overlap_and_a_missing_interface():
    ports = Ports(({"right": "male"}, {"left": "female"}, {"left": "female"}))
    topo = Topology(3).with_dock(Dock(0, "right", 1), ports, SIZE)
    with pytest.raises(ValueError, match="already holds"):
        topo.with_dock(Dock(0, "right", 2), ports, SIZE)
    with pytest.raises(ValueError, match="no male interface"):
        Topology(3).with_dock(Dock(1, "right", 2), ports, SIZE)
    square = Ports(({"right": "male", "front": "male"}, {"left": "female", "front": "male"},
                    {"back": "female", "right": "male"}, {"back": "female", "left": "female"}))
    t = Topology(4)
    for d in (Dock(0, "right", 1), Dock(0, "front", 2), Dock(1, "front", 3)):
        t = t.with_dock(d, square, SIZE)
    with pytest.raises(ValueError, match="already one body"):
        t.with_dock(Dock(2, "right", 3), square, SIZE)


# -- capture tolerances -------------------------------------------------------------------------


@pytest.mark.concurrent
@pytest.mark.parametrize(("field", "edge"), [("lateral_m", 0.035), ("roll_deg", 12.5),
                                              ("pitch_deg", 10.0), ("yaw_deg", 15.5)])
def test_capture_tolerance_admits_its_edges_and_nothing_beyond(field, edge):
    tol = CaptureTolerance()
    zero = dict(gap_m=0.03, lateral_m=0.0, roll_deg=0.0, pitch_deg=0.0, yaw_deg=0.0,
                closing_speed_mps=0.1)
    assert tol.admits(Misalignment(**{**zero, field: edge}))
    assert tol.admits(Misalignment(**{**zero, field: -edge})) or field == "lateral_m"
    beyond = Misalignment(**{**zero, field: edge * 1.001})
    assert tol.violations(beyond) and field in tol.violations(beyond)[0]


@pytest.mark.concurrent
def test_misalignment_reads_back_a_pose_built_by_hand():
    dock = Dock(0, "right", 1)
    q_f = quat_from_euler(math.radians(3.0), math.radians(-2.0), math.radians(5.0))
    # female port 20 mm beyond the docked place, 10 mm north and 4 mm down: its centre is the
    # port plus half a unit along its own -y... put the port where we want it
    port = np.array([0.01, SIZE / 2 + 0.02, 0.004])
    centre = port + rotation_matrix(q_f) @ np.array([0.0, SIZE / 2, 0.0])
    mis = misalignment(dock, SIZE, np.zeros(3), quat_from_yaw(0.0), centre, q_f,
                       np.zeros(3), np.array([0.0, -0.2, 0.0]))
    assert mis.gap_m == pytest.approx(0.02, abs=1e-12)
    assert mis.lateral_m == pytest.approx(math.hypot(0.01, 0.004), abs=1e-12)
    assert (mis.roll_deg, mis.pitch_deg, mis.yaw_deg) == pytest.approx((3.0, -2.0, 5.0),
                                                                       abs=1e-9)
    assert mis.closing_speed_mps == pytest.approx(0.2, abs=1e-12)


@pytest.mark.concurrent
def test_the_dock_detector_needs_the_docked_pose_for_its_hold_time():
    det = DockDetector()
    good = Misalignment(0.001, 0.001, 0.5, 0.5, 0.5, 0.0)
    bad = Misalignment(0.01, 0.001, 0.5, 0.5, 0.5, 0.0)
    assert not det.update(0.0, good)
    assert not det.update(0.1, good)
    assert not det.update(0.15, bad)  # a break restarts the clock
    assert not det.update(0.2, good)
    assert det.update(0.4, good)


# -- the interface physics --------------------------------------------------------------------


@pytest.mark.concurrent
def test_momentum_is_conserved_through_a_dock():
    fleet = free_pair(offset_m=0.04, lateral_m=0.005, closing_mps=0.12,
                      attitude=(math.radians(2.0), math.radians(-1.5), math.radians(2.0)))
    fleet.bodies[1].physics.set_state(slice(10, 13), [0.02, -0.01, 0.03])  # and it turns
    lin0, ang0 = fleet.momentum()
    fleet.advance(1.8)
    assert "locked" in kinds(fleet) and [b.units for b in fleet.bodies] == [(0, 1)]
    lin1, ang1 = fleet.momentum()
    # the interface forces are equal and opposite at one point and the merge keeps momentum;
    # what remains is the step's explicit coupling (held forces while the bodies move), far
    # below the momenta themselves (0.19 kg m/s, 0.6 kg m^2/s here)
    np.testing.assert_allclose(lin1, lin0, atol=1e-9)
    np.testing.assert_allclose(ang1, ang0, atol=2e-4 * np.linalg.norm(ang0))


@pytest.mark.concurrent
def test_a_too_fast_approach_is_a_collision_not_a_dock():
    fleet = free_pair(offset_m=0.06, closing_mps=0.5)
    lin0, _ = fleet.momentum()
    v_rel0 = fleet.bodies[1].physics.state[8] - fleet.bodies[0].physics.state[8]
    fleet.advance(0.6)
    assert "collision" in kinds(fleet) and "capture" not in kinds(fleet)
    assert "locked" not in kinds(fleet) and len(fleet.bodies) == 2
    v_rel1 = fleet.bodies[1].physics.state[8] - fleet.bodies[0].physics.state[8]
    assert v_rel0 < 0 < v_rel1  # they bounced apart
    np.testing.assert_allclose(fleet.momentum()[0], lin0, atol=1e-9)


@pytest.mark.concurrent
def test_a_unit_flown_into_another_s_side_meets_its_frame():
    """Unit 1 flown at 0.3 m/s into unit 0's front, where neither has an interface: their frames
    (inset ``frame_inset_m`` from the sides) meet as MuJoCo's contacts, the two part again, and
    momentum is kept (the contact forces are equal and opposite); they never overlap by more than
    the soft contact's few millimetres (measured 1.1 mm)."""
    fleet = FleetPhysics(UNIT, PAIR, FleetStart(((0.0, 0.0, -3.0), (SIZE + 0.05, 0.0, -3.0))),
                         PhysicsParams(gravity_mps2=0.0), profile("ideal"))
    fleet.bodies[1].physics.set_state(7, -0.3)
    lin0, _ = fleet.momentum()
    closest = np.inf
    for _ in range(600):
        fleet.step()
        d = fleet.unit_state(1)[0:3] - fleet.unit_state(0)[0:3]
        closest = min(closest, float(np.linalg.norm(d)))
    frames_touch_m = SIZE - 2 * PhysicsParams().frame_inset_m
    assert frames_touch_m - 0.005 < closest < frames_touch_m
    v0, v1 = fleet.unit_state(0)[7], fleet.unit_state(1)[7]
    assert v1 > v0  # parted: unit 1 now moves north of unit 0
    np.testing.assert_allclose(fleet.momentum()[0], lin0, atol=1e-9)
    assert not {"capture", "collision"} & set(kinds(fleet))


@pytest.mark.concurrent
def test_a_cone_that_misses_the_mouth_meets_the_female_s_face():
    """60 mm off the axis (the mouth takes 35 mm): a collision; the cone's tip stops at the
    female's face, so the ports stay about a cone's length apart (measured 29.2 mm against the
    cone's 30: the soft contact), and the contact's impulse is counted; momentum is kept."""
    fleet = free_pair(offset_m=0.06, lateral_m=0.06, closing_mps=0.2)
    lin0, _ = fleet.momentum()
    closest = np.inf
    for _ in range(500):
        fleet.step()
        closest = min(closest, fleet.misalignment(fleet.pairs[0]).gap_m)
    assert "collision" in kinds(fleet) and "capture" not in kinds(fleet)
    cone = fleet.interface.cone_length_m
    assert cone - 0.005 < closest < cone
    clear = next(e for e in fleet.events if e["kind"] == "clear")
    # it bounced: the impulse of a head-on stop is the reduced mass (0.775 kg) times the closing
    # speed, 0.155 N s, (1 + e) times it with a restitution e; measured 0.171 N s (the off-axis
    # blow turns the units, which takes some of it)
    reduced_kg = 0.5 * fleet.bodies[0].physics.truth.mass_kg
    assert 0.5 * reduced_kg * 0.2 < clear["impulse_ns"] < 2.0 * reduced_kg * 0.2
    np.testing.assert_allclose(fleet.momentum()[0], lin0, atol=1e-9)


@pytest.mark.concurrent
@pytest.mark.parametrize(("lateral_m", "attitude_deg", "captured"), [
    (0.035, (0.0, 0.0, 0.0), True), (0.036, (0.0, 0.0, 0.0), False),
    (0.0, (0.0, 0.0, 15.5), True), (0.0, (0.0, 0.0, 16.0), False),
    (0.0, (12.5, 0.0, 0.0), True), (0.0, (13.0, 0.0, 0.0), False),
    (0.0, (0.0, 10.0, 0.0), True), (0.0, (0.0, 10.5, 0.0), False),
])
def test_capture_exactly_at_the_tolerance_edges(lateral_m, attitude_deg, captured):
    """The funnel judges the pose as the cone's tip reaches it: inside the paper's tolerances
    (edges included) a capture, beyond them a collision."""
    att = tuple(math.radians(a) for a in attitude_deg)
    # the port is on the unit's side: turning the unit moves it; place it so that the port, not
    # the centre, is the given lateral offset from the male's axis
    fleet = free_pair(offset_m=0.035, lateral_m=lateral_m, closing_mps=0.05, attitude=att)
    ph = fleet.bodies[1].physics
    port_offset = rotation_matrix(ph.state[3:7]) @ np.array([0.0, -SIZE / 2, 0.0])
    ph.set_state(slice(0, 3), ph.state[0:3] + np.array([0.0, -SIZE / 2, 0.0]) - port_offset)
    fleet.advance(0.3)
    first = next(e for e in fleet.events if e["kind"] in ("capture", "collision"))
    assert first["kind"] == ("capture" if captured else "collision"), first


@pytest.mark.concurrent
def test_a_separation_without_repulsion_does_not_detach_on_its_own():
    # the gentle interface (weak magnets, the funnel's damper): captured at 0.30 s, seated at
    # 0.86 s, locked at 1.86 s in this pair without rotors
    fleet = free_pair(interface=InterfaceModel(repulsion=False))
    fleet.advance(2.2)
    assert "locked" in kinds(fleet)
    fleet.set_servo(0, 1, 2000.0)
    fleet.advance(2.0)
    assert "released" in kinds(fleet) and len(fleet.bodies) == 2
    mis = fleet.misalignment(fleet.pairs[0])
    assert abs(mis.gap_m) < 1e-3 and "detached" not in kinds(fleet)


@pytest.mark.concurrent
@pytest.mark.parametrize(("scale", "within_s"), [(1.0, 0.010), (GENTLE_MAGNET_SCALE, 0.025)])
def test_a_separation_with_repulsion_detaches_within_milliseconds_of_the_release(scale, within_s):
    """The paper: full detachment within 4 ms of the ring reaching separation mode. The full-size
    magnets reversed push with 46 N: the end stop's spring takes a few steps to let go (1 ms
    steps; measured 6 ms, bound 10). Sized for a gentle capture they push with 3.7 N: measured
    20 ms (bound 25), as the 16 deg turn of the full-size magnets took (3.8 N, 21 ms)."""
    fleet = free_pair(interface=InterfaceModel(repulsion=True, repulsion_turn_deg=30.0,
                                               magnet_scale=scale))
    fleet.advance(2.2)
    assert "locked" in kinds(fleet)
    lin0, _ = fleet.momentum()
    fleet.set_servo(0, 1, 2000.0)
    fleet.advance(1.0)
    release = next(e["t_s"] for e in fleet.events if e["kind"] == "released")
    detach = next(e["t_s"] for e in fleet.events if e["kind"] == "detached")
    assert 0.0 < detach - release <= within_s
    assert fleet.misalignment(fleet.pairs[0]).gap_m > 0.1
    np.testing.assert_allclose(fleet.momentum()[0], lin0, atol=1e-9)


@pytest.mark.concurrent
def test_the_rings_repel_as_hard_as_they_attract_one_slot_on():
    m = AxialMagnets()
    for gap in (0.0, 0.002, 0.01, 0.03):
        assert m.force_n(gap, math.radians(30.0)) == pytest.approx(-m.force_n(gap, 0.0))
    assert abs(m.force_n(0.0, math.radians(15.0))) < 0.02 * m.force_n(0.0, 0.0)
    assert m.force_n(0.031, 0.0) == 0.0


# -- missions -----------------------------------------------------------------------------------


@pytest.mark.concurrent
def test_a_docking_mission_file_with_a_bad_step_names_it():
    data = {"name": "x", "units": [{"position": [0, 0], "ports": {"right": "male"}},
                                   {"position": [0, 1.4], "ports": {"left": "female"}}],
            "steps": [{"kind": "dock", "male": 0, "side": "right", "female": 1},
                      {"kind": "separate", "male": 0, "female": 1, "speed": 3}]}
    with pytest.raises(ConfigError, match=r"steps\[1\]\.speed"):
        parse_docking_mission(data)
    data["steps"][1] = {"kind": "dock", "male": 1, "side": "left", "female": 0}
    with pytest.raises(ConfigError, match="no male interface"):
        parse_docking_mission(data)
    assert load_docking_mission("assemble-L3").n_units == 3


# -- reconfiguration ----------------------------------------------------------------------------


@pytest.mark.concurrent
def test_a_merged_controller_takes_over_the_wrench_the_parts_were_producing():
    """Bumpless switch, by hand: two single units each hovering with their own thrust; the
    docked body's actuator model starts at the sum of thrusts and at the moment of the two
    thrusts about its new centre (zero when they are equal, the offset times the difference
    otherwise)."""
    from flightstack.control.flight import ControlSpec
    from flightstack.control.reconfiguration import Reconfigurator

    rc = Reconfigurator(UNIT, ControlSpec(state="truth"), pool_size=3)
    a, b = rc.build(Topology(2), (0,)), rc.build(Topology(2), (1,))
    a.fc.actuators.reset(np.array([15.0, 0.0, 0.0, 0.0]))
    b.fc.actuators.reset(np.array([16.0, 0.0, 0.0, 0.0]))
    topo = Topology(2).with_dock(Dock(0, "right", 1), PAIR, SIZE)
    merged = rc.build(topo, (0, 1))
    x_a = np.array([0, 0, -1.5, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0], dtype=float)
    x_b = x_a.copy()
    x_b[1] = SIZE
    Reconfigurator.activate(merged, [a, b], [x_a, x_b], 3.0)
    w = merged.fc.actuators.output
    assert w[0] == pytest.approx(31.0)
    # thrust along -z: unit 1 (east, +y) pushing harder rolls the body left: Mx = -(y1 F1 + y0 F0)
    # about the centre y = SIZE / 2
    assert w[1] == pytest.approx(-(SIZE / 2 * 16.0 - SIZE / 2 * 15.0))
    assert w[2] == pytest.approx(0.0, abs=1e-12) and w[3] == pytest.approx(0.0, abs=1e-12)


def test_the_control_loop_misses_no_more_deadlines_while_a_controller_is_rebuilt():
    """A 500 Hz loop (one body's estimator, APC and allocation per period, paced on the clock)
    with the docked body's controller built in a worker thread in the middle: the periods late
    by more than one period during the build (and 0.1 s after) are no more than in as long a
    window of steady flight just before (+3 for a shared machine's noise). A machine that misses
    more than 5 % in steady flight cannot tell: the test then warns (as the real-time flight
    tests do)."""
    import threading
    import time

    from flightstack.control.flight import ControlSpec
    from flightstack.control.reconfiguration import Reconfigurator
    from flightstack.mission.trajectories import Hover
    from flightstack.runtime.pacing import Pacer

    rc = Reconfigurator(UNIT, ControlSpec(state="truth"), pool_size=4)
    body = rc.build(Topology(2), (0,))
    topo = Topology(2).with_dock(Dock(0, "right", 1), PAIR, SIZE)
    x = np.array([0, 0, -1.5, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0], dtype=float)
    traj = Hover(x[0:3], 0.0)
    period = 0.002
    n = 750  # 1.5 s: 0.5 s steady, the build, then steady again
    built: list[object] = []
    lateness = np.zeros(n)
    pacer = Pacer(period)
    k = 0
    worker = None
    while k < n:
        late = pacer.due()
        if late is None:
            time.sleep(max(0.0, pacer.remaining_s() - 2e-4))
            continue
        lateness[k] = late + period * pacer.missed
        pacer.missed = 0
        body.fc.step(k * period, traj, x)
        if k == 375:
            worker = threading.Thread(target=lambda: built.append(rc.build(topo, (0, 1))))
            worker.start()
        k += 1
    assert worker is not None
    worker.join(timeout=10)
    assert built, "the worker built no controller"
    build_ms = built[0].build_ms  # type: ignore[attr-defined]
    window = max(50, int(build_ms / 1e3 / period) + 50)
    during = int((lateness[375:375 + window] > period).sum())
    steady = int((lateness[375 - window:375] > period).sum())
    if steady > 0.05 * window:  # the machine does not hold 500 Hz at all: nothing to compare
        keeps, bare_pct = machine_keeps_time()
        assert not keeps, (f"the paced loop missed {steady} of {window} periods in steady "
                           f"flight on a machine whose bare 2 ms loop misses {bare_pct:.1f} %")
        import warnings

        warnings.warn(f"the paced loop missed {steady} of {window} periods in steady flight: "
                      "the machine is too busy to judge the switch", stacklevel=1)
        return
    assert during <= steady + 3, (during, steady, build_ms)


# -- whole flights ------------------------------------------------------------------------------


@pytest.mark.concurrent  # lockstep or in process: no wall-clock judgement
def test_dock_separate_flies_on_the_ideal_plant_and_is_judged_on_the_truth():
    from sim_bridge.docking_loop import DockingFlight, DockingRunSpec

    flight = DockingFlight(DockingRunSpec(load_docking_mission("dock-separate"),
                                          plant=profile("ideal")))
    out = flight.run()
    assert out["completed"], out["crash_reason"]
    (dock,) = out["docks"]
    (sep,) = out["separations"]
    assert set(dock) >= {"units", "success", "height_error_m", "peak_xy_accel_mps2",
                         "peak_z_accel_mps2", "time_to_lock_s"}
    assert set(sep) >= {"units", "success", "max_tilt_deg", "time_to_stable_s"}
    assert dock["success"] and sep["success"]
    assert dock["height_error_m"] <= 0.042  # the paper's figure
    # the latch closes its delay after full insertion, timed from the seating to a simulator
    # period (the delay is an input set to the paper's 1.003 s, not a result); the funnel's
    # damper takes the cone in over 0.56 s from the capture (measured), bound 0.8 s
    assert dock["seated_to_lock_s"] == pytest.approx(1.003, abs=0.002)
    assert dock["time_to_lock_s"] <= 1.003 + 0.8
    # a capture as gentle as the paper's (3.47 m/s^2 across, 12.63 along z)
    assert dock["peak_xy_accel_mps2"] <= 3.5 and dock["peak_z_accel_mps2"] <= 12.6
    # the simulator merged and split the bodies, and the leader switched twice
    kinds_ = [e["kind"] for e in out["events"]]
    assert "merged" in kinds_ and "split" in kinds_
    assert [s["bodies"] for s in out["switches"]] == [[[0, 1]], [[0], [1]]]
    # each unit took off as a flight controller does, its thrust ramped on the gear until it
    # was seen to lift off (within the ramp: after the 1 s spool-up, before the refusal), and
    # each was seen to touch down before the rotors stopped
    gear = GroundSettings()
    lifts = [e for e in out["events"] if e["kind"] == "lift-off"]
    assert sorted(u for e in lifts for u in e["units"]) == [0, 1]
    assert all(gear.spoolup_s < e["t_s"] < gear.spoolup_s + gear.ramp_s for e in lifts), lifts
    assert max(e["t_s"] for e in lifts) < dock["window_from_s"]
    downs = [u for e in out["events"] if e["kind"] == "touchdown" for u in e["units"]]
    assert sorted(downs) == [0, 1]
    # on the truth: both units stand on the ground again, apart (more than the funnel's length
    # between the ports) and level
    x = np.asarray(flight.rows_x)[-1]
    gap = misalignment(Dock(0, "right", 1), SIZE, x[0, 0:3], x[0, 3:7], x[1, 0:3], x[1, 3:7])
    assert gap.gap_m > 0.03
    assert all(abs(x[u, 2] - flight.ground_z[u]) < 0.05 for u in range(2))


@pytest.mark.concurrent
def test_a_servo_turns_one_interface_s_ring_and_the_others_stay_locked():
    """Unit 0 with two male interfaces (an L of three): its second servo output opens the front
    latch only; the body splits into the pair still docked on the right and the lone unit."""
    ports = Ports(({"right": "male", "front": "male"}, {"left": "female"}, {"back": "female"}))
    fleet = FleetPhysics(UNIT, ports, FleetStart(((0.0, 0.0, -3.0), (0.0, SIZE + 0.04, -3.0),
                                                  (SIZE + 0.04, 0.0, -3.0))),
                         PhysicsParams(gravity_mps2=0.0), profile("ideal"))
    fleet.bodies[1].physics.set_state(8, -0.1)
    fleet.bodies[2].physics.set_state(7, -0.1)
    fleet.advance(1.8)
    assert [b.units for b in fleet.bodies] == [(0, 1, 2)]
    assert ports.servo_of(0, "front") == 1 and ports.servo_of(0, "right") == 2  # SIDES order
    fleet.set_servo(0, 1, 2000.0)
    fleet.advance(0.5)
    assert [b.units for b in fleet.bodies] == [(0, 1), (2,)]
    with pytest.raises(ValueError, match="drives no ring"):
        fleet.set_servo(0, 3, 2000.0)
    with pytest.raises(ValueError, match="PWM"):
        fleet.set_servo(0, 1, float("nan"))


# -- commands -----------------------------------------------------------------------------------


@pytest.mark.concurrent
def test_mars_fly_and_mars_dock_refuse_what_a_docking_mission_cannot_take(tmp_path):
    from tests.conftest import run_mars

    r = run_mars("fly", "--mission", "no-such-mission", "--json")
    assert r.returncode == 2 and "no-such-mission" in r.stderr and not r.stdout
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\n[[units]]\nposition = [0, 0]\nports = { up = "male" }\n'
                   '[[steps]]\nkind = "dock"\n')
    r = run_mars("dock", str(bad), "--json")
    assert r.returncode == 2 and "units[0].ports" in r.stderr and not r.stdout
    r = run_mars("dock", "--repulsion-turn", "40")
    assert r.returncode == 2 and "--repulsion-turn" in r.stderr


@pytest.mark.concurrent  # lockstep or in process: no wall-clock judgement
def test_a_docking_mission_flies_through_the_processes_and_is_judged_on_the_truth(tmp_path):
    """`mars fly --mission dock-separate --lockstep`: the fleet's simulator, two followers and
    the docking leader over UDP. The ideal plant (exact motion capture): the issue's bounds
    on the simulator's truth, the servo command through the male's follower to its vehicle."""
    import json

    from tests.conftest import free_udp_base, run_mars

    base = free_udp_base(170, lo=21000, hi=60000) + 20
    log = tmp_path / "dock.rrd"
    r = run_mars("fly", "--mission", "dock-separate", "--lockstep", "--profile", "ideal",
                 "--base-port", str(base), "--log", str(log), "--json", timeout_s=240)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout)
    assert out["completed"] and not out["crashed"], out["crash_reason"]
    (dock,) = out["docks"]
    (sep,) = out["separations"]
    assert dock["success"] and sep["success"]
    assert dock["height_error_m"] <= 0.042  # the paper's figure (measured 0.005)
    assert dock["seated_to_lock_s"] == pytest.approx(1.003, abs=0.002)  # as in process
    assert dock["time_to_lock_s"] <= 1.003 + 0.8
    assert dock["peak_xy_accel_mps2"] <= 3.5 and dock["peak_z_accel_mps2"] <= 12.6
    assert [s["bodies"] for s in out["switches"]] == [[[0, 1]], [[0], [1]]]
    # the simulator merged and split the bodies; the latch opened on the male's servo, which
    # its vehicle applied once and acknowledged to the leader through the follower
    kinds_ = [e["kind"] for e in out["events"] if e.get("source") == "sim"]
    assert "merged" in kinds_ and "split" in kinds_ and "released" in kinds_
    assert [a["result"] for a in out["leader"]["servo_acks"]] == [0]
    assert out["vehicles"][0].get("servo_commands") == 1 and \
        "servo_commands" not in out["vehicles"][1]
    # on the truth: both units on the ground again, apart, level
    end = np.asarray(out["truth"]["units_at_end_m"])
    assert np.linalg.norm(end[1, 0:2] - end[0, 0:2]) > SIZE + 0.03
    assert np.all(np.abs(end[:, 2] - np.asarray(out["truth"]["units_at_start_m"])[:, 2]) < 0.05)
    assert out["truth"]["max_tilt_deg"] < 30.0
    # the recording tells the same flight: its events in the order they happened, its last
    # poses the truth's end positions (float32 in Rerun: 1e-5 m), sampled to the end
    from flightstack.records.tables import read_series

    series = {x.entity: x for x in read_series([log])[0]}
    texts = [str(t).split(":")[0] for t in series["/events"].columns["text"]]
    order = ["capture", "seated", "merged", "locked", "split", "released", "detached"]
    assert [t for t in texts if t in order] == order
    assert texts.count("switch") == len(out["switches"]) == 2
    locked = next(t for t in series["/events"].columns["text"] if str(t).startswith("locked"))
    assert f"time_to_lock_s={dock['time_to_lock_s']}" in str(locked)
    for k in (0, 1):
        pose = series[f"/world/units/{k}"].columns
        np.testing.assert_allclose([pose["tx"][-1], pose["ty"][-1], pose["tz"][-1]],
                                   end[k], atol=1e-5)


@pytest.mark.concurrent  # lockstep or in process: no wall-clock judgement
def test_the_docking_experiment_tables_its_flights_beside_the_paper(tmp_path):
    import json

    from sim_bridge.experiments import Context, run_experiment

    ctx = Context(tmp_path, quick=True, jobs=2, profile="ideal")
    report = run_experiment("docking", ctx)
    runs = report.data["runs"]
    assert len(runs) == 3  # aligned and at the tolerance corner with repulsion; none without
    aligned = [r for r in runs if r["lateral_mm"] == 0.0]
    assert len(aligned) == 2 and all(r["dock"]["success"] for r in aligned)
    # both part; without repulsion the cone lets go only as the units are flown out of it, as
    # in the paper (there 2.9 s against 0.5 s; measured on the ideal plant: detached 0.86 s
    # after the release against 0.02 s, stable after 2.05 s against at once)
    pushed = next(r for r in aligned if r["repulsion"])
    held = next(r for r in aligned if not r["repulsion"])
    assert pushed["separation"]["success"] and held["separation"]["success"]
    assert held["separation"]["detach_after_release_s"] > \
        10 * pushed["separation"]["detach_after_release_s"]
    assert held["separation"]["time_to_stable_s"] > pushed["separation"]["time_to_stable_s"]
    # aligned, the male slides in at the first approach without touching the rim; at the
    # tolerance corner (35 mm across, 15 deg of yaw) it docks too (at the edge of the funnel's
    # mouth: captured, or past the rim after meeting it, or at a second approach after backing
    # off), without tumbling, and the dock holds the paper's height figure
    assert all(r["dock"]["attempts"] == 1 and r["dock"]["collisions"] == 0 for r in aligned)
    corner = next(r for r in runs if r["lateral_mm"] == 35.0)
    assert corner["yaw_deg"] == 15.0 and corner["dock"]["success"]
    assert corner["dock"]["attempts"] <= 2 and not corner["crashed"]
    assert corner["dock"]["height_error_m"] <= 0.042
    # the report's "ours" column is the median of the flights' own figures in results.json
    data = json.loads((tmp_path / "results.json").read_text())
    assert data["runs"] == json.loads(json.dumps(runs))
    rows = {}
    for line in (tmp_path / "report.md").read_text().splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if len(cells) == 4 and cells[0].startswith(("dock:", "separation")):
            rows[cells[0]] = cells[1:]
    # two flights with repulsion (both succeed, above): the median of two is their midpoint;
    # one without: its own figure
    rep = [r for r in runs if r["repulsion"]]
    assert len(rep) == 2 and all(r["dock"]["success"] and r["separation"]["success"]
                                 for r in rep)
    (norep,) = [r for r in runs if not r["repulsion"]]

    def mid(part, key):
        return 0.5 * (rep[0][part][key] + rep[1][part][key])

    assert float(rows["dock: height deviation [m]"][0]) == pytest.approx(
        mid("dock", "height_error_m"), abs=5e-4)  # printed to 3 decimals
    assert float(rows["dock: peak x/y acceleration [m/s^2]"][0]) == pytest.approx(
        mid("dock", "peak_xy_accel_mps2"), abs=5e-3)
    assert float(rows["dock: peak z acceleration [m/s^2]"][0]) == pytest.approx(
        mid("dock", "peak_z_accel_mps2"), abs=5e-3)
    assert rows["dock: peak z acceleration [m/s^2]"][1] == "12.63"  # the paper's hovering unit
    assert float(rows["separation, repulsion: max tilt [deg]"][0]) == pytest.approx(
        mid("separation", "max_tilt_deg"), abs=0.05)
    assert float(rows["separation, no repulsion: max tilt [deg]"][0]) == pytest.approx(
        norep["separation"]["max_tilt_deg"], abs=0.05)
    # the latch's delay is an input (the paper's figure), labelled so in the ours column
    lock_row = "dock: full insertion to lock [s] (input: the paper's figure, not modelled)"
    assert rows[lock_row][0].endswith(" (input)")
    assert float(rows[lock_row][0].removesuffix(" (input)")) == pytest.approx(1.003, abs=2e-3)
    # the paper's column beside it is the paper's (MARS-Dragonfly, docking experiments)
    assert [rows[k][1] for k in ("dock: height deviation [m]",
                                 "dock: peak x/y acceleration [m/s^2]",
                                 "separation, repulsion: max tilt [deg]",
                                 "separation, no repulsion: max tilt [deg]")] == \
        ["0.042", "3.47", "5.8", "7.2"]
    # the figure draws our docks (tab:blue points) beside the paper's figures (tab:red)
    import matplotlib.image as mpimg
    from matplotlib.colors import to_rgb

    img = mpimg.imread(tmp_path / "docking.png")[..., :3]
    for colour in ("tab:blue", "tab:red"):
        near = np.linalg.norm(img - np.asarray(to_rgb(colour)), axis=-1) < 0.08
        assert near.sum() > 50, colour


@pytest.mark.concurrent
def test_an_overloaded_docking_leader_refuses_the_take_off_on_the_gear_and_lands_in_the_air():
    """The docking pilot's answer to its leader's overload watchdog: while every unit still
    stands on its gear (the spool-up and the ramp) the take-off is refused and every rotor
    stops at once; once the units fly, the mission fails and they land from where they are."""
    from sim_bridge.docking_loop import DockingFlight, DockingRunSpec

    flight = DockingFlight(DockingRunSpec(load_docking_mission("dock-separate"),
                                          plant=profile("ideal")))
    pilot = flight.pilot
    try:
        for k in range(500):  # 1 s of periods on the gear (the states stay at rest)
            flight._sense()
            pilot.step(k * flight.period_s)
        assert all(b.gear is not None and not b.gear.airborne for b in pilot.bodies)
        assert pilot.overloaded("control loop overloaded: 50 %") == "take-off refused"
        assert pilot.motors_off and pilot.failed and pilot.done
        assert not pilot.step(1.0).any()  # every rotor stopped
    finally:
        flight.worker.shutdown(wait=True)
        pilot.close()
    flight = DockingFlight(DockingRunSpec(load_docking_mission("dock-separate"),
                                          plant=profile("ideal")))
    pilot = flight.pilot
    try:
        flight._sense()
        pilot.step(0.0)
        for b in pilot.bodies:  # as after lift-off: flying
            b.gear = None
        assert pilot.overloaded("control loop overloaded: 50 %") == "landed"
        assert pilot.failed and not pilot.motors_off
        pilot.step(flight.period_s)  # the landing's first period plans each body's descent
        assert [e["kind"] for e in pilot.log_events][-2:] == ["mission failed", "land"]
        assert all(b.gear is not None and b.gear.airborne for b in pilot.bodies)  # watched
    finally:
        flight.worker.shutdown(wait=True)
        pilot.close()


@pytest.mark.concurrent
def test_a_dock_s_peak_accelerations_are_the_truth_s_on_each_axis():
    """Hand-made truth at 500 Hz: unit 0 speeds up north at 1 m/s^2 and east at 0.5 m/s^2, unit
    1 sinks faster at 3 m/s^2 (its vertical velocity a straight line): over the window the
    peak horizontal acceleration is |(1, 0.5)| = 1.118 m/s^2, the vertical one 3 m/s^2, from
    the velocity's change over 20 ms (exact for a straight line)."""
    from flightstack.docking.figures import TruthRows, dock_figures

    period = 0.002
    t = np.arange(500) * period
    x = np.zeros((500, 2, 13))
    x[:, :, 3] = 1.0
    x[:, 0, 7], x[:, 0, 8] = 1.0 * t, 0.5 * t
    x[:, 1, 9] = 3.0 * t
    rows = TruthRows(t, x, x[:, :, 0:3].copy(), period)
    out = dock_figures(rows, {"units": [0, 1], "window_from_s": 0.2, "window_to_s": 0.8}, [])
    assert out["peak_xy_accel_mps2"] == pytest.approx(math.hypot(1.0, 0.5), rel=1e-9)
    assert out["peak_z_accel_mps2"] == pytest.approx(3.0, rel=1e-9)
    assert out["height_error_m"] == 0.0 and out["time_to_lock_s"] is None
