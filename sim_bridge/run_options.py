"""The options of one in-process flight (`mars run`) as a value: parsed from the command line,
turned back into one, and built into a `RunSpec`.

A campaign samples these and prints ``argv()`` beside each result, so any run of it is one
`mars run ... --json` line away; the round trip (options -> command line -> options) is exact
because floats are written with ``repr``.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field, fields, replace

from flightstack.mission.faults import FOREVER_S, parse_fault
from flightstack.model.config import MarsConfig, PayloadSpec

# the in-process engine carries out these `--fault` kinds; the others need processes
INPROCESS_FAULTS = ("rotor", "link-burst", "link-stall", "mocap-loss")
PAYLOAD_DROP_M = 0.1  # an unmodelled payload hangs rigidly this far below the units' centre


@dataclass(frozen=True)
class RunOptions:
    """Every flag of `mars run`, with its default."""

    config: str
    trajectory: str = "circle"
    laps: float = 1.0
    speed: float = 1.0  # m/s
    radius: float = 1.5  # m
    altitude: float = 1.5  # m above ground
    duration: float | None = None  # s (default: the trajectory's)
    controller: str = "apc"
    allocation: str = "balanced"
    model: str = "equal"
    delay_ms: float = 10.0
    jitter_ms: float = 0.0
    loss: float = 0.0
    link_profile: str = "wifi"
    stalls_per_min: float = 0.0
    seed: int = 0
    profile: str = "realistic"
    mismatch: float | None = None
    state: str = "estimate"
    believe: str | None = None
    wind: tuple[float, float, float] = (0.0, 0.0, 0.0)  # mean wind, m/s NED
    gust: float = 0.0  # Dryden RMS, m/s
    sensor_noise: float = 1.0  # scale of motion-capture and IMU noise (estimator tuned for 1)
    payload_kg: float = 0.0  # an unmodelled rigid payload
    fault: tuple[str, ...] = field(default=())  # KIND@T[:ARGS], in-process kinds only

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> RunOptions:
        values = {f.name: getattr(args, f.name) for f in fields(cls)}
        values["wind"] = tuple(float(v) for v in values["wind"])
        values["fault"] = tuple(values["fault"] or ())
        return cls(**values)

    def argv(self) -> list[str]:
        """The `mars` arguments that fly exactly this run (defaults left out)."""
        out = ["run", self.config]
        default = RunOptions(self.config)
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "config" or value == getattr(default, f.name):
                continue
            # FLAG=VALUE: a value such as "-0.1,1.4,0.0" must not read as a flag
            flag = "--" + f.name.replace("_", "-")
            if f.name == "fault":
                out += [f"{flag}={text}" for text in value]
            elif f.name == "wind":
                out.append(f"{flag}=" + ",".join(repr(float(v)) for v in value))
            else:
                out.append(f"{flag}={value!r}" if isinstance(value, float) else
                           f"{flag}={value}")
        return out

    def command_line(self) -> str:
        return " ".join(["mars", *self.argv(), "--json"])

    def with_(self, **changes: object) -> RunOptions:
        return replace(self, **changes)  # type: ignore[arg-type]


def build_spec(opts: RunOptions, cfg: MarsConfig, believed: MarsConfig | None = None):
    """The `RunSpec` of ``opts`` for the loaded ``cfg`` (and ``--believe`` configuration).
    ValueError names the flag; TrajectoryInfeasible when the path cannot be flown."""
    from flightstack.mission.missions import PLAN_PREFIX
    from flightstack.mission.trajectories import check_feasible, named
    from flightstack.model.abstraction import virtual_quadrotor
    from flightstack.runtime.commandline import plant_arguments_problem
    from flightstack.wire.link import LinkModel
    from sim_bridge.closed_loop import RunSpec
    from sim_bridge.physics import RotorFault, Wind
    from sim_bridge.plant import profile

    if believed is not None and believed.n_units != cfg.n_units:
        raise ValueError(f"--believe {opts.believe}: {believed.n_units} unit(s), but {cfg.name} "
                         f"has {cfg.n_units}")
    problem = plant_arguments_problem(argparse.Namespace(profile=opts.profile,
                                                         mismatch=opts.mismatch))
    if problem:
        raise ValueError(problem)
    if not opts.gust >= 0:
        raise ValueError(f"--gust: expected an RMS speed >= 0, got {opts.gust:g}")
    if not opts.sensor_noise >= 0:
        raise ValueError(f"--sensor-noise: expected a scale >= 0, got {opts.sensor_noise:g}")
    if opts.sensor_noise != 1.0 and opts.profile == "ideal":
        raise ValueError("--sensor-noise: the ideal plant has exact sensors; use --profile "
                         "realistic")
    tuned = profile(opts.profile, opts.mismatch, opts.seed)
    plant = _noisier(tuned, opts.sensor_noise)
    model = believed or cfg
    if opts.payload_kg:
        if not opts.payload_kg > 0:
            raise ValueError(f"--payload-kg: expected a mass > 0, got {opts.payload_kg:g}")
        if cfg.payload is not None:
            raise ValueError(f"--payload-kg: {cfg.name} already carries a payload")
        xs = [u.position_m[0] for u in cfg.units]
        ys = [u.position_m[1] for u in cfg.units]
        cfg = cfg.with_payload(PayloadSpec("rigid", opts.payload_kg,
                                           (sum(xs) / len(xs), sum(ys) / len(ys),
                                            PAYLOAD_DROP_M)))
    rotor_faults, link_out, link_stall, mocap_out = [], [], [], []
    for text in opts.fault:
        fault = parse_fault(text, cfg.n_units)
        if fault.kind not in INPROCESS_FAULTS:
            raise ValueError(f"--fault {text}: {fault.kind} needs the processes; fly it with "
                             f"`mars fly --fault` (in-process: {', '.join(INPROCESS_FAULTS)})")
        if fault.kind == "rotor":
            unit, motor = int(fault.args[0]), int(fault.args[1])  # checked by parse_fault
            fraction = fault.args[2] if len(fault.args) > 2 else 0.0
            rotor_faults.append(RotorFault(unit, motor, fault.time_s, fraction))
        elif fault.kind in ("link-burst", "link-stall"):
            if len(fault.args) > 1:
                raise ValueError(f"--fault {text}: in-process, the link carries every unit's "
                                 "commands (give DURATION_S only)")
            (link_out if fault.kind == "link-burst" else link_stall).append(
                (fault.time_s, fault.args[0]))
        else:
            mocap_out.append((fault.time_s, fault.args[0] if fault.args else FOREVER_S))
    try:
        link = LinkModel(opts.delay_ms * 1e-3, opts.jitter_ms * 1e-3, opts.loss, opts.seed,
                         opts.link_profile, opts.stalls_per_min)
    except ValueError as exc:
        raise ValueError(f"--loss: {exc}") from None  # the flags' types check the rest
    start = (0.0, 0.0, -opts.altitude)
    planned = None
    if opts.trajectory.startswith(PLAN_PREFIX):
        from flightstack.planning.planner import PlanError, plan_named

        try:  # planned for the assembly the controller believes in, as a lab would
            planned = plan_named(model, opts.trajectory, start, opts.speed, opts.model)
        except PlanError as exc:
            raise ValueError(f"--trajectory {opts.trajectory}: {exc}") from None
        traj = planned.trajectory
    else:
        traj = named(opts.trajectory, start, opts.laps, opts.speed, opts.radius, opts.duration)
    vq = virtual_quadrotor(model, opts.model)
    check_feasible(traj, vq.mass_kg, vq.inertia_virtual_kgm2, vq.G_V, vq.f_rotor_min_n,
                   vq.f_rotor_max_n, vq.theta_z_rad)
    return RunSpec(cfg, traj, opts.controller, opts.allocation, opts.model, link,
                   wind=Wind(opts.wind, opts.gust, opts.seed), faults=tuple(rotor_faults),
                   duration_s=opts.duration, model_config=model if model is not cfg else None,
                   plant=plant, state=opts.state, link_outages=tuple(link_out),
                   link_stalls=tuple(link_stall),
                   mocap_outages=tuple(mocap_out), tuned_plant=tuned, plan=planned)


def load_spec(opts: RunOptions):
    """`build_spec` with the configurations loaded by name or path (ConfigError if invalid)."""
    from flightstack.model.config import load_config

    cfg = load_config(opts.config)
    return build_spec(opts, cfg, load_config(opts.believe) if opts.believe else None)


def _noisier(plant, scale: float):
    """``plant`` with its motion capture and IMU noise scaled by ``scale``."""
    if scale == 1.0:
        return plant
    mocap = plant.mocap and replace(plant.mocap,
                                    position_noise_m=plant.mocap.position_noise_m * scale,
                                    attitude_noise_rad=plant.mocap.attitude_noise_rad * scale)
    imu = plant.imu and replace(plant.imu, gyro_noise_density=plant.imu.gyro_noise_density * scale,
                                accel_noise_density=plant.imu.accel_noise_density * scale)
    return plant.with_(mocap=mocap, imu=imu)
