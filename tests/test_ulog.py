"""The ULog writer against pyulog, PX4's own reader: what is written is what is read."""

from __future__ import annotations

import numpy as np
import pytest
from pyulog import ULog

from flightstack.records.ulog import ULogWriter

pytestmark = pytest.mark.concurrent


def test_pyulog_reads_back_formats_samples_parameters_and_messages(tmp_path) -> None:
    path = tmp_path / "t.ulg"
    w = ULogWriter(path)
    w.add_format("vehicle_attitude", [("uint64_t", "timestamp"), ("float[4]", "q"),
                                      ("uint8_t", "quat_reset_counter")])
    w.add_format("vehicle_status", [("uint64_t", "timestamp"), ("uint8_t", "nav_state"),
                                    ("bool", "failsafe"), ("int32_t", "n")])
    w.info("sys_name", "PX4")
    w.parameter("COM_OF_LOSS_T", 0.5)
    w.parameter("COM_OBL_RC_ACT", 4)
    att, status = w.subscribe("vehicle_attitude"), w.subscribe("vehicle_status")
    pa, ps = w.packer("vehicle_attitude").pack, w.packer("vehicle_status").pack
    for k in range(5):
        w.write(att, pa(10_000 * k, 1.0, 0.0, 0.0, 0.25 * k, k))
    w.write(status, ps(20_000, 14, False, -7))
    w.log("critical", 30_000, "Failsafe: offboard lost, landing")
    w.parameter("COM_OF_LOSS_T", 1.25)
    w.write(status, ps(40_000, 18, True, 3))
    w.close()

    log = ULog(str(path))
    assert log.msg_info_dict["sys_name"] == "PX4"
    assert log.initial_parameters == {"COM_OF_LOSS_T": 0.5, "COM_OBL_RC_ACT": 4}
    assert [(n, v) for _, n, v in log.changed_parameters] == [("COM_OF_LOSS_T", 1.25)]
    a = log.get_dataset("vehicle_attitude").data
    np.testing.assert_array_equal(a["timestamp"], [0, 10_000, 20_000, 30_000, 40_000])
    np.testing.assert_array_equal(a["q[3]"], np.float32([0.0, 0.25, 0.5, 0.75, 1.0]))
    np.testing.assert_array_equal(a["quat_reset_counter"], [0, 1, 2, 3, 4])
    s = log.get_dataset("vehicle_status").data
    assert list(s["nav_state"]) == [14, 18] and list(s["failsafe"]) == [0, 1]
    assert list(s["n"]) == [-7, 3]
    (m,) = log.logged_messages
    assert (m.timestamp, m.log_level_str(), m.message) == \
        (30_000, "CRITICAL", "Failsafe: offboard lost, landing")
    assert log.dropouts == []


def test_a_format_after_the_data_began_or_without_a_timestamp_is_refused(tmp_path) -> None:
    w = ULogWriter(tmp_path / "t.ulg")
    with pytest.raises(ValueError, match="first field must be uint64_t timestamp"):
        w.add_format("x", [("float", "a")])
    w.add_format("x", [("uint64_t", "timestamp")])
    w.subscribe("x")
    with pytest.raises(ValueError, match="before the first subscription"):
        w.add_format("y", [("uint64_t", "timestamp")])
    with pytest.raises(ValueError, match="no format"):
        w.subscribe("z")
    w.close()
