"""The leader's whole control step: estimator, controller, allocation and the actuator model.

`FlightController` adds the state estimator, allocation, the actuator model and timing to a
controller (`flightstack.control.controllers`): measurements in, rotor forces out.
`make_flight_controller` builds one from a configuration and a `ControlSpec`: the one factory
that the leader, `mars run` and the experiments use.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from flightstack.control.actuators import ActuatorModel
from flightstack.control.allocation import AllocationResult, BalancedAllocator, RuleAllocator
from flightstack.control.apc import APCSettings
from flightstack.control.choices import ALLOCATIONS, CONTROLLERS, STATE_SOURCES
from flightstack.control.compiled_step import CompiledStep, supports
from flightstack.control.controllers import APCController, Disturbance, PIDController
from flightstack.control.estimation import EstimatorSettings, StateEstimator
from flightstack.control.ground import GroundSettings, level_wrench
from flightstack.mission.trajectories import Trajectory
from flightstack.model.abstraction import VirtualQuadrotor, equal_arm, virtual_quadrotor
from flightstack.model.config import GRAVITY_MPS2, MarsConfig
from flightstack.model.geometry import geometry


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
                 estimator: StateEstimator | None = None,
                 inertia_kgm2: np.ndarray | None = None) -> None:
        self.controller = controller
        self.allocator = allocator
        self.actuators = actuators
        self.estimator = estimator
        self.fixed_rotors: dict[int, float] = {}
        # the believed inertia: the attitude held level on the gear (`ground_step`)
        self.inertia_kgm2 = inertia_kgm2 if inertia_kgm2 is not None else \
            estimator.inertia if estimator is not None else controller.vq.inertia_kgm2
        self._ground_wrench = np.zeros(4)
        # the whole step in one compiled call where the parts allow it (the default ones)
        self.compiled = CompiledStep(controller, allocator, actuators, estimator) \
            if supports(controller, allocator, actuators) else None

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

    def pin_rotors(self, cfg: MarsConfig, fixed: dict[int, float]) -> str | None:
        """`set_fixed_rotors` when ``fixed`` differs from the rotors pinned now; what was done,
        in words (None: nothing changed). RuntimeError when too few rotors are left."""
        if fixed == self.fixed_rotors:
            return None
        t0 = time.perf_counter()
        vq = self.set_fixed_rotors(cfg, fixed)
        return (f"effectiveness: {len(fixed)} rotor(s) pinned {sorted(fixed)}; virtual "
                f"quadrotor re-derived in {(time.perf_counter() - t0) * 1e3:.1f} ms (yaw offset "
                f"{math.degrees(vq.theta_z_rad):.1f} deg, forces {vq.f_rotor_min_n:.2f}.."
                f"{vq.f_rotor_max_n:.2f} N)")

    def virtual_wrench(self, step: ControlStep) -> np.ndarray:
        """The wrench the controller's virtual-quadrotor forces make (what APC commanded, for
        the recording), or the step's own for a controller without them."""
        f_v = getattr(self.controller, "last_forces_v", None)
        return step.wrench if f_v is None else self.controller.vq.G_V @ f_v

    def warm_up(self, x: np.ndarray, traj: Trajectory, solves: int = 5) -> None:
        """The first solves build the QP's factorisation and the warm start (milliseconds
        each): done on the ground before the flight, not in its first control periods."""
        for _ in range(solves):
            self.controller.update(0.0, x, traj)

    def hover_load(self, mass_kg: float, f_max_n: np.ndarray) -> tuple[bool, float]:
        """Whether the rotors (pinned ones at their forces) can hold ``mass_kg`` in a hover, and
        the largest rotor force that takes as a fraction of its top force: the landing test
        after a failure (`flightstack.control.failsafe.LANDING_LOAD_LIMIT`)."""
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
        before = self.actuators.output.copy()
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
        fx, fy, fz = force.tolist()
        norm = math.sqrt(fx * fx + fy * fy + fz * fz)
        if norm > cap:
            force = force * (cap / norm)
        return Disturbance(force, est.disturbance_torque_nm)

    def ground_step(self, thrust_n: float, settings: GroundSettings,
                    x: np.ndarray | None = None) -> ControlStep:
        """One period on the landing gear (spool-up, the take-off ramp, spool-down): the
        collective ``thrust_n`` with the attitude held level (`level_wrench`), allocated and
        through the actuator model; the position controller is not asked. On ``x`` if given,
        else on the estimate (which, grounded, takes no input)."""
        t0 = time.perf_counter()
        x = self._state(x)
        wrench = level_wrench(thrust_n, x, self.inertia_kgm2, settings, self._ground_wrench)
        return self._allocate(wrench.copy(), x, t0)

    def take_over(self) -> None:
        """Lift-off: the position controller flies from here, starting from the wrench the
        rotors deliver now (`APCController.take_over`)."""
        self.controller.take_over(self.actuators.output)

    def step(self, t: float, traj: Trajectory, x: np.ndarray | None = None) -> ControlStep:
        """One control period at time ``t``: on ``x`` if given, else on the estimate."""
        if self.compiled is not None:
            c = self.compiled
            result = c.step(t, traj, x)
            ms = c.seconds * 1e3
            return ControlStep(c.wrench.copy(), result, float(ms[0]), float(ms[1]),
                               float(ms[2]), c.x.copy())
        t0 = time.perf_counter()
        x = self._state(x)
        return self._allocate(self.controller.update(t, x, traj, self.actuators,
                                                     self.disturbance()), x, t0)

    def _state(self, x: np.ndarray | None) -> np.ndarray:
        """``x``, or the estimate when none is handed in."""
        if x is not None:
            return x
        est = self.estimator
        if est is None or not est.initialised:
            raise RuntimeError("no state: the estimator has had no motion-capture sample")
        return est.state()

    def _allocate(self, wrench: np.ndarray, x: np.ndarray, t0: float) -> ControlStep:
        """The period's ``wrench`` (computed since ``t0``) allocated and pushed through the
        actuator model; the estimator predicts on what the rotors delivered over the period."""
        t1 = time.perf_counter()
        result = self.allocator.solve(wrench)
        t2 = time.perf_counter()
        before = self.actuators.output.copy()
        self.actuators.push(result.achieved)
        est = self.estimator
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
    return FlightController(controller, allocator, actuators, estimator, geo.inertia_kgm2)
