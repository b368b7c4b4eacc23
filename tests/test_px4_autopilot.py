"""The simulated unit's own PX4 in failsafe (`sim_bridge.px4_autopilot`): its mixer against PX4's
normalisation by hand, and its Land, Hold and Terminate flown on the simulator's physics against
PX4's parameters (MPC_LAND_SPEED, the land detector's times)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightstack.model.config import QUAD_X_SPIN, load_config
from flightstack.model.geometry import effectiveness_matrix
from flightstack.model.rotations import euler_from_quat
from sim_bridge.endpoint import UnitStatus
from sim_bridge.physics import AssemblyPhysics
from sim_bridge.px4_autopilot import Px4Autopilot, Px4Params, px4_mixer
from tests.conftest import FixedOwnFlight

pytestmark = pytest.mark.concurrent  # judges nothing on the wall clock

PERIOD_S = 0.002


def test_the_mixer_is_px4s_normalised_pseudo_inverse_for_the_units_quad_x() -> None:
    """Quad-X with every rotor the same distance from the centre: each rotor's roll and pitch
    entry is +-1/sqrt(2) (RMS 1/sqrt(2) over the two that act per sign), yaw +-1, thrust 1; and
    each input moves only its own axis (effectiveness times mixer is diagonal)."""
    cfg = load_config("1")
    mix = px4_mixer(cfg)
    assert np.allclose(np.abs(mix[:, :2]), 1 / math.sqrt(2))
    assert np.allclose(np.abs(mix[:, 2]), 1.0) and np.allclose(mix[:, 3], 1.0)
    b = effectiveness_matrix(np.asarray(cfg.unit.rotors_m), np.asarray(QUAD_X_SPIN) *
                             cfg.unit.c_z_m)[[1, 2, 3, 0]]
    product = b @ mix
    assert np.allclose(product - np.diag(np.diag(product)), 0.0, atol=1e-12)
    assert np.all(np.diag(product) > 0)  # each input turns the body its own way


def _fly(cfg_name: str, action: str, seconds: float, push_mps=(0.0, 0.0, 0.0)):
    """A lone unit hovering at 1.5 m hands over to its own PX4 (with an initial velocity);
    per period: time, the unit's state, and the autopilot."""
    cfg = load_config(cfg_name)
    ph = AssemblyPhysics(cfg)
    ph.reset((0.0, 0.0, -1.5), 0.0)
    ph.set_commands(ph.hover_commands())
    ph.set_state(slice(7, 10), np.asarray(push_mps, dtype=float))
    ap = Px4Autopilot(cfg, lambda: ph.unit_states[0], action)
    ap.start(ph.t_s)
    substeps = round(PERIOD_S / ph.params.dt_s)
    rows = []
    for _ in range(round(seconds / PERIOD_S)):
        ph.set_commands(np.asarray(ap.commands(ph.t_s)))
        for _ in range(substeps):
            ph.step()
        rows.append((ph.t_s, ph.unit_states[0].copy(), ap.landed, ap.disarm))
    return rows, ap


def test_land_descends_at_the_land_speed_and_the_land_detector_disarms() -> None:
    """MPC_LAND_SPEED 0.7 m/s: measured 0.71-0.74 m/s through the descent (the velocity loop's
    P and I overshoot a little), the position held within a millimetre; on the ground the
    collective winds down to the land detector's low-thrust level, then LNDMC_TRIG_TIME (1 s)
    to "landed" and COM_DISARM_LAND (2 s) more to disarm; disarmed, the motors are off."""
    rows, ap = _fly("1", "land", 10.0)
    t = np.array([r[0] for r in rows])
    x = np.array([r[1] for r in rows])
    descending = (t > 0.6) & (x[:, 2] < -0.4)
    assert x[descending, 9] == pytest.approx(0.7, abs=0.06)
    assert np.abs(x[:, 0:2]).max() < 1e-3
    touchdown = t[np.argmax(x[:, 2] > -0.11)]  # the gear's settled height is ~0.10 m
    landed_at = t[np.argmax([r[2] for r in rows])]
    disarm_at = t[np.argmax([r[3] for r in rows])]
    assert landed_at - touchdown >= Px4Params().land_trig_time_s
    assert disarm_at - landed_at == pytest.approx(Px4Params().disarm_land_s, abs=PERIOD_S)
    assert disarm_at - touchdown < 6.0  # measured 4.6 s
    assert ap.commands(t[-1] + PERIOD_S) == (0.0, 0.0, 0.0, 0.0)


def test_hold_brings_a_pushed_unit_back_and_keeps_its_height() -> None:
    """Pushed at 1 m/s east, Hold (position P 0.95 /s, velocity PID) stops it, returns it to
    where the failsafe began and holds the height (measured: 3.0 cm off after 8 s, the height
    within 4.9 cm; bounds 5 and 10 cm), never tilted beyond
    MPC_TILTMAX_AIR, and never landed."""
    rows, _ = _fly("1", "hold", 8.0, push_mps=(0.0, 1.0, 0.0))
    x = np.array([r[1] for r in rows])
    assert x[:, 1].max() > 0.2  # it was carried away first
    assert np.linalg.norm(x[-1, 0:3] - (0.0, 0.0, -1.5)) < 0.05
    assert np.abs(x[:, 2] + 1.5).max() < 0.1
    tilt = [math.degrees(math.acos(min(1.0, math.cos(r) * math.cos(p))))
            for r, p, _ in (euler_from_quat(q) for q in x[:, 3:7])]
    assert max(tilt) <= Px4Params().tilt_max_deg
    assert not any(r[2] for r in rows)


def test_terminate_stops_the_motors_at_once() -> None:
    cfg = load_config("1")
    ap = Px4Autopilot(cfg, lambda: np.r_[0, 0, -1.5, 1, 0, 0, 0, np.zeros(6)], "terminate")
    ap.start(0.0)
    assert ap.commands(0.002) == (0.0, 0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="offboard-loss action"):
        Px4Autopilot(cfg, lambda: np.zeros(13), "return")


def test_the_vehicle_hands_its_motors_to_its_own_flight_and_disarms_on_its_verdict() -> None:
    """Offboard silent past COM_OF_LOSS_T: the own flight starts then and commands the
    motors; when its land detector says disarm, the unit disarms (and stays so)."""
    st, own = UnitStatus(), FixedOwnFlight(0.3)
    st.armed, st.main_mode = True, 6
    st.controls, st.last_command_sim_s, st.offboard_since_s = (0.5,) * 4, 0.0, 0.0
    assert st.autopilot(0.4, 0.5, own) is None and st.outputs(0.4, own) == (0.5,) * 4
    assert st.autopilot(0.6, 0.5, own) == "failsafe_entered" and own.started_at == [0.6]
    assert st.outputs(0.6, own) == (0.3,) * 4
    own.disarm = True
    assert st.autopilot(5.0, 0.5, own) == "landed_disarmed"
    assert not st.armed and st.outputs(5.0, own) == (0.0,) * 4
    assert st.autopilot(5.1, 0.5, own) is None
