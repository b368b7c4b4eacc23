"""State estimation for the leader: delayed, noisy motion capture and gyros to the full state.

Two small Kalman filters run at the control rate, each one model shared by the three axes (so one
covariance serves all three):

* translation, per world axis ``[p, v, d]``: ``d`` is an unknown acceleration (the external
  force over the believed mass: drag, wind, a payload, a thrust error); the known input is the
  thrust the rotors are believed to produce along the estimated attitude, plus gravity;
* rotation, an error-state filter per body axis ``[theta, w, d_alpha, b_gyro]`` around a nominal
  quaternion: ``d_alpha`` is an unknown angular acceleration (torque from a centre-of-mass offset,
  rotor mismatch, drag), ``b_gyro`` the gyros' bias; the known input is the believed moment.

Latency: a motion-capture sample of time ``t_m`` is compared with the estimate *stored* for
``t_m`` (a short history), and its gain uses the measurement row of the delayed state,
``H = [1, -D, D^2 / 2, ...]`` with ``D = t_now - t_m``; the correction lands on the present state
and is carried back into the stored history, so the output is the present, not the past. A gate
refuses samples whose normalised innovation is implausible (a chi-square bound on three axes) or
whose time is not within ``time_tolerance_s`` of the expected one. `health` says how long since
the last accepted sample and how many were refused.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from flightstack.config import GRAVITY_MPS2
from flightstack.rotations import (
    cross3,
    quat_conjugate,
    quat_from_rotvec,
    quat_multiply,
    rotation_matrix,
    rotvec_from_quat,
)


@dataclass(frozen=True)
class EstimatorSettings:
    """Noise model and gates. Spectral densities are per square root of hertz."""

    latency_s: float = 0.008  # nominal motion-capture latency (the gate's expected time)
    position_noise_m: float = 5e-4  # per sample, per axis
    attitude_noise_rad: float = math.radians(0.2)
    gyro_noise_rps: float = 0.004  # per sample, per axis (one averaged gyro)
    # process noise, tuned on the realistic plant (2x1, mismatch 2): lower is smoother control,
    # higher follows a changing disturbance (a turning drag force) faster
    accel_psd: float = 0.05  # unmodelled acceleration, m/s^2
    force_walk_psd: float = 1.5  # change of the disturbance acceleration, m/s^3
    ang_accel_psd: float = 0.2  # unmodelled angular acceleration, rad/s^2
    torque_walk_psd: float = 1.0  # change of the disturbance angular acceleration, rad/s^3
    gyro_bias_walk_psd: float = 1e-4  # rad/s^2
    gate_chi2: float = 40.0  # three-axis normalised innovation bound (p < 1e-8 for a true sample)
    reacquire_s: float = 0.1  # refused this long: the next sample is taken, uncertainty widened
    contact_scale: float = 10.0  # process noise multiplier while `contact` is set
    # physical limits of the estimate: beyond them the model, not the body, has run away
    max_speed_mps: float = 30.0
    max_rate_rps: float = 30.0
    max_disturbance_mps2: float = 2.0 * GRAVITY_MPS2
    max_disturbance_rps2: float = 200.0
    time_tolerance_s: float = 0.5
    history_s: float = 0.06  # must exceed the latency and its jitter


@dataclass(frozen=True)
class EstimatorHealth:
    """The estimator's own account of itself."""

    since_last_s: float  # since the last accepted motion-capture sample (inf before the first)
    accepted: int
    refused_gate: int  # innovation beyond the gate
    refused_time: int  # time stamp outside the tolerated window or the stored history
    nis_mean: float  # mean normalised innovation squared of accepted samples (3 on average)
    reacquired: int  # times the estimate was pulled back after ``reacquire_s`` of refusals


def _transition(dt: float, n: int) -> np.ndarray:
    """[value, rate, rate of rate (, constant)] integrated over ``dt``."""
    f = np.eye(n)
    f[0, 1], f[0, 2], f[1, 2] = dt, 0.5 * dt * dt, dt
    return f


def _process_noise(dt: float, n: int, q_acc: float, q_walk: float, q_bias: float = 0.0
                   ) -> np.ndarray:
    """Discrete noise of white acceleration ``q_acc`` on the rate and a random walk ``q_walk`` of
    the third state (constant-acceleration model), plus a bias walk."""
    q = np.zeros((n, n))
    a, w = q_acc**2, q_walk**2
    q[:2, :2] += a * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
    q[:3, :3] += w * np.array([[dt**5 / 20, dt**4 / 8, dt**3 / 6],
                               [dt**4 / 8, dt**3 / 3, dt**2 / 2],
                               [dt**3 / 6, dt**2 / 2, dt]])
    if n > 3:
        q[3, 3] = q_bias**2 * dt
    return q


class StateEstimator:
    """Full state ``[p, q, v, w]`` at the control rate, plus the external force and torque."""

    def __init__(self, mass_kg: float, inertia_kgm2: np.ndarray, period_s: float,
                 settings: EstimatorSettings | None = None,
                 gravity_mps2: float = GRAVITY_MPS2) -> None:
        self.s = settings or EstimatorSettings()
        self.mass_kg = mass_kg
        self.inertia = np.asarray(inertia_kgm2, dtype=float)
        self.inertia_inv = np.linalg.inv(self.inertia)
        self.period_s = period_s
        self.gravity = np.array([0.0, 0.0, gravity_mps2])
        s = self.s
        self._f3 = _transition(period_s, 3)
        self._f4 = _transition(period_s, 4)
        self._q3 = _process_noise(period_s, 3, s.accel_psd, s.force_walk_psd)
        self._q4 = _process_noise(period_s, 4, s.ang_accel_psd, s.torque_walk_psd,
                                  s.gyro_bias_walk_psd)
        self._b3 = np.array([0.5 * period_s**2, period_s, 0.0])
        self._q3c = self._q3 * s.contact_scale
        self._q4c = self._q4 * s.contact_scale
        self._lim_lin = np.array([np.inf, s.max_speed_mps, s.max_disturbance_mps2])
        self._lim_att = np.array([np.inf, s.max_rate_rps, s.max_disturbance_rps2, np.inf])
        n_hist = max(4, math.ceil(s.history_s / period_s) + 1)
        self._t_hist = np.full(n_hist, -np.inf)
        self._p_hist = np.zeros((n_hist, 3))
        self._q_hist = np.zeros((n_hist, 4))
        self._head = 0
        self.initialised = False
        self.t_s = 0.0
        self.lin = np.zeros((3, 3))  # rows: axes; columns: p, v, d
        self.att = np.zeros((3, 4))  # error state kept zero; columns: theta, w, d_alpha, b
        self.q = np.array([1.0, 0.0, 0.0, 0.0])
        self._prior_lin, self._prior_att = 4.0, 100.0  # disturbance variances at the start
        self.p_lin = np.zeros((3, 3))  # set by `initialise`
        self.p_att = np.zeros((4, 4))
        self._last_accept_s = -math.inf
        self._accepted = 0
        self._refused_gate = 0
        self._refused_time = 0
        self._nis_sum = 0.0
        self.reacquired = 0  # times the gate was overruled after ``reacquire_s`` of refusals
        # set near the ground at take-off and landing: contact forces and torques the model
        # lacks act, so the model is trusted less (process noise times ``contact_scale``)
        self.contact = False
        self.record_times = False  # keep the duration of every update (benchmarks)
        self.update_times_s: list[float] = []

    # -- output ---------------------------------------------------------------------------------

    def state(self) -> np.ndarray:
        """``[p, q, v, w]`` now (NED, FRD body rates)."""
        return np.concatenate([self.lin[:, 0], self.q, self.lin[:, 1], self.att[:, 1]])

    @property
    def disturbance_force_n(self) -> np.ndarray:
        """Estimated external force on the body (world frame)."""
        return self.mass_kg * self.lin[:, 2]

    @property
    def disturbance_torque_nm(self) -> np.ndarray:
        """Estimated external torque about the centroid (body frame)."""
        return self.inertia @ self.att[:, 2]

    @property
    def gyro_bias_rps(self) -> np.ndarray:
        return self.att[:, 3].copy()

    def health(self) -> EstimatorHealth:
        return EstimatorHealth(self.t_s - self._last_accept_s, self._accepted,
                               self._refused_gate, self._refused_time,
                               self._nis_sum / self._accepted if self._accepted else 0.0,
                               self.reacquired)

    # -- time update ----------------------------------------------------------------------------

    def initialise(self, t_s: float, position_m: np.ndarray, quaternion: np.ndarray,
                   velocity_mps: np.ndarray | None = None, rates_rps: np.ndarray | None = None,
                   disturbance_force_n: np.ndarray | None = None,
                   gyro_bias_rps: np.ndarray | None = None) -> None:
        """Start at a measured pose: at rest, or (a body formed in flight by docking or
        separation) moving as given, with a known external force and gyro bias."""
        self.t_s = t_s
        self.lin[:] = 0.0
        self.lin[:, 0] = position_m
        self.att[:] = 0.0
        if velocity_mps is not None:
            self.lin[:, 1] = velocity_mps
        if rates_rps is not None:
            self.att[:, 1] = rates_rps
        if disturbance_force_n is not None:
            self.lin[:, 2] = np.asarray(disturbance_force_n, dtype=float) / self.mass_kg
        if gyro_bias_rps is not None:
            self.att[:, 3] = gyro_bias_rps
        self.q = np.asarray(quaternion, dtype=float) / np.linalg.norm(quaternion)
        self.p_lin = np.diag([1e-4, 1.0, self._prior_lin])
        self.p_att = np.diag([1e-3, 1.0, self._prior_att, 1e-3])
        self._t_hist[:] = -np.inf
        self.initialised = True
        self._store()
        self._last_accept_s = t_s

    def predict(self, wrench: np.ndarray) -> None:
        """Advance one control period under the wrench ``[F, Mx, My, Mz]`` (assembly frame)
        believed to act on the body during it."""
        t0 = time.perf_counter()
        dt = self.period_s
        rot = rotation_matrix(self.q)
        acc = -rot[:, 2] * (wrench[0] / self.mass_kg) + self.gravity
        self.lin = self.lin @ self._f3.T + np.outer(acc, self._b3)
        self.p_lin = self._f3 @ self.p_lin @ self._f3.T + (self._q3c if self.contact else self._q3)
        w = self.att[:, 1]
        alpha = self.inertia_inv @ (np.asarray(wrench[1:4]) - cross3(w, self.inertia @ w)) \
            + self.att[:, 2]
        self.q = quat_multiply(self.q, quat_from_rotvec(w * dt + 0.5 * alpha * dt * dt))
        self.att[:, 1] = w + alpha * dt
        self._limit()
        self.p_att = self._f4 @ self.p_att @ self._f4.T + (self._q4c if self.contact else self._q4)
        self.t_s += dt
        self._store()
        if self.record_times:
            self.update_times_s.append(time.perf_counter() - t0)

    def _store(self) -> None:
        k = self._head = (self._head + 1) % self._t_hist.size
        self._t_hist[k] = self.t_s
        self._p_hist[k] = self.lin[:, 0]
        self._q_hist[k] = self.q

    def _stored_at(self, t_s: float) -> tuple[np.ndarray, np.ndarray] | None:
        """Stored position and attitude at ``t_s`` (linear / normalised-linear interpolation)."""
        order = np.argsort(self._t_hist)
        order = order[np.isfinite(self._t_hist[order])]
        times = self._t_hist[order]
        if times.size == 0 or t_s < times[0] - 1e-9 or t_s > times[-1] + 1e-9:
            return None
        j = min(max(int(np.searchsorted(times, t_s)), 1), times.size - 1)
        if times.size == 1:
            return self._p_hist[order[0]].copy(), self._q_hist[order[0]].copy()
        a, b = order[j - 1], order[j]
        span = self._t_hist[b] - self._t_hist[a]
        w = 0.0 if span <= 0 else min(1.0, max(0.0, (t_s - self._t_hist[a]) / span))
        p = (1 - w) * self._p_hist[a] + w * self._p_hist[b]
        qa, qb = self._q_hist[a], self._q_hist[b]
        if qa @ qb < 0:
            qb = -qb
        q = (1 - w) * qa + w * qb
        return p, q / np.linalg.norm(q)

    # -- measurement updates --------------------------------------------------------------------

    def correct_pose(self, t_meas_s: float, position_m: np.ndarray,
                     quaternion: np.ndarray) -> bool:
        """Fuse one motion-capture sample taken at ``t_meas_s``; False when refused."""
        t0 = time.perf_counter()
        accepted = self._correct_pose(t_meas_s, position_m, quaternion)
        if self.record_times:
            self.update_times_s.append(time.perf_counter() - t0)
        return accepted

    def _correct_pose(self, t_meas_s: float, position_m: np.ndarray,
                      quaternion: np.ndarray) -> bool:
        position_m = np.asarray(position_m, dtype=float)
        quaternion = np.asarray(quaternion, dtype=float)
        if not (np.all(np.isfinite(position_m)) and np.all(np.isfinite(quaternion))
                and np.linalg.norm(quaternion) > 0.5):
            self._refused_gate += 1
            return False
        if not self.initialised:
            self.initialise(t_meas_s, position_m, quaternion)
            self._accepted += 1
            return True
        s = self.s
        lag = self.t_s - t_meas_s
        if abs(lag - s.latency_s) > s.time_tolerance_s:
            self._refused_time += 1
            return False
        stored = self._stored_at(t_meas_s)
        if stored is None:
            self._refused_time += 1
            return False
        p_then, q_then = stored
        lag = max(0.0, lag)
        y_lin = position_m - p_then
        q_rel = quat_multiply(quat_conjugate(q_then), quaternion)
        y_att = rotvec_from_quat(q_rel)
        h3 = np.array([1.0, -lag, 0.5 * lag * lag])
        h4 = np.array([1.0, -lag, 0.5 * lag * lag, 0.0])
        ph3 = self.p_lin @ h3
        ph4 = self.p_att @ h4
        s_lin = float(h3 @ ph3) + s.position_noise_m**2
        s_att = float(h4 @ ph4) + s.attitude_noise_rad**2
        nis = float(y_lin @ y_lin) / s_lin + float(y_att @ y_att) / s_att
        if nis > 2.0 * s.gate_chi2:
            if self.t_s - self._last_accept_s <= s.reacquire_s:
                self._refused_gate += 1
                return False
            # lost: the model has drifted from the measurements (a knock, a contact the model
            # lacks). Widen position and attitude (and their rates) to the innovation and fuse.
            self.reacquired += 1
            self.p_lin[0, 0] += float(y_lin @ y_lin) / 3
            self.p_att[0, 0] += float(y_att @ y_att) / 3
            ph3 = self.p_lin @ h3
            ph4 = self.p_att @ h4
            s_lin = float(h3 @ ph3) + s.position_noise_m**2
            s_att = float(h4 @ ph4) + s.attitude_noise_rad**2
            nis = 2.0 * s.gate_chi2
        k3 = ph3 / s_lin
        k4 = ph4 / s_att
        d_lin = np.outer(y_lin, k3)
        d_att = np.outer(y_att, k4)
        self.p_lin = self.p_lin - np.outer(k3, ph3)
        self.p_att = self.p_att - np.outer(k4, ph4)
        self._apply(d_lin, d_att)
        self._accepted += 1
        self._nis_sum += nis / 2.0
        self._last_accept_s = self.t_s
        return True

    @property
    def horizontal_disturbance_mps2(self) -> np.ndarray:
        """The horizontal external force per unit mass (world frame), a copy."""
        return self.lin[0:2, 2].copy()

    def hold_horizontal_disturbance(self, accel_mps2: np.ndarray) -> None:
        """Put the horizontal external force back to a value known to hold: a push the leader
        knows to be short (a separation's repulsion) is then flown as the motion it causes
        instead of being learned as a steady force that outlasts it."""
        self.lin[0:2, 2] = np.asarray(accel_mps2, dtype=float)

    def forget_horizontal_disturbance(self) -> None:
        """Drop the horizontal external force: without position measurements it cannot be
        tracked, and most of it is drag that changes with the speed (it would push a braking
        body on). The vertical part (weight and thrust errors) stays."""
        self.lin[0:2, 2] = 0.0

    def correct_attitude(self, quaternion: np.ndarray, noise_rad: float = 0.01) -> bool:
        """Fuse an attitude taken now (the units' own attitude estimates, when motion capture
        is lost); position and velocity are left to the model. False when refused."""
        q = np.asarray(quaternion, dtype=float)
        if not self.initialised or not np.all(np.isfinite(q)) or np.linalg.norm(q) < 0.5:
            return False
        y = rotvec_from_quat(quat_multiply(quat_conjugate(self.q), q / np.linalg.norm(q)))
        self._correct_rotation_now(y, np.array([1.0, 0.0, 0.0, 0.0]), noise_rad**2)
        return True

    def correct_gyro(self, rates_rps: np.ndarray, noise_rps: float | None = None) -> None:
        """Fuse one body-rate sample of the gyros (taken now)."""
        t0 = time.perf_counter()
        z = np.asarray(rates_rps, dtype=float)
        if not np.all(np.isfinite(z)):
            return
        r = (noise_rps if noise_rps is not None else self.s.gyro_noise_rps) ** 2
        self._correct_rotation_now(z - (self.att[:, 1] + self.att[:, 3]),
                                   np.array([0.0, 1.0, 0.0, 1.0]), r)
        if self.record_times:
            self.update_times_s.append(time.perf_counter() - t0)

    def _correct_rotation_now(self, y: np.ndarray, h: np.ndarray, r: float) -> None:
        """One rotation-filter update with innovation ``y`` (per axis), row ``h`` and noise
        variance ``r``, on the present state only: such a sample barely moves the attitude, and
        carrying each one back into the history would cost more than the rest of the update."""
        ph = self.p_att @ h
        k = ph / (float(h @ ph) + r)
        self.p_att = self.p_att - np.outer(k, ph)
        d = np.outer(y, k)
        self.att[:, 1:] += d[:, 1:]
        self._limit()
        self.q = quat_multiply(self.q, quat_from_rotvec(d[:, 0]))
        self.q /= np.linalg.norm(self.q)

    def _limit(self) -> None:
        s = self.s
        if (np.abs(self.lin) <= self._lim_lin).all() and (np.abs(self.att) <= self._lim_att).all():
            return
        np.clip(self.lin[:, 1], -s.max_speed_mps, s.max_speed_mps, out=self.lin[:, 1])
        np.clip(self.lin[:, 2], -s.max_disturbance_mps2, s.max_disturbance_mps2,
                out=self.lin[:, 2])
        np.clip(self.att[:, 1], -s.max_rate_rps, s.max_rate_rps, out=self.att[:, 1])
        np.clip(self.att[:, 2], -s.max_disturbance_rps2, s.max_disturbance_rps2,
                out=self.att[:, 2])

    def _apply(self, d_lin: np.ndarray, d_att: np.ndarray) -> None:
        """Add a correction to the present state and carry it back into the stored history."""
        self.lin += d_lin
        self.att[:, 1:] += d_att[:, 1:]
        self._limit()
        self.q = quat_multiply(self.q, quat_from_rotvec(d_att[:, 0]))
        self.q /= np.linalg.norm(self.q)
        ages = self.t_s - self._t_hist
        valid = np.isfinite(ages)
        ages = np.where(valid, ages, 0.0)
        back = np.stack([np.ones_like(ages), -ages, 0.5 * ages * ages], axis=1)  # (K, 3)
        self._p_hist += back @ d_lin.T
        half = 0.5 * (back @ d_att[:, :3].T)  # (K, 3) small rotation vectors, halved
        dq = np.concatenate([np.ones((half.shape[0], 1)), half], axis=1)
        dq /= np.linalg.norm(dq, axis=1, keepdims=True)
        self._q_hist = quat_multiply(self._q_hist, dq)
