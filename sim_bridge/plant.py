"""What the simulated plant is, as opposed to what the controller believes: one profile object.

`PlantProfile` holds every realism knob: rotor-speed dynamics, aerodynamics, ground effect, the
spread of the true parameters around the configuration (`draw_plant`), the motion-capture and
IMU models. ``ideal`` is the controller's own model (closed forms in the tests); ``realistic``
is the default for flying. Wind and its Dryden turbulence (`DrydenWind`) are set in
`physics.Wind`.

`TruePlant` is one draw: per-unit mass, centre-of-mass offset and inertia, per-rotor ``k_f``,
``k_m`` and motor time constants. The physics is built from it; the controller only ever sees the
configuration. `MotionCapture` and `Gyros` turn the physics' truth into delayed, noisy samples.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from flightstack.model.config import QUAD_X_SPIN, MarsConfig
from flightstack.model.geometry import _point_mass_inertia, geometry, rotor_positions
from flightstack.model.rotations import quat_multiply

PROFILES = ("realistic", "ideal")


@dataclass(frozen=True)
class MocapModel:
    """Motion capture: sample rate, latency, noise and seeded dropout bursts."""

    rate_hz: float = 120.0
    latency_s: float = 0.008
    position_noise_m: float = 5e-4
    attitude_noise_rad: float = math.radians(0.2)
    dropouts_per_s: float = 0.1  # how often a burst of lost samples starts
    dropout_mean_s: float = 0.05  # mean length of a burst (exponential)
    # the longest burst: an occlusion the system recovers from, below the leader's 0.2 s
    # state-loss threshold (uncut, one flight in twenty lost its state to chance); a longer
    # loss is a fault, injected with ``mocap-loss``
    dropout_max_s: float = 0.15


@dataclass(frozen=True)
class ImuModel:
    """Each unit's IMU as PX4's Gazebo Iris models it (gazebo_imu_plugin defaults)."""

    rate_hz: float = 250.0
    gyro_noise_density: float = 3.394e-4  # rad/s/sqrt(Hz)
    gyro_random_walk: float = 3.8785e-5  # rad/s^2/sqrt(Hz)
    gyro_turn_on_bias_rps: float = 0.0087
    accel_noise_density: float = 4e-3  # m/s^2/sqrt(Hz)
    accel_random_walk: float = 6e-3  # m/s^3/sqrt(Hz)
    accel_turn_on_bias_mps2: float = 0.196


@dataclass(frozen=True)
class PlantProfile:
    """Every realism knob of the simulated plant."""

    name: str = "realistic"
    rotor_dynamics: bool = True  # rotor speed states, separate spin-up/down, THR_MDL_FAC ESC
    aerodynamics: bool = True  # rotor H-force and quadratic body drag
    ground_effect: bool = True  # Cheeseman-Bennett per rotor below two diameters
    ground_effect_cap: float = 1.4  # largest thrust ratio near the ground
    mismatch: float = 1.0  # spread of the true parameters (1: mass 5 %, CoM 1 cm, ...)
    seed: int = 0
    mocap: MocapModel | None = field(default_factory=MocapModel)  # None: exact, every period
    imu: ImuModel | None = field(default_factory=ImuModel)  # None: no IMU samples

    def with_(self, **changes: object) -> PlantProfile:
        return replace(self, **changes)  # type: ignore[arg-type]


def profile(name: str, mismatch: float | None = None, seed: int = 0) -> PlantProfile:
    """A profile by name; ``mismatch`` overrides the spread of the realistic one."""
    if name == "ideal":
        return PlantProfile("ideal", False, False, False, mismatch=0.0, seed=seed, mocap=None,
                            imu=None)
    if name == "realistic":
        return PlantProfile(seed=seed, mismatch=1.0 if mismatch is None else mismatch)
    raise ValueError(f"unknown plant profile {name!r} (one of {', '.join(PROFILES)})")


@dataclass(frozen=True)
class TruePlant:
    """One draw of the true assembly (assembly frame, SI); rotor arrays unit by unit."""

    mass_kg: float  # rigid body
    centroid_m: np.ndarray  # (3,) true centre of mass
    inertia_kgm2: np.ndarray  # (3, 3) about the true centre of mass
    reference_m: np.ndarray  # (3,) the believed centroid: the point motion capture reports
    rotor_xy_m: np.ndarray  # (nr, 2)
    spin: np.ndarray  # (nr,)
    k_f: np.ndarray  # (nr,) thrust coefficient, N s^2
    c_z_m: np.ndarray  # (nr,) k_m / k_f
    tau_up_s: np.ndarray  # (nr,)
    tau_down_s: np.ndarray  # (nr,)
    w_max_rps: np.ndarray  # (nr,)
    k_f_believed: float  # what the ESC's command curve was made for

    @property
    def f_max_n(self) -> np.ndarray:
        return self.k_f * self.w_max_rps**2


# One standard deviation at mismatch 1 (the spread): mass, CoM, inertia, k_f, k_m, lag.
SPREAD = {"mass": 0.05, "com_m": 0.01, "inertia": 0.10, "k_f": 0.05, "k_m": 0.10, "tau": 0.20}


@dataclass(frozen=True)
class UnitDraws:
    """Each unit's own departures from the configuration (one draw of a fleet): kept apart
    from any assembly so that a unit keeps its truth when it docks or separates."""

    mass_factor: np.ndarray  # (n,)
    com_offset_m: np.ndarray  # (n, 3) centre of mass off the unit's centre
    inertia_factor: np.ndarray  # (n, 3)
    k_f_factor: np.ndarray  # (4n,)
    k_m_factor: np.ndarray  # (4n,)
    tau_factor: np.ndarray  # (4n,)

    def select(self, units: list[int] | tuple[int, ...]) -> UnitDraws:
        """The draws of ``units`` (fleet indices), in that order."""
        idx = np.asarray(units, dtype=int)
        rotors = (4 * idx[:, None] + np.arange(4)).ravel()
        return UnitDraws(self.mass_factor[idx], self.com_offset_m[idx],
                         self.inertia_factor[idx], self.k_f_factor[rotors],
                         self.k_m_factor[rotors], self.tau_factor[rotors])


def draw_units(n_units: int, mismatch: float = 0.0, seed: int = 0) -> UnitDraws:
    """Per-unit spread around the configuration (normal, seeded; factors clipped to stay
    physical)."""
    rng = np.random.default_rng(seed)
    n, nr = n_units, 4 * n_units

    def factor(sigma: float, size: int | tuple[int, ...]) -> np.ndarray:
        return np.clip(1.0 + mismatch * sigma * rng.standard_normal(size), 0.5, 1.5)

    mass_f = factor(SPREAD["mass"], n)
    com = mismatch * SPREAD["com_m"] * rng.standard_normal((n, 3))
    inertia_f = factor(SPREAD["inertia"], (n, 3))
    k_f = factor(SPREAD["k_f"], nr)
    c_z = factor(SPREAD["k_m"], nr)
    tau_f = factor(SPREAD["tau"], nr)
    return UnitDraws(mass_f, com, inertia_f, k_f, c_z, tau_f)


def physical_moments(moments_kgm2: np.ndarray) -> np.ndarray:
    """Principal moments of inertia that a body can have: none above the sum of the other two
    (a flat body meets it with equality). Drawn moments are scaled independently, so a drawn
    unit's yaw moment can exceed the sum of its roll and pitch ones; it is lowered to it."""
    m = np.array(moments_kgm2, dtype=float)
    for k in range(3):
        others = m.sum() - m[k]
        m[k] = min(m[k], others)
    return m


def draw_plant(cfg: MarsConfig, mismatch: float = 0.0, seed: int = 0,
               draws: UnitDraws | None = None) -> TruePlant:
    """The true plant: the configuration's values, each drawn around with ``mismatch`` times the
    spread; or, given ``draws`` (one per unit of ``cfg``, in order), those units' own."""
    d = draws if draws is not None else draw_units(cfg.n_units, mismatch, seed)
    n, u = cfg.n_units, cfg.unit
    nr = 4 * n
    if len(d.mass_factor) != n:
        raise ValueError(f"draws for {len(d.mass_factor)} units, configuration has {n}")
    geo = geometry(cfg)
    masses = [u.mass_kg * d.mass_factor[i] for i in range(n)]
    points = [np.array([pl.position_m[0], pl.position_m[1], 0.0]) + d.com_offset_m[i]
              for i, pl in enumerate(cfg.units)]
    own = [np.diag(physical_moments(np.asarray(u.inertia_kgm2) * d.inertia_factor[i]))
           for i in range(n)]
    if cfg.payload is not None and cfg.payload.kind == "rigid":
        masses.append(cfg.payload.mass_kg)
        points.append(np.asarray(cfg.payload.position_m, dtype=float))
        own.append(np.diag(cfg.payload.inertia_kgm2))
    m = np.asarray(masses)
    total = float(m.sum())
    centroid = (m[:, None] * np.vstack(points)).sum(axis=0) / total
    inertia = sum((j + _point_mass_inertia(mi, pi - centroid)
                   for mi, pi, j in zip(m, points, own, strict=True)), start=np.zeros((3, 3)))
    return TruePlant(
        mass_kg=total, centroid_m=centroid, inertia_kgm2=inertia,
        reference_m=geo.centroid_m.copy(), rotor_xy_m=rotor_positions(cfg),
        spin=np.tile(np.asarray(QUAD_X_SPIN, dtype=float), n), k_f=u.k_f * d.k_f_factor,
        c_z_m=u.c_z_m * d.k_m_factor, tau_up_s=u.tau_up_s * d.tau_factor,
        tau_down_s=u.tau_down_s * d.tau_factor,
        w_max_rps=np.full(nr, u.rotor_speed_max_rps), k_f_believed=u.k_f)


class DrydenWind:
    """Mean wind plus Dryden turbulence (MIL-F-8785C, low altitude), seeded.

    Longitudinal (north) through the first-order Dryden filter, lateral and vertical through the
    second-order ones, all driven by white noise and advanced in fixed steps as time goes on.
    Length scales for ``altitude_m``; the frozen-turbulence airspeed is ``airspeed_mps`` (a
    hovering body has none of its own, so a fixed convection speed stands in).
    """

    def __init__(self, mean_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0),
                 intensity_mps: float = 0.0, seed: int = 0, dt_s: float = 1e-3,
                 altitude_m: float = 1.5, airspeed_mps: float = 2.0) -> None:
        self.mean = np.asarray(mean_ned_mps, dtype=float)
        self.intensity_mps = intensity_mps
        self.seed = seed
        self.dt_s = dt_s
        h_ft = max(altitude_m, 0.5) / 0.3048
        l_u = h_ft / (0.177 + 0.000823 * h_ft) ** 1.2 * 0.3048
        l_w = max(altitude_m, 0.5)
        sigma_u = intensity_mps
        sigma_w = intensity_mps * (0.177 + 0.000823 * h_ft) ** 0.4
        self.sigma = np.array([sigma_u, sigma_u, sigma_w])
        self.tc = np.array([l_u, l_u, l_w]) / airspeed_mps  # time constants L / V
        self.reset()

    def reset(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        self._t = 0.0
        self._x = np.zeros((3, 2))  # filter states per axis
        self._gust = np.zeros(3)

    def _advance(self) -> None:
        """One step of the shaping filters, each scaled to its RMS ``sigma``.

        Longitudinal ``1 / (1 + T s)``: exact AR(1). Lateral and vertical
        ``(1 + sqrt3 T s) / (1 + T s)^2``: under white noise of unit spectral density its output
        variance is ``1 / T``, so the gain is ``sigma sqrt(T)``; Euler steps (dt << T).
        """
        dt, tc, sig = self.dt_s, self.tc, self.sigma
        n = self._rng.standard_normal(3)
        a = math.exp(-dt / tc[0])
        self._x[0, 0] = a * self._x[0, 0] + sig[0] * math.sqrt(1 - a * a) * n[0]
        self._gust[0] = self._x[0, 0]
        for k in (1, 2):
            t = tc[k]
            x1, x2 = self._x[k]
            white = n[k] / math.sqrt(dt)
            x1 += dt * (-x1 + sig[k] * math.sqrt(t) * white) / t
            x2 += dt * (-x2 + x1) / t
            self._x[k] = (x1, x2)
            self._gust[k] = x2 + math.sqrt(3.0) * (x1 - x2)
        self._t += dt

    def at(self, t_s: float) -> np.ndarray:
        """Wind velocity (NED, m/s) at ``t_s``; time runs forward (an earlier time restarts)."""
        if self.intensity_mps == 0.0:
            return self.mean
        if t_s < self._t - 1e-9:
            self.reset()
        while self._t < t_s - 1e-12:
            self._advance()
        return self.mean + self._gust


@dataclass(frozen=True)
class PoseSample:
    """One motion-capture sample: taken at ``t_s``, delivered at ``arrival_s``."""

    t_s: float
    arrival_s: float
    position_m: np.ndarray
    quaternion: np.ndarray


class MotionCapture:
    """Samples the reference point's pose at its rate; delivers each after the latency."""

    def __init__(self, model: MocapModel, seed: int = 0) -> None:
        self.m = model
        self.rng = np.random.default_rng(seed + 7919)
        self.period_s = 1.0 / model.rate_hz
        self._next_s = 0.0
        self._dropout_until_s = -math.inf
        self._queue: list[PoseSample] = []
        self.dropped = 0

    def due(self, t_s: float) -> bool:
        """Whether `observe` at ``t_s`` takes a sample (callers skip working out the truth for
        it otherwise)."""
        return t_s + 1e-12 >= self._next_s

    def observe(self, t_s: float, position_m: np.ndarray, quaternion: np.ndarray) -> None:
        """Call at every physics step with the truth; takes a sample when one is due."""
        if t_s + 1e-12 < self._next_s:
            return
        self._next_s += self.period_s * max(1, math.floor((t_s - self._next_s) / self.period_s)
                                            + 1)
        m = self.m
        if t_s < self._dropout_until_s:
            self.dropped += 1
            return
        if self.rng.random() < m.dropouts_per_s * self.period_s:
            self._dropout_until_s = t_s + min(self.rng.exponential(m.dropout_mean_s),
                                              m.dropout_max_s)
            self.dropped += 1
            return
        p = np.asarray(position_m) + m.position_noise_m * self.rng.standard_normal(3)
        r = m.attitude_noise_rad * self.rng.standard_normal(3)
        half = 0.5 * r
        dq = np.concatenate([[1.0], half]) / math.sqrt(1.0 + float(half @ half))
        qn = quat_multiply(np.asarray(quaternion, dtype=float), dq)
        self._queue.append(PoseSample(t_s, t_s + m.latency_s, p, qn))

    def deliver(self, t_s: float) -> list[PoseSample]:
        """Samples that have arrived by ``t_s``, oldest first."""
        ready = [s for s in self._queue if s.arrival_s <= t_s + 1e-12]
        if ready:
            self._queue = [s for s in self._queue if s.arrival_s > t_s + 1e-12]
        return ready


class Gyros:
    """The units' IMUs (rigidly docked: every gyro measures the body rates; accelerometers the
    specific force, taken at the centroid): white noise of the sampled density, a turn-on bias
    per unit and its random walk. `sample` averages the gyros (the in-process estimator's
    input); `sample_units` is what each unit's PX4 would publish."""

    def __init__(self, model: ImuModel, n_units: int, seed: int = 0) -> None:
        self.m = model
        self.n = n_units
        self.rng = np.random.default_rng(seed + 104729)
        self.period_s = 1.0 / model.rate_hz
        self.bias = model.gyro_turn_on_bias_rps * self.rng.standard_normal((n_units, 3))
        self.accel_bias = model.accel_turn_on_bias_mps2 * self.rng.standard_normal((n_units, 3))
        self._next_s = 0.0
        self.noise_rps = model.gyro_noise_density * math.sqrt(model.rate_hz)

    def sample_units(self, t_s: float, rates_rps: np.ndarray, specific_force_mps2: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray] | None:
        """Every unit's (gyro, accelerometer) reading, (n, 3) each, when a sample is due at
        ``t_s``, else None. The accelerometers have their own turn-on bias, walk and noise."""
        if t_s + 1e-12 < self._next_s:
            return None
        self._next_s += self.period_s
        m, n = self.m, self.n
        root_dt = math.sqrt(self.period_s)
        # one draw for the four (the same numbers, in the same order, as four draws): the
        # biases' walks, the gyros' and the accelerometers' white noise
        z = self.rng.standard_normal((4, n, 3))
        self.bias += m.gyro_random_walk * root_dt * z[0]
        self.accel_bias += m.accel_random_walk * root_dt * z[1]
        gyro = rates_rps + self.bias + self.noise_rps * z[2]
        accel = specific_force_mps2 + self.accel_bias + \
            m.accel_noise_density * math.sqrt(m.rate_hz) * z[3]
        return gyro, accel

    def sample(self, t_s: float, rates_rps: np.ndarray) -> np.ndarray | None:
        """The units' gyros averaged, when a sample is due at ``t_s``, else None."""
        got = self.sample_units(t_s, rates_rps, np.zeros(3))
        return None if got is None else got[0].mean(axis=0)

    @property
    def averaged_noise_rps(self) -> float:
        return self.noise_rps / math.sqrt(self.n)
