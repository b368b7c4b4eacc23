"""`mars sim` and `mars bench sim`: the simulator on its own, for any MAVLink client."""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
import uuid
from pathlib import Path

from flightstack.control.failsafe import OFFBOARD_LOSS_ACTIONS
from flightstack.docking.interface import SEPARATION_TURN_DEG
from flightstack.mission.faults import FOREVER_S
from flightstack.runtime.arguments import (
    DELAY_MS,
    DURATION_S,
    PROBABILITY,
    RATE_HZ,
    SEED,
    STALLS_PER_MIN,
    TIME_S,
    base_port,
    number,
    port,
    vector,
)
from flightstack.runtime.commandline import (
    ALLOCATION_HELP,
    CONFIG_HELP,
    CONTROLLER_HELP,
    EXIT_BAD_INPUT,
    EXIT_FAILURE,
    EXIT_OK,
    HOST_HELP,
    LINK_PROFILE_HELP,
    PLANNED_HELP,
    STALLS_HELP,
    add_path_arguments,
    add_plant_arguments,
    load_or_exit,
    plant_arguments_problem,
    refuse_unavailable,
    run_command,
    trajectory_name,
)
from flightstack.wire.link import LINK_PROFILES
from flightstack.wire.ports import GCS_PORT, MAX_UNITS


def _fault(text: str):
    from sim_bridge.physics import RotorFault

    parts = text.split(":")
    if len(parts) != 4:
        raise argparse.ArgumentTypeError("--fault: expected UNIT:MOTOR:TIME_S:COMMAND, "
                                         "e.g. 1:3:5.0:0")
    try:
        return RotorFault(int(parts[0]), int(parts[1]), float(parts[2]), float(parts[3]))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--fault {text}: not numbers") from None


def plant_from_args(args: argparse.Namespace):
    """The `PlantProfile` of ``--profile``, ``--mismatch`` and ``--seed``; ValueError names the
    flag."""
    from sim_bridge.plant import profile

    problem = plant_arguments_problem(args)
    if problem:
        raise ValueError(problem)
    return profile(args.profile, args.mismatch, args.seed)


def add_sim_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="run the simulator (PX4 SITL stand-in) on its own",
                       description="Simulate an assembly behind one MAVLink endpoint per unit: "
                       "unit i sends from SIM_PORT+i to BASE_PORT+i and answers whoever talks "
                       "to it; the assembly's ODOMETRY goes to the motion-capture port.")
    p.add_argument("config", nargs="?", help="the assembly (or --mission)")
    p.add_argument("--mission", metavar="NAME|FILE", help="a docking mission's fleet instead of "
                   "an assembly: free and docked bodies, one motion-capture rigid body per unit "
                   "(component 25 + unit), servo commands for the docking interfaces")
    p.add_argument("--no-repulsion", action="store_true", help="--mission: separation turns "
                   "the rings to neutral")
    p.add_argument("--repulsion-turn", type=number(above=15, at_most=30, unit="deg"),
                   default=SEPARATION_TURN_DEG,
                   metavar="DEG", help="--mission: the rings' turn for separation, "
                   f"15 < DEG <= 30 (default {SEPARATION_TURN_DEG:g}: polarity reversed, a 3.7 N "
                   "push; 16: a 0.3 N one)")
    p.add_argument("--truth", metavar="FILE.npz", help="--mission: every unit's true state at "
                   "every period, the bodies and the latch's events, written at the end")
    p.add_argument("--lockstep", action="store_true", help="advance only on every armed unit's "
                   "command (deterministic); default: real time")
    p.add_argument("--physics", choices=("builtin", "jsbsim"), default="builtin",
                   help="builtin (default: the compiled rigid-body plant) or jsbsim (its "
                   "cross-check)")
    p.add_argument("--rate", type=RATE_HZ, default=500.0,
                   help="control rate, Hz (default 500)")
    p.add_argument("--telemetry-rate", type=RATE_HZ, default=100.0,
                   help="Hz (default 100)")
    p.add_argument("--host", default="127.0.0.1", help=HOST_HELP)
    p.add_argument("--base-port", type=base_port, default=14540, help="clients' base port")
    p.add_argument("--sim-port", type=number(integer=True, at_least=1024,
                   at_most=65535 - MAX_UNITS), default=14580, help="simulator's base port")
    p.add_argument("--mocap-port", type=port, action="append", default=None,
                   help="a leader's ODOMETRY port (repeat for a standby; default 14530)")
    p.add_argument("--mocap-loss", type=vector(2, at_least=0, at_most=FOREVER_S, unit="s"),
                   action="append", default=[], metavar="FROM_S,DURATION_S",
                   help="fault: no motion-capture samples for a while (repeatable)")
    p.add_argument("--mocap-forge", type=TIME_S,
                   action="append", default=[],
                   metavar="FROM_S",
                   help="fault: 1 s of forged (unsigned and wrongly signed) motion capture")
    p.add_argument("--wind", type=vector(3, at_most=50, unit="m/s"), default=(0.0, 0.0, 0.0),
                   metavar="N,E,D", help="mean wind, m/s (NED)")
    p.add_argument("--gust", type=number(at_least=0, at_most=30, unit="m/s"), default=0.0,
                   help="RMS gust per axis, m/s")
    p.add_argument("--fault", type=_fault, action="append", default=[],
                   metavar="UNIT:MOTOR:TIME_S:COMMAND", help="stick a rotor (repeatable)")
    p.add_argument("--noise", type=number(at_least=0, at_most=100), default=0.0,
                   help="scale of sensor noise on telemetry (1 = 1 cm, 0.5 deg, ...; 0 = exact)")
    p.add_argument("--seed", type=SEED, default=0)
    add_plant_arguments(p)
    p.add_argument("--drag", type=number(at_least=0, at_most=100, unit="N/(m/s)"), default=0.0,
                   help="linear drag, N/(m/s)")
    p.add_argument("--offboard-timeout", type=number(above=0, at_most=60, unit="s"), default=0.5,
                   help="PX4's COM_OF_LOSS_T: offboard signal silent this long, s, and the unit "
                   "fails safe (default 0.5)")
    p.add_argument("--offboard-loss-action", choices=OFFBOARD_LOSS_ACTIONS, default="land",
                   help="PX4's COM_OBL_RC_ACT, flown by the unit's own PX4-like controllers: "
                   "land (default: hold the position, descend at 0.7 m/s, disarm on the "
                   "ground), hold (position and height; PX4's default Position mode without "
                   "sticks), terminate (motors off)")
    p.add_argument("--key", help="hex signing key (default: $MARS_SIGNING_KEY when set): sign "
                   "everything sent, refuse unsigned motor commands")
    p.add_argument("--accept-unsigned-commands", action="store_true",
                   help="with a key: still take unsigned motor commands (MAVSDK cannot sign)")
    p.add_argument("--duration", type=DURATION_S,
                   help="stop after this much simulated time, s")
    p.add_argument("--log", help="write the truth (pose, rotor thrusts, events) to this .rrd")
    p.add_argument("--recording-id", default=None, help="the flight's Rerun recording id (the "
                   "leader's, to open both files as one recording)")
    p.add_argument("--log-rate", type=RATE_HZ, default=None,
                   metavar="HZ",
                   help="truth samples per second (default: every control period)")
    p.add_argument("--tlog", help="write every MAVLink frame sent and received to this .tlog")
    p.add_argument("--ulog", metavar="PREFIX", help="each unit's PX4 log, PREFIX-unit{i}.ulg "
                   "(ULog: PX4's topics, parameters and failsafe messages; MAVLink units)")
    p.add_argument("--gcs", nargs="?", type=port, const=GCS_PORT, default=None, metavar="PORT",
                   help="a ground-station link per unit, as PX4 SITL's: each unit's status, "
                   "parameters and position go to this UDP port on --host (default "
                   f"{GCS_PORT}, QGroundControl's) and it answers whoever talks to it there; "
                   "unsigned, motor commands refused")
    p.add_argument("--dds", nargs="?", const="", default=None, metavar="NAMESPACE[@DOMAIN]",
                   help="units are PX4 v1.15 behind the Micro XRCE-DDS Agent instead of MAVLink "
                   "endpoints: their uXRCE-DDS topics under rt/NAMESPACE/fmu/ (a template with "
                   "{unit} or {sysid}; default unit{unit}) on DDS domain DOMAIN (default 0); "
                   "real time only")
    p.set_defaults(run=run_sim)


def run_sim(args: argparse.Namespace) -> int:
    from sim_bridge.physics import PhysicsParams, Wind
    from sim_bridge.server import SimServer

    if (args.config is None) == (args.mission is None):
        print("error: mars sim: give an assembly (CONFIG) or --mission, not both",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    cfg = load_or_exit(args.config) if args.mission is None else None
    if args.rate <= 0 or args.telemetry_rate <= 0:
        print("error: --rate, --telemetry-rate: must be positive", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.log_rate is not None and not 0 < args.log_rate <= args.rate:
        print(f"error: --log-rate: expected a rate in (0, {args.rate:g}] Hz, got "
              f"{args.log_rate:g}", file=sys.stderr)
        return EXIT_BAD_INPUT
    key = None
    key_text = args.key or os.environ.get("MARS_SIGNING_KEY")
    if key_text:
        try:
            key = bytes.fromhex(key_text)
        except ValueError:
            key = b""
        if len(key) != 32:
            print("error: --key: expected 64 hex digits (32 bytes)", file=sys.stderr)
            return EXIT_BAD_INPUT
    if args.mission is not None:
        return _run_fleet_sim(args, key)
    assert cfg is not None
    try:
        plant = plant_from_args(args)
        physics = make_physics(cfg, args.physics, PhysicsParams(drag_linear_nspm=args.drag),
                               Wind(args.wind, args.gust, args.seed), tuple(args.fault), plant)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    for flag, given in (("--gcs", args.gcs is not None), ("--ulog", args.ulog is not None)):
        if given and args.dds is not None:
            print(f"error: {flag}: the MAVLink units' only; --dds units have none",
                  file=sys.stderr)
            return EXIT_BAD_INPUT
    dds = None
    if args.dds is not None:
        from flightstack.wire.px4_msgs import parse_dds_target

        try:
            dds = parse_dds_target(args.dds, "--dds")
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return EXIT_BAD_INPUT
    opts = _sim_options(args, key, dds)
    try:
        server = SimServer(cfg, physics, opts)
    except (OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    units = f"{args.host}:{args.sim_port}+i -> {args.base_port}+i" if dds is None else \
        f"DDS domain {dds.domain}, rt/{dds.namespace}/fmu/"
    return _serve(server, f"{cfg.name}, {cfg.n_units} unit(s)", plant, units, args)


def _serve(server, what: str, plant, units: str, args: argparse.Namespace) -> int:
    """Say what is served, serve until the duration ends, SIGTERM or Ctrl-C, close the server
    and print its statistics."""
    signal.signal(signal.SIGTERM, lambda *_: server.stop())
    print(f"mars sim: {what}, {'lockstep' if args.lockstep else 'real time'} at "
          f"{args.rate:g} Hz, {plant.name} plant (seed {plant.seed}); unit i: {units}; "
          f"mocap -> {', '.join(map(str, args.mocap_port or [14530]))}",
          file=sys.stderr, flush=True)
    try:
        server.run(args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        server.close()
    print(json.dumps(server.stats(), default=float), flush=True)
    return EXIT_OK


def _sim_options(args: argparse.Namespace, key: bytes | None, dds=None):
    from sim_bridge.server import SensorNoise, SimFaults, SimOptions

    n = args.noise
    noise = SensorNoise(0.01 * n, 0.01 * n, 0.0087 * n, 0.005 * n, 0.05 * n, args.seed)
    return SimOptions(host=args.host, client_base_port=args.base_port,
                      sim_base_port=args.sim_port,
                      mocap_peer_ports=tuple(args.mocap_port or [14530]),
                      faults=SimFaults(tuple(args.mocap_loss), tuple(args.mocap_forge)),
                      rate_hz=args.rate, telemetry_hz=args.telemetry_rate,
                      lockstep=args.lockstep, offboard_timeout_s=args.offboard_timeout,
                      offboard_loss_action=args.offboard_loss_action,
                      noise=noise, key=key, log_path=args.log,
                      refuse_unsigned=not args.accept_unsigned_commands,
                      recording_id=args.recording_id or str(uuid.uuid4()),
                      log_rate_hz=args.log_rate, tlog_path=args.tlog, dds=dds,
                      gcs_port=args.gcs, ulog_prefix=args.ulog)


def _run_fleet_sim(args: argparse.Namespace, key: bytes | None) -> int:
    """`mars sim --mission`: a docking mission's fleet behind the units' endpoints."""
    from flightstack.docking.missions import load_docking_mission, mission_unit
    from sim_bridge.fleet import FleetPhysics, FleetStart
    from sim_bridge.fleet_server import FleetServer
    from sim_bridge.interface import InterfaceModel
    from sim_bridge.physics import PhysicsParams, Wind

    if refuse_unavailable("mars sim --mission", (
        ("--physics jsbsim", args.physics != "builtin"), ("--fault", bool(args.fault)),
        ("--mocap-forge", bool(args.mocap_forge)), ("--dds", args.dds is not None),
        ("--log", bool(args.log)), ("--noise", args.noise != 0.0)), "a docking fleet"):
        return EXIT_BAD_INPUT
    try:
        mission = load_docking_mission(args.mission)
        plant = plant_from_args(args)
        interface = InterfaceModel(repulsion=not args.no_repulsion,
                                   repulsion_turn_deg=args.repulsion_turn)
        fleet = FleetPhysics(mission_unit(mission), mission.ports,
                             FleetStart(tuple((x, y) for x, y in mission.positions_m)),
                             PhysicsParams(drag_linear_nspm=args.drag),
                             plant, Wind(args.wind, args.gust, args.seed), interface)
        fleet.prepare(mission.steps)  # every body it will make, before the clock runs
        server = FleetServer(mission, fleet, _sim_options(args, key),
                             Path(args.truth) if args.truth else None)
    except (OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    return _serve(server, f"docking mission {mission.name}, {mission.n_units} units", plant,
                  f"{args.host}:{args.sim_port}+i -> {args.base_port}+i", args)


def make_physics(cfg, backend: str, params, wind, faults, plant=None):
    """The physics backend by name (the JSBSim one mirrors the built-in interface and models
    the ideal plant only)."""
    if backend == "jsbsim":
        from sim_bridge.jsbsim_backend import JSBSimPhysics

        if plant is not None and plant.name != "ideal":
            raise ValueError("--physics jsbsim: models the ideal plant only; add --profile ideal")
        return JSBSimPhysics(cfg, params, wind, faults)
    from sim_bridge.physics import AssemblyPhysics

    return AssemblyPhysics(cfg, params, wind, faults, plant)


def add_bench_parser(bench_sub: argparse._SubParsersAction) -> None:
    p = bench_sub.add_parser("sim", help="physics steps per second")
    p.add_argument("--json", action="store_true")
    p.add_argument("--seconds", type=number(above=0, at_most=3600, unit="s"), default=2.0,
                   help="simulated seconds per case")
    p.set_defaults(run=run_bench_sim)


def run_bench_sim(args: argparse.Namespace) -> int:
    import numpy as np

    from flightstack.model.config import PayloadSpec, load_config
    from flightstack.model.geometry import geometry
    from sim_bridge.physics import AssemblyPhysics
    from sim_bridge.plant import PROFILES, profile

    rows = []
    for base in ("1", "2x1", "2x2"):
        for with_payload in (False, True):
            cfg = load_config(base)
            if with_payload:  # 1 kg on a 1 m cable below the centroid: the assembly hovers
                cx, cy, _ = geometry(cfg).centroid_m
                cfg = cfg.with_payload(PayloadSpec("suspended", 1.0, (cx, cy, 0.05),
                                                   cable_length_m=1.0))
            row: dict[str, object] = {"config": base, "units": cfg.n_units,
                                      "suspended_payload": with_payload}
            for name in PROFILES:  # both plants, interleaved run by run (same machine load)
                ph = AssemblyPhysics(cfg, plant_profile=profile(name))
                ph.set_commands(ph.hover_commands())  # rotors already spun up to hover:
                ph.reset((0.0, 0.0, -5.0), rotor_forces_n=ph.command_forces().copy())
                ph.set_commands(ph.hover_commands())  # the ideal plant then holds still
                start_m = ph.position.copy()
                steps = round(args.seconds / ph.params.dt_s)
                runs = []
                for _ in range(5):
                    t0 = time.perf_counter()
                    for _ in range(steps // 5):
                        ph.step()
                    runs.append((steps // 5) / (time.perf_counter() - t0))
                row[f"{name}_steps_per_s_median"] = float(np.median(runs))
                # what was timed: the physics clock's advance and the hovering body's drift
                row[f"{name}_steps"] = 5 * (steps // 5)
                row[f"{name}_simulated_s"] = ph.t_s
                row[f"{name}_hover_drift_m"] = float(np.linalg.norm(ph.position - start_m))
            rows.append(row)
    if args.json:
        print(json.dumps({"rows": rows, "target_steps_per_s_4_units_payload": 20000}))
        return EXIT_OK
    print(f"{'config':<8}{'units':>6}{'payload':>10}{'realistic steps/s':>19}"
          f"{'ideal steps/s':>15}{'realistic / ideal':>19}   (medians of 5)")
    for r in rows:
        real, ideal = r["realistic_steps_per_s_median"], r["ideal_steps_per_s_median"]
        print(f"{r['config']:<8}{r['units']:>6}{'suspended' if r['suspended_payload'] else '-':>10}"
              f"{real:>19,.0f}{ideal:>15,.0f}{real / ideal:>19.2f}")
    print("target: >= 20,000 steps/s for 4 units with a suspended payload, realistic plant")
    return EXIT_OK


def add_run_parser(sub: argparse._SubParsersAction) -> None:
    from flightstack.control.choices import ALLOCATIONS, CONTROLLERS

    p = sub.add_parser("run", help="fly in-process: controller + allocation against the physics",
                       description="Closed loop in one process through an in-memory link with "
                       "the network link's delay model. Starts hovering at the trajectory's start "
                       "(1.5 m up by default).")
    p.add_argument("config", help=CONFIG_HELP.replace(" (default 2x1)", ""))
    p.add_argument("--trajectory", type=trajectory_name, default="circle", help=PLANNED_HELP)
    add_path_arguments(p, 1.0, "circle laps flown (default 1)")
    p.add_argument("--duration", type=DURATION_S,
                   help="s (default: the trajectory's)")
    p.add_argument("--controller", choices=CONTROLLERS, default="apc", help=CONTROLLER_HELP)
    p.add_argument("--allocation", choices=ALLOCATIONS, default="balanced", help=ALLOCATION_HELP)
    p.add_argument("--model", choices=("equal", "unequal"), default="equal",
                   help="the virtual quadrotor's arms: equal (default) or unequal")
    p.add_argument("--delay-ms", type=DELAY_MS, default=10.0,
                   help="mean one-way link delay, ms (default 10)")
    p.add_argument("--jitter-ms", type=DELAY_MS, default=0.0,
                   help="link delay's spread, ms (default 0)")
    p.add_argument("--loss", type=PROBABILITY, default=0.0,
                   help="share of the command packets lost: wifi 0..0.45 (in bursts), "
                   "independent 0..0.99 (default 0)")
    p.add_argument("--link-profile", choices=LINK_PROFILES, default=LINK_PROFILES[0],
                   help=LINK_PROFILE_HELP)
    p.add_argument("--stalls-per-min", type=STALLS_PER_MIN, default=0.0,
                   help=STALLS_HELP.format(0.0))
    p.add_argument("--seed", type=SEED, default=0,
                   help="draws the plant, sensors, wind, link")
    add_plant_arguments(p)
    p.add_argument("--state", choices=("estimate", "truth"), default="estimate",
                   help="estimate (default): motion capture through the estimator; truth: the "
                   "simulator's exact state (the ideal plant always flies on it)")
    p.add_argument("--believe", metavar="CONFIG", help="the configuration the controller "
                   "believes (default: CONFIG itself); e.g. 2x1-rigid --believe 2x1 is an "
                   "unmodelled payload")
    p.add_argument("--wind", type=vector(3, at_most=50, unit="m/s"), default=(0.0, 0.0, 0.0),
                   metavar="N,E,D", help="mean wind, m/s (NED)")
    p.add_argument("--gust", type=number(at_least=0, at_most=30, unit="m/s"), default=0.0,
                   help="Dryden turbulence RMS, m/s")
    p.add_argument("--sensor-noise", type=number(at_least=0, at_most=100), default=1.0,
                   metavar="SCALE",
                   help="scale of the motion-capture and IMU noise (default 1 = 0.5 mm, 0.2 deg, "
                   "Iris IMUs); the estimator stays tuned for 1")
    p.add_argument("--payload-kg", type=number(at_least=0, at_most=100, unit="kg"), default=0.0,
                   metavar="KG",
                   help="a rigid payload the controller does not know, 0.1 m below the units' "
                   "centre")
    p.add_argument("--fault", action="append", default=[], metavar="KIND@T[:ARGS]",
                   help="rotor@T:UNIT,MOTOR[,FRACTION], link-burst@T:DURATION_S, "
                   "link-stall@T:DURATION_S or mocap-loss@T[:DURATION_S] (repeatable; see "
                   "`mars fly --fault`)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(run=run_inprocess)


def run_inprocess(args: argparse.Namespace) -> int:
    from flightstack.control.chatter import STEADY_AFTER_S, chatter_text
    from flightstack.mission.trajectories import TrajectoryInfeasible
    from sim_bridge.closed_loop import run
    from sim_bridge.run_options import RunOptions, build_spec

    opts = RunOptions.from_args(args)
    cfg = load_or_exit(args.config)
    believed = load_or_exit(args.believe) if args.believe else None
    try:
        spec = build_spec(opts, cfg, believed)
    except TrajectoryInfeasible as exc:
        print(f"error: --trajectory {args.trajectory}: infeasible for {cfg.name}: {exc}",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    plant = spec.plant
    believed = spec.believed
    result = run(spec)
    summary = {"config": cfg.name, "believed": believed.name, "trajectory": args.trajectory,
               "controller": args.controller, "allocation": args.allocation,
               "state": spec.state_source, **result.summary()}
    too_close = False
    if spec.plan is not None:  # judged on the truth, with the true assembly's footprint
        from flightstack.planning.collision import flown_clearance

        clearance, at_s = flown_clearance(spec.plan.map, cfg, result.t, result.states)
        summary.update(plan=spec.plan.summary(), margin_m=spec.plan.map.margin_m,
                       min_clearance_m=clearance, min_clearance_at_s=at_s)
        too_close = clearance < spec.plan.map.margin_m
    if args.json:
        print(json.dumps(summary))
    else:
        believe = f" (controller believes {believed.name})" if args.believe else ""
        print(f"{cfg.name}{believe}: {args.trajectory} with {args.controller} + "
              f"{args.allocation} allocation, link delay {args.delay_ms:g} ms; {plant.name} "
              f"plant, seed {plant.seed}, on the {spec.state_source} state")
        print(f"  position error mean {summary['mean_position_error_m']:.4f} m, max "
              f"{summary['max_position_error_m']:.4f} m; attitude error mean "
              f"{summary['mean_attitude_error_deg']:.2f} deg, max "
              f"{summary['max_attitude_error_deg']:.2f} deg")
        print(f"  {summary['sim_s']:.1f} s simulated in {summary['wall_s']:.1f} s; controller "
              f"{summary['controller_ms_median']:.3f} ms, allocation "
              f"{summary['allocation_ms_median']:.3f} ms (medians)")
        print(f"  rotor commands: {chatter_text(summary)} (after the first {STEADY_AFTER_S:g} s)")
        if "estimator" in summary:
            est = summary["estimator"]
            d = summary["disturbance_force_n_end"]
            print(f"  estimate vs truth: mean {est['mean_position_error_m']:.4f} m; external "
                  f"force at the end [{d[0]:.2f}, {d[1]:.2f}, {d[2]:.2f}] N (NED)")
        for f in result.rotor_failures:
            print(f"  rotor {f['rotor']} found failed at {f['time_s']:.2f} s "
                  f"({100 * f['speed_fraction']:.0f} % of top speed)")
        if result.landing_reason is not None:
            print(f"  {result.outcome} ({result.landing_reason}), as `mars fly` would")
        if spec.plan is not None:
            pl = spec.plan
            print(f"  plan through map {pl.map.name}: {pl.summary()['length_m']} m in "
                  f"{pl.trajectory.duration_s:.1f} s, yaw {pl.summary()['yaw_range_deg']} deg; "
                  f"closest to an obstacle {summary['min_clearance_m']:.3f} m at "
                  f"{summary['min_clearance_at_s']:.1f} s (the map's margin "
                  f"{pl.map.margin_m:g} m{', NOT kept' if too_close else ''})")
        if result.crashed:
            print(f"  CRASHED: {result.crash_reason}")
    # a crash, a failsafe's landing, a landing that never reached the ground or a plan's margin
    # not kept is not a success
    return EXIT_OK if result.outcome == "completed" and not too_close else EXIT_FAILURE


def main(argv: list[str] | None = None) -> int:
    """`python -m sim_bridge ARGS`: `mars sim ARGS`."""
    parser = argparse.ArgumentParser(prog="python -m sim_bridge", allow_abbrev=False)
    add_sim_parser(parser.add_subparsers(dest="command", required=True))
    return run_command(parser.parse_args(["sim", *(sys.argv[1:] if argv is None else argv)]))


def add_dock_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("dock", help="fly a docking mission in-process: dock, fly docked, separate",
                       description="Units take off apart, dock in the air, fly as one assembly "
                       "and separate, in one process (free and docked bodies with the magnets' "
                       "force map; one controller per body, rebuilt on every dock and "
                       "separation). Judged on the simulator's truth.")
    p.add_argument("mission", nargs="?", default="dock-separate",
                   help="dock-separate (default), assemble-L3, or a docking mission TOML")
    p.add_argument("--profile", choices=("realistic", "ideal"), default="realistic",
                   help="realistic (default) or ideal plant (see `mars fly --help`)")
    p.add_argument("--seed", type=SEED, default=0,
                   help="draws the plant and its sensors")
    p.add_argument("--no-repulsion", action="store_true",
                   help="separate by turning the ring to neutral: the units fly apart")
    p.add_argument("--repulsion-turn", type=number(above=15, at_most=30, unit="deg"),
                   default=SEPARATION_TURN_DEG,
                   metavar="DEG", help="the ring's turn for separation, 15 < DEG <= 30 (default "
                   f"{SEPARATION_TURN_DEG:g}: polarity reversed, a 3.7 N push; 16: a 0.3 N one)")
    p.add_argument("--approach-lateral-mm", type=number(at_least=-100, at_most=100, unit="mm"),
                   default=0.0,
                   help="error put into every final approach, across the docking axis")
    p.add_argument("--approach-yaw-deg", type=number(at_least=-45, at_most=45, unit="deg"),
                   default=0.0,
                   help="yaw error put into every final approach")
    p.add_argument("--log", metavar="FILE.rrd", help="Rerun recording (default "
                   "logs/dock-MISSION-TIME.rrd)")
    p.add_argument("--json", action="store_true", help="stdout: one JSON object")
    p.set_defaults(run=run_dock)


def run_dock(args: argparse.Namespace) -> int:
    from flightstack.control.chatter import chatter_text
    from flightstack.docking.missions import load_docking_mission
    from flightstack.docking.recording import write_docking_recording
    from sim_bridge.docking_loop import DockingFlight, DockingRunSpec
    from sim_bridge.interface import InterfaceModel
    from sim_bridge.plant import profile

    try:
        mission = load_docking_mission(args.mission)
        interface = InterfaceModel(repulsion=not args.no_repulsion,
                                   repulsion_turn_deg=args.repulsion_turn)
        spec = DockingRunSpec(mission, profile(args.profile, seed=args.seed), interface,
                              approach_lateral_m=args.approach_lateral_mm * 1e-3,
                              approach_yaw_deg=args.approach_yaw_deg)
        flight = DockingFlight(spec)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    summary = flight.run()
    stamp = time.strftime("%Y%m%d-%H%M%S")
    path = Path(args.log or f"logs/dock-{mission.name}-{stamp}.rrd")
    summary["recording"] = str(write_docking_recording(
        path, flight.truth_rows(), flight.rows_bodies, flight.unit.size_m, summary))
    if args.json:
        print(json.dumps(summary, default=float))
    else:
        print(f"{mission.name}: {mission.n_units} units, {spec.plant.name} plant, seed "
              f"{spec.plant.seed}; {'completed' if summary['completed'] else 'NOT completed'} "
              f"in {summary['sim_s']:.1f} s simulated ({summary['wall_s']:.0f} s)")
        for d in summary["docks"]:  # type: ignore[union-attr]
            print(f"  dock {d['units']}: {'ok' if d['success'] else 'FAILED'} after "
                  f"{d['attempts']} approach(es); height error "
                  f"{d.get('height_error_m', float('nan')):.3f} m, peak x/y acceleration "
                  f"{d.get('peak_xy_accel_mps2', float('nan')):.2f} m/s^2 (z "
                  f"{d.get('peak_z_accel_mps2', float('nan')):.2f}), time to lock "
                  f"{d.get('time_to_lock_s')} s from capture, {d.get('seated_to_lock_s')} s "
                  "from full insertion (the latch's delay: an input, the paper's figure)")
        for s in summary["separations"]:  # type: ignore[union-attr]
            print(f"  separation {s['units']}: {'ok' if s['success'] else 'FAILED'}; max tilt "
                  f"{s.get('max_tilt_deg', float('nan')):.1f} deg, stable after "
                  f"{s.get('time_to_stable_s')} s")
        print(f"  rotor commands: {chatter_text(summary)}")
        if summary["crashed"]:
            print(f"  CRASHED: {summary['crash_reason']}")
        print(f"  recording: {summary['recording']}")
    return EXIT_OK if summary["completed"] else EXIT_FAILURE
