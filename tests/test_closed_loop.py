"""In-process closed loop: the tracking targets of the controller issue, and the PID baseline."""

from __future__ import annotations

import json

import numpy as np
import pytest

from flightstack.config import load_config
from flightstack.link import InMemoryLink, LinkModel
from flightstack.trajectory import Circle, Hover
from sim_bridge.closed_loop import RunSpec, run
from tests.conftest import run_mars


def test_mars_run_2x1_three_laps_meets_the_paper_best() -> None:
    r = run_mars("run", "2x1", "--trajectory", "circle", "--laps", "3", "--json", timeout_s=600)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    for key in ("mean_position_error_m", "max_position_error_m", "mean_attitude_error_deg",
                "max_attitude_error_deg", "crashed", "sim_s", "wall_s"):
        assert key in out
    assert not out["crashed"]
    assert out["mean_position_error_m"] <= 0.03  # the paper's best in Gazebo: 0.026 m
    assert out["sim_s"] == pytest.approx(3 * 2 * np.pi * 1.5 + 2.0, abs=0.01)


@pytest.mark.parametrize("name", ["1", "3x1", "2x2", "L4"])
def test_apc_tracks_the_circle_on_other_configurations(name: str) -> None:
    res = run(RunSpec(load_config(name), Circle([0.0, 0.0, -1.5], 1.5, 1.0, laps=1)))
    assert not res.crashed
    assert res.position_error.mean() <= 0.05


@pytest.mark.parametrize("name", ["1", "2x1"])
def test_pid_baseline_hovers_and_flies_the_circle(name: str) -> None:
    cfg = load_config(name)
    hover = run(RunSpec(cfg, Hover([0.0, 0.0, -1.5], 8.0), controller="pid",
                        allocation="rule"))
    assert not hover.crashed and hover.position_error.max() < 0.02
    circle = run(RunSpec(cfg, Circle([0.0, 0.0, -1.5], 1.5, 1.0, laps=1), controller="pid",
                         allocation="rule"))
    assert not circle.crashed
    assert circle.position_error.mean() < 0.15  # worse than APC, as in the paper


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
    assert all(row["proxsuite_median_ms"] > 0 for row in rows)
    r = run_mars("bench", "allocation", "--units", "0")
    assert r.returncode == 2
