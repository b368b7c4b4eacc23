"""Flight controllers behind one interface: ``update(t, x, trajectory) -> wrench`` (assembly frame).

``x`` is the assembly state ``[p, q, v, w]`` (NED, FRD body rates); the wrench is
``[F, Mx, My, Mz]`` about the centroid in assembly axes, ready for allocation.

* `APCController`: the paper's APC on the virtual quadrotor. The virtual frame is yawed by
  ``theta_z*``; states and references go in through `VirtualQuadrotor`'s rotation and the wrench
  comes back through it (one place for the transformation).
* `PIDController`: the ModQuad-style baseline: a simplified near-hover model with cascaded PID
  (position -> attitude -> rate), small-angle tilt commands and the assembly inertia.

`FlightController` adds the state estimator, allocation, the actuator model and timing: the full
control step of the leader. `make_flight_controller` builds one from a configuration and a
`ControlSpec`: the one factory that the leader, `mars run` and the experiments use.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from flightstack.abstraction import VirtualQuadrotor, equal_arm, virtual_quadrotor
from flightstack.actuators import ActuatorModel
from flightstack.allocation import AllocationResult, BalancedAllocator, RuleAllocator
from flightstack.apc import APC, APCSettings
from flightstack.config import GRAVITY_MPS2, MarsConfig
from flightstack.dynamics import DiscreteModel, ModelParams
from flightstack.estimation import EstimatorSettings, StateEstimator
from flightstack.geometry import geometry
from flightstack.rotations import (
    euler_from_quat,
    quat_from_yaw,
    quat_multiply,
    rotation_matrix,
)
from flightstack.trajectory import ReferenceTable, Trajectory


def model_params(vq: VirtualQuadrotor, motor_tau_s: float = 0.0,
                 gravity: float = GRAVITY_MPS2) -> ModelParams:
    return ModelParams(vq.mass_kg, vq.inertia_virtual_kgm2, vq.G_V, vq.f_rotor_min_n,
                       vq.f_rotor_max_n, gravity, motor_tau_s)


@dataclass(frozen=True)
class Disturbance:
    """Estimated external force (world, N) and torque (assembly body, N m)."""

    force_n: np.ndarray
    torque_nm: np.ndarray


class APCController:
    """APC on the virtual quadrotor of an assembly."""

    name = "apc"

    def __init__(self, vq: VirtualQuadrotor, settings: APCSettings | None = None,
                 motor_tau_s: float = 0.0) -> None:
        self.vq = vq
        self.settings = settings or APCSettings()
        self.motor_tau_s = motor_tau_s
        self.params = model_params(vq, motor_tau_s)
        self.apc = APC(self.params, self.settings)
        self._node_times = np.arange(self.settings.horizon + 1) * self.settings.dt_s
        # forward prediction over the commands still on their way (`ActuatorModel.pending`): x0
        # is where the body and its rotors will be when this command takes effect
        self._predict = DiscreteModel(self.settings.control_period_s)
        self._table: ReferenceTable | None = None
        self._set_frames(vq)
        self.last_forces_v = np.full(4, vq.mass_kg * GRAVITY_MPS2 / 4)

    def _set_frames(self, vq: VirtualQuadrotor) -> None:
        self._q_theta = quat_from_yaw(vq.theta_z_rad)
        self._rz = vq.rotation
        self._p_vec = self.params.vector()
        self._g_v_inv = np.linalg.inv(vq.G_V)

    def set_virtual_quadrotor(self, vq: VirtualQuadrotor) -> None:
        """A new abstraction (docking, payload, failure) without rebuilding the solver."""
        self.vq = vq
        self.params = model_params(vq, self.motor_tau_s)
        self.apc.set_params(self.params)
        self._set_frames(vq)

    def virtual_forces(self, wrench: np.ndarray) -> np.ndarray:
        """Virtual rotor forces of an assembly-frame wrench ``[F, Mx, My, Mz]``."""
        w = np.asarray(wrench, dtype=float)
        return self._g_v_inv @ np.concatenate([w[:1], self._rz.T @ w[1:4]])

    def prepare(self, traj: Trajectory, table: ReferenceTable | None = None) -> None:
        """Sample the trajectory's reference before the loop starts (it takes a while)."""
        self._table = table if table is not None and table.traj is traj else ReferenceTable(
            traj, self.vq.mass_kg)

    def to_virtual(self, x: np.ndarray) -> np.ndarray:
        """Assembly state to virtual-frame state (same point, body axes yawed by theta*)."""
        out = x.copy()
        out[3:7] = quat_multiply(x[3:7], self._q_theta)
        out[10:13] = self._rz.T @ x[10:13]
        return out

    def update(self, t: float, x: np.ndarray, traj: Trajectory,
               actuators: ActuatorModel | None = None,
               disturbance: Disturbance | None = None) -> np.ndarray:
        s = self.settings
        if disturbance is not None:
            self.apc.set_disturbance(disturbance.force_n, self._rz.T @ disturbance.torque_nm)
            self._p_vec = self.apc.params_vector
        xb = self.to_virtual(np.asarray(x, dtype=float))
        if actuators is None:  # no bookkeeping: rotors at the last command, nothing pending
            x0 = np.concatenate([xb, self.last_forces_v])
        else:
            x0 = np.concatenate([xb, self.virtual_forces(actuators.output)])
            for cmd in actuators.pending:
                x0 = self._predict(x0, self.virtual_forces(cmd), self._p_vec)
                t = t + s.control_period_s
        if self._table is None or self._table.traj is not traj:
            self.prepare(traj)
        refs = self._table.at(t + self._node_times)
        # to the virtual frame, all nodes at once
        refs[:, 3:7] = quat_multiply(refs[:, 3:7], self._q_theta)
        refs[:, 10:13] = refs[:, 10:13] @ self._rz
        f_v = self.apc.solve(x0, refs.T)
        self.last_forces_v = f_v
        return self.vq.wrench_to_assembly(self.vq.G_V @ f_v)


@dataclass(frozen=True)
class PIDGains:
    """Cascaded PID gains (assembly frame), scaled to the assembly by mass and inertia.

    Tuned on the 1 and 2x1 assemblies for the 1 m/s circle (see README, Baselines): position
    loop bandwidth about 1.2 rad/s with damping 0.9, attitude 6 rad/s, rate 25 rad/s.
    """

    kp_pos: tuple[float, float, float] = (1.6, 1.6, 3.0)
    ki_pos: tuple[float, float, float] = (0.3, 0.3, 0.8)
    kd_pos: tuple[float, float, float] = (2.2, 2.2, 3.0)
    kp_att: tuple[float, float, float] = (6.0, 6.0, 3.0)
    kp_rate: tuple[float, float, float] = (25.0, 25.0, 10.0)
    ki_rate: tuple[float, float, float] = (5.0, 5.0, 2.0)
    max_tilt_rad: float = math.radians(35.0)
    integral_limit: float = 2.0


class PIDController:
    """ModQuad-style baseline: near-hover model, cascaded PID, no virtual yaw offset."""

    name = "pid"

    def __init__(self, vq: VirtualQuadrotor, gains: PIDGains | None = None,
                 dt_s: float = 0.002) -> None:
        self.vq = vq
        self.g = gains or PIDGains()
        self.dt = dt_s
        self.mass = vq.mass_kg
        self.inertia = np.diag(np.diag(vq.inertia_kgm2))  # near-hover model: principal only
        self._i_pos = np.zeros(3)
        self._i_rate = np.zeros(3)

    def prepare(self, traj: Trajectory, table: ReferenceTable | None = None) -> None:
        """Nothing to precompute: the PID reads the flat outputs directly."""

    def update(self, t: float, x: np.ndarray, traj: Trajectory,
               actuators: ActuatorModel | None = None,
               disturbance: Disturbance | None = None) -> np.ndarray:
        """The integrators take care of offsets: the disturbance estimate is not used."""
        del actuators, disturbance
        g = self.g
        flat = traj.flat(t)
        p, q, v, w = x[0:3], x[3:7], x[7:10], x[10:13]
        e_p = flat.p - p
        e_v = flat.v - v
        self._i_pos = np.clip(self._i_pos + e_p * self.dt, -g.integral_limit, g.integral_limit)
        acc = flat.a + np.asarray(g.kp_pos) * e_p + np.asarray(g.kd_pos) * e_v \
            + np.asarray(g.ki_pos) * self._i_pos
        # near hover: thrust along -z, small-angle tilt from horizontal acceleration
        yaw_ref = flat.yaw
        cy, sy = math.cos(yaw_ref), math.sin(yaw_ref)
        ax_h = cy * acc[0] + sy * acc[1]
        ay_h = -sy * acc[0] + cy * acc[1]
        pitch_ref = float(np.clip(-ax_h / GRAVITY_MPS2, -g.max_tilt_rad, g.max_tilt_rad))
        roll_ref = float(np.clip(ay_h / GRAVITY_MPS2, -g.max_tilt_rad, g.max_tilt_rad))
        thrust = self.mass * (GRAVITY_MPS2 - acc[2])
        roll, pitch, yaw = euler_from_quat(q)
        yaw_err = math.atan2(math.sin(yaw_ref - yaw), math.cos(yaw_ref - yaw))
        e_att = np.array([roll_ref - roll, pitch_ref - pitch, yaw_err])
        rate_ref = np.asarray(g.kp_att) * e_att
        e_rate = rate_ref - w
        self._i_rate = np.clip(self._i_rate + e_rate * self.dt, -g.integral_limit,
                               g.integral_limit)
        torque = self.inertia @ (np.asarray(g.kp_rate) * e_rate
                                 + np.asarray(g.ki_rate) * self._i_rate)
        return np.array([max(0.0, thrust), *torque])


@dataclass
class StepTiming:
    controller_ms: list[float] = field(default_factory=list)
    allocation_ms: list[float] = field(default_factory=list)


@dataclass(frozen=True)
class ControlStep:
    wrench: np.ndarray  # requested, assembly frame
    allocation: AllocationResult
    controller_ms: float
    allocation_ms: float
    estimator_ms: float  # the estimator's time update (0 on the perfect-state path)
    state: np.ndarray  # the state the controller acted on (estimate or truth)


class FlightController:
    """Estimator, controller, allocation and the actuator model: measurements in, rotor forces
    out. Without an estimator the caller hands in the state (the perfect-state path)."""

    def __init__(self, controller: APCController | PIDController,
                 allocator: BalancedAllocator | RuleAllocator, actuators: ActuatorModel,
                 estimator: StateEstimator | None = None) -> None:
        self.controller = controller
        self.allocator = allocator
        self.actuators = actuators
        self.estimator = estimator
        self.fixed_rotors: dict[int, float] = {}

    def set_fixed_rotors(self, cfg: MarsConfig, fixed: dict[int, float]) -> VirtualQuadrotor:
        """Rotors that no longer follow commands, with the force each is believed to produce
        (a failed rotor, a lost unit's four): allocation pins them and the controller gets the
        virtual quadrotor of the others (PX4's rule: a failure changes the effectiveness, not
        the method). An empty map restores the full assembly. Milliseconds, no solver rebuilt."""
        vq = equal_arm(cfg, fixed=fixed) if fixed else \
            virtual_quadrotor(cfg, self.controller.vq.model)  # raises before anything changes
        self.fixed_rotors = dict(fixed)
        self.allocator.clear_overrides()
        for rotor, force in fixed.items():
            self.allocator.override_rotor(rotor, force, force)
        if isinstance(self.controller, APCController):
            self.controller.set_virtual_quadrotor(vq)
        return vq

    def hover_load(self, mass_kg: float, f_max_n: np.ndarray) -> tuple[bool, float]:
        """Whether the rotors (pinned ones at their forces) can hold ``mass_kg`` in a hover, and
        the largest rotor force that takes as a fraction of its top force: the landing test
        after a failure (`flightstack.failsafe.LANDING_LOAD_LIMIT`)."""
        hover = self.allocator.solve(np.array([mass_kg * GRAVITY_MPS2, 0.0, 0.0, 0.0]))
        return bool(hover.feasible), float(np.max(hover.f / f_max_n))

    def shadow(self, t: float, traj: Trajectory, applied: np.ndarray) -> AllocationResult:
        """A hot standby's period: the controller solves on the estimate (warm start kept) but
        ``applied`` (the primary's wrench) is what the rotors and the estimator get. Returns the
        rotor forces of ``applied`` under this allocator (for rotor monitoring)."""
        est = self.estimator
        x = est.state() if est is not None and est.initialised else None
        if x is not None:
            self.controller.update(t, x, traj, self.actuators, self.disturbance())
        result = self.allocator.solve(applied)
        before = self.actuators.output
        self.actuators.push(np.asarray(applied, dtype=float))
        if est is not None and est.initialised:
            est.predict(0.5 * (before + self.actuators.output))
        return result

    def reset(self, wrench: np.ndarray, x: np.ndarray | None = None, t_s: float = 0.0) -> None:
        """Before a flight: the rotors settled at ``wrench``; the estimator at rest at ``x``
        (otherwise it starts from the first motion-capture sample)."""
        self.actuators.reset(wrench)
        if self.estimator is not None and x is not None:
            self.estimator.initialise(t_s, x[0:3], x[3:7])

    def disturbance(self) -> Disturbance | None:
        """The estimate handed to the controller, its force capped at half the weight: more
        than that is no disturbance to fly against but a failure (a lost rotor or unit) that
        the estimate would only chase."""
        est = self.estimator
        if est is None:
            return None
        force = est.disturbance_force_n
        cap = 0.5 * est.mass_kg * GRAVITY_MPS2
        norm = float(np.linalg.norm(force))
        if norm > cap:
            force = force * (cap / norm)
        return Disturbance(force, est.disturbance_torque_nm)

    def step(self, t: float, traj: Trajectory, x: np.ndarray | None = None) -> ControlStep:
        """One control period at time ``t``: on ``x`` if given, else on the estimate."""
        t0 = time.perf_counter()
        est = self.estimator
        if x is None:
            if est is None or not est.initialised:
                raise RuntimeError("no state: the estimator has had no motion-capture sample")
            x = est.state()
        wrench = self.controller.update(t, x, traj, self.actuators, self.disturbance())
        t1 = time.perf_counter()
        result = self.allocator.solve(wrench)
        t2 = time.perf_counter()
        before = self.actuators.output
        self.actuators.push(result.achieved)
        if est is not None and est.initialised:
            est.predict(0.5 * (before + self.actuators.output))
        t3 = time.perf_counter()
        return ControlStep(wrench, result, (t1 - t0) * 1e3, (t2 - t1) * 1e3, (t3 - t2) * 1e3, x)


@dataclass(frozen=True)
class ControlSpec:
    """Which controller and allocation fly an assembly, at what rate, predicting what delay, on
    which state."""

    controller: str = "apc"  # apc | pid
    allocation: str = "balanced"  # balanced | rule
    model: str = "equal"  # virtual quadrotor: equal | unequal
    rate_hz: float = 500.0
    prediction_s: float = 0.010  # the nominal link delay APC predicts over
    apc: APCSettings | None = None  # default: from rate_hz
    state: str = "estimate"  # estimate (motion capture through the estimator) | truth
    estimator: EstimatorSettings | None = None


CONTROLLERS = ("apc", "pid")
ALLOCATIONS = ("balanced", "rule")
STATE_SOURCES = ("estimate", "truth")


def make_flight_controller(cfg: MarsConfig, spec: ControlSpec,
                           vq: VirtualQuadrotor | None = None,
                           reuse: APCController | None = None) -> FlightController:
    """Controller, allocator, actuator model and estimator by name, built from what the
    controller believes (``cfg``). ``reuse``: an APC controller already built (its solver
    does not depend on the assembly) is handed the new virtual quadrotor instead of building one:
    milliseconds instead of a fifth of a second (reconfiguration in flight)."""
    if spec.controller not in CONTROLLERS:
        raise ValueError(f"unknown controller {spec.controller!r} (apc or pid)")
    if spec.allocation not in ALLOCATIONS:
        raise ValueError(f"unknown allocation {spec.allocation!r} (balanced or rule)")
    if spec.state not in STATE_SOURCES:
        raise ValueError(f"unknown state source {spec.state!r} (estimate or truth)")
    vq = vq or virtual_quadrotor(cfg, spec.model)
    geo = geometry(cfg)
    dt = 1.0 / spec.rate_hz
    tau = cfg.unit.motor_tau_s
    if spec.controller == "apc" and reuse is not None:
        reuse.set_virtual_quadrotor(vq)
        controller: APCController | PIDController = reuse
    elif spec.controller == "apc":
        settings = spec.apc or APCSettings(control_period_s=dt)
        controller = APCController(vq, settings, tau)
    else:
        controller = PIDController(vq, dt_s=dt)
    if spec.allocation == "balanced":
        allocator: BalancedAllocator | RuleAllocator = BalancedAllocator(
            geo.G_M, geo.f_min_n, geo.f_max_n)
    else:
        allocator = RuleAllocator(geo.G_M, geo.f_min_n, geo.f_max_n)
    hover = np.array([geo.mass_kg * GRAVITY_MPS2, 0.0, 0.0, 0.0])
    actuators = ActuatorModel(spec.prediction_s, tau, dt, hover)
    estimator = StateEstimator(geo.mass_kg, geo.inertia_kgm2, dt, spec.estimator) \
        if spec.state == "estimate" else None
    return FlightController(controller, allocator, actuators, estimator)


def tilt_deg(q: np.ndarray) -> float:
    """Angle between body z and world z."""
    return math.degrees(math.acos(max(-1.0, min(1.0, float(rotation_matrix(q)[2, 2])))))
