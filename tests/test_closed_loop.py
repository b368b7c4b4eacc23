"""In-process closed loop on the built-in (ideal) plant: APC and the PID baseline.

Error bounds are three times what was measured on this plant (2-core Xeon VM, 2026-12-14; the
runs are deterministic), so a controller ten times worse fails them; the paper's Gazebo figures
(0.026 m and up) stay in the reports, where they are compared, not here.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from flightstack.config import load_config
from flightstack.link import InMemoryLink, LinkModel
from flightstack.trajectory import Circle, Hover
from sim_bridge.closed_loop import RunSpec, run
from tests.conftest import run_mars

# mean position error measured on one lap of the 1.5 m, 1 m/s circle [m]
APC_ONE_LAP_MEAN_M = {"1": 3.6e-5, "3x1": 1.54e-4, "2x2": 7.6e-5, "L4": 1.40e-4}
MARGIN = 3.0


def test_mars_run_2x1_three_laps_tracks_within_three_times_the_measured_error() -> None:
    r = run_mars("run", "2x1", "--trajectory", "circle", "--laps", "3", "--json", timeout_s=600)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    for key in ("mean_position_error_m", "max_position_error_m", "mean_attitude_error_deg",
                "max_attitude_error_deg", "crashed", "sim_s", "wall_s"):
        assert key in out
    assert not out["crashed"]
    assert out["mean_position_error_m"] <= MARGIN * 2.8e-5  # measured 2.82e-5 m
    assert out["sim_s"] == pytest.approx(3 * 2 * np.pi * 1.5 + 2.0, abs=0.01)


@pytest.mark.parametrize("name", sorted(APC_ONE_LAP_MEAN_M))
def test_apc_tracks_the_circle_on_other_configurations(name: str) -> None:
    res = run(RunSpec(load_config(name), Circle([0.0, 0.0, -1.5], 1.5, 1.0, laps=1)))
    assert not res.crashed
    assert res.position_error.mean() <= MARGIN * APC_ONE_LAP_MEAN_M[name]


@pytest.mark.parametrize("name", ["1", "2x1"])
def test_pid_baseline_hovers_and_flies_the_circle(name: str) -> None:
    cfg = load_config(name)
    hover = run(RunSpec(cfg, Hover([0.0, 0.0, -1.5], 8.0), controller="pid",
                        allocation="rule"))
    assert not hover.crashed and hover.position_error.max() < 1e-6  # measured 3e-16 m
    circle = run(RunSpec(cfg, Circle([0.0, 0.0, -1.5], 1.5, 1.0, laps=1), controller="pid",
                         allocation="rule"))
    assert not circle.crashed
    # measured 0.0499 m on both; far worse than APC (below 1e-4 m here), as in the paper
    assert circle.position_error.mean() < MARGIN * 0.05


def test_link_model_delays_and_drops_deterministically() -> None:
    link = InMemoryLink(LinkModel(delay_s=0.010, jitter_s=0.002, loss=0.1, seed=5))
    for k in range(1000):
        link.send(k * 0.002, k)
    got = link.receive(10.0)
    assert link.stats.dropped == 1000 - len(got)
    assert 60 < link.stats.dropped < 140  # 10 % of 1000, within 3 sigma (sigma = 9.5)
    assert np.mean(link.stats.delays_s) == pytest.approx(0.010, abs=0.0003)
    again = InMemoryLink(LinkModel(delay_s=0.010, jitter_s=0.002, loss=0.1, seed=5))
    for k in range(1000):
        again.send(k * 0.002, k)
    assert again.receive(10.0) == got
    assert got != sorted(got)  # 2 ms jitter on 2 ms spacing reorders some packets


def test_infeasible_trajectory_exits_2() -> None:
    r = run_mars("run", "4x1", "--trajectory", "circle", "--speed", "8", "--radius", "0.5")
    assert r.returncode == 2
    assert "infeasible" in r.stderr and "virtual rotor" in r.stderr


def test_benchmarks_run_and_report_their_references() -> None:
    r = run_mars("bench", "allocation", "--units", "1,50", "--json", timeout_s=300)
    assert r.returncode == 0, r.stderr
    rows = json.loads(r.stdout)["rows"]
    assert [row["units"] for row in rows] == [1, 50]
    assert all(row["max_abs_diff_n"] < 1e-6 for row in rows)  # same answers as proxsuite
    r = run_mars("bench", "allocation", "--units", "0")
    assert r.returncode == 2
