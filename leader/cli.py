"""Command line of the leader (`python -m leader`, `mars leader`)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from flightstack.runtime.arguments import (
    DELAY_MS,
    RATE_HZ,
    TIME_S,
    number,
)
from flightstack.runtime.commandline import (
    ALLOCATION_HELP,
    CONTROLLER_HELP,
    EXIT_BAD_INPUT,
    EXIT_FAILURE,
    EXIT_OK,
    PLANNED_HELP,
    add_flight_arguments,
    add_path_arguments,
    load_or_exit,
    read_key,
    refuse_unavailable,
    run_command,
    trajectory_name,
)


def add_leader_arguments(p: argparse.ArgumentParser) -> None:
    from flightstack.control.choices import ALLOCATIONS, CONTROLLERS

    add_flight_arguments(p)
    p.add_argument("--trajectory", type=trajectory_name, default="circle", help=PLANNED_HELP)
    p.add_argument("--mission", help="mission TOML file (instead of --trajectory)")
    add_path_arguments(p, 2.0, "circle laps flown (default 2)")
    p.add_argument("--rate", type=RATE_HZ, default=500.0,
                   help="control rate, Hz (default 500)")
    p.add_argument("--controller", choices=CONTROLLERS, default="apc", help=CONTROLLER_HELP)
    p.add_argument("--allocation", choices=ALLOCATIONS, default="balanced", help=ALLOCATION_HELP)
    p.add_argument("--link-delay-ms", type=DELAY_MS,
                   default=10.0,
                   help="nominal link delay the APC predicts over (default 10)")
    p.add_argument("--state", choices=("estimate", "truth"), default="estimate",
                   help="estimate (default): fuse motion-capture poses in the estimator; truth: "
                   "fly on full ODOMETRY states as they come (the ideal simulator's feed)")
    p.add_argument("--log", help="Rerun recording to write (.rrd)")
    p.add_argument("--recording-id", default=None, help="the flight's Rerun recording id "
                   "(the simulator's, to open both files as one recording; default: a new one)")
    p.add_argument("--log-rate", type=RATE_HZ, default=None,
                   metavar="HZ",
                   help="recording rate (default: every control step)")
    p.add_argument("--cpu", type=number(integer=True, at_least=0, at_most=4095), default=None,
                   help="pin the control loop to this CPU (Linux; its logger goes elsewhere)")
    p.add_argument("--connect-timeout", type=number(above=0, at_most=3600, unit="s"), default=60.0,
                   help="s to wait for motion capture and followers (default 60)")
    p.add_argument("--standby", action="store_true",
                   help="run as the hot standby (system id 251, ports base-11 and base-21): "
                   "shadow the primary and take over when it is silent for 50 ms")
    p.add_argument("--standby-feed", action=argparse.BooleanOptionalAction, default=True,
                   help="primary: stream the controller state to a hot standby every period "
                   "(default on; --no-standby-feed when no standby runs)")
    p.add_argument("--exit-at", type=TIME_S, default=None,
                   metavar="T_S",
                   help="fault injection: vanish (no goodbye) at this simulator time")
    p.add_argument("--overload-at", default=None, metavar="T_S,MS",
                   help="fault injection: from this simulator time every control period also "
                   "burns MS milliseconds of CPU (a computer too slow for its loop)")
    p.add_argument("--stall-at", type=TIME_S, default=None, metavar="T_S",
                   help="fault injection (mars fly's): at this simulator time, say so on the "
                   "descriptor of --stall-fd (the launcher then stops this process a while)")
    p.add_argument("--stall-fd", type=number(integer=True, at_least=3, at_most=65535),
                   default=None, help=argparse.SUPPRESS)
    p.add_argument("--no-repulsion", action="store_true",
                   help="--docking: the interfaces do not repel; parts are flown apart")
    p.add_argument("--approach-lateral-mm", type=number(at_least=-100, at_most=100, unit="mm"),
                   default=0.0,
                   help="--docking: error put into every final approach, across the axis")
    p.add_argument("--approach-yaw-deg", type=number(at_least=-45, at_most=45, unit="deg"),
                   default=0.0,
                   help="--docking: yaw error put into every final approach")
    p.add_argument("--references", metavar="FILE.npz",
                   help="--docking: write every unit's reference at every period here")


def run_leader(args: argparse.Namespace) -> int:
    import uuid

    from flightstack.control.flight import ControlSpec
    from flightstack.mission.missions import PLAN_PREFIX, MissionSpec, Segment, load_mission
    from flightstack.wire.ports import PortPlan
    from leader.app import Leader, LeaderOptions, print_summary
    from leader.sockets import LeaderError

    if args.docking is not None:
        return _run_docking_leader(args)
    cfg = load_or_exit(args.config)
    n_cpus = os.cpu_count() or 1
    if args.cpu is not None and not 0 <= args.cpu < n_cpus:
        print(f"error: --cpu: expected 0..{n_cpus - 1} on this machine, got {args.cpu}",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.log_rate is not None and not 0 < args.log_rate <= args.rate:
        print(f"error: --log-rate: expected a rate in (0, {args.rate:g}] Hz (the control rate), "
              f"got {args.log_rate:g}", file=sys.stderr)
        return EXIT_BAD_INPUT
    key = read_key(args)
    if key is None:
        return EXIT_BAD_INPUT
    if args.mission:
        mission = load_mission(args.mission)
    else:
        mission = MissionSpec((Segment(args.trajectory, args.laps, args.speed, args.radius),),
                              altitude_m=args.altitude)
    plans = {}
    if any(seg.trajectory.startswith(PLAN_PREFIX) for seg in mission.segments):
        from flightstack.model.config import ConfigError
        from flightstack.planning.planner import PlanError, plan_mission

        try:  # before any socket opens: a plan that fails starts nothing
            plans = plan_mission(cfg, mission)
        except (ConfigError, PlanError) as exc:
            print(f"error: {'--mission' if args.mission else '--trajectory'}: {exc}",
                  file=sys.stderr)
            return EXIT_BAD_INPUT
        for name, planned in plans.items():
            print(f"leader: {name}: {planned.summary()}", file=sys.stderr, flush=True)
    try:
        control = ControlSpec(args.controller, args.allocation, rate_hz=args.rate,
                              prediction_s=args.link_delay_ms * 1e-3, state=args.state)
        opts = LeaderOptions(PortPlan(args.base_port, args.host), key, args.lockstep, mission,
                             plans, control, connect_timeout_s=args.connect_timeout, cpu=args.cpu,
                             log_path=Path(args.log) if args.log else None,
                             recording_id=args.recording_id or str(uuid.uuid4()),
                             log_rate_hz=args.log_rate, standby=args.standby,
                             standby_feed=args.standby_feed, exit_at_s=args.exit_at,
                             overload_at=_overload(args.overload_at),
                             stall_at=_stall(args.stall_at, args.stall_fd))
        leader = Leader(cfg, opts)
    except (LeaderError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    # the mission is done only when flown to its end (or, for a standby, not needed)
    return _fly(leader, print_summary, ("completed", "standby, not needed"))


def _overload(text: str | None) -> tuple[float, float] | None:
    """``--overload-at T_S,MS``; ValueError names the flag."""
    if text is None:
        return None
    try:
        t_s, ms = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--overload-at: expected T_S,MS (two numbers), got {text!r}") from None
    if not (t_s >= 0 and ms > 0):
        raise ValueError(f"--overload-at: the time must be >= 0 and the load > 0 ms, got {text}")
    return t_s, ms


def _stall(at_s: float | None, fd: int | None) -> tuple[float, int] | None:
    """``--stall-at T_S`` with ``--stall-fd``; ValueError names the flag."""
    if at_s is None:
        return None
    if fd is None:
        raise ValueError("--stall-at: needs --stall-fd, the launcher's pipe (mars fly --fault "
                         "leader-stall@T:S)")
    return at_s, fd


def _run_docking_leader(args: argparse.Namespace) -> int:
    """`mars leader --docking MISSION [--lockstep]`: the docking mission's leader."""
    from flightstack.control.flight import ControlSpec
    from flightstack.docking.missions import load_docking_mission
    from flightstack.docking.pilot import ApproachErrors, DockingHardware
    from flightstack.wire.ports import PortPlan
    from leader.docking_app import DockingLeader, DockingLeaderOptions, print_summary
    from leader.sockets import LeaderError

    if refuse_unavailable("--docking", (
        ("--standby", args.standby), ("--mission", bool(args.mission)),
        ("--exit-at", args.exit_at is not None), ("--log", bool(args.log)),
        ("--overload-at", args.overload_at is not None),
        ("--stall-at", args.stall_at is not None),
        ("--controller/--allocation",
         (args.controller, args.allocation) != ("apc", "balanced"))), "a docking mission"):
        return EXIT_BAD_INPUT
    key = read_key(args)
    if key is None:
        return EXIT_BAD_INPUT
    try:
        mission = load_docking_mission(args.docking)
        control = ControlSpec("apc", "balanced", "equal", args.rate,
                              args.link_delay_ms * 1e-3, state=args.state)
        opts = DockingLeaderOptions(
            PortPlan(args.base_port, args.host), key, control,
            DockingHardware(repulsion=not args.no_repulsion),
            ApproachErrors(args.approach_lateral_mm * 1e-3, args.approach_yaw_deg),
            connect_timeout_s=args.connect_timeout,
            references_path=Path(args.references) if args.references else None,
            lockstep=args.lockstep, cpu=args.cpu)
        leader = DockingLeader(mission, opts)
    except (LeaderError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    return _fly(leader, print_summary, ("completed",))


def _fly(leader, print_summary, done: tuple[str, ...]) -> int:
    """Run a built leader to its end (SIGTERM interrupts it), close it, print its summary; the
    exit code says whether its outcome is one of ``done``."""
    from flightstack.runtime.children import terminated_as_interrupt
    from leader.sockets import LeaderError

    try:
        with terminated_as_interrupt():
            summary = leader.run()
    except LeaderError as exc:
        print(f"error: leader: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    except KeyboardInterrupt:
        print("leader: interrupted", file=sys.stderr)
        return 130
    finally:
        leader.close()
    print_summary(summary)
    return EXIT_OK if summary["outcome"] in done else EXIT_FAILURE


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m leader", description="the leader process",
                                     allow_abbrev=False)
    add_leader_arguments(parser)
    parser.set_defaults(run=run_leader)
    return run_command(parser.parse_args(sys.argv[1:] if argv is None else argv))
