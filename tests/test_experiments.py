"""`mars experiment`: the quick suite end to end, and the pieces it is built from."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flightstack.model.config import load_config
from tests.conftest import REPO, run_mars

pytestmark = pytest.mark.concurrent  # judges nothing on the wall clock

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_with_preset_scales_the_layout_to_the_new_unit_size() -> None:
    hw = load_config("2x1-dragging")
    iris = hw.with_preset("iris")
    k = 0.65 / 0.6  # Iris footprint over the hardware unit's
    assert iris.unit.mass_kg == 1.5 and iris.unit.f_max_n == pytest.approx(7.07)
    assert iris.units[1].position_m == pytest.approx((0.0, 0.6 * k))
    assert iris.payload.position_m == pytest.approx((0.0, 0.3 * k, 0.05))  # z is not scaled
    assert iris.payload.mass_kg == hw.payload.mass_kg
    assert iris.total_mass_kg == pytest.approx(2 * 1.5 + 1.0)


def test_case_replaces_payload_mass_and_cable() -> None:
    from sim_bridge.experiments.cases import Case

    cfg = Case("k", "2x1-suspended", payload_kg=1.5, cable_m=0.7).assembly()
    assert cfg.payload.mass_kg == 1.5 and cfg.payload.cable_length_m == 0.7
    assert cfg.unit.mass_kg == 1.5  # Iris by default


def test_metrics_against_a_hand_computed_run() -> None:
    """A run offset by a constant (0.3, 0.4, -0.12) m from its reference: mean error 0.52 m,
    horizontal 0.5 m, height 0.12 m; level attitude throughout."""
    from sim_bridge.closed_loop import RunResult
    from sim_bridge.experiments.cases import Case, metrics

    k = 50
    t = np.arange(k) * 0.002
    ref_p = np.column_stack([np.linspace(0, 1, k), np.zeros(k), np.full(k, -1.5)])
    states = np.zeros((k, 13))
    states[:, 0:3] = ref_p + np.array([0.3, 0.4, -0.12])
    states[:, 3] = 1.0
    ref_q = np.tile([1.0, 0, 0, 0], (k, 1))
    r = RunResult(t, states, ref_p, ref_q, np.ones((k, 8)), np.zeros((k, 4)),
                  np.ones(k, dtype=bool), np.zeros(k), np.zeros(k), None, False, "", 0.1, k, 0,
                  0.0)
    m = metrics(Case("hand", "2x1"), r)
    assert m["mean_position_error_m"] == pytest.approx(math.sqrt(0.3**2 + 0.4**2 + 0.12**2))
    assert m["mean_xy_error_m"] == pytest.approx(0.5)
    assert m["max_height_error_m"] == pytest.approx(0.12)
    assert m["max_attitude_error_deg"] == pytest.approx(0.0, abs=1e-9)
    assert m["unmet_wrench_steps"] == 0 and not m["crashed"]


def test_bad_arguments_are_refused() -> None:
    r = run_mars("experiment", "nope")
    assert r.returncode == 2 and "invalid choice" in r.stderr
    r = run_mars("experiment", "scaling", "--jobs", "0")
    assert r.returncode == 2 and "--jobs" in r.stderr


@pytest.fixture(scope="module")
def quick_all(tmp_path_factory):
    out = tmp_path_factory.mktemp("experiments")
    r = run_mars("experiment", "all", "--quick", "--out", str(out), "--jobs", "2", "--json",
                 timeout_s=240)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout)["experiments"], out


def test_quick_suite_writes_every_report_plot_and_json(quick_all) -> None:
    data, out = quick_all
    assert set(data) == {"abstraction", "tracking", "payload", "ablation", "agile", "scaling",
                         "magnets"}
    for name, d in data.items():
        folder = out / name
        report = (folder / "report.md").read_text()
        assert report.startswith("# ") and "paper" in report.lower()
        results = json.loads((folder / "results.json").read_text())
        assert results["experiment"] == name
        assert (results["profile"], results["seed"]) == ("realistic", 0)
        assert "Plant: **realistic**, seed 0" in report
        assert d["plots"], name
        for png in d["plots"]:
            with open(png, "rb") as f:
                assert f.read(8) == PNG_MAGIC, png
    for name in ("tracking", "payload", "ablation", "agile"):
        for row in data[name]["rows"]:
            assert Path(row["rrd"]).is_file() and Path(row["png"]).is_file(), row["rrd"]


def test_quick_run_recording_verifies_and_holds_the_flight(quick_all) -> None:
    """One run's .rrd read back with rerun's own tools: it holds the whole flight at 25 Hz
    (samples on the timeline; a series' static style is not a sample)."""
    import rerun as rr

    row = quick_all[0]["tracking"]["rows"][0]
    verify = subprocess.run([str(Path(sys.executable).parent / "rerun"), "rrd", "verify",
                             row["rrd"]], capture_output=True, text=True, timeout=120)
    assert verify.returncode == 0, verify.stderr
    rows: dict[str, int] = {}
    for chunk in rr.chunk.RrdReader(row["rrd"]).stream().collect().stream():
        if not chunk.is_static:
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    expected = int(row["flown_s"] * 25)  # 25 Hz over the flight
    assert abs(rows["/position_error"] - expected) <= 2
    assert rows["/units/1/rotor/4/force"] == rows["/position_error"]


def test_quick_ablation_has_the_paper_keys_and_ordering_of_the_baseline(quick_all) -> None:
    ab = quick_all[0]["ablation"]
    assert set(ab["averages"]) == {"pid_rule", "apc_rule", "apc_balanced"}
    tasks = {(r["method"], r["task"]) for r in ab["rows"]}
    assert {(m, t) for m in ab["averages"] for t in ("tracking", "payload", "dragging")} <= tasks
    # the quick grid is deterministic for its seed: its averages as measured here on the
    # realistic plant, seed 0 (2026-12-25; a stored result, reproduced to the digit in two
    # runs), to 25 % for another machine's libraries
    avg = ab["averages"]
    measured = {"pid_rule": 0.4638, "apc_rule": 0.0550, "apc_balanced": 0.0392}
    for method, value in measured.items():
        assert avg[method] == pytest.approx(value, rel=0.25), method
    # the paper's ordering: PID + rule worst, APC + balanced best, and the report says so
    assert avg["pid_rule"] > avg["apc_rule"] > avg["apc_balanced"]
    assert ab["pid_rule_worst"] and ab["apc_balanced_best"] and ab["ordering_reproduced"]
    # chatter under every method, averaged over the paper's three tasks (measured 0.037,
    # 0.064 and 0.042 N RMS a period), to 25 % likewise
    chatter = {"pid_rule": 0.0367, "apc_rule": 0.0636, "apc_balanced": 0.0419}
    for method, value in chatter.items():
        assert ab["chatter_rms_n_averages"][method] == pytest.approx(value, rel=0.25), method


# quick tracking (one lap) mean errors measured on the realistic plant (seed 0), judged on the
# simulator's truth, 2026-12-15 [m]; the paper's are 0.026 to 0.133 m
QUICK_TRACKING_MEAN_M = {"2x1": 4.20e-3, "2x2": 4.33e-3, "3x1": 4.79e-3, "L3": 4.26e-3,
                         "2x1-rigid": 3.84e-3}


def test_quick_tracking_within_three_times_the_measured_error(quick_all) -> None:
    tr = quick_all[0]["tracking"]
    assert [r["label"] for r in tr["rows"]] == ["a", "b", "c", "d", "e"]
    for r in tr["rows"]:
        assert not r["crashed"], r["config"]
        assert r["mean_position_error_m"] <= 3 * QUICK_TRACKING_MEAN_M[r["config"]], r["config"]


def test_quick_abstraction_and_agile_against_closed_forms(quick_all) -> None:
    data = quick_all[0]
    rows = {r["config"]: r for r in data["abstraction"]["rows"]}
    # a square 2x2 is symmetric under 90 degree turns: no yaw offset can add torque capacity
    assert rows["2x2"]["improvement_pct"] == pytest.approx(0.0, abs=1e-6)
    # without payload the dash reaches its design pitch, atan(a_peak / g) = 40 degrees, give or
    # take the realistic plant's drag and rotor lag (measured 41.3 degrees)
    assert data["agile"]["no_payload"]["max_pitch_deg"] == pytest.approx(40.0, abs=3.0)
    assert [r["payload_kg"] for r in data["agile"]["rows"]] == [0.5, 1.0]
    sc = data["scaling"]["rows"]
    assert [r["units"] for r in sc] == [1, 10, 50, 100]
    assert [r["rotors"] for r in sc] == [4, 40, 200, 400]


def test_quick_magnets_report_against_physical_facts(quick_all) -> None:
    """The optimised arrangement beats the baseline on the exact (magpylib) field too; the
    separation turn reverses every facing pair, so it repels with the holding force's magnitude
    (an exact symmetry of the alternating ring); the pull stays attractive as the male is
    withdrawn, peaks within a layer pitch (the layers pull back into line) and has mostly faded
    at 20 mm; the force map the docking model loads holds the contact force at its first node."""
    from flightstack.magnets.exact import ForceMap

    mg = quick_all[0]["magnets"]
    assert mg["magpylib"]["objective_T"]["optimized"] > mg["magpylib"]["objective_T"]["baseline"]
    hold = mg["holding_force_n"]["optimized"]
    assert hold > 0
    assert mg["separation"]["axial_force_n"] == pytest.approx(-hold, rel=0.02)
    gap = mg["force_vs_gap"]["optimized"]
    assert gap["gap_mm"][0] == 0.0 and gap["force_n"][0] == pytest.approx(hold, rel=1e-9)
    assert all(f > 0 for f in gap["force_n"])
    assert mg["pull_out_force_n"]["optimized"] == pytest.approx(max(gap["force_n"]), rel=1e-9)
    assert gap["force_n"][-1] < 0.25 * max(gap["force_n"])  # 20 mm
    fm = ForceMap.load(mg["force_map"])
    assert fm.at(0.0, 0.0, 0.0)[0][2] == pytest.approx(hold, rel=1e-9)


# quick transport mean errors measured on the realistic plant, seed 0, 2026-12-25 [m]
QUICK_TRANSPORT_MEAN_M = {
    ("tracking", 0.1): 0.0158, ("tracking", 0.2): 0.0214, ("tracking", 0.6): 0.0449,
    ("dragging", 0.1): 0.0157, ("dragging", 0.2): 0.0216, ("dragging", 0.6): 0.0494,
    ("sloshing", 0.53): 0.0134, ("agile", 0.1): 0.0162, ("agile", 0.2): 0.0265,
    ("agile", 0.6): 0.0747}


def test_transport_quick_has_every_row_of_the_paper_table(tmp_path) -> None:
    """`mars experiment transport --quick --json`: one row per task and payload of the paper's
    hardware table, the paper's figures beside ours, a recording and plot per run; the sloshing
    run beside the paper's attitude errors. Ours are judged against what we measured on the
    realistic plant, seed 0 (2026-12-18, again 2026-12-25): sloshing 0.0134 m, pitch error
    mean 1.67 deg (max 4.40), roll 0.19 (0.84); bounds twice those. Every run's position error
    within 1.5 times ours as measured (`QUICK_TRANSPORT_MEAN_M`: the runs are deterministic for
    the seed), and below the paper's hardware figure where ours was (all but tracking with
    600 g, 1.32 times the paper's)."""
    from sim_bridge.experiments.paper import REAL_TRANSPORT

    out = tmp_path / "transport"
    r = run_mars("experiment", "transport", "--quick", "--out", str(out), "--jobs", "2",
                 "--json", timeout_s=240)
    assert r.returncode == 0, r.stderr[-3000:]
    data = json.loads(r.stdout)
    got = {(row["task"], row["payload_kg"]): row for row in data["rows"]}
    assert set(got) == {(t, m) for t, rows in REAL_TRANSPORT.items() for m in rows}
    for (task, mass), row in got.items():
        assert row["paper_position_error_m"] == REAL_TRANSPORT[task][mass][0]
        assert not row["crashed"], row["crash_reason"]
        ours = QUICK_TRANSPORT_MEAN_M[(task, mass)]
        assert row["mean_position_error_m"] <= 1.5 * ours, (task, mass)
        if ours < REAL_TRANSPORT[task][mass][0]:
            assert row["mean_position_error_m"] < REAL_TRANSPORT[task][mass][0], (task, mass)
        assert Path(row["rrd"]).is_file() and Path(row["png"]).is_file()
    slosh = data["sloshing"]
    assert slosh["paper"]["pitch_mean"] == 1.74 and slosh["paper"]["roll_max"] == 3.47
    ours = slosh["ours"]
    assert ours["mean_position_error_m"] <= 2 * 0.0134
    assert ours["mean_pitch_error_deg"] <= 2 * 1.67 and ours["max_pitch_error_deg"] <= 2 * 4.40
    assert ours["mean_roll_error_deg"] <= 2 * 0.19 and ours["max_roll_error_deg"] <= 2 * 0.84
    assert "paper" in (out / "report.md").read_text()


def test_a_report_names_the_command_and_the_commit_that_made_it(tmp_path) -> None:
    """The report and its JSON carry the command line and this checkout's commit (as git
    itself names it), the day and the machine."""
    import time

    from sim_bridge.experiments import Context, Report

    head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short=12", "HEAD"],
                          capture_output=True, text=True, timeout=10).stdout.strip()
    rep = Report("ablation", "t", sections=["x"])
    md, js = rep.write(Context(tmp_path, quick=True, seed=3), 1.0)
    text = md.read_text()
    assert "Command: `mars experiment ablation --quick --seed 3`" in text
    assert f"made at commit {head}" in text and time.strftime("%Y-%m-%d", time.gmtime()) in text
    data = json.loads(js.read_text())
    assert data["command"] == "mars experiment ablation --quick --seed 3"
    assert data["made"]["commit"] == head
