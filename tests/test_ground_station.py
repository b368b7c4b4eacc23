"""A ground station on a simulated unit: the parameter protocol with PX4's names, what a ground
station asks on connect, the battery, and a set COM_OF_LOSS_T changing the failsafe's timing.

The client here is the test's own (pymavlink's message classes, its own socket), speaking the
protocol as the MAVLink specification and QGroundControl do: the whole list, then a read and a
set by name, integers byte-wise."""

from __future__ import annotations

import json
import os
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

from flightstack.wire.protocol import FrameDecoder, frames_in, mavlink, new_encoder
from sim_bridge.battery import Battery, BatteryModel, shaft_power_w
from sim_bridge.endpoint import UnitEndpoint
from sim_bridge.px4_params import INT32, PARAMETERS, REAL32, ParameterSet
from tests.conftest import REPO, free_udp_base

GCS_SYSTEM, GCS_COMPONENT = 255, 190  # QGroundControl's own ids
# nothing here is judged on the wall clock: the failsafe's timing on the simulator's own
pytestmark = pytest.mark.concurrent


class _Own:
    """The unit's own flight in failsafe, as the endpoint's failsafe logic sees it."""

    disarm = False

    def __init__(self) -> None:
        self.started_at: float | None = None

    def start(self, t_s: float) -> None:
        self.started_at = t_s

    def commands(self, t_s: float) -> tuple[float, float, float, float]:
        return (0.3, 0.3, 0.3, 0.3)


class _Client:
    """A ground station: one socket, an unsigned encoder, frames decoded as they come."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.mav = new_encoder(GCS_SYSTEM, GCS_COMPONENT)
        self.decoder = FrameDecoder()
        self.peer: tuple[str, int] | None = None

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def send(self, msg: mavlink.MAVLink_message) -> None:
        assert self.peer is not None
        self.sock.sendto(msg.pack(self.mav), self.peer)

    def receive(self) -> list[mavlink.MAVLink_message]:
        out = []
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (TimeoutError, BlockingIOError):
                return out
            self.peer = addr
            for frame in frames_in(data):
                msg = self.decoder.decode(frame.data)
                if msg is not None:
                    out.append(msg)

    def close(self) -> None:
        self.sock.close()


def _bits(value: int) -> float:
    return struct.unpack("<f", struct.pack("<i", value))[0]


def _as_int(value: float) -> int:
    return struct.unpack("<i", struct.pack("<f", value))[0]


def _unit(gcs: _Client) -> UnitEndpoint:
    ep = UnitEndpoint(0, 1, ("127.0.0.1", 0), ("127.0.0.1", 9), 0.5,
                      parameters=ParameterSet(0.5, "land"), gcs_peer=("127.0.0.1", gcs.port))
    gcs.peer = ep.gcs.sock.getsockname()
    return ep


def _exchange(ep: UnitEndpoint, gcs: _Client, msg: mavlink.MAVLink_message
              ) -> list[mavlink.MAVLink_message]:
    gcs.send(msg)
    time.sleep(0.02)
    ep.receive_gcs(0.0)
    ep.flush()
    return gcs.receive()


def test_a_ground_station_downloads_reads_and_sets_px4s_parameters() -> None:
    """PX4 v1.15's defaults, typed here from its parameter reference, come back by name; the
    list has every index once with the count in each; integers travel byte-wise."""
    gcs = _Client()
    ep = _unit(gcs)
    try:
        values = _exchange(ep, gcs, mavlink.MAVLink_param_request_list_message(1, 1))
        params = [m for m in values if m.get_type() == "PARAM_VALUE"]
        n = params[0].param_count
        assert n == len(params) >= 40
        assert sorted(m.param_index for m in params) == list(range(n))
        by_name = {m.param_id: m for m in params}
        px4_defaults = {"MPC_LAND_SPEED": 0.7, "MC_ROLL_P": 6.5, "MC_PITCH_P": 6.5,
                        "MC_YAW_P": 2.8, "MPC_XY_P": 0.95, "MPC_Z_P": 1.0,
                        "MPC_TILTMAX_AIR": 45.0, "LNDMC_TRIG_TIME": 1.0,
                        "COM_DISARM_LAND": 2.0, "MC_ROLLRATE_P": 0.15, "MC_YAWRATE_P": 0.2,
                        "MPC_THR_MIN": 0.12, "MPC_Z_VEL_MAX_DN": 1.5}
        for name, value in px4_defaults.items():
            m = by_name[name]
            assert m.param_type == REAL32 and m.param_value == pytest.approx(value, rel=1e-6)
        # this stack's 0.5 s (PX4's default is 1 s), and Land (4) as an int32's bytes
        assert by_name["COM_OF_LOSS_T"].param_value == pytest.approx(0.5)
        act = by_name["COM_OBL_RC_ACT"]
        assert act.param_type == INT32 and _as_int(act.param_value) == 4

        # a read by name, then by index
        read = _exchange(ep, gcs, mavlink.MAVLink_param_request_read_message(
            1, 1, b"MPC_LAND_SPEED", -1))
        assert [(m.param_id, m.param_index) for m in read] == \
            [("MPC_LAND_SPEED", by_name["MPC_LAND_SPEED"].param_index)]
        read = _exchange(ep, gcs, mavlink.MAVLink_param_request_read_message(1, 1, b"", 3))
        assert [m.param_index for m in read] == [3]
        assert _exchange(ep, gcs, mavlink.MAVLink_param_request_read_message(
            1, 1, b"NOT_A_PARAM", -1)) == []

        # a set: the new value back, on the ground station's link and on the onboard one
        onboard = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        onboard.bind(("127.0.0.1", 0))
        onboard.settimeout(0.5)
        ep.peer = onboard.getsockname()
        got = _exchange(ep, gcs, mavlink.MAVLink_param_set_message(
            1, 1, b"MPC_LAND_SPEED", 1.2, REAL32))
        assert [(m.param_id, m.param_value) for m in got] == [("MPC_LAND_SPEED",
                                                                pytest.approx(1.2))]
        told = [FrameDecoder().decode(f.data) for f in frames_in(onboard.recv(65535))]
        assert any(m.get_type() == "PARAM_VALUE" and m.param_id == "MPC_LAND_SPEED"
                   for m in told)
        onboard.close()
        assert ep.parameters.px4.land_speed_mps == pytest.approx(1.2)
        # refused: out of PX4's range, the wrong type, an action not flown here (3, Return);
        # the value in force comes back each time
        for msg in (mavlink.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", -1.0, REAL32),
                    mavlink.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 2.0, INT32),
                    mavlink.MAVLink_param_set_message(1, 1, b"COM_OBL_RC_ACT", _bits(3),
                                                      INT32)):
            got = _exchange(ep, gcs, msg)
            assert len(got) == 1 and got[0].param_id == msg.param_id
        assert ep.parameters.offboard_timeout_s == 0.5
        assert ep.parameters.offboard_loss_action == "land"
        assert ep.status.counters["param_refused"] == 3
        got = _exchange(ep, gcs, mavlink.MAVLink_param_set_message(
            1, 1, b"COM_OBL_RC_ACT", _bits(6), INT32))
        assert _as_int(got[0].param_value) == 6
        assert ep.parameters.offboard_loss_action == "terminate"
    finally:
        ep.close()
        gcs.close()


def test_a_set_com_of_loss_t_moves_the_failsafe_and_the_units_own_flight_takes_its_gains(
        ) -> None:
    """Offboard with the last command at 0 s: with PX4's 0.5 s the failsafe starts after
    0.5 s; set to 1.5 s it has not started at 1.4 s and has at 1.6 s. A set gain reaches the
    unit's own flight controllers (`on_parameters`)."""
    gcs = _Client()
    ep = _unit(gcs)
    configured = []
    ep.on_parameters = configured.append
    try:
        _exchange(ep, gcs, mavlink.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 1.5,
                                                             REAL32))
        assert ep.timeout_s == 1.5 and configured == [ep.parameters]
        st, own = ep.status, _Own()
        st.armed, st.main_mode = True, 6
        st.controls, st.last_command_sim_s, st.offboard_since_s = (0.5,) * 4, 0.0, 0.0
        assert ep.motor_commands(1.4, own) == (0.5,) * 4 and not st.failsafe
        assert ep.motor_commands(1.6, own) == (0.3,) * 4 and st.failsafe
        assert own.started_at == 1.6
        # the ground station hears the failsafe (heartbeat in Land, and PX4's text)
        ep.flush()
        heard = gcs.receive()
        assert any(m.get_type() == "STATUSTEXT" and "Failsafe" in m.text for m in heard)
        assert any(m.get_type() == "HEARTBEAT" and m.custom_mode == (6 << 24 | 4 << 16)
                   for m in heard)  # PX4: AUTO (4), its LAND sub-mode (6)
        _exchange(ep, gcs, mavlink.MAVLink_param_set_message(1, 1, b"MC_ROLL_P", 5.0, REAL32))
        assert configured[-1].px4.roll_p == 5.0 and configured[-1].px4.pitch_p == 6.5
    finally:
        ep.close()
        gcs.close()


def test_the_ground_stations_link_answers_what_qgroundcontrol_asks_and_refuses_motors(
        ) -> None:
    gcs = _Client()
    ep = _unit(gcs)
    try:
        for mission_type in (0, 1, 2):  # mission, fence, rally: none
            got = _exchange(ep, gcs, mavlink.MAVLink_mission_request_list_message(
                1, 1, mission_type))
            assert [(m.get_type(), m.count, m.mission_type, m.target_system) for m in got] == \
                [("MISSION_COUNT", 0, mission_type, GCS_SYSTEM)]
        got = _exchange(ep, gcs, mavlink.MAVLink_command_long_message(
            1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0))
        version = [m for m in got if m.get_type() == "AUTOPILOT_VERSION"]
        assert version and version[0].capabilities & \
            mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
        got = _exchange(ep, gcs, mavlink.MAVLink_command_long_message(
            1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
        assert [m.result for m in got if m.get_type() == "COMMAND_ACK"] == \
            [mavlink.MAV_RESULT_ACCEPTED]
        assert ep.status.armed
        _exchange(ep, gcs, mavlink.MAVLink_set_actuator_control_target_message(
            0, 0, 1, 1, [0.9, 0.9, 0.9, 0.9, 0, 0, 0, 0]))
        assert ep.status.controls == (0.0,) * 4
        assert ep.status.counters["refused_gcs_motor_command"] == 1
        kinds = {m.get_type(): m for m in ep.status_messages()}
        assert set(kinds) == {"SYS_STATUS", "EXTENDED_SYS_STATE", "BATTERY_STATUS"}
        assert kinds["EXTENDED_SYS_STATE"].landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
        assert kinds["SYS_STATUS"].voltage_battery == 16800  # a full 4S pack at rest
    finally:
        ep.close()
        gcs.close()


def test_the_battery_sags_by_ohms_law_and_counts_its_charge() -> None:
    """4S, 60 mOhm, 80 % drive: 200 W of shaft power is 250 W from the pack. Its terminal
    voltage V and current I satisfy V = E - I R and I V = 250 W (E = 16.8 V full: V = 15.85 V,
    I = 15.77 A by hand); a minute of it uses I * 60 / 3.6 mAh."""
    b = Battery(BatteryModel())
    assert b.voltage_v == pytest.approx(16.8) and b.remaining == 1.0
    b.draw(200.0, 1e-9)
    e = 16.8
    assert b.voltage_v == pytest.approx(e - b.current_a * 0.06, rel=1e-9)
    assert b.current_a * b.voltage_v == pytest.approx(250.0, rel=1e-9)
    assert b.voltage_v == pytest.approx(15.854, abs=1e-3)
    assert b.current_a == pytest.approx(15.77, abs=1e-2)
    used = 0.0
    for _ in range(600):
        used += b.current_a * 0.1 / 3.6
        b.draw(200.0, 0.1)
    assert b.used_mah == pytest.approx(used + b.current_a * 1e-9 / 3.6, rel=1e-3)
    assert b.used_mah == pytest.approx(15.77 * 60 / 3.6, rel=0.01)
    assert b.voltage_v < 15.854  # the open-circuit voltage fell with the charge used
    # shaft power: drag torque c_z F times speed, summed
    assert shaft_power_w([2.0, 3.0], [100.0, -200.0], 0.01) == pytest.approx(2.0 + 6.0)


def _sim(port_base: int, gcs_port: int, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "flightstack.cli", "sim", "1", "--base-port", str(port_base),
         "--sim-port", str(port_base + 40), "--mocap-port", str(port_base - 10),
         "--profile", "ideal", "--gcs", str(gcs_port), *extra],
        cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        start_new_session=True, env=dict(os.environ, MARS_SIGNING_KEY=""))


def _until(gcs: _Client, what, timeout_s: float) -> list[mavlink.MAVLink_message]:
    seen: list[mavlink.MAVLink_message] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        seen += gcs.receive()
        if what(seen):
            return seen
    raise AssertionError(f"not within {timeout_s} s: {[m.get_type() for m in seen][-20:]}")


def test_mars_sim_serves_a_ground_station_and_a_set_offboard_loss_time_is_flown() -> None:
    """`mars sim --gcs PORT`: the unit's heartbeat comes to the ground station's port, the
    parameter list downloads, COM_OF_LOSS_T is set to 1.2 s there; then a follower's part on
    the onboard link (arm, offboard, motor commands, silence): the failsafe's STATUSTEXT comes
    1.2 s of the simulator's time (its SYSTEM_TIME) after the last command, not PX4's 0.5."""
    base = free_udp_base(60, lo=21000, hi=60000) + 20
    gcs = _Client()
    sim = _sim(base, gcs.port)
    onboard = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        onboard.bind(("127.0.0.1", base))
        onboard.settimeout(0.05)
        beats = _until(gcs, lambda s: any(m.get_type() == "HEARTBEAT" for m in s), 30.0)
        hb = next(m for m in beats if m.get_type() == "HEARTBEAT")
        assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4 and hb.get_srcSystem() == 1
        gcs.send(mavlink.MAVLink_param_request_list_message(1, 1))
        got = _until(gcs, lambda s: {m.param_index for m in s if m.get_type() == "PARAM_VALUE"}
                     == set(range(len(ParameterSet(0.5, "land")))), 5.0)
        assert any(m.get_type() == "PARAM_VALUE" and m.param_id == "COM_OF_LOSS_T"
                   and m.param_value == pytest.approx(0.5) for m in got)
        gcs.send(mavlink.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 1.2, REAL32))
        _until(gcs, lambda s: any(m.get_type() == "PARAM_VALUE" and m.param_id ==
                                  "COM_OF_LOSS_T" and m.param_value == pytest.approx(1.2)
                                  for m in s), 5.0)
        # the follower's part, unsigned (the simulator has no key here)
        mav = new_encoder(250, 191)
        sim_addr = ("127.0.0.1", base + 40)
        for cmd, p1, p2 in ((mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, 0),
                            (mavlink.MAV_CMD_DO_SET_MODE, 1, 6)):
            onboard.sendto(mavlink.MAVLink_command_long_message(
                1, 1, cmd, 0, p1, p2, 0, 0, 0, 0, 0).pack(mav), sim_addr)
            time.sleep(0.1)
        # 1 s of idle-thrust commands at about 100 Hz, the simulator's clock read all the
        # while from its ODOMETRY on the onboard link (every period with the ideal plant)
        onboard.setblocking(False)
        decoder = FrameDecoder()
        sim_now_s = None
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            while True:
                try:
                    data = onboard.recv(65535)
                except BlockingIOError:
                    break
                for frame in frames_in(data):
                    m = decoder.decode(frame.data)
                    if m is not None and m.get_type() == "ODOMETRY":
                        sim_now_s = m.time_usec * 1e-6
            onboard.sendto(mavlink.MAVLink_set_actuator_control_target_message(
                0, 0, 1, 1, [0.05] * 4 + [0.0] * 4).pack(mav), sim_addr)
            time.sleep(0.01)
        # the last command reached the simulator at or after this time of its own
        last_cmd_sim_s = sim_now_s
        assert last_cmd_sim_s is not None
        seen = _until(gcs, lambda s: any(m.get_type() == "STATUSTEXT" for m in s), 5.0)
        k = next(i for i, m in enumerate(seen) if m.get_type() == "STATUSTEXT")
        assert "Failsafe" in seen[k].text
        # the simulator's time of the failsafe: the next ATTITUDE_QUATERNION's (10 Hz here)
        seen = seen[k:] + _until(gcs, lambda s: any(
            m.get_type() == "ATTITUDE_QUATERNION" for m in seen[k:] + s), 2.0)
        t_failsafe_s = next(m for m in seen if m.get_type() == "ATTITUDE_QUATERNION"
                            ).time_boot_ms * 1e-3
        # 1.2 s after the last command's arrival (itself at most a 10 ms round of this loop
        # after the clock read), read to the ground link's 0.1 s of attitude, and a period
        assert 1.2 <= t_failsafe_s - last_cmd_sim_s <= 1.2 + 0.01 + 0.1 + 0.002
    finally:
        onboard.close()
        gcs.close()
        if sim.poll() is None:
            os.killpg(sim.pid, signal.SIGTERM)
        try:
            sim.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(sim.pid, signal.SIGKILL)
            sim.wait()


def test_mars_fly_gives_each_unit_a_ground_station_link_and_a_set_loss_time_is_flown(
        tmp_path) -> None:
    """`mars fly --gcs PORT` (lockstep, 2x1): both units' heartbeats come to one ground
    station, each unit's whole parameter list downloads, and COM_OF_LOSS_T set to 1.0 s on
    unit 2 before its follower dies at 8 s puts that unit's failsafe 1.0 s later, at 9.0 s of
    the simulator's time (its default, 0.5 s, would be at 8.5 s)."""
    import threading

    from tests.conftest import run_mars

    gcs = _Client()
    seen: list[tuple[float, mavlink.MAVLink_message]] = []
    peers: dict[int, tuple[str, int]] = {}
    stop = threading.Event()

    def listen() -> None:
        while not stop.is_set():
            try:
                data, addr = gcs.sock.recvfrom(65535)
            except TimeoutError:
                continue
            for frame in frames_in(data):
                m = gcs.decoder.decode(frame.data)
                if m is None:
                    continue
                seen.append((time.monotonic(), m))
                sid = m.get_srcSystem()
                if m.get_type() == "HEARTBEAT" and sid not in peers:
                    peers[sid] = addr
                    gcs.peer = addr
                    gcs.send(mavlink.MAVLink_param_request_list_message(sid, 1))
                    if sid == 2:
                        gcs.send(mavlink.MAVLink_param_set_message(
                            2, 1, b"COM_OF_LOSS_T", 1.0, REAL32))

    listener = threading.Thread(target=listen, daemon=True)
    listener.start()
    try:
        base = free_udp_base(170, lo=21000, hi=60000) + 20
        r = run_mars("fly", "2x1", "--lockstep", "--laps", "0.5", "--base-port", str(base),
                     "--gcs", str(gcs.port), "--fault", "follower-kill@8:1",
                     "--log", str(tmp_path / "f.rrd"), "--json", timeout_s=240)
    finally:
        stop.set()
        listener.join(timeout=5)
        gcs.close()
    assert r.returncode == 1, r.stderr[-3000:]  # landed early: a unit was lost
    msgs = [m for _, m in seen]
    assert set(peers) == {1, 2}
    n = len(ParameterSet(0.5, "land"))
    for sid in (1, 2):
        assert {m.param_index for m in msgs if m.get_type() == "PARAM_VALUE"
                and m.get_srcSystem() == sid} == set(range(n))
    assert any(m.get_type() == "PARAM_VALUE" and m.get_srcSystem() == 2 and
               m.param_id == "COM_OF_LOSS_T" and m.param_value == pytest.approx(1.0)
               for m in msgs)
    k = next(i for i, m in enumerate(msgs) if m.get_type() == "STATUSTEXT"
             and m.get_srcSystem() == 2 and "Failsafe" in m.text)
    t_att_s = next(m.time_boot_ms * 1e-3 for m in msgs[k:]
                   if m.get_type() == "ATTITUDE_QUATERNION" and m.get_srcSystem() == 2)
    # the failsafe 1.0 s after the last command (just before 8 s), read to the ground link's
    # 0.1 s of attitude
    assert 9.0 - 0.01 <= t_att_s <= 9.0 + 0.1 + 0.01, t_att_s
    assert not any(m.get_type() == "STATUSTEXT" and m.get_srcSystem() == 1
                   and "Failsafe" in m.text for m in msgs)
    _judge_ulog(json.loads(r.stdout), tmp_path)


ULOG_TOPICS = {"vehicle_status", "vehicle_attitude", "vehicle_local_position",
               "vehicle_angular_velocity", "sensor_combined", "actuator_motors",
               "actuator_outputs", "offboard_control_mode", "vehicle_land_detected",
               "failsafe_flags"}


def _judge_ulog(summary: dict, folder) -> None:
    """Each unit's `.ulg`, read by pyulog (PX4's own reader): the topics, time running
    forward, the parameters in the header and the one set in flight, the failsafe's message
    for the lost unit, its navigation state Land, and the attitude the simulator's truth had
    at the same instants (to 1e-5 deg: the log holds float32, whose step near 1 is 6e-8, 3e-6 deg
    of angle a component; measured 1.5e-6 deg)."""
    import numpy as np
    from pyulog import ULog

    from flightstack.model.rotations import euler_from_quat
    from flightstack.records.tables import read_series

    assert [Path(p).name for p in summary["ulogs"]] == ["f-unit0.ulg", "f-unit1.ulg"]
    truth = {x.entity: x for x in read_series([summary["truth_log"]])[0]}
    t_truth = np.round(truth["/truth/attitude/roll"].time_s * 1e6).astype(np.int64)
    defaults = ParameterSet(0.5, "land")
    bin_dir = Path(sys.executable).parent  # pyulog's command-line tools
    info = subprocess.run([str(bin_dir / "ulog_info"), summary["ulogs"][1]], capture_output=True,
                          text=True, timeout=60)
    assert info.returncode == 0 and "vehicle_attitude" in info.stdout, info.stderr
    csv = subprocess.run([str(bin_dir / "ulog2csv"), "-o", str(folder), summary["ulogs"][1]],
                         capture_output=True, text=True, timeout=60)
    assert csv.returncode == 0, csv.stderr
    assert {p.name for p in Path(folder).glob("f-unit1_*_0.csv")} == \
        {f"f-unit1_{t}_0.csv" for t in ULOG_TOPICS}
    for unit, path in enumerate(summary["ulogs"]):
        log = ULog(path)
        assert {d.name for d in log.data_list} == ULOG_TOPICS
        for d in log.data_list:
            assert np.all(np.diff(d.data["timestamp"].astype(np.int64)) >= 0), d.name
        for p in PARAMETERS:
            assert log.initial_parameters[p.name] == pytest.approx(defaults.value(p.name))
        texts = [(m.timestamp * 1e-6, m.message) for m in log.logged_messages]
        status = log.get_dataset("vehicle_status").data
        if unit == 1:
            assert [(n, v) for _, n, v in log.changed_parameters] == \
                [("COM_OF_LOSS_T", pytest.approx(1.0))]
            t_fs = next(t for t, m in texts if m.startswith("Failsafe: offboard lost"))
            assert 9.0 <= t_fs <= 9.0 + 0.004, texts  # 1.0 s after the last command
            assert 18 in status["nav_state"] and status["failsafe"].any()  # AUTO_LAND
        else:
            assert texts == [] and not status["failsafe"].any()
        att = log.get_dataset("vehicle_attitude").data
        q = np.column_stack([att[f"q[{k}]"] for k in range(4)])
        t_log = att["timestamp"].astype(np.int64)
        both, in_log, in_truth = np.intersect1d(t_log, t_truth, return_indices=True)
        assert len(both) > 1000  # 10 s and more at 100 Hz
        ours = np.degrees(euler_from_quat(q[in_log].astype(float)))
        for k, axis in enumerate(("roll", "pitch", "yaw")):
            true = truth[f"/truth/attitude/{axis}"].columns["value"][in_truth]
            np.testing.assert_allclose(ours[:, k], true, atol=1e-5)
