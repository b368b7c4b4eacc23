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

The filter runs compiled (`flightstack/control/native/estimator.c`, its quaternion formulas
generated from `flightstack.model.rotations`): a few microseconds a period. Its state is read and
written here through numpy views (``lin``, ``att``, ``q``, ``p_lin``, ``p_att``).
"""

from __future__ import annotations

import ctypes
import math
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from flightstack.control import native
from flightstack.model.config import GRAVITY_MPS2
from flightstack.model.rotations import (
    quat_from_rotvec_sx,
    quat_multiply_sx,
    rotation_matrix_sx,
    rotvec_from_quat_sx,
)


@dataclass(frozen=True)
class EstimatorSettings:
    """Noise model and gates. Spectral densities are per square root of hertz."""

    latency_s: float = 0.008  # nominal motion-capture latency (the gate's expected time)
    position_noise_m: float = 5e-4  # per sample, per axis (the motion-capture system's)
    # the position noise the filter assumes, over the sensor's: the translation filter's
    # bandwidth. At 1 every sample's noise reaches the disturbance estimate and, through APC,
    # the rotors (0.36 N RMS change per period on 2x1); at 3 the commands are 0.03 N smoother
    # with the same tracking (measured with the input-step cost of APC, see docs/control.md)
    position_noise_inflation: float = 3.0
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


_LIB: ctypes.CDLL | None = None
_P = ctypes.c_void_p


def _model_functions() -> list[ca.Function]:
    """The quaternion formulas the compiled filter calls."""
    a, b = ca.SX.sym("a", 4), ca.SX.sym("b", 4)
    r = ca.SX.sym("r", 3)
    return [ca.Function("est_qmul", [a, b], [quat_multiply_sx(a, b)]),
            ca.Function("est_qexp", [r], [quat_from_rotvec_sx(r)]),
            ca.Function("est_qlog", [a], [rotvec_from_quat_sx(a)]),
            ca.Function("est_body_z", [a], [rotation_matrix_sx(a)[:, 2]])]


def _library() -> ctypes.CDLL:
    global _LIB
    if _LIB is None:
        lib = native.load("estimator", _model_functions(), "est_model")
        d = ctypes.c_double
        lib.est_create.restype = _P
        lib.est_create.argtypes = [ctypes.c_int]
        lib.est_destroy.argtypes = [_P]
        lib.est_configure.argtypes = [_P, _P]
        for name in ("est_lin", "est_att", "est_q", "est_p_lin", "est_p_att"):
            getattr(lib, name).restype = ctypes.POINTER(d)
            getattr(lib, name).argtypes = [_P]
        lib.est_time.restype = d
        lib.est_time.argtypes = [_P]
        lib.est_initialised.argtypes = [_P]
        lib.est_grounded.argtypes = [_P]
        lib.est_set_grounded.argtypes = [_P, ctypes.c_int]
        lib.est_health.argtypes = [_P, _P]
        lib.est_initialise.argtypes = [_P, d, _P, _P, _P, _P, _P, _P]
        lib.est_predict.argtypes = [_P, _P]
        lib.est_correct_pose.argtypes = [_P, d, _P, _P]
        lib.est_correct_gyro.argtypes = [_P, _P, d]
        lib.est_correct_attitude.argtypes = [_P, _P, d]
        _LIB = lib
    return _LIB


def _view(pointer, shape: tuple[int, ...]) -> np.ndarray:
    return np.ctypeslib.as_array(pointer, shape=shape)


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
        s = self.s
        n_hist = max(4, math.ceil(s.history_s / period_s) + 1)
        lib = self._lib = _library()
        self._ws = ctypes.c_void_p(lib.est_create(n_hist))
        if not self._ws.value:
            raise ValueError(f"estimator history of {n_hist} periods out of range (4..256): "
                             f"history_s {s.history_s} at a period of {period_s} s")
        model = np.concatenate([
            [period_s, mass_kg, gravity_mps2], self.inertia.ravel(), self.inertia_inv.ravel(),
            _transition(period_s, 3).ravel(), _transition(period_s, 4).ravel(),
            _process_noise(period_s, 3, s.accel_psd, s.force_walk_psd).ravel(),
            _process_noise(period_s, 4, s.ang_accel_psd, s.torque_walk_psd,
                           s.gyro_bias_walk_psd).ravel(),
            [s.max_speed_mps, s.max_disturbance_mps2, s.max_rate_rps,
             s.max_disturbance_rps2, s.latency_s, s.time_tolerance_s,
             (s.position_noise_m * s.position_noise_inflation)**2,
             s.attitude_noise_rad**2, s.gyro_noise_rps**2, s.gate_chi2, s.reacquire_s]])
        lib.est_configure(self._ws, model.ctypes.data)
        self.lin = _view(lib.est_lin(self._ws), (3, 3))  # rows: axes; columns: p, v, d
        self.att = _view(lib.est_att(self._ws), (3, 4))  # columns: theta (zero), w, d_alpha, b
        self.q = _view(lib.est_q(self._ws), (4,))
        self.p_lin = _view(lib.est_p_lin(self._ws), (3, 3))
        self.p_att = _view(lib.est_p_att(self._ws), (4, 4))
        # per-call buffers, their addresses taken once
        self._b = {k: np.zeros(n) for k, n in (("p", 3), ("q", 4), ("v", 3), ("w", 3),
                                                ("d", 3), ("bias", 3), ("wrench", 4),
                                                ("health", 6))}
        self._a = {k: ctypes.c_void_p(v.ctypes.data) for k, v in self._b.items()}
        self.record_times = False  # keep the duration of every update (benchmarks)
        self.update_times_s: list[float] = []

    def __del__(self) -> None:
        ws = getattr(self, "_ws", None)
        if ws is not None and ws.value:
            self._lib.est_destroy(ws)
            self._ws = None

    # -- output ---------------------------------------------------------------------------------

    @property
    def initialised(self) -> bool:
        return bool(self._lib.est_initialised(self._ws))

    @property
    def t_s(self) -> float:
        """The estimate's time (the motion-capture clock), s."""
        return float(self._lib.est_time(self._ws))

    @property
    def grounded(self) -> bool:
        """Set while the body stands on its landing gear (before lift-off, after touchdown):
        the ground takes up the weight the rotors do not carry (it pushes, never pulls), the
        gear the horizontal force and the moments, and the disturbances are not learnt (they
        would carry the ground's push and the gear's torque into the air); they start from
        zero at lift-off, with a narrower spread than at initialisation (0.2 m/s^2 and
        1 rad/s^2: the lift-off's own transient is not taken for one)."""
        return bool(self._lib.est_grounded(self._ws))

    @grounded.setter
    def grounded(self, value: bool) -> None:
        self._lib.est_set_grounded(self._ws, int(bool(value)))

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

    @property
    def reacquired(self) -> int:
        """Times the gate was overruled after ``reacquire_s`` of refusals."""
        return int(self._health()[4])

    def _health(self) -> np.ndarray:
        self._lib.est_health(self._ws, self._a["health"])
        return self._b["health"]

    def health(self) -> EstimatorHealth:
        h = self._health()
        accepted = int(h[1])
        return EstimatorHealth(float(h[0]), accepted, int(h[2]), int(h[3]),
                               float(h[5]) / accepted if accepted else 0.0, int(h[4]))

    # -- time update ----------------------------------------------------------------------------

    def initialise(self, t_s: float, position_m: np.ndarray, quaternion: np.ndarray,
                   velocity_mps: np.ndarray | None = None, rates_rps: np.ndarray | None = None,
                   disturbance_force_n: np.ndarray | None = None,
                   gyro_bias_rps: np.ndarray | None = None) -> None:
        """Start at a measured pose: at rest, or (a body formed in flight by docking or
        separation) moving as given, with a known external force and gyro bias."""
        b, a = self._b, self._a
        b["p"][:] = position_m
        b["q"][:] = quaternion

        def given(key: str, value: np.ndarray | None, scale: float = 1.0):
            if value is None:
                return None
            b[key][:] = np.asarray(value, dtype=float) * scale
            return a[key]

        self._lib.est_initialise(self._ws, float(t_s), a["p"], a["q"],
                                 given("v", velocity_mps), given("w", rates_rps),
                                 given("d", disturbance_force_n, 1.0 / self.mass_kg),
                                 given("bias", gyro_bias_rps))

    def predict(self, wrench: np.ndarray) -> None:
        """Advance one control period under the wrench ``[F, Mx, My, Mz]`` (assembly frame)
        believed to act on the body during it."""
        t0 = time.perf_counter()
        self._b["wrench"][:] = wrench
        self._lib.est_predict(self._ws, self._a["wrench"])
        if self.record_times:
            self.update_times_s.append(time.perf_counter() - t0)

    # -- measurement updates --------------------------------------------------------------------

    def correct_pose(self, t_meas_s: float, position_m: np.ndarray,
                     quaternion: np.ndarray) -> bool:
        """Fuse one motion-capture sample taken at ``t_meas_s``; False when refused."""
        t0 = time.perf_counter()
        b, a = self._b, self._a
        b["p"][:] = position_m
        b["q"][:] = quaternion
        accepted = bool(self._lib.est_correct_pose(self._ws, float(t_meas_s), a["p"], a["q"]))
        if self.record_times:
            self.update_times_s.append(time.perf_counter() - t0)
        return accepted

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
        self._b["q"][:] = quaternion
        return bool(self._lib.est_correct_attitude(self._ws, self._a["q"], noise_rad**2))

    def correct_gyro(self, rates_rps: np.ndarray, noise_rps: float | None = None) -> None:
        """Fuse one body-rate sample of the gyros (taken now)."""
        t0 = time.perf_counter()
        self._b["w"][:] = rates_rps
        self._lib.est_correct_gyro(self._ws, self._a["w"],
                                   -1.0 if noise_rps is None else noise_rps**2)
        if self.record_times:
            self.update_times_s.append(time.perf_counter() - t0)
