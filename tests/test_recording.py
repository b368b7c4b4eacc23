"""Recordings read back: what `FlightLog` and `TruthLog` write is what `mars export` and
`mars view` find, sample for sample, against the values that were logged."""

from __future__ import annotations

import uuid

import numpy as np
import pandas as pd
import pytest

from flightstack.model.config import load_config
from flightstack.model.rotations import euler_from_quat, quat_from_euler
from flightstack.records.flight_log import FlightLog, TruthLog
from flightstack.records.tables import export, read_series, summary
from tests.conftest import run_mars

pytestmark = pytest.mark.concurrent  # judges nothing on the wall clock

N = 613  # not a multiple of the batch: the last partial batch must be written too
DT = 0.002


def _states() -> np.ndarray:
    t = np.arange(N) * DT
    x = np.zeros((N, 13))
    x[:, 0] = np.sin(t)
    x[:, 2] = -1.5
    for k, tk in enumerate(t):
        x[k, 3:7] = quat_from_euler(0.1 * np.sin(3 * tk), -0.05, 0.2 + tk)
    return x


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    folder = tmp_path_factory.mktemp("rec")
    cfg = load_config("2x1")
    rid = str(uuid.uuid4())
    x = _states()
    log = FlightLog(folder / "f.rrd", cfg, rid)
    log.static_scene()
    truth = TruthLog(folder / "f-truth.rrd", cfg, rid, 8, cable_payload=False)
    for k in range(N):
        t = 100.0 + k * DT  # the simulator's clock need not start at zero
        log.state(t, x[k], x[k, 3:7], 0.01 * k, np.array([30.0, 0.1, 0.2, 0.3]),
                  np.full(8, 3.0 + k * 1e-3), apc_ms=0.5, alloc_ms=0.05, feasible=1.0,
                  unmet_n=0.0, achieved=np.array([30.0, 0.1, 0.2, 0.3 + k]))
        truth.state(t, x[k], np.full(8, 2.0))
    log.event(100.5, "an event")
    log.close()
    truth.close()
    return folder, x


def test_every_sample_is_read_back_with_its_value(recording) -> None:
    folder, x = recording
    series, other = read_series([folder / "f.rrd", folder / "f-truth.rrd"])
    by = {s.entity: s for s in series}
    for entity in ("/attitude/roll", "/units/1/rotor/4/force", "/timing/apc_ms",
                   "/allocation/unmet_n", "/truth/attitude/yaw", "/truth/units/0/rotor/1/thrust",
                   "/world/mars", "/world/truth", "/estimate/position/x"):
        assert len(by[entity].time_s) == N, entity
    np.testing.assert_allclose(by["/attitude/roll"].time_s, 100.0 + np.arange(N) * DT, atol=1e-9)
    roll = np.degrees([euler_from_quat(q)[0] for q in x[:, 3:7]])
    np.testing.assert_allclose(by["/attitude/roll"].columns["value"], roll, rtol=1e-12)
    np.testing.assert_allclose(by["/units/1/rotor/4/force"].columns["value"],
                               3.0 + np.arange(N) * 1e-3, rtol=1e-12)
    np.testing.assert_allclose(by["/allocation/achieved/Mz"].columns["value"],
                               0.3 + np.arange(N), rtol=1e-12)
    pose = by["/world/mars"].columns  # Rerun stores xyzw as float32
    np.testing.assert_allclose(np.column_stack([pose["qw"], pose["qx"], pose["qy"], pose["qz"]]),
                               x[:, 3:7], atol=1e-6)
    np.testing.assert_allclose(pose["tx"], x[:, 0], atol=1e-6)
    assert list(by["/events"].columns["text"]) == ["an event"]
    assert "/world/reference" not in by and "/world/mars/units/0" in other


def test_export_tables_read_back_by_pandas_with_the_same_rows(recording, tmp_path) -> None:
    folder, _ = recording
    files = [folder / "f.rrd", folder / "f-truth.rrd"]
    info = summary(files)
    samples = {r["entity"]: r["samples"] for r in info["series"]}
    for fmt, read in (("csv", pd.read_csv), ("parquet", pd.read_parquet)):
        written = export(files, tmp_path / fmt, fmt)
        att = read(written["attitude"])
        assert list(att.columns) == ["time_s", "pitch", "roll", "yaw"]
        assert len(att) == samples["/attitude/roll"] == N
        units = read(written["units"])
        assert len(units) == N and "1_rotor_4_force" in units.columns
        truth = read(written["truth_units"])
        assert len(truth) == samples["/truth/units/0/rotor/1/thrust"]
        assert read(written["world_mars"]).shape == (N, 8)  # time + tx ty tz qx qy qz qw
    assert info["duration_s"] == pytest.approx((N - 1) * DT, abs=1e-9)
    rate = {r["entity"]: r["rate_hz"] for r in info["series"]}["/attitude/roll"]
    assert rate == pytest.approx(1 / DT, rel=1e-6)


def test_export_and_view_commands(recording, tmp_path) -> None:
    folder, _ = recording
    r = run_mars("export", str(folder / "f.rrd"), "--format", "parquet", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "attitude.parquet").is_file()
    r = run_mars("view", str(folder / "f.rrd"), str(folder / "f-truth.rrd"))
    assert r.returncode == 0 and "/truth/attitude/roll" in r.stdout and "500.0 Hz" in r.stdout
    r = run_mars("export", str(tmp_path / "missing.rrd"))
    assert r.returncode == 2 and "no such recording" in r.stderr


def test_repeated_time_stamps_keep_one_row_per_sample() -> None:
    """In real time the leader may step twice on one motion-capture sample: the group keeps one
    row per sample (a join on time alone would multiply them series by series)."""
    from flightstack.records.tables import Series, tables

    t = np.array([0.0, 0.002, 0.002, 0.004, 0.004, 0.004, 0.006])
    members = [Series(f"/units/0/rotor/{m}/force", t, {"value": np.arange(7.0) + m})
               for m in range(1, 5)]
    # one series with its own, shorter time column: joined on (time, occurrence)
    members.append(Series("/units/1/rotor/1/force", t[[0, 1, 3, 6]], {"value": np.ones(4)}))
    table = tables(members)["units"]
    assert table.num_rows == 7
    assert table.column("0_rotor_3_force").to_pylist() == list(np.arange(7.0) + 3)
    assert table.column("1_rotor_1_force").null_count == 3
