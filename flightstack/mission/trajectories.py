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
from flightstack.model.rotations import quat_from_euler, rotation_rows

E_Z = np.array([0.0, 0.0, 1.0])


class TrajectoryInfeasible(ValueError):
    """The assembly cannot fly this trajectory; the message says when and why."""


@dataclass(frozen=True)
class FlatOutput:
    """The flat outputs at one instant: position and its first three derivatives, yaw."""

    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    j: np.ndarray
    yaw: float = 0.0
    yaw_rate: float = 0.0


@dataclass(frozen=True)
class FlatOutputs:
    """The flat outputs at ``n`` instants: ``(n, 3)`` arrays and ``(n,)`` yaw and yaw rate."""

    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    j: np.ndarray
    yaw: np.ndarray
    yaw_rate: np.ndarray

    def row(self, i: int) -> FlatOutput:
        return FlatOutput(self.p[i].copy(), self.v[i].copy(), self.a[i].copy(),
                          self.j[i].copy(), float(self.yaw[i]), float(self.yaw_rate[i]))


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
    """Base class: ``duration_s`` and `flat_at` (vectorised over times); times beyond the ends
    are clamped."""

    duration_s: float = 0.0

    def flat_at(self, times: np.ndarray) -> FlatOutputs:
        """The flat outputs at every time of ``times`` (one call for a whole grid: a reference
        table fills a plan's horizon at once)."""
        raise NotImplementedError

    def flat(self, t: float) -> FlatOutput:
        return self.flat_at(np.array([float(t)])).row(0)

    @property
    def start(self) -> np.ndarray:
        return self.flat(0.0).p

    @property
    def end(self) -> np.ndarray:
        return self.flat(self.duration_s).p


def references(flat: FlatOutputs, mass_kg: float, gravity: float = GRAVITY_MPS2
               ) -> tuple[np.ndarray, np.ndarray]:
    """The ``(n, 13)`` states ``[p, q, v, w]`` and ``(n,)`` collective thrusts that realise the
    flat outputs (exact for a rigid body): the rotor force ``m (a - g e_z)`` along body -z, the
    given yaw, the rates from the jerk."""
    force = mass_kg * (flat.a - gravity * E_Z)  # what the rotors must produce, world frame
    thrust = np.sqrt(np.einsum("ij,ij->i", force, force))
    if np.any(thrust < 1e-9):
        raise TrajectoryInfeasible("the trajectory asks for free fall (zero thrust)")
    zb = -force / thrust[:, None]
    yaw = np.asarray(flat.yaw, dtype=float)
    cy, sy = np.cos(yaw), np.sin(yaw)
    # ZYX Euler angles with the given yaw: Rz(yaw)^T z_b = (sin p cos r, -sin r, cos p cos r)
    zx = cy * zb[:, 0] + sy * zb[:, 1]
    zy = -sy * zb[:, 0] + cy * zb[:, 1]
    if np.any(zb[:, 2] <= 0.0):
        raise TrajectoryInfeasible("the trajectory asks for thrust pointing down (inverted)")
    roll = np.arcsin(np.clip(-zy, -1.0, 1.0))
    pitch = np.arctan2(zx, zb[:, 2])
    q = quat_from_euler(roll, pitch, yaw)
    r = rotation_rows(q[:, 0], q[:, 1], q[:, 2], q[:, 3])
    # j = -(F'/m) z_b - (F/m) (w_y x_b - w_x y_b), with x_b, y_b the rotation's first columns
    h = flat.j * (mass_kg / thrust)[:, None]
    hx, hy, hz = h[:, 0], h[:, 1], h[:, 2]
    w_y = -(hx * r[0][0] + hy * r[1][0] + hz * r[2][0])
    w_x = hx * r[0][1] + hy * r[1][1] + hz * r[2][1]
    cr, sr = np.cos(roll), np.sin(roll)
    upright = np.abs(cr) > 1e-6
    w_z = np.where(upright, (flat.yaw_rate * np.cos(pitch) - w_y * sr)
                   / np.where(upright, cr, 1.0), 0.0)
    states = np.concatenate([flat.p, q, flat.v, np.stack([w_x, w_y, w_z], axis=1)], axis=1)
    return states, thrust


def reference(flat: FlatOutput, mass_kg: float, gravity: float = GRAVITY_MPS2) -> Reference:
    """`references` at one instant."""
    one = FlatOutputs(flat.p[None], flat.v[None], flat.a[None], flat.j[None],
                      np.array([flat.yaw]), np.array([flat.yaw_rate]))
    states, thrust = references(one, mass_kg, gravity)
    x = states[0]
    return Reference(flat.p, flat.v, flat.a, x[3:7].copy(), x[10:13].copy(), float(thrust[0]),
                     float(flat.yaw))


def _constant_yaw(n: int, yaw: float) -> tuple[np.ndarray, np.ndarray]:
    return np.full(n, float(yaw)), np.zeros(n)


# ----------------------------------------------------------------------------- phase profiles


def _smoothstep5(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Quintic 10x^3 - 15x^4 + 6x^5 and its first three derivatives, clamped to [0, 1]."""
    inside = (x > 0.0) & (x < 1.0)
    xi = np.clip(x, 0.0, 1.0)
    s = np.where(x >= 1.0, 1.0, np.where(inside, 10 * xi**3 - 15 * xi**4 + 6 * xi**5, 0.0))
    s1 = np.where(inside, 30 * xi**2 - 60 * xi**3 + 30 * xi**4, 0.0)
    s2 = np.where(inside, 60 * xi - 180 * xi**2 + 120 * xi**3, 0.0)
    s3 = np.where(inside, 60 - 360 * xi + 360 * xi**2, 0.0)
    return s, s1, s2, s3


def _integral_up(x: np.ndarray) -> np.ndarray:
    """The integral of the quintic from 0 to ``x`` (clamped to [0, 1])."""
    x = np.clip(x, 0.0, 1.0)
    return 2.5 * x**4 - 3 * x**5 + x**6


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

    def at(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """phi, phi', phi'', phi''' at every time of ``times``."""
        r, tr, d = self.rate, self.ramp_s, self.duration_s
        t = np.clip(np.asarray(times, dtype=float), 0.0, d)
        if tr <= 0.0:
            return r * t, np.full_like(t, r), np.zeros_like(t), np.zeros_like(t)
        up, down = t < tr, t > d - tr
        x = np.where(down, (d - t) / tr, t / tr)
        s, s1, s2, _ = _smoothstep5(x)
        ramp_phase = r * tr * _integral_up(x)
        phi = np.where(up, ramp_phase, np.where(down, self.total - ramp_phase,
                                                 r * tr / 2 + r * (t - tr)))
        d1 = np.where(up | down, r * s, r)
        d2 = np.where(up, r * s1 / tr, np.where(down, -r * s1 / tr, 0.0))
        d3 = np.where(up | down, r * s2 / tr**2, 0.0)
        return phi, d1, d2, d3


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

    def curve(self, phi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``c`` and its first three derivatives in ``phi`` at every phase: ``(n, 3)`` each."""
        raise NotImplementedError

    def flat_at(self, times: np.ndarray) -> FlatOutputs:
        phi, d1, d2, d3 = self.phase.at(times)
        c0, c1, c2, c3 = self.curve(phi)
        d1c, d2c, d3c = d1[:, None], d2[:, None], d3[:, None]
        p = self.origin + c0
        v = c1 * d1c
        a = c2 * d1c**2 + c1 * d2c
        j = c3 * d1c**3 + 3 * c2 * d1c * d2c + c1 * d3c
        yaw, yaw_rate = _constant_yaw(len(phi), self.yaw0)
        if self.yaw_mode == "tangent":
            t0 = self.curve(np.zeros(1))[1][0]
            yaw = self.yaw0 + np.arctan2(c1[:, 1], c1[:, 0]) - math.atan2(t0[1], t0[0])
            denom = c1[:, 0] ** 2 + c1[:, 1] ** 2
            turning = (c1[:, 0] * c2[:, 1] - c1[:, 1] * c2[:, 0]) * d1
            yaw_rate = np.where(denom > 0, turning / np.where(denom > 0, denom, 1.0), 0.0)
        return FlatOutputs(p, v, a, j, yaw, yaw_rate)


def _ramp_for(rate: float, total: float, ramp_s: float) -> float:
    """Shorten the ramps when the path is too short for them."""
    return min(ramp_s, total / rate)


def _planar(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.stack([x, y, np.zeros_like(x)], axis=1)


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

    def curve(self, phi: np.ndarray):
        r = self.radius
        c, s = r * np.cos(phi), r * np.sin(phi)
        return _planar(c, s), _planar(-s, c), _planar(-c, -s), _planar(s, -c)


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

    def curve(self, phi: np.ndarray):
        z = np.zeros((len(phi), 3))
        return phi[:, None] * self.direction, np.tile(self.direction, (len(phi), 1)), z, z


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

    def curve(self, phi: np.ndarray):
        a = self.a
        s1, c1 = a * np.sin(phi), a * np.cos(phi)
        s2, c2 = a * np.sin(2 * phi), a * np.cos(2 * phi)
        return (_planar(s1, s2 / 2), _planar(c1, c2), _planar(-s1, -2 * s2),
                _planar(-c1, -4 * c2))


class Hover(Trajectory):
    """Hold a point and a yaw for ``duration_s``."""

    def __init__(self, position: Sequence[float], duration_s: float, yaw: float = 0.0) -> None:
        self.p = np.asarray(position, dtype=float)
        self.duration_s = float(duration_s)
        self.yaw = yaw

    def flat_at(self, times: np.ndarray) -> FlatOutputs:
        n = len(times)
        z = np.zeros((n, 3))
        return FlatOutputs(np.tile(self.p, (n, 1)), z, z, z, *_constant_yaw(n, self.yaw))


class MinimumSnap(Trajectory):
    """Minimum-snap polynomial (degree 7 per segment) through waypoints, at rest at both ends.

    Segment times are allocated in proportion to the square root of their lengths (shorter
    segments get relatively more time, which keeps peak accelerations even) and scaled so that
    the whole path takes ``length / mean_speed_mps``; or ``durations_s`` are given. Yaw is
    ``yaw`` throughout, or, with ``yaws`` (one per waypoint, rad, unwrapped), a fourth
    minimum-snap axis through them.
    """

    DEG = 8  # coefficients per segment

    def __init__(self, waypoints: Sequence[Sequence[float]], mean_speed_mps: float = 1.0,
                 durations_s: Sequence[float] | None = None, yaw: float = 0.0,
                 yaws: Sequence[float] | None = None) -> None:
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
        self.yaw_coeffs = None
        if yaws is not None:
            y = np.asarray(yaws, dtype=float)
            if y.shape != (len(w),) or not np.all(np.isfinite(y)):
                raise ValueError("minimum snap: one finite yaw per waypoint")
            self.yaw_coeffs = self._solve_axis(y)
            self.yaw = float(y[0])

    @staticmethod
    def _basis(s: np.ndarray, d: int) -> np.ndarray:
        """Rows of the d-th derivative of [1, s, ..., s^7] at every ``s``: ``(len(s), 8)``."""
        s = np.asarray(s, dtype=float)
        out = np.zeros((s.size, MinimumSnap.DEG))
        for i in range(d, MinimumSnap.DEG):
            out[:, i] = math.factorial(i) / math.factorial(i - d) * s.ravel() ** (i - d)
        return out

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
            r[seg * 8:(seg + 1) * 8] = sign * self._basis(np.array([s]), d)[0] / durs[seg] ** d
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
        # the same problem, scaled: cost to a unit largest entry, each constraint to a unit row
        # (many short segments otherwise spread the entries over ten orders of magnitude)
        h = h / np.abs(h).max()
        norms = np.linalg.norm(a, axis=1)
        a, b = a / norms[:, None], b / norms
        kkt = np.block([[h, a.T], [a, np.zeros((a.shape[0], a.shape[0]))]])
        sol = np.linalg.lstsq(kkt, np.concatenate([np.zeros(n), b]), rcond=None)[0]
        return sol[:n].reshape(m, self.DEG)

    def flat_at(self, times: np.ndarray) -> FlatOutputs:
        t = np.clip(np.asarray(times, dtype=float), 0.0, self.duration_s)
        seg = np.clip(np.searchsorted(self.t_start, t, side="right") - 1, 0,
                      len(self.durations) - 1)
        dur = self.durations[seg]
        s = (t - self.t_start[seg]) / dur
        c = self.coeffs[seg]  # (n, DEG, 3)
        p, v, a, j = (np.einsum("ni,nik->nk", self._basis(s, d), c) / (dur**d)[:, None]
                      for d in range(4))
        if self.yaw_coeffs is None:
            return FlatOutputs(p, v, a, j, *_constant_yaw(len(t), self.yaw))
        cy = self.yaw_coeffs[seg]  # (n, DEG)
        yaw = np.einsum("ni,ni->n", self._basis(s, 0), cy)
        yaw_rate = np.einsum("ni,ni->n", self._basis(s, 1), cy) / dur
        return FlatOutputs(p, v, a, j, yaw, yaw_rate)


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

    def flat_at(self, times: np.ndarray) -> FlatOutputs:
        T = self.duration_s
        t = np.asarray(times, dtype=float)
        s = np.clip(t / T, 0.0, 1.0)
        c3, c4, c5 = self._c
        moving = t < T
        g = s + c3 * s**3 + c4 * s**4 + c5 * s**5
        dg = np.where(moving, 1 + 3 * c3 * s**2 + 4 * c4 * s**3 + 5 * c5 * s**4, 0.0)
        ddg = np.where(moving, 6 * c3 * s + 12 * c4 * s**2 + 20 * c5 * s**3, 0.0)
        dddg = np.where(moving, 6 * c3 + 24 * c4 * s + 60 * c5 * s**2, 0.0)
        v0 = self._v0
        return FlatOutputs(self._p0 + v0 * T * g[:, None], v0 * dg[:, None],
                           v0 * ddg[:, None] / T, v0 * dddg[:, None] / T**2,
                           *_constant_yaw(len(t), self.yaw))


class Superposition(Trajectory):
    """The horizontal motion of one trajectory with the vertical motion of another."""

    def __init__(self, horizontal: Trajectory, vertical: Trajectory) -> None:
        self.h, self.v = horizontal, vertical
        self.duration_s = max(horizontal.duration_s, vertical.duration_s)

    def flat_at(self, times: np.ndarray) -> FlatOutputs:
        a, b = self.h.flat_at(times), self.v.flat_at(times)

        def mix(x: np.ndarray, y: np.ndarray) -> np.ndarray:
            return np.concatenate([x[:, 0:2], y[:, 2:3]], axis=1)

        return FlatOutputs(mix(a.p, b.p), mix(a.v, b.v), mix(a.a, b.a), mix(a.j, b.j), a.yaw,
                           a.yaw_rate)


class Shifted(Trajectory):
    """A trajectory moved by a constant offset (a plan made from a nominal take-off point, flown
    from where the assembly stands)."""

    def __init__(self, traj: Trajectory, offset_m: Sequence[float]) -> None:
        self.traj = traj
        self.offset_m = np.asarray(offset_m, dtype=float)
        self.duration_s = traj.duration_s

    def flat_at(self, times: np.ndarray) -> FlatOutputs:
        f = self.traj.flat_at(times)
        return FlatOutputs(f.p + self.offset_m, f.v, f.a, f.j, f.yaw, f.yaw_rate)


class Concatenation(Trajectory):
    """Trajectories flown one after the other (each should start where the last ended)."""

    def __init__(self, parts: Sequence[Trajectory]) -> None:
        if not parts:
            raise ValueError("empty trajectory sequence")
        self.parts = list(parts)
        self.starts = np.concatenate([[0.0], np.cumsum([p.duration_s for p in parts])[:-1]])
        self.duration_s = float(sum(p.duration_s for p in parts))

    def flat_at(self, times: np.ndarray) -> FlatOutputs:
        t = np.asarray(times, dtype=float)
        k = np.clip(np.searchsorted(self.starts, t, side="right") - 1, 0, len(self.parts) - 1)
        n = len(t)
        out = [np.zeros((n, 3)) for _ in range(4)] + [np.zeros(n), np.zeros(n)]
        for i in np.unique(k):
            sel = k == i
            part = self.parts[i].flat_at(t[sel] - self.starts[i])
            for dst, src in zip(out, (part.p, part.v, part.a, part.j, part.yaw,
                                      part.yaw_rate), strict=True):
                dst[sel] = src
        return FlatOutputs(*out)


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
    states, thrust = references(traj.flat_at(times), mass_kg, gravity)
    rates = states[:, 10:13] @ rz_t.T
    acc = np.gradient(rates, dt_s, axis=0) if len(times) > 2 else np.zeros_like(rates)
    torque = acc @ inertia_virtual.T + np.cross(rates, rates @ inertia_virtual.T)
    f_v = np.concatenate([thrust[:, None], torque], axis=1) @ g_inv.T
    bad = np.any((f_v < lo - 1e-9) | (f_v > hi + 1e-9), axis=1)
    if np.any(bad):
        i = int(np.argmax(bad))
        k = int(np.argmax(np.maximum(lo - f_v[i], f_v[i] - hi)))
        raise TrajectoryInfeasible(
            f"at t = {times[i]:.2f} s the trajectory needs thrust {thrust[i]:.1f} N and torque "
            f"{np.round(torque[i], 2).tolist()} N m: virtual rotor {k + 1} would need "
            f"{f_v[i, k]:.2f} N, outside [{lo:.2f}, {hi:.2f}] N "
            f"({margin:.0%} margin inside the {f_lo:.2f}..{f_hi:.2f} N box)")


class ReferenceTable:
    """A trajectory's full reference on a fine grid, read back by interpolation.

    The controller needs the reference at every horizon node every control period; sampling the
    flat outputs on a grid turns that into a few vectorised operations. The grid is filled as
    time reaches it (`fill_to`, one vectorised call for many rows): a new plan costs its first
    second at once (under a millisecond), then a call every half second; never the whole plan
    inside one control period. ``states`` holds the rows filled so far
    (``filled`` of them).
    """

    # rows computed beyond the one asked for: a call costs about the same for 1 row or 100
    # (numpy's per-operation overhead, 0.3-0.7 ms here), so half a second of plan at a time
    AHEAD = 100

    def __init__(self, traj: Trajectory, mass_kg: float, dt_s: float = 0.005,
                 gravity: float = GRAVITY_MPS2) -> None:
        self.traj = traj
        self.dt = dt_s
        self.mass_kg = mass_kg
        self.gravity = gravity
        n = math.ceil(traj.duration_s / dt_s) + 2
        self.times = np.arange(n) * dt_s
        self.states = np.zeros((n, 13))
        self._thrust = np.zeros(n)
        self.filled = 0

    def fill_to(self, t_s: float) -> None:
        """Rows up to the one after ``t_s`` (clamped to the plan), computed if not yet."""
        n = len(self.times)
        k = min(n, max(2, int(t_s / self.dt) + 2))
        if k <= self.filled:
            return
        i0, k = self.filled, min(n, k + self.AHEAD)
        states, thrust = references(self.traj.flat_at(self.times[i0:k]), self.mass_kg,
                                    self.gravity)
        # consecutive quaternions on one hemisphere, so that interpolation is meaningful: each
        # row's sign against its raw predecessor (the first against the stored, turned row),
        # accumulated
        q = states[:, 3:7]
        before = np.concatenate([self.states[i0 - 1:i0, 3:7] if i0 > 0 else q[0:1], q[:-1]])
        signs = np.where(np.einsum("ij,ij->i", q, before) < 0.0, -1.0, 1.0)
        q *= np.cumprod(signs)[:, None]
        self.states[i0:k] = states
        self._thrust[i0:k] = thrust
        self.filled = k

    @property
    def thrust_n(self) -> np.ndarray:
        """The collective thrust at every row (fills the whole plan)."""
        self.fill_to(self.traj.duration_s)
        return self._thrust

    def at_time(self, t_s: float) -> np.ndarray:
        """The reference state (13) at one time, as `at`."""
        self.fill_to(t_s)
        x = min(max(t_s / self.dt, 0.0), len(self.times) - 1.0)
        i = min(int(x), len(self.times) - 2)
        frac = x - i
        out = self.states[i] * (1.0 - frac) + self.states[i + 1] * frac
        out[3:7] /= math.sqrt(float(out[3:7] @ out[3:7]))
        return out

    def at(self, times: np.ndarray) -> np.ndarray:
        """(len(times), 13) reference states, linearly interpolated, quaternions normalised."""
        times = np.asarray(times, dtype=float)
        self.fill_to(float(times.max()) if times.size else 0.0)
        x = (times / self.dt).clip(0.0, len(self.times) - 1.0)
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
