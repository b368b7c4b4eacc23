"""Reference trajectories and their full state by differential flatness (NED world, FRD body).

Every trajectory yields the flat outputs (position and its first three derivatives, yaw and yaw
rate) at any time; `reference` turns them into attitude, body rates and collective thrust for the
assembly: the rotor force ``m (a - g e_z)`` points along body -z, yaw fixes the rest, and the
rates follow from the jerk. `check_feasible` samples a trajectory and refuses it, with the time and
the reason, when the virtual quadrotor's rotor boxes cannot produce the wrench it needs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from flightstack.model.config import GRAVITY_MPS2
from flightstack.model.rotations import cross3, quat_from_euler, rotation_matrix

E_Z = np.array([0.0, 0.0, 1.0])


class TrajectoryInfeasible(ValueError):
    """The assembly cannot fly this trajectory; the message says when and why."""


@dataclass(frozen=True)
class FlatOutput:
    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    j: np.ndarray
    yaw: float = 0.0
    yaw_rate: float = 0.0


@dataclass(frozen=True)
class Reference:
    """Full reference of the assembly at one instant."""

    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    q: np.ndarray  # attitude, [w, x, y, z]
    w: np.ndarray  # body rates, FRD
    thrust_n: float
    yaw: float

    def state(self) -> np.ndarray:
        return np.concatenate([self.p, self.q, self.v, self.w])


class Trajectory:
    """Base class: ``duration_s`` and ``flat(t)``; times beyond the ends are clamped."""

    duration_s: float = 0.0

    def flat(self, t: float) -> FlatOutput:
        raise NotImplementedError

    @property
    def start(self) -> np.ndarray:
        return self.flat(0.0).p

    @property
    def end(self) -> np.ndarray:
        return self.flat(self.duration_s).p


def reference(flat: FlatOutput, mass_kg: float, gravity: float = GRAVITY_MPS2) -> Reference:
    """Attitude, rates and thrust that realise the flat outputs (exact for a rigid body)."""
    t_vec = mass_kg * (flat.a - gravity * E_Z)  # force the rotors must produce, world frame
    thrust = float(np.linalg.norm(t_vec))
    if thrust < 1e-9:
        raise TrajectoryInfeasible("the trajectory asks for free fall (zero thrust)")
    z_b = -t_vec / thrust
    # ZYX Euler angles with the given yaw: Rz(yaw)^T z_b = (sin p cos r, -sin r, cos p cos r)
    cy, sy = math.cos(flat.yaw), math.sin(flat.yaw)
    zx = cy * z_b[0] + sy * z_b[1]
    zy = -sy * z_b[0] + cy * z_b[1]
    if z_b[2] <= 0.0:
        raise TrajectoryInfeasible("the trajectory asks for thrust pointing down (inverted)")
    roll = math.asin(max(-1.0, min(1.0, -zy)))
    pitch = math.atan2(zx, z_b[2])
    q = quat_from_euler(roll, pitch, flat.yaw)
    rot = rotation_matrix(q)
    x_b, y_b = rot[:, 0], rot[:, 1]
    # j = -(F'/m) z_b - (F/m) (w_y x_b - w_x y_b)
    h = mass_kg / thrust * flat.j
    w_y = -float(h @ x_b)
    w_x = float(h @ y_b)
    cr, sr = math.cos(roll), math.sin(roll)
    w_z = (flat.yaw_rate * math.cos(pitch) - w_y * sr) / cr if abs(cr) > 1e-6 else 0.0
    return Reference(flat.p, flat.v, flat.a, q, np.array([w_x, w_y, w_z]), thrust, flat.yaw)


# ----------------------------------------------------------------------------- phase profiles


def _smoothstep5(x: float) -> tuple[float, float, float, float]:
    """Quintic 10x^3 - 15x^4 + 6x^5 and its first three derivatives, clamped to [0, 1]."""
    if x <= 0.0:
        return 0.0, 0.0, 0.0, 0.0
    if x >= 1.0:
        return 1.0, 0.0, 0.0, 0.0
    return (10 * x**3 - 15 * x**4 + 6 * x**5, 30 * x**2 - 60 * x**3 + 30 * x**4,
            60 * x - 180 * x**2 + 120 * x**3, 60 - 360 * x + 360 * x**2)


@dataclass(frozen=True)
class PhaseProfile:
    """Phase ``phi(t)`` growing at ``rate`` rad/s after a smooth ramp up, with a ramp down."""

    rate: float  # cruise phase rate, rad/s
    total: float  # total phase, rad
    ramp_s: float

    @property
    def duration_s(self) -> float:
        # each ramp covers rate * ramp / 2 of phase
        return self.total / self.rate + self.ramp_s

    def at(self, t: float) -> tuple[float, float, float, float]:
        """phi, phi', phi'', phi''' at time t."""
        t = min(max(t, 0.0), self.duration_s)
        r, tr, d = self.rate, self.ramp_s, self.duration_s

        def integral_up(x: float) -> float:  # integral of the quintic from 0 to x (x in [0,1])
            x = min(max(x, 0.0), 1.0)
            return 2.5 * x**4 - 3 * x**5 + x**6

        if tr <= 0.0:
            return r * t, r, 0.0, 0.0
        if t < tr:
            s, s1, s2, _ = _smoothstep5(t / tr)
            return r * tr * integral_up(t / tr), r * s, r * s1 / tr, r * s2 / tr**2
        if t > d - tr:
            x = (d - t) / tr
            s, s1, s2, _ = _smoothstep5(x)
            return self.total - r * tr * integral_up(x), r * s, -r * s1 / tr, r * s2 / tr**2
        return r * tr / 2 + r * (t - tr), r, 0.0, 0.0


class PhasedCurve(Trajectory):
    """A planar curve ``c(phi)`` followed with a `PhaseProfile`; yaw fixed or along the path."""

    def __init__(self, phase: PhaseProfile, origin: np.ndarray, yaw_mode: str = "fixed",
                 yaw: float = 0.0) -> None:
        if yaw_mode not in ("fixed", "tangent"):
            raise ValueError(f"yaw mode must be fixed or tangent, got {yaw_mode!r}")
        self.phase = phase
        self.origin = np.asarray(origin, dtype=float)
        self.yaw_mode = yaw_mode
        self.yaw0 = yaw
        self.duration_s = phase.duration_s

    def curve(self, phi: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        raise NotImplementedError

    def flat(self, t: float) -> FlatOutput:
        phi, d1, d2, d3 = self.phase.at(t)
        c0, c1, c2, c3 = self.curve(phi)
        p = self.origin + c0
        v = c1 * d1
        a = c2 * d1**2 + c1 * d2
        j = c3 * d1**3 + 3 * c2 * d1 * d2 + c1 * d3
        yaw, yaw_rate = self.yaw0, 0.0
        if self.yaw_mode == "tangent":
            yaw = self.yaw0 + math.atan2(c1[1], c1[0]) - math.atan2(*self.curve(0.0)[1][1::-1])
            denom = c1[0] ** 2 + c1[1] ** 2
            yaw_rate = float((c1[0] * c2[1] - c1[1] * c2[0]) / denom * d1) if denom > 0 else 0.0
        return FlatOutput(p, v, a, j, yaw, yaw_rate)


def _ramp_for(rate: float, total: float, ramp_s: float) -> float:
    """Shorten the ramps when the path is too short for them."""
    return min(ramp_s, total / rate)


class Circle(PhasedCurve):
    """Circle of ``radius_m`` at ``speed_mps`` for ``laps``, starting (and ending) at ``start``;
    the centre lies ``radius_m`` behind the start along -x. Smooth speed ramps at both ends."""

    def __init__(self, start: Sequence[float], radius_m: float = 1.5, speed_mps: float = 1.0,
                 laps: float = 1.0, yaw_mode: str = "fixed", yaw: float = 0.0,
                 ramp_s: float = 2.0) -> None:
        if radius_m <= 0 or speed_mps <= 0 or laps <= 0:
            raise ValueError("circle: radius, speed and laps must be positive")
        self.radius = radius_m
        rate = speed_mps / radius_m
        total = 2 * math.pi * laps
        phase = PhaseProfile(rate, total, _ramp_for(rate, total, ramp_s))
        origin = np.asarray(start, dtype=float) - np.array([radius_m, 0.0, 0.0])
        super().__init__(phase, origin, yaw_mode, yaw)

    def curve(self, phi: float):
        r = self.radius
        c, s = math.cos(phi), math.sin(phi)
        return (np.array([r * c, r * s, 0.0]), np.array([-r * s, r * c, 0.0]),
                np.array([-r * c, -r * s, 0.0]), np.array([r * s, -r * c, 0.0]))


class Line(PhasedCurve):
    """Straight from ``start`` to ``end`` at ``speed_mps`` with smooth speed ramps at both ends
    (a docking approach)."""

    def __init__(self, start: Sequence[float], end: Sequence[float], speed_mps: float,
                 yaw: float = 0.0, ramp_s: float = 1.0) -> None:
        a, b = np.asarray(start, dtype=float), np.asarray(end, dtype=float)
        length = float(np.linalg.norm(b - a))
        if length <= 0 or speed_mps <= 0:
            raise ValueError("line: the ends must differ and the speed must be positive")
        self.direction = (b - a) / length
        super().__init__(PhaseProfile(speed_mps, length, _ramp_for(speed_mps, length, ramp_s)),
                         a, "fixed", yaw)

    def curve(self, phi: float):
        z = np.zeros(3)
        return self.direction * phi, self.direction.copy(), z, z


class FigureEight(PhasedCurve):
    """Lemniscate of Gerono ``x = a sin(phi)``, ``y = a/2 sin(2 phi)`` through ``start``; the
    phase rate is set so that the mean speed is ``speed_mps``."""

    def __init__(self, start: Sequence[float], size_m: float = 2.0, speed_mps: float = 1.0,
                 laps: float = 1.0, yaw_mode: str = "fixed", yaw: float = 0.0,
                 ramp_s: float = 2.0) -> None:
        if size_m <= 0 or speed_mps <= 0 or laps <= 0:
            raise ValueError("figure-eight: size, speed and laps must be positive")
        self.a = size_m
        phis = np.linspace(0, 2 * math.pi, 2001)
        speeds = np.hypot(self.a * np.cos(phis), self.a * np.cos(2 * phis))
        length = float(np.trapezoid(speeds, phis))
        rate = speed_mps * 2 * math.pi / length
        total = 2 * math.pi * laps
        phase = PhaseProfile(rate, total, _ramp_for(rate, total, ramp_s))
        super().__init__(phase, np.asarray(start, dtype=float), yaw_mode, yaw)

    def curve(self, phi: float):
        a = self.a
        s1, c1 = math.sin(phi), math.cos(phi)
        s2, c2 = math.sin(2 * phi), math.cos(2 * phi)
        return (np.array([a * s1, a / 2 * s2, 0.0]), np.array([a * c1, a * c2, 0.0]),
                np.array([-a * s1, -2 * a * s2, 0.0]), np.array([-a * c1, -4 * a * c2, 0.0]))


class Hover(Trajectory):
    """Hold a point and a yaw for ``duration_s``."""

    def __init__(self, position: Sequence[float], duration_s: float, yaw: float = 0.0) -> None:
        self.p = np.asarray(position, dtype=float)
        self.duration_s = float(duration_s)
        self.yaw = yaw

    def flat(self, t: float) -> FlatOutput:
        z = np.zeros(3)
        return FlatOutput(self.p.copy(), z, z, z, self.yaw, 0.0)


class MinimumSnap(Trajectory):
    """Minimum-snap polynomial (degree 7 per segment) through waypoints, at rest at both ends.

    Segment times are allocated in proportion to the square root of their lengths (shorter
    segments get relatively more time, which keeps peak accelerations even) and scaled so that
    the whole path takes ``length / mean_speed_mps``; or ``durations_s`` are given.
    """

    DEG = 8  # coefficients per segment

    def __init__(self, waypoints: Sequence[Sequence[float]], mean_speed_mps: float = 1.0,
                 durations_s: Sequence[float] | None = None, yaw: float = 0.0) -> None:
        w = np.asarray(waypoints, dtype=float)
        if w.ndim != 2 or w.shape[0] < 2 or w.shape[1] != 3:
            raise ValueError("minimum snap needs at least two [x, y, z] waypoints")
        lengths = np.linalg.norm(np.diff(w, axis=0), axis=1)
        if np.any(lengths <= 0):
            raise ValueError("minimum snap: consecutive waypoints must differ")
        if durations_s is None:
            if mean_speed_mps <= 0:
                raise ValueError("minimum snap: mean speed must be positive")
            share = np.sqrt(lengths)
            durations = share / share.sum() * lengths.sum() / mean_speed_mps
        else:
            durations = np.asarray(durations_s, dtype=float)
            if durations.shape != lengths.shape or np.any(durations <= 0):
                raise ValueError("minimum snap: one positive duration per segment")
        self.waypoints = w
        self.durations = durations
        self.t_start = np.concatenate([[0.0], np.cumsum(durations)[:-1]])
        self.duration_s = float(durations.sum())
        self.yaw = yaw
        self.coeffs = np.stack([self._solve_axis(w[:, k]) for k in range(3)], axis=-1)

    @staticmethod
    def _basis(t: float, d: int) -> np.ndarray:
        """Row of the d-th derivative of [1, t, ..., t^7] at t."""
        row = np.zeros(MinimumSnap.DEG)
        for i in range(d, MinimumSnap.DEG):
            row[i] = math.factorial(i) / math.factorial(i - d) * t ** (i - d)
        return row

    def _solve_axis(self, points: np.ndarray) -> np.ndarray:
        """Coefficients per segment in normalised time ``s = tau / T`` (well conditioned)."""
        m = len(self.durations)
        n = self.DEG * m
        durs = self.durations
        # snap cost: integral over t of (d4 p / dt4)^2 = T^-7 integral over s of (d4 p / ds4)^2
        h = np.zeros((n, n))
        for seg, dur in enumerate(durs):
            for i in range(4, self.DEG):
                for j in range(4, self.DEG):
                    ci = math.factorial(i) / math.factorial(i - 4)
                    cj = math.factorial(j) / math.factorial(j - 4)
                    h[seg * 8 + i, seg * 8 + j] = ci * cj / (i + j - 7) / dur**7
        rows, rhs = [], []

        def put(seg: int, s: float, d: int, sign: float = 1.0) -> np.ndarray:
            r = np.zeros(n)  # d-th time derivative at normalised time s of segment seg
            r[seg * 8:(seg + 1) * 8] = sign * self._basis(s, d) / durs[seg] ** d
            return r

        rows.append(put(0, 0.0, 0))
        rhs.append(points[0])
        for d in (1, 2, 3):
            rows.append(put(0, 0.0, d))
            rhs.append(0.0)
            rows.append(put(m - 1, 1.0, d))
            rhs.append(0.0)
        for seg in range(m):
            rows.append(put(seg, 1.0, 0))
            rhs.append(points[seg + 1])
        for seg in range(m - 1):
            for d in range(5):  # continuity of position through snap at the joints
                rows.append(put(seg, 1.0, d) + put(seg + 1, 0.0, d, -1.0))
                rhs.append(0.0)
        a = np.array(rows)
        b = np.array(rhs)
        kkt = np.block([[h, a.T], [a, np.zeros((a.shape[0], a.shape[0]))]])
        sol = np.linalg.lstsq(kkt, np.concatenate([np.zeros(n), b]), rcond=None)[0]
        return sol[:n].reshape(m, self.DEG)

    def flat(self, t: float) -> FlatOutput:
        t = min(max(t, 0.0), self.duration_s)
        seg = int(np.searchsorted(self.t_start, t, side="right") - 1)
        seg = min(max(seg, 0), len(self.durations) - 1)
        dur = self.durations[seg]
        s = (t - self.t_start[seg]) / dur
        c = self.coeffs[seg]
        p, v, a, j = (self._basis(s, d) @ c / dur**d for d in range(4))
        return FlatOutput(p, v, a, j, self.yaw, 0.0)


# septic rest-to-rest profile s(x) = 35x^4 - 84x^5 + 70x^6 - 20x^7: peak s' and peak s''
_SEPTIC_PEAK_VEL = 35.0 / 16.0
_SEPTIC_PEAK_ACC = 7.513188404399293


def agile_dash(start: Sequence[float], peak_speed_mps: float = 4.0,
               target_pitch_deg: float = 40.0, heading: float = 0.0,
               gravity: float = GRAVITY_MPS2) -> MinimumSnap:
    """Rest-to-rest minimum-snap dash along ``heading`` whose peak acceleration tilts the
    assembly to ``target_pitch_deg`` (``a = g tan(pitch)``) at the given peak speed."""
    if not 0 < target_pitch_deg < 80 or peak_speed_mps <= 0:
        raise ValueError("agile: pitch must be in (0, 80) degrees and speed positive")
    acc = gravity * math.tan(math.radians(target_pitch_deg))
    duration = peak_speed_mps * _SEPTIC_PEAK_ACC / (_SEPTIC_PEAK_VEL * acc)
    distance = peak_speed_mps * duration / _SEPTIC_PEAK_VEL
    p0 = np.asarray(start, dtype=float)
    p1 = p0 + distance * np.array([math.cos(heading), math.sin(heading), 0.0])
    return MinimumSnap([p0, p1], durations_s=[duration], yaw=heading)


class Braking(Trajectory):
    """From a position moving at a velocity to rest, smoothly: per axis the quintic with
    ``(p0, v0, a = 0)`` at the start and ``(p0 + v0 T / 2, 0, 0)`` after ``duration_s``, so the
    reference neither jumps nor asks for a sudden stop (the tilt stays small)."""

    def __init__(self, position: Sequence[float], velocity: Sequence[float], duration_s: float,
                 yaw: float = 0.0) -> None:
        if duration_s <= 0:
            raise ValueError("braking: the duration must be positive")
        p0 = np.asarray(position, dtype=float)
        v0 = np.asarray(velocity, dtype=float)
        T = float(duration_s)
        self.duration_s = T
        self.yaw = yaw
        # p(s) = p0 + v0 T g(s), g = s + c3 s^3 + c4 s^4 + c5 s^5, s = t / T; g(1) = 1/2,
        # g'(1) = 0 and g''(1) = 0 fix the three coefficients
        a = np.array([[1.0, 1.0, 1.0], [3.0, 4.0, 5.0], [6.0, 12.0, 20.0]])
        self._c = np.linalg.solve(a, np.array([0.5 - 1.0, -1.0, 0.0]))
        self._p0, self._v0 = p0, v0

    def flat(self, t: float) -> FlatOutput:
        T = self.duration_s
        s = min(max(t / T, 0.0), 1.0)
        c3, c4, c5 = self._c
        g = s + c3 * s**3 + c4 * s**4 + c5 * s**5
        dg = 1 + 3 * c3 * s**2 + 4 * c4 * s**3 + 5 * c5 * s**4
        ddg = 6 * c3 * s + 12 * c4 * s**2 + 20 * c5 * s**3
        dddg = 6 * c3 + 24 * c4 * s + 60 * c5 * s**2
        if t >= T:
            dg = ddg = dddg = 0.0
        v0 = self._v0
        return FlatOutput(self._p0 + v0 * T * g, v0 * dg, v0 * ddg / T, v0 * dddg / T**2,
                          self.yaw, 0.0)


class Superposition(Trajectory):
    """The horizontal motion of one trajectory with the vertical motion of another."""

    def __init__(self, horizontal: Trajectory, vertical: Trajectory) -> None:
        self.h, self.v = horizontal, vertical
        self.duration_s = max(horizontal.duration_s, vertical.duration_s)

    def flat(self, t: float) -> FlatOutput:
        a, b = self.h.flat(t), self.v.flat(t)
        pick = np.array([1.0, 1.0, 0.0])

        def mix(x: np.ndarray, y: np.ndarray) -> np.ndarray:
            return x * pick + y * (1 - pick)

        return FlatOutput(mix(a.p, b.p), mix(a.v, b.v), mix(a.a, b.a), mix(a.j, b.j), a.yaw,
                          a.yaw_rate)


class Concatenation(Trajectory):
    """Trajectories flown one after the other (each should start where the last ended)."""

    def __init__(self, parts: Sequence[Trajectory]) -> None:
        if not parts:
            raise ValueError("empty trajectory sequence")
        self.parts = list(parts)
        self.starts = np.concatenate([[0.0], np.cumsum([p.duration_s for p in parts])[:-1]])
        self.duration_s = float(sum(p.duration_s for p in parts))

    def flat(self, t: float) -> FlatOutput:
        k = int(np.searchsorted(self.starts, t, side="right") - 1)
        k = min(max(k, 0), len(self.parts) - 1)
        return self.parts[k].flat(t - self.starts[k])


def check_feasible(traj: Trajectory, mass_kg: float, inertia_virtual: np.ndarray,
                   G_V: np.ndarray, f_lo: float, f_hi: float, theta_z: float = 0.0,
                   margin: float = 0.05, dt_s: float = 0.01,
                   gravity: float = GRAVITY_MPS2) -> None:
    """Refuse a trajectory whose wrench leaves the virtual rotor boxes (with a margin).

    The wrench is ``[F, I w' + w x I w]`` in the virtual frame, ``w'`` by central differences.
    """
    g_inv = np.linalg.inv(G_V)
    lo = f_lo + margin * (f_hi - f_lo)
    hi = f_hi - margin * (f_hi - f_lo)
    c, s = math.cos(theta_z), math.sin(theta_z)
    rz_t = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    times = np.arange(0.0, traj.duration_s + dt_s / 2, dt_s)
    rates = []
    refs = []
    for t in times:
        ref = reference(traj.flat(float(t)), mass_kg, gravity)
        refs.append(ref)
        rates.append(rz_t @ ref.w)
    rates_arr = np.array(rates)
    acc = np.gradient(rates_arr, dt_s, axis=0) if len(times) > 2 else np.zeros_like(rates_arr)
    for t, ref, w, wd in zip(times, refs, rates_arr, acc, strict=True):
        torque = inertia_virtual @ wd + cross3(w, inertia_virtual @ w)
        f_v = g_inv @ np.concatenate([[ref.thrust_n], torque])
        if np.any(f_v < lo - 1e-9) or np.any(f_v > hi + 1e-9):
            k = int(np.argmax(np.maximum(lo - f_v, f_v - hi)))
            raise TrajectoryInfeasible(
                f"at t = {t:.2f} s the trajectory needs thrust {ref.thrust_n:.1f} N and torque "
                f"{np.round(torque, 2).tolist()} N m: virtual rotor {k + 1} would need "
                f"{f_v[k]:.2f} N, outside [{lo:.2f}, {hi:.2f}] N "
                f"({margin:.0%} margin inside the {f_lo:.2f}..{f_hi:.2f} N box)")


class ReferenceTable:
    """A trajectory's full reference sampled once on a fine grid, read back by interpolation.

    The controller needs the reference at every horizon node every control period; sampling the
    flat outputs once (per flight) turns that into a few vectorised operations.
    """

    def __init__(self, traj: Trajectory, mass_kg: float, dt_s: float = 0.005,
                 gravity: float = GRAVITY_MPS2) -> None:
        self.traj = traj
        self.dt = dt_s
        n = math.ceil(traj.duration_s / dt_s) + 2
        self.times = np.arange(n) * dt_s
        rows = [reference(traj.flat(float(t)), mass_kg, gravity) for t in self.times]
        self.states = np.array([r.state() for r in rows])  # (n, 13)
        # keep consecutive quaternions on one hemisphere so interpolation is meaningful
        for k in range(1, n):
            if self.states[k, 3:7] @ self.states[k - 1, 3:7] < 0:
                self.states[k, 3:7] *= -1
        self.thrust_n = np.array([r.thrust_n for r in rows])

    def at_time(self, t_s: float) -> np.ndarray:
        """The reference state (13) at one time, as `at`."""
        x = min(max(t_s / self.dt, 0.0), len(self.times) - 1.0)
        i = min(int(x), len(self.times) - 2)
        frac = x - i
        out = self.states[i] * (1.0 - frac) + self.states[i + 1] * frac
        out[3:7] /= math.sqrt(float(out[3:7] @ out[3:7]))
        return out

    def at(self, times: np.ndarray) -> np.ndarray:
        """(len(times), 13) reference states, linearly interpolated, quaternions normalised."""
        x = np.clip(np.asarray(times, dtype=float) / self.dt, 0.0, len(self.times) - 1.0)
        i = np.minimum(x.astype(int), len(self.times) - 2)
        frac = (x - i)[:, None]
        out = self.states[i] * (1.0 - frac) + self.states[i + 1] * frac
        out[:, 3:7] /= np.linalg.norm(out[:, 3:7], axis=1, keepdims=True)
        return out


TRAJECTORIES = ("circle", "figure8", "hover", "minsnap", "agile")


def named(name: str, start: Sequence[float], laps: float = 1.0, speed_mps: float = 1.0,
          radius_m: float = 1.5, duration_s: float | None = None) -> Trajectory:
    """The CLI's trajectories by name, starting at ``start`` (NED)."""
    p0 = np.asarray(start, dtype=float)
    if name == "circle":
        return Circle(p0, radius_m, speed_mps, laps)
    if name == "figure8":
        return FigureEight(p0, 2.0, speed_mps, laps)
    if name == "hover":
        return Hover(p0, 10.0 if duration_s is None else duration_s)
    if name == "minsnap":
        square = [[0, 0, 0], [2, 0, 0], [2, 2, -0.5], [0, 2, 0], [0, 0, 0]]
        return MinimumSnap([p0 + np.array(w, dtype=float) for w in square], speed_mps)
    if name == "agile":
        dash = agile_dash(p0)
        return Concatenation([dash, Hover(dash.end, 2.0)])
    raise ValueError(f"unknown trajectory {name!r} (one of {', '.join(TRAJECTORIES)})")
