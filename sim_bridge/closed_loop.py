"""In-process closed loop: controller and allocation against the built-in physics.

The commands cross an `InMemoryLink` with the same delay model as the network link, so
experiments see the Wi-Fi delay without sockets. One `run` is deterministic for its inputs.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from flightstack.control.allocation import BalancedAllocator
from flightstack.control.apc import APCSettings
from flightstack.control.chatter import STEADY_AFTER_S, command_chatter
from flightstack.control.estimation import EstimatorSettings
from flightstack.control.failsafe import LANDING_LOAD_LIMIT
from flightstack.control.flight import ControlSpec, FlightController, make_flight_controller
from flightstack.control.ground import GroundThrust
from flightstack.control.rotor_health import RotorMonitor
from flightstack.control.supervisor import DESCENT, MISSION, FlightSupervisor, blind_state
from flightstack.mission.faults import window_left_s
from flightstack.mission.missions import Mission
from flightstack.mission.trajectories import Trajectory, references
from flightstack.model.abstraction import virtual_quadrotor
from flightstack.model.config import GRAVITY_MPS2, MarsConfig
from flightstack.model.geometry import geometry
from flightstack.model.rotations import attitude_error_angle
from flightstack.model.thrust_curve import command_to_force, force_to_command
from flightstack.wire.link import InMemoryLink, LinkModel
from sim_bridge.physics import AssemblyPhysics, PhysicsParams, RotorFault, Wind
from sim_bridge.plant import Gyros, MotionCapture, PlantProfile, profile

if TYPE_CHECKING:
    from flightstack.planning.planner import Plan


@dataclass(frozen=True)
class RunSpec:
    """Everything one closed-loop run depends on."""

    config: MarsConfig
    trajectory: Trajectory
    controller: str = "apc"  # apc | pid
    allocation: str = "balanced"  # balanced | rule
    model: str = "equal"  # virtual quadrotor: equal | unequal
    link: LinkModel = field(default_factory=LinkModel)
    rate_hz: float = 500.0
    physics: PhysicsParams = field(default_factory=PhysicsParams)
    wind: Wind = field(default_factory=Wind)
    faults: tuple[RotorFault, ...] = ()
    apc: APCSettings | None = None
    duration_s: float | None = None  # default: the trajectory's
    crash_position_error_m: float = 5.0
    # what the controller and the allocation are built from (default: ``config``); a payload
    # present in ``config`` but not here is an unmodelled payload
    model_config: MarsConfig | None = None
    plant: PlantProfile = field(default_factory=lambda: profile("realistic"))
    state: str = "estimate"  # estimate | truth (the perfect state; always so on the ideal plant)
    # (start_s, duration_s) windows in which every command packet is lost / held until the
    # window ends / no motion-capture sample is taken (the in-process stand-ins of `mars fly`'s
    # link-burst, link-stall and mocap-loss)
    link_outages: tuple[tuple[float, float], ...] = ()
    link_stalls: tuple[tuple[float, float], ...] = ()
    mocap_outages: tuple[tuple[float, float], ...] = ()
    # what the estimator is tuned for (default: the plant's own motion capture and IMU); a
    # plant noisier than this is sensor noise the estimator does not know
    tuned_plant: PlantProfile | None = None
    esc_rate_hz: float = 100.0  # ESC speed reports the rotor monitor judges (0: no monitor)
    plan: Plan | None = None  # the plan ``trajectory`` came from (`mars run --trajectory plan:MAP`)

    @property
    def believed(self) -> MarsConfig:
        return self.model_config or self.config

    @property
    def state_source(self) -> str:
        return "truth" if self.state == "truth" or self.plant.mocap is None else "estimate"

    @property
    def control(self) -> ControlSpec:
        est = None
        tuned = self.tuned_plant or self.plant
        if self.plant.mocap is not None and tuned.mocap is not None:
            m = tuned.mocap
            est = EstimatorSettings(latency_s=m.latency_s, position_noise_m=m.position_noise_m,
                                    attitude_noise_rad=m.attitude_noise_rad)
            if self.plant.imu is not None and tuned.imu is not None:
                gyro = Gyros(tuned.imu, self.config.n_units)
                est = replace(est, gyro_noise_rps=gyro.averaged_noise_rps)
        return ControlSpec(self.controller, self.allocation, self.model, self.rate_hz,
                           self.link.delay_s, self.apc, self.state_source, est)


@dataclass
class RunResult:
    t: np.ndarray
    states: np.ndarray  # (K, 13) the simulator's truth (reference point)
    ref_p: np.ndarray  # (K, 3)
    ref_q: np.ndarray  # (K, 4)
    forces: np.ndarray  # (K, 4n) commanded rotor forces
    wrench: np.ndarray  # (K, 4) requested wrench, assembly frame
    feasible: np.ndarray  # (K,) allocation met the wrench
    controller_ms: np.ndarray
    allocation_ms: np.ndarray
    payload: np.ndarray | None
    crashed: bool
    crash_reason: str
    wall_s: float
    link_sent: int
    link_dropped: int
    theta_z_rad: float
    estimates: np.ndarray | None = None  # (K, 13) what the controller acted on, when estimated
    disturbance_force_n: np.ndarray | None = None  # (K, 3) estimated, world frame
    disturbance_torque_nm: np.ndarray | None = None  # (K, 3) estimated, body frame
    profile: str = "ideal"
    seed: int = 0
    mocap_dropped: int = 0
    estimator_refused: int = 0
    # rotors the monitor found failed: {"rotor", "time_s", "speed_fraction"}; and when (if) the
    # remaining rotors could no longer hover with the leader's margin, so `mars fly` would land
    rotor_failures: list[dict[str, float]] = field(default_factory=list)
    landing_required_at_s: float | None = None
    # how the run ended: "completed" (its whole duration flown), a failsafe's landing
    # ("landed after state loss", "landed early"), "crashed"; and the landing's reason
    outcome: str = "completed"
    landing_reason: str | None = None

    @property
    def position_error(self) -> np.ndarray:
        return np.linalg.norm(self.states[:, 0:3] - self.ref_p, axis=1)

    @property
    def attitude_error_deg(self) -> np.ndarray:
        return np.degrees([attitude_error_angle(q, r)
                           for q, r in zip(self.states[:, 3:7], self.ref_q, strict=True)])

    def summary(self) -> dict[str, object]:
        pe = self.position_error
        ae = self.attitude_error_deg
        out: dict[str, object] = {
            "profile": self.profile,
            "seed": self.seed,
            "mean_position_error_m": float(pe.mean()),
            "max_position_error_m": float(pe.max()),
            "mean_attitude_error_deg": float(ae.mean()),
            "max_attitude_error_deg": float(ae.max()),
            "crashed": self.crashed,
            "crash_reason": self.crash_reason,
            "sim_s": float(self.t[-1]) if len(self.t) else 0.0,
            "wall_s": self.wall_s,
            "infeasible_allocations": int((~self.feasible).sum()),
            # the commands' change per period after the start's transients
            **command_chatter(self.forces, self.t >= STEADY_AFTER_S).as_dict(),
            "controller_ms_median": float(np.median(self.controller_ms)),
            "allocation_ms_median": float(np.median(self.allocation_ms)),
            "link": {"sent": self.link_sent, "dropped": self.link_dropped},
            "theta_z_deg": math.degrees(self.theta_z_rad),
            "rotor_failures": self.rotor_failures,
            "landing_required_at_s": self.landing_required_at_s,
            "outcome": self.outcome,
            "landing_reason": self.landing_reason,
        }
        if self.estimates is not None:
            est_err = np.linalg.norm(self.estimates[:, 0:3] - self.states[:, 0:3], axis=1)
            out["estimator"] = {
                "mean_position_error_m": float(est_err.mean()),
                "max_position_error_m": float(est_err.max()),
                "mocap_samples_dropped": self.mocap_dropped,
                "samples_refused": self.estimator_refused,
            }
            assert self.disturbance_force_n is not None and self.disturbance_torque_nm is not None
            out["disturbance_force_n_end"] = self.disturbance_force_n[-1].tolist()
            out["disturbance_torque_nm_end"] = self.disturbance_torque_nm[-1].tolist()
        return out


def hover_forces(cfg: MarsConfig) -> np.ndarray:
    """Balanced rotor forces that hold everything lifted (cable payload included) level."""
    geo = geometry(cfg)
    alloc = BalancedAllocator(geo.G_M, geo.f_min_n, geo.f_max_n)
    return alloc.solve(np.array([cfg.total_mass_kg * GRAVITY_MPS2, 0.0, 0.0, 0.0])).f


def run(spec: RunSpec, flight_controller: FlightController | None = None) -> RunResult:
    """Fly ``spec``; a prepared ``flight_controller`` may be passed in (benchmarks inspect it)."""
    cfg = spec.config
    believed = spec.believed
    vq = virtual_quadrotor(believed, spec.model)
    fc = flight_controller or make_flight_controller(believed, spec.control, vq)
    plant = spec.plant
    ph = AssemblyPhysics(cfg, spec.physics, spec.wind, spec.faults, plant)
    substeps = max(1, round(1.0 / (spec.rate_hz * spec.physics.dt_s)))
    period = substeps * spec.physics.dt_s
    traj = spec.trajectory
    duration = traj.duration_s if spec.duration_s is None else spec.duration_s
    steps = round(duration / period) + 1
    f_hover = hover_forces(cfg)
    ph.reset()  # on the gear: where a landing ends
    ground_z = float(ph.position[2])
    ph.reset(tuple(traj.start), yaw_rad=traj.flat(0.0).yaw, rotor_forces_n=f_hover)
    fac = believed.unit.thr_mdl_fac
    applied = force_to_command(f_hover, ph.f_min, ph.f_max, fac)
    believed_geo = geometry(believed)
    fc.reset(believed_geo.G_M @ hover_forces(believed))
    estimated = fc.estimator is not None
    mocap = MotionCapture(plant.mocap, plant.seed) if estimated and plant.mocap else None
    gyros = Gyros(plant.imu, cfg.n_units, plant.seed) if estimated and plant.imu else None
    if fc.estimator is not None:  # start from the first sample, as it is seen before take-off
        x_start = ph.body_state()
        first = None
        if mocap is not None:
            mocap.observe(0.0, x_start[0:3], x_start[3:7])
            first = next(iter(mocap.deliver(math.inf)), None)
        fc.estimator.initialise(0.0, x_start[0:3] if first is None else first.position_m,
                                x_start[3:7] if first is None else first.quaternion)
    link: InMemoryLink[np.ndarray] = InMemoryLink(spec.link)
    nr = ph.n_rotors
    # the leader's failsafes, decided as it decides them: a landing from where the body is when
    # motion capture is lost, or when a rotor failure leaves too little headroom; a landing
    # may run past the trajectory's end, by at most `LANDING_ALLOWANCE_S`
    sup = None
    if fc.estimator is not None and mocap is not None:
        sup = FlightSupervisor(Mission(traj, (("segment0", 0.0, duration),)), ground_z,
                               GroundThrust.of(believed_geo.f_min_n, believed_geo.mass_kg))
    total = steps + (round(LANDING_ALLOWANCE_S / period) if sup is not None else 0)
    steps, planned = total, steps
    t_arr = np.zeros(steps)
    states = np.zeros((steps, 13))
    estimates = np.zeros((steps, 13)) if estimated else None
    dist_f = np.zeros((steps, 3)) if estimated else None
    dist_m = np.zeros((steps, 3)) if estimated else None
    ref_x, _ = references(traj.flat_at(np.arange(steps) * period), cfg.total_mass_kg)
    ref_p, ref_q = ref_x[:, 0:3], ref_x[:, 3:7]  # the plan at every step, computed at once
    forces = np.zeros((steps, nr))
    wrench = np.zeros((steps, 4))
    feasible = np.ones(steps, dtype=bool)
    c_ms = np.zeros(steps)
    a_ms = np.zeros(steps)
    payload = np.zeros((steps, 3)) if ph.cable else None
    crashed, reason = False, ""
    outcome = "completed"
    health = _RotorHealth(spec, fc, ph, period, float(np.mean(f_hover)))
    fly, ref_t0 = traj, 0.0  # the reference flown now, and when it began
    wall0 = time.perf_counter()
    k = 0
    for k in range(steps):
        t = k * period
        if k >= planned and (sup is None or sup.mode != DESCENT):
            k -= 1
            break  # the trajectory flown to its end
        health.report(t)
        x = ph.body_state()
        est = fc.estimator
        fly_on = None
        if est is not None:
            if mocap is not None:
                for sample in mocap.deliver(t):
                    est.correct_pose(sample.t_s, sample.position_m, sample.quaternion)
            if gyros is not None:
                reading = gyros.sample(t, ph.rates)
                if reading is not None:
                    est.correct_gyro(reading)
        if sup is not None:
            assert est is not None
            xe = est.state()
            est.grounded = sup.grounded()
            lost = est.health().since_last_s > sup.settings.state_loss_s
            if lost:  # the units' own attitudes, rates and heights, as the leader takes them
                if sup.mode == MISSION:
                    est.forget_horizontal_disturbance()
                fly_on = xe = blind_state(est, xe, x[3:7], x[10:13], x[2], x[9])
            if health.hover_load is not None and sup.rotors_failed(t, xe, *health.hover_load):
                ref_t0, fly = _new_reference(sup, ref_p, ref_q, k, period, cfg)
            decision = sup.step(t, xe, state_lost=lost)
            if decision.new_reference:
                ref_t0, fly = _new_reference(sup, ref_p, ref_q, k, period, cfg)
            if decision.end is not None:
                outcome = decision.end
                if outcome.startswith("crashed: "):  # the failure detector's
                    crashed, reason = True, f"{outcome.removeprefix('crashed: ')} at t = {t:.2f} s"
                k -= 1
                break
        thrust = sup.ground_thrust_n(t) if sup is not None else None
        step = fc.step(t - ref_t0, fly, fly_on if est is not None else x) if thrust is None \
            else fc.ground_step(thrust, sup.ground.settings, fly_on)
        if not (spec.link_outages and window_left_s(t, spec.link_outages)):
            link.send(t, force_to_command(step.allocation.f, ph.f_min, ph.f_max, fac),
                      window_left_s(t, spec.link_stalls) if spec.link_stalls else 0.0)
        for cmd in link.receive(t):
            applied = cmd
        t_arr[k], states[k] = t, x
        if est is not None:
            assert estimates is not None and dist_f is not None and dist_m is not None
            estimates[k], dist_f[k], dist_m[k] = step.state, est.disturbance_force_n, \
                est.disturbance_torque_nm
        forces[k], wrench[k], feasible[k] = step.allocation.f, step.wrench, step.allocation.feasible
        c_ms[k], a_ms[k] = step.controller_ms + step.estimator_ms, step.allocation_ms
        if payload is not None:
            payload[k] = ph.payload_position
        xs = x.tolist()
        px, py, pz, qw, qx, qy, qz = xs[0:7]
        rx, ry, rz = ref_p[k].tolist()
        if not math.isfinite(sum(xs)):  # an infinity or a nan anywhere
            crashed, reason = True, f"state not finite at t = {t:.2f} s"
            break
        if qx * qx + qy * qy > 0.5 * (qw * qw + qx * qx + qy * qy + qz * qz):  # tilt > 90 deg
            crashed, reason = True, f"flipped over at t = {t:.2f} s"
            break
        if (px - rx) ** 2 + (py - ry) ** 2 + (pz - rz) ** 2 > spec.crash_position_error_m ** 2:
            crashed, reason = True, (f"position error above {spec.crash_position_error_m} m at "
                                     f"t = {t:.2f} s")
            break
        if t > 1.0 and pz > -0.05 and rz < -0.5:
            crashed, reason = True, f"hit the ground at t = {t:.2f} s"
            break
        if k + 1 == steps and sup is not None and sup.mode == DESCENT:
            outcome = f"a landing not on the ground after {LANDING_ALLOWANCE_S:g} s"
        ph.set_commands(applied)
        health.commanded(t, applied)
        for _ in range(substeps):
            ph.step()
            if mocap is not None and mocap.due(ph.t_s) and not (
                    spec.mocap_outages and window_left_s(ph.t_s, spec.mocap_outages)):
                mocap.observe(ph.t_s, ph.position, ph.quaternion)
    n = k + 1
    est = fc.estimator
    if crashed:
        outcome = "crashed"
    return RunResult(
        t_arr[:n], states[:n], ref_p[:n], ref_q[:n], forces[:n], wrench[:n], feasible[:n],
        c_ms[:n], a_ms[:n], None if payload is None else payload[:n], crashed, reason,
        time.perf_counter() - wall0, link.stats.sent, link.stats.dropped, vq.theta_z_rad,
        None if estimates is None else estimates[:n], None if dist_f is None else dist_f[:n],
        None if dist_m is None else dist_m[:n], plant.name, plant.seed,
        mocap.dropped if mocap is not None else 0,
        (est.health().refused_gate + est.health().refused_time) if est is not None else 0,
        health.failures, health.landing_required_at_s, outcome,
        sup.landing_reason if sup is not None else None)


LANDING_ALLOWANCE_S = 20.0  # a failsafe landing from 5 m braking 2 m/s takes about 15 s


def _new_reference(sup: FlightSupervisor, ref_p: np.ndarray, ref_q: np.ndarray, k: int,
                   period_s: float, cfg: MarsConfig) -> tuple[float, Trajectory]:
    """The supervisor's new reference from step ``k`` on: the plan's rows rewritten (what the
    run's errors and crash judge compare with), its start time and trajectory returned."""
    traj = sup.trajectory
    assert traj is not None
    ref_x, _ = references(traj.flat_at(np.arange(len(ref_p) - k) * period_s), cfg.total_mass_kg)
    ref_p[k:], ref_q[k:] = ref_x[:, 0:3], ref_x[:, 3:7]
    return sup.ref_t0_s, traj


class _RotorHealth:
    """The followers' rotor monitoring in one process: ESC speed reports from the physics at
    ``spec.esc_rate_hz`` judged against the commands applied; a failed rotor is pinned in the
    allocation and the virtual quadrotor re-derived, as the leader does on a rotor report.
    ``hover_load`` (feasible, the largest rotor's share of its top force in a hover) is what
    the supervisor judges once a failure is seen (`FlightSupervisor.rotors_failed`, which lands
    beyond `LANDING_LOAD_LIMIT`); ``landing_required_at_s`` records when that limit was first
    passed (also where no supervisor flies: the perfect-state path)."""

    def __init__(self, spec: RunSpec, fc: FlightController, ph: AssemblyPhysics,
                 period_s: float, initial_force_n: float) -> None:
        self.spec, self.fc, self.ph = spec, fc, ph
        self.geo = geometry(spec.believed)
        u = spec.believed.unit
        on = spec.esc_rate_hz > 0 and ph.rotor_speeds_rps is not None
        self.monitor = RotorMonitor(ph.n_rotors, u.k_f, u.rotor_speed_max_rps, 0.0,
                                    u.motor_tau_s, period_s, initial_force_n) if on else None
        self.every = max(1, round(1.0 / (spec.esc_rate_hz * period_s))) if on else 0
        self.k = 0
        self.fixed: dict[int, float] = {}
        self.failures: list[dict[str, float]] = []
        self.landing_required_at_s: float | None = None
        self.hover_load: tuple[bool, float] | None = None

    def commanded(self, t_s: float, commands: np.ndarray) -> None:
        if self.monitor is not None:
            u = self.spec.believed.unit
            self.monitor.commanded(t_s, command_to_force(np.asarray(commands), u.f_min_n,
                                                         u.f_max_n, u.thr_mdl_fac))

    def report(self, t_s: float) -> None:
        """One ESC report at ``t_s`` (every ``every`` periods)."""
        self.k += 1
        if self.monitor is None or self.k % self.every:
            return
        speeds = self.ph.rotor_speeds_rps
        assert speeds is not None
        known = set(self.monitor.failed)
        changed = False
        for failure in self.monitor.observe(0, speeds * (60.0 / (2 * math.pi)), t_s):
            if failure.rotor not in known:
                self.failures.append({"rotor": failure.rotor, "time_s": failure.time_s,
                                      "speed_fraction": failure.speed_fraction})
            self.fixed[failure.rotor] = failure.force_n
            changed = True
        if not changed:
            return
        try:
            self.fc.set_fixed_rotors(self.spec.believed, dict(self.fixed))
        except RuntimeError:  # too few rotors left for a virtual quadrotor: keep the last one
            return
        feasible, load = self.fc.hover_load(self.geo.mass_kg, self.geo.f_max_n)
        self.hover_load = (feasible, load)
        if self.landing_required_at_s is None and (not feasible or load > LANDING_LOAD_LIMIT):
            self.landing_required_at_s = t_s
