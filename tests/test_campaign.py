"""Campaigns: the campaign file, sampling, the in-process fault stand-ins, the exact crash-rate
interval, the result store, and whole campaigns on a local cluster and on a scheduler and worker
started apart, whose per-run results must agree run by run.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import signal
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from flightstack.cli.main import build_parser
from sim_bridge.campaign.report import crash_rate_ci95
from sim_bridge.campaign.runner import (
    STATUS_CRASHED,
    STATUS_LANDED,
    STATUS_OK,
    ResultStore,
    same_result,
)
from sim_bridge.campaign.spec import BUILTIN, CampaignError, load_campaign, parse_campaign
from sim_bridge.run_options import RunOptions
from tests.conftest import REPO, run_mars

pytestmark = pytest.mark.concurrent  # judges nothing on the wall clock

# A campaign small enough for a test: a single quadrotor hovering 2 s; some seeds carry a 6 kg
# payload the controller does not know, which its rotors cannot lift (4 f_max / g = 3.3 kg in
# all, the unit's own 1.55 kg included): those runs must crash, the others fly.
TINY = """
name = "tiny"
runs = 4
[flight]
config = "1"
trajectory = "hover"
duration = 2.0
[sample]
mismatch = { uniform = [0.0, 1.0] }
payload_kg = { choice = [0.0, 6.0] }
"""


# -- the campaign file -----------------------------------------------------------------------

@pytest.mark.parametrize(("change", "field"), [
    ({"color": 1}, "color"),
    ({"runs": 0}, "runs"),
    ({"flight": {"config": "2x1", "seed": 3}}, "flight.seed"),
    ({"sample": {"mismatch": {"uniform": [2.0, 1.0]}}}, "sample.mismatch.uniform"),
    ({"sample": {"mismatch": {"gauss": [1, 2]}}}, "sample.mismatch"),
    ({"sample": {"fault": {"choice": ["rotor", "meteor"]}}}, "sample.fault"),
    ({"sample": {"warp": 1.0}}, "sample.warp"),
    ({"sample": {"wind": 1.0}}, "sample.wind"),
    ({"sample": {"fault_unit": {"integers": [0.5, 2]}}}, "sample.fault_unit.integers"),
])
def test_a_bad_campaign_file_names_the_field(change: dict, field: str) -> None:
    raw = {"name": "x", "flight": {"config": "2x1"}, **change}
    with pytest.raises(CampaignError, match=field.replace(".", r"\.")):
        parse_campaign(raw)


def test_a_bad_campaign_exits_2_before_starting_anything(tmp_path: Path) -> None:
    spec = tmp_path / "bad.toml"
    spec.write_text('name = "bad"\n[flight]\nconfig = "2x1"\ndelay_ms = -5.0\n')
    out = tmp_path / "out"
    r = run_mars("campaign", str(spec), "--out", str(out), "--runs", "2", timeout_s=60)
    assert r.returncode == 2, r.stderr
    assert "link: delay" in r.stderr
    assert not out.exists()  # nothing half-started
    r = run_mars("campaign", "no-such-campaign", timeout_s=60)
    assert r.returncode == 2 and "robustness-2x1" in r.stderr


def test_builtin_campaigns_sample_options_mars_run_accepts_unchanged() -> None:
    """The printed command line is the run: parsed by `mars run`'s own parser it gives the very
    same options (floats written with repr), for 30 seeds of every built-in campaign."""
    parser = build_parser()
    for name in BUILTIN:
        spec = load_campaign(name)
        for seed in range(30):
            opts = spec.options(seed)
            args = parser.parse_args(opts.argv())
            assert RunOptions.from_args(args) == opts, (name, seed)
            assert opts.command_line().endswith("--json")


def test_sampling_is_seeded_per_dimension_and_within_its_distribution() -> None:
    base = {"name": "s", "flight": {"config": "2x1"},
            "sample": {"mismatch": {"uniform": [0.5, 1.5]}, "gust": {"normal": [0.2, 0.1],
                                                                   "min": 0.0, "max": 0.3}}}
    spec = parse_campaign(base)
    more = parse_campaign({**base, "sample": {**base["sample"],
                                              "loss": {"uniform": [0.0, 0.1]}}})
    draws = [spec.draw(s) for s in range(2000)]
    assert draws[7] == spec.draw(7)  # the same seed, the same run
    # adding a dimension leaves the others' draws as they were
    assert all({k: v for k, v in more.draw(s).items() if k != "loss"} == draws[s]
               for s in range(50))
    m = np.array([d["mismatch"] for d in draws])
    # U(0.5, 1.5): mean 1, sd 1/sqrt(12); the sample mean of 2000 within 4 standard errors
    assert m.min() >= 0.5 and m.max() <= 1.5
    assert abs(m.mean() - 1.0) < 4 * (1 / math.sqrt(12)) / math.sqrt(2000)
    g = np.array([d["gust"] for d in draws])
    assert g.min() >= 0.0 and g.max() <= 0.3
    assert all(round(v, 4) == v for v in m)  # four decimals: the command line is exact


def test_a_sampled_wind_and_fault_become_mars_run_options() -> None:
    spec = parse_campaign({"name": "w", "flight": {"config": "2x2"}, "sample": {
        "wind_speed": 2.0, "wind_dir_deg": 90.0, "fault": "rotor", "fault_time": 4.5,
        "fault_unit": 3, "fault_motor": 2, "fault_fraction": 0.5}})
    opts = spec.options(11)
    assert opts.seed == 11
    assert opts.wind == pytest.approx((0.0, 2.0, 0.0), abs=1e-4)  # from the east: +E in NED
    assert opts.fault == ("rotor@4.5:3,2,0.5",)


# -- in-process faults -------------------------------------------------------------------------

def test_inprocess_faults_refuse_what_needs_processes() -> None:
    for bad, words in ((["--fault", "leader-kill@3"], "needs the processes"),
                       (["--fault", "link-burst@3:0.1,1"], "every unit"),
                       (["--fault", "rotor@3:0,7"], "motor must be 1..4"),
                       (["--sensor-noise", "-1"], "--sensor-noise"),
                       (["--payload-kg", "0.5", "--believe", "2x1"], None)):
        r = run_mars("run", "2x1", "--duration", "0.1", *bad, timeout_s=60)
        if words is None:  # a payload the controller does not know is fine with --believe
            assert r.returncode == 0, r.stderr
        else:
            assert r.returncode == 2 and words in r.stderr, (bad, r.stderr)
    r = run_mars("run", "2x1-rigid", "--duration", "0.1", "--payload-kg", "0.5", timeout_s=60)
    assert r.returncode == 2 and "already carries a payload" in r.stderr


def test_inprocess_rotor_failure_is_found_and_flown_around_and_nothing_else_is() -> None:
    """The followers' rotor monitor, run in the closed loop: a dead motor of the 2x2 is found
    within the 0.1 s the fault experiment requires, the others never are, and the 2x2 holds
    its hover on the 15 rotors left (within 30 mm, the fault experiment's bound)."""
    from sim_bridge.closed_loop import run
    from sim_bridge.run_options import load_spec

    healthy = run(load_spec(RunOptions("2x2", trajectory="hover", duration=3.0, seed=2)))
    assert healthy.rotor_failures == [] and not healthy.crashed
    faulty = run(load_spec(RunOptions("2x2", trajectory="hover", duration=3.0, seed=2,
                                      fault=("rotor@1.5:2,3",))))
    assert [f["rotor"] for f in faulty.rotor_failures] == [4 * 2 + 2]
    assert 0.0 < faulty.rotor_failures[0]["time_s"] - 1.5 <= 0.1
    assert not faulty.crashed and faulty.position_error.mean() < 0.03
    assert faulty.landing_required_at_s is None  # 15 rotors hover well inside the margin


def test_inprocess_link_burst_loses_exactly_its_packets() -> None:
    """A 0.1 s burst at 500 Hz is 50 commands never sent (hand count), and nothing else."""
    from sim_bridge.closed_loop import run
    from sim_bridge.run_options import load_spec

    r = run(load_spec(RunOptions("2x1", trajectory="hover", duration=1.0,
                                 fault=("link-burst@0.5:0.1",))))
    assert len(r.t) == 501
    assert r.link_sent == 501 - 50 and not r.crashed


# -- the crash-rate interval -------------------------------------------------------------------

def test_crash_rate_interval_is_the_exact_binomial_one() -> None:
    """Clopper-Pearson in closed form where it has one: no crash in n runs has upper bound
    1 - 0.025^(1/n); all n crashed, lower bound 0.025^(1/n); one in two, 1 - sqrt(0.975) and
    sqrt(0.975)."""
    lo, hi = crash_rate_ci95(0, 40)
    assert lo == 0.0 and hi == pytest.approx(1 - 0.025 ** (1 / 40), rel=1e-9)
    lo, hi = crash_rate_ci95(25, 25)
    assert lo == pytest.approx(0.025 ** (1 / 25), rel=1e-9) and hi == 1.0
    lo, hi = crash_rate_ci95(1, 2)
    assert lo == pytest.approx(1 - math.sqrt(0.975), rel=1e-9)
    assert hi == pytest.approx(math.sqrt(0.975), rel=1e-9)


# -- the result store --------------------------------------------------------------------------

def _row(spec, seed: int, error: float) -> dict[str, object]:
    drawn = spec.draw(seed)
    return {"seed": seed, **{d: drawn[d] for d in spec.dimensions}, "status": STATUS_OK,
            "mean_position_error_m": error, "max_position_error_m": 2 * error,
            "max_tilt_deg": 1.0, "max_attitude_error_deg": 1.0, "command_chatter_rms_n": 0.03,
            "command_jump_max_n": 0.2 + error, "crashed": False,
            "crash_reason": "", "sim_s": 2.0, "wall_s": 1.0, "rotor_failures": 0,
            "first_detection_s": None, "landing_required_at_s": None, "error": "",
            "outcome": "completed",
            "command": spec.options(seed).command_line()}


def test_store_keeps_rows_exactly_drops_a_torn_line_and_refuses_another_campaign(
        tmp_path: Path) -> None:
    spec = parse_campaign({"name": "st", "flight": {"config": "2x1"},
                           "sample": {"mismatch": {"uniform": [0.0, 2.0]},
                                      "fault": {"choice": ["none", "rotor"]}}})
    store = ResultStore(tmp_path, spec)
    assert store.open() == {}
    rows = [_row(spec, s, 0.1 + s / 3) for s in range(3)]
    for r in rows:
        store.append(r)
    with store.csv.open("a") as fh:
        fh.write("3,0.5,no")  # a campaign killed mid-write
    again = ResultStore(tmp_path, spec).open()
    assert sorted(again) == [0, 1, 2]
    assert all(again[r["seed"]] == r for r in rows)  # floats come back bit for bit
    with store.csv.open() as fh:
        assert len(list(csv.reader(fh))) == 4  # the torn line is gone from the file
    other = parse_campaign({"name": "st", "flight": {"config": "2x2"}})
    with pytest.raises(CampaignError, match="another campaign"):
        ResultStore(tmp_path, other).open()


# -- whole campaigns -----------------------------------------------------------------------------

def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rows(folder: Path) -> dict[int, dict[str, object]]:
    from sim_bridge.campaign.runner import parse_row

    with (folder / "results.csv").open(newline="") as fh:
        return {int(r["seed"]): parse_row(r) for r in csv.DictReader(fh)}


@pytest.mark.timeout(420)
def test_campaign_local_then_resumed_then_on_a_separate_scheduler(tmp_path: Path) -> None:
    spec_file = tmp_path / "tiny.toml"
    spec_file.write_text(TINY)
    spec = load_campaign(str(spec_file))
    payloads = {s: spec.draw(s)["payload_kg"] for s in spec.seeds()}
    assert set(payloads.values()) == {0.0, 6.0}  # both outcomes are in the sample

    local = tmp_path / "local"
    r = run_mars("campaign", str(spec_file), "--out", str(local), "--workers", "2", "--json",
                 "--no-progress", timeout_s=240)
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["runs"] == 4 and s["flown_now"] == 4 and s["errors"] == 0
    rows = _rows(local)
    for seed, payload in payloads.items():  # judged by the simulator's truth
        assert rows[seed]["status"] == (STATUS_CRASHED if payload else STATUS_OK)
    crashes = sum(p > 0 for p in payloads.values())
    assert s["crashes"] == crashes
    # Clopper-Pearson's exact 95 % interval for k of 4, from the binomial's tails by hand
    # (k = 0: 1 - 0.025^(1/4) = 0.6024 above; k = 2: 0.0676 to 0.9324; the rest likewise)
    by_hand = {0: (0.0, 0.6024), 1: (0.0063, 0.8059), 2: (0.0676, 0.9324),
               3: (0.1941, 0.9937), 4: (0.3976, 1.0)}
    assert s["crash_rate_ci95"] == pytest.approx(list(by_hand[crashes]), abs=1e-4)
    ok = [float(r["mean_position_error_m"]) for r in rows.values() if r["status"] == STATUS_OK]
    assert s["error_p50_m"] == pytest.approx(statistics.median(ok))  # the standard library's
    from flightstack.records.tables import read_series
    from sim_bridge.campaign.runner import RECORDING_RATE_HZ

    for c in s["crashed_runs"]:  # each crash kept with its recording, which shows the crash:
        series = {x.entity: x for x in read_series([c["recording"]])[0]}
        events = list(series["/events"].columns["text"])
        assert events[-1] == f"crashed: {c['reason']}", events
        # sampled up to the moment the reason names (one recording period at most before it)
        crash_t = float(re.search(r"t = ([0-9.]+) s", c["reason"])[1])
        pose = series["/world/mars"]
        assert crash_t - 1.0 / RECORDING_RATE_HZ - 0.01 <= pose.time_s[-1] <= crash_t + 0.01
        # 6 kg under a 1.55 kg unit whose four rotors lift 32 N at most: it sank (NED z grows)
        assert pose.columns["tz"][-1] > pose.columns["tz"][0] + 0.05
    assert s["worst_recording"]["reproduced"] is True
    assert (local / "report.md").read_text().count("mars run 1 ") >= 4

    # the same folder again: nothing is flown twice
    r = run_mars("campaign", str(spec_file), "--out", str(local), "--json", "--no-progress",
                 timeout_s=120)
    assert r.returncode == 0, r.stderr
    again = json.loads(r.stdout)
    assert again["flown_now"] == 0 and again["finished_before"] == 4
    assert _rows(local) == rows

    # a worst run's printed command line flies it again, with the same figures
    worst = s["worst"][0]
    r = run_mars(*worst["command"].split()[1:], timeout_s=120)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["mean_position_error_m"] == pytest.approx(
        worst["mean_position_error_m"], rel=1e-9)

    # a scheduler and a worker started apart, as on a lab's cluster
    port = _free_tcp_port()
    logs = [open(tmp_path / name, "w") for name in ("scheduler.log", "worker.log")]  # noqa: SIM115
    env = {**os.environ, "DASK_DISTRIBUTED__WORKER__DAEMON": "False"}
    procs = []
    try:
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port",
             str(port), "--no-dashboard"], stdout=logs[0], stderr=subprocess.STDOUT, cwd=REPO,
            start_new_session=True, env=env))
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "dask", "worker", f"tcp://127.0.0.1:{port}", "--nthreads",
             "1", "--nworkers", "1", "--no-dashboard"], stdout=logs[1],
            stderr=subprocess.STDOUT, cwd=REPO, start_new_session=True, env=env))
        remote = tmp_path / "remote"
        r = run_mars("campaign", str(spec_file), "--out", str(remote), "--scheduler",
                     f"tcp://127.0.0.1:{port}", "--json", "--no-progress", timeout_s=240)
        assert r.returncode == 0, r.stderr + (tmp_path / "worker.log").read_text()[-2000:]
        assert json.loads(r.stdout)["workers"] == 1
        remote_rows = _rows(remote)
        assert sorted(remote_rows) == sorted(rows)
        for seed in rows:
            assert same_result(remote_rows[seed], rows[seed]), (seed, remote_rows[seed],
                                                                rows[seed])
            for dim in spec.dimensions:
                assert remote_rows[seed][dim] == rows[seed][dim]
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        deadline = time.monotonic() + 10
        for p in procs:
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(5)
        for f in logs:
            f.close()


MOCAP_LOSS = """
name = "mocap-loss"
runs = 2
[flight]
config = "1"
trajectory = "hover"
duration = 4.0
[sample]
fault = { choice = ["mocap-loss"] }
fault_time = { uniform = [1.5, 2.0] }
fault_duration = { uniform = [0.5, 0.6] }
"""


@pytest.mark.timeout(300)
def test_a_campaign_with_motion_capture_lost_lands_its_runs(tmp_path: Path) -> None:
    """Half a second without motion capture is beyond the leader's 0.2 s: each run lands, as
    `mars fly` would, and the campaign counts landings, not crashes (before the supervisor
    flew these runs blind, off their reference, until motion capture returned)."""
    spec_file = tmp_path / "loss.toml"
    spec_file.write_text(MOCAP_LOSS)
    out = tmp_path / "out"
    r = run_mars("campaign", str(spec_file), "--out", str(out), "--workers", "1", "--json",
                 "--no-progress", timeout_s=240)
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["runs"] == 2 and s["crashes"] == 0 and s["landings"] == 2, s
    assert [x["outcome"] for x in s["landed_runs"]] == ["landed after state loss"] * 2
    rows = _rows(out)
    assert {row["status"] for row in rows.values()} == {STATUS_LANDED}
    assert "## Failsafe landings" in (out / "report.md").read_text()


def _landing(case: tuple[str, int]) -> tuple[str, int, str, list, bool]:
    from sim_bridge.closed_loop import run
    from sim_bridge.run_options import load_spec

    config, seed = case
    r = run(load_spec(RunOptions(config, trajectory="hover", duration=3.0, seed=seed,
                                 fault=("mocap-loss@1.5",))))
    return config, seed, r.outcome, r.rotor_failures, r.crashed


def test_fifty_landings_across_the_library_declare_no_healthy_rotor_failed() -> None:
    """Ten library assemblies x five plant draws, each hovering until motion capture is lost at
    1.5 s and then landing blind to the ground and spooling down (the leader's landing: the
    rotors from hover to idle, where a healthy rotor's speed departs most from the believed
    curve): every one lands, none crashes, and the followers' rotor monitor, fed the ESC speeds
    of the realistic rotors, declares no rotor failed (measured 0 of 50, 2026-12-25). Two
    workers: 40 s here. (A dead rotor is still found within 0.1 s:
    `test_inprocess_rotor_failure_is_found_and_flown_around_and_nothing_else_is`.)"""
    from concurrent.futures import ProcessPoolExecutor

    cases = [(c, s) for c in ("1", "2x1", "2x2", "3x1", "4x1", "L3", "L4", "T4", "L5", "P5")
             for s in range(5)]
    with ProcessPoolExecutor(2) as pool:
        results = list(pool.map(_landing, cases))
    assert len(results) == 50
    for config, seed, outcome, failures, crashed in results:
        assert outcome == "landed after state loss" and not crashed, (config, seed, outcome)
        assert failures == [], (config, seed, failures)
