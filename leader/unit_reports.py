"""What the units say through their followers (signed, on the leader's link): gyro samples into
the estimator, their own attitude and height (what a landing without motion capture flies on),
rotor failures, and heartbeats (silent, back, applying our commands or not).

The frequent ones (gyros, attitude, height, heartbeats) are read straight from their frames'
fields; the gyro samples that came since the last period are fused once, as their mean at the
mean's noise (independent noise: the same correction as fusing each in turn)."""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from flightstack.control.estimation import StateEstimator
from flightstack.control.supervisor import blind_state
from flightstack.wire.mavlink_codec import field_index
from flightstack.wire.protocol import HIGHRES_IMU_GYRO, Frame, mavlink, parse_rotor_report
from leader.followers import Followers, FollowerView

GYRO_STALE_US = 4000  # a gyro sample further than this from now is not fused as "now"
_ATT = field_index(mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION)
_POS = field_index(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
_STATUS = field_index(mavlink.MAVLINK_MSG_ID_HEARTBEAT)["system_status"]


@dataclass
class UnitTelemetry:
    """What a unit's own autopilot reports through its follower (signed)."""

    q: np.ndarray | None = None
    rates: np.ndarray | None = None
    attitude_wall: float = -math.inf
    z_m: float | None = None  # at the unit (NED), its own estimate
    vz_mps: float | None = None
    position_wall: float = -math.inf


class UnitReports:
    """The followers' reports, taken one message at a time (`take`). ``changed``: a rotor failed
    or a unit came back since the effectiveness was last re-derived."""

    def __init__(self, followers: Followers, estimator: StateEstimator | None,
                 gyro_noise_rps: float, refused: Counter, say: Callable[[str], None],
                 now_us: Callable[[], int], sim_time_s: Callable[[], float]) -> None:
        self.followers = followers
        self.estimator = estimator
        self.gyro_noise_rps = gyro_noise_rps
        self.refused = refused
        self.say = say
        self.now_us = now_us
        self.sim_time_s = sim_time_s
        self.telemetry = [UnitTelemetry() for _ in followers.views]
        self.rotor_failures: dict[int, float] = {}  # rotor -> its believed force (N)
        self.rotor_events: list[dict[str, float]] = []
        self.gyro_counts = {"fused": 0, "stale": 0}
        self._gyro_sum = [0.0, 0.0, 0.0]  # the samples taken since the last `fuse_gyros`
        self._gyro_n = 0
        self.changed = False
        self.flying = False
        self._kept_disturbance: tuple[np.ndarray, np.ndarray] | None = None

    def take(self, f: FollowerView, frame: Frame) -> None:
        kind = frame.msg_id
        if kind == mavlink.MAVLINK_MSG_ID_DEBUG_FLOAT_ARRAY:
            if frame.msg is not None:
                self._rotor_report(f, frame.msg)
            return
        if kind not in (mavlink.MAVLINK_MSG_ID_HIGHRES_IMU,
                        mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                        mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                        mavlink.MAVLINK_MSG_ID_HEARTBEAT):
            return
        v = frame.fields()
        if v is None:
            self.refused["link_malformed"] += 1
            return
        if kind == mavlink.MAVLINK_MSG_ID_HIGHRES_IMU:
            self._gyro(int(v[0]), v[HIGHRES_IMU_GYRO])
            return
        tel = self.telemetry[f.index]
        if kind == mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            tel.q = np.array(v[_ATT["q1"]:_ATT["q4"] + 1])
            tel.rates = np.array(v[_ATT["rollspeed"]:_ATT["yawspeed"] + 1])
            tel.attitude_wall = time.monotonic()
        elif kind == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            tel.z_m, tel.vz_mps = float(v[_POS["z"]]), float(v[_POS["vz"]])
            tel.position_wall = time.monotonic()
        else:
            back = self.followers.heartbeat(f, v)
            self._obeying(f, v[_STATUS] != mavlink.MAV_STATE_CRITICAL)
            if back:
                self.say(f"follower of unit {f.index} (system id {f.system_id}) is back: its "
                         "rotors count again")
                self.changed = True

    def _rotor_report(self, f: FollowerView, msg) -> None:
        report = parse_rotor_report(msg)
        if report is None:
            self.refused["link_bad_report"] += 1
            return
        rotor = 4 * f.index + report.motor - 1
        if rotor not in self.rotor_failures:
            self.say(f"rotor {rotor} (unit {f.index} motor {report.motor}) failed, says its "
                     f"follower: at {100 * report.speed_fraction:.0f} % of top speed, "
                     "against its command")
            self.rotor_events.append({
                "rotor": rotor, "unit": f.index, "motor": report.motor,
                "detected_sim_s": report.time_usec * 1e-6,
                "acted_sim_s": self.sim_time_s(), "force_n": report.force_n})
        self.rotor_failures[rotor] = report.force_n
        self.changed = True

    def _gyro(self, time_usec: int, w: tuple[float, float, float]) -> None:
        """One unit's gyro sample, taken as of now (it left the unit well under a period ago)
        and fused with the others of this period by `fuse_gyros`; one of another instant than
        now (a follower that stalled) is dropped."""
        est = self.estimator
        if est is None or not est.initialised or not self.flying:
            return
        if not all(math.isfinite(c) for c in w):
            self.refused["gyro_not_finite"] += 1
            return
        if abs(self.now_us() - time_usec) > GYRO_STALE_US:
            self.gyro_counts["stale"] += 1
            return
        s = self._gyro_sum
        s[0] += w[0]
        s[1] += w[1]
        s[2] += w[2]
        self._gyro_n += 1

    def fuse_gyros(self) -> None:
        """The gyro samples taken since the last call into the estimator: their mean, at the
        noise of a mean of that many."""
        n = self._gyro_n
        if n == 0 or self.estimator is None:
            return
        s = self._gyro_sum
        self.estimator.correct_gyro(np.array(s) / n, self.gyro_noise_rps / math.sqrt(n))
        self.gyro_counts["fused"] += n
        s[0] = s[1] = s[2] = 0.0
        self._gyro_n = 0

    def _obeying(self, f: FollowerView, obeying: bool) -> None:
        """While a follower does not apply our commands, what the estimator learns as external
        force and torque is our own unapplied commands: the estimate from before is kept and
        put back once every follower obeys again."""
        if obeying == f.obeying:
            return
        est = self.estimator
        was_all = all(g.obeying for g in self.followers.views)
        f.obeying = obeying
        if not self.flying or est is None:
            return
        if was_all and not obeying:
            self._kept_disturbance = (est.lin[:, 2].copy(), est.att[:, 2].copy())
            self.say(f"follower of unit {f.index} is not applying commands: the disturbance "
                     "estimate is kept")
        elif obeying and all(g.obeying for g in self.followers.views) and \
                self._kept_disturbance is not None:
            est.lin[:, 2], est.att[:, 2] = self._kept_disturbance
            self._kept_disturbance = None
            self.say("every follower applies commands again: the disturbance estimate from "
                     "before is restored")

    def blind_state(self, x: np.ndarray) -> np.ndarray:
        """Without motion capture: `blind_state` on the units' own estimates (attitude and
        rates, height and sink rate), averaged over the reports fresher than 0.1 s."""
        now = time.monotonic()
        att = [u for u in self.telemetry if now - u.attitude_wall < 0.1]
        pos = [u for u in self.telemetry if now - u.position_wall < 0.1]
        return blind_state(
            self.estimator, x,
            np.mean([u.q for u in att], axis=0) if att else None,
            np.mean([u.rates for u in att], axis=0) if att else None,
            float(np.mean([u.z_m for u in pos])) if pos else None,
            float(np.mean([u.vz_mps for u in pos])) if pos else None)
