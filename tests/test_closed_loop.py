"""In-process closed loop: APC and the PID baseline on the ideal plant (the controller's own
model, exact state), and APC with the estimator on the realistic plant (mismatched, delayed noisy
motion capture, drag, rotor dynamics), judged on the simulator's truth.

Error bounds are three times what was measured (2-core Xeon VM, 2026-12-15; the runs are
deterministic), so a controller three times worse fails them, except where the issue's own
target is the tighter bound; the paper's Gazebo figures (0.026 m and up) stay in the reports.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from flightstack.mission.trajectories import Circle, Hover
from flightstack.model.config import load_config
from sim_bridge.closed_loop import RunSpec, run
from sim_bridge.plant import profile
from tests.conftest import run_mars

pytestmark = pytest.mark.concurrent  # judges nothing on the wall clock

IDEAL = profile("ideal")
# mean position error measured on one lap of the 1.5 m, 1 m/s circle, ideal plant [m]
APC_ONE_LAP_MEAN_M = {"1": 2.03e-5, "3x1": 2.50e-4, "2x2": 6.1e-5, "L4": 2.31e-4}
MARGIN = 3.0


def test_mars_run_2x1_three_laps_on_the_realistic_plant_is_offset_free() -> None:
    """The default plant: the paper's best Gazebo figure is 0.0261 m; the issue asks <= 0.01 m,
    measured 0.0038 m (the tighter bound, 3x, applies)."""
    r = run_mars("run", "2x1", "--trajectory", "circle", "--laps", "3", "--json", timeout_s=240)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    for key in ("mean_position_error_m", "max_position_error_m", "mean_attitude_error_deg",
                "max_attitude_error_deg", "crashed", "sim_s", "wall_s", "estimator",
                "disturbance_force_n_end"):
        assert key in out
    assert (out["profile"], out["seed"], out["state"]) == ("realistic", 0, "estimate")
    assert not out["crashed"]
    assert out["mean_position_error_m"] <= MARGIN * 0.0038
    assert out["estimator"]["samples_refused"] == 0
    assert out["sim_s"] == pytest.approx(3 * 2 * np.pi * 1.5 + 2.0, abs=0.01)


def test_a_twice_as_mismatched_plant_still_flies() -> None:
    """Mismatch 2 (mass 10 %, CoM 2 cm, inertia 20 %, k_f 10 %, k_m 20 %, lags 40 %), seed 7:
    measured 0.0045 m mean over three laps; one lap here, bounded by three times that (the
    issue's 0.03 m is looser)."""
    res = run(RunSpec(load_config("2x1"), Circle([0.0, 0.0, -1.5], 1.5, 1.0, laps=1),
                      plant=profile("realistic", mismatch=2.0, seed=7)))
    assert not res.crashed
    assert res.position_error.mean() <= MARGIN * 0.0045


def test_an_unmodelled_payload_is_estimated_and_flown_offset_free() -> None:
    """2x1-rigid (a 0.5 kg payload) flown by a controller that believes 2x1, at 2 m/s: the
    paper's APC is about 0.16 m off; measured 0.0192 m here, bound by the issue's 0.03 m. The
    estimated external force holds the payload's weight, 4.9 N down, give or take the drawn
    plant's thrust error (k_f 5 % of 35 N: about 1.7 N at 1 sigma)."""
    r = run_mars("run", "2x1-rigid", "--believe", "2x1", "--speed", "2", "--laps", "3",
                 "--json", timeout_s=240)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["believed"] == "2x1" and not out["crashed"]
    assert out["mean_position_error_m"] <= 0.03
    assert 4.9 - 3.4 < out["disturbance_force_n_end"][2] < 4.9 + 3.4


def test_mars_run_on_the_ideal_plant_tracks_within_three_times_the_measured_error() -> None:
    r = run_mars("run", "2x1", "--laps", "3", "--profile", "ideal", "--json", timeout_s=240)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert (out["profile"], out["state"]) == ("ideal", "truth") and "estimator" not in out
    assert out["mean_position_error_m"] <= MARGIN * 2.11e-5  # measured 2.11e-5 m


@pytest.mark.parametrize("name", sorted(APC_ONE_LAP_MEAN_M))
def test_apc_tracks_the_circle_on_other_configurations(name: str) -> None:
    res = run(RunSpec(load_config(name), Circle([0.0, 0.0, -1.5], 1.5, 1.0, laps=1),
                      plant=IDEAL))
    assert not res.crashed
    assert res.position_error.mean() <= MARGIN * APC_ONE_LAP_MEAN_M[name]


@pytest.mark.parametrize("name", ["1", "2x1"])
def test_pid_baseline_hovers_and_flies_the_circle(name: str) -> None:
    cfg = load_config(name)
    hover = run(RunSpec(cfg, Hover([0.0, 0.0, -1.5], 8.0), controller="pid",
                        allocation="rule", plant=IDEAL))
    # measured 3e-16 m: the ideal plant hovers exactly, so any error is rounding; 1e-6 m bounds
    # a drift, not a measurement's spread
    assert not hover.crashed and hover.position_error.max() < 1e-6
    circle = run(RunSpec(cfg, Circle([0.0, 0.0, -1.5], 1.5, 1.0, laps=1), controller="pid",
                         allocation="rule", plant=IDEAL))
    assert not circle.crashed
    # measured 0.0499 m on both; far worse than APC (below 1e-4 m here), as in the paper
    assert circle.position_error.mean() < MARGIN * 0.05


def test_infeasible_trajectory_exits_2() -> None:
    r = run_mars("run", "4x1", "--trajectory", "circle", "--speed", "8", "--radius", "0.5")
    assert r.returncode == 2
    assert "infeasible" in r.stderr and "virtual rotor" in r.stderr


def test_benchmarks_run_and_report_their_references() -> None:
    r = run_mars("bench", "allocation", "--units", "1,50", "--json", timeout_s=240)
    assert r.returncode == 0, r.stderr
    rows = json.loads(r.stdout)["rows"]
    assert [row["units"] for row in rows] == [1, 50]
    assert all(row["max_abs_diff_n"] < 1e-6 for row in rows)  # same answers as proxsuite
    r = run_mars("bench", "allocation", "--units", "0")
    assert r.returncode == 2


@pytest.mark.parametrize(("args", "names"), [
    (("--mismatch", "-1"), "--mismatch"),
    (("--profile", "ideal", "--mismatch", "1"), "--mismatch"),
    (("--believe", "2x2"), "--believe"),
    (("--gust", "-0.5"), "--gust"),
])
def test_bad_plant_arguments_exit_2_naming_the_flag(args, names) -> None:
    r = run_mars("run", "2x1", *args)
    assert r.returncode == 2
    assert names in r.stderr


def test_a_crash_in_process_exits_1() -> None:
    """20 m/s of Dryden turbulence (RMS) throws the 2x1 far off its circle: the truth's crash
    judge (5 m off, a flip or the ground) ends the run, and the exit says so."""
    r = run_mars("run", "2x1", "--gust", "20", "--laps", "1", "--json", timeout_s=240)
    s = json.loads(r.stdout)
    assert s["crashed"] and s["crash_reason"], s
    assert r.returncode == 1


def test_lost_motion_capture_lands_the_run_as_the_leader_would() -> None:
    """`mars run` with 3 s of motion capture lost at 4 s: the leader's failsafe (0.2 s without
    a sample) lands from where the body is; judged on the truth it ends on its gear, at rest and
    level, and the exit is 1 (the mission was not flown to its end)."""
    from sim_bridge.physics import AssemblyPhysics
    from sim_bridge.run_options import RunOptions, load_spec

    r = run_mars("run", "2x1", "--laps", "1", "--fault", "mocap-loss@4:3", "--json",
                 timeout_s=240)
    s = json.loads(r.stdout)
    assert r.returncode == 1, r.stderr
    assert s["outcome"] == "landed after state loss" and not s["crashed"], s
    assert s["landing_reason"] == "motion capture silent for more than 0.20 s"
    res = run(load_spec(RunOptions(config="2x1", laps=1.0, fault=("mocap-loss@4:3",))))
    assert res.outcome == "landed after state loss"
    x = res.states
    # on the gear at the end (within 2 cm of its rest height: the ground spring settles it a
    # few mm either way), at rest and level
    ph = AssemblyPhysics(load_config("2x1"))
    ph.reset()
    assert abs(x[-1, 2] - ph.position[2]) < 0.02
    assert np.linalg.norm(x[-1, 7:10]) < 0.1
    tilt = np.degrees(np.arccos(np.clip(1 - 2 * (x[-1, 4] ** 2 + x[-1, 5] ** 2), -1, 1)))
    assert tilt < 5.0
    # the landing's reference (from the first period it differs from the circle's) never sinks
    # faster than the 0.5 m/s descent, and began within 0.2 s + a sample period + latency of
    # the outage
    circle = Circle((0.0, 0.0, -1.5), 1.5, 1.0, 1.0)
    plan = circle.flat_at(res.t[res.t <= circle.duration_s]).p
    apart = np.linalg.norm(res.ref_p[: len(plan)] - plan, axis=1) > 1e-9
    t_land = res.t[np.argmax(apart)]
    assert 4.2 <= t_land <= 4.2 + 1 / 120 + 0.008 + 0.004
    vz = np.diff(res.ref_p[:, 2]) / np.diff(res.t)
    assert vz[res.t[:-1] >= t_land].max() <= 0.5 + 1e-6


@pytest.mark.parametrize("unit", [0, 2])
def test_an_end_units_stuck_rotors_are_flown_around_without_a_flip(unit: int) -> None:
    """The 3x1 hovering, an end unit's four motors stuck at 45 % command at 8 s (the realistic
    plant, on the estimate): the rotor monitor finds them, the controller's re-derived model
    carries their moment about the centre of mass, and the assembly, whose other rotors need
    82 % of their top force to hover, lands early as the supervisor's 70 % limit asks, never
    tipping past 20 deg (measured 7.4 and 9.7 deg; before the pinned rotors' moment was in the
    model, both flipped within a second)."""
    from flightstack.model.rotations import tilt_deg
    from sim_bridge.physics import RotorFault

    faults = tuple(RotorFault(unit, motor, 8.0, 0.45) for motor in (1, 2, 3, 4))
    res = run(RunSpec(load_config("3x1"), Hover([0.0, 0.0, -1.5], 14.0), faults=faults))
    assert not res.crashed, res.crash_reason
    assert sorted(f["rotor"] for f in res.rotor_failures) == [4 * unit + k for k in range(4)]
    # found 0.19-0.27 s after the fault (measured): a motor stuck at 57 % of its top speed
    # departs from the command slowly where the hover asks about 70 %
    assert all(8.0 < f["time_s"] < 8.4 for f in res.rotor_failures), res.rotor_failures
    assert res.outcome == "landed early" and "82 %" in str(res.landing_reason)
    assert max(tilt_deg(q) for q in res.states[:, 3:7]) <= 20.0
