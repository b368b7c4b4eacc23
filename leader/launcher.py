"""`mars fly`: the simulator, one follower per unit and the leader as separate OS processes over
UDP, a mission flown to the end, every process ended, and a summary.

The same processes can be started by hand on different machines (`mars sim`, `mars follower`,
`mars leader` with matching ``--base-port`` and ``--host``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import secrets
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from flightstack.control.chatter import chatter_text
from flightstack.control.failsafe import OFFBOARD_LOSS_ACTIONS
from flightstack.mission.missions import PLAN_PREFIX
from flightstack.runtime.arguments import (
    DURATION_S,
    RATE_HZ,
    SEED,
    base_port,
    number,
    port,
)
from flightstack.runtime.children import dies_with_parent, terminated_as_interrupt
from flightstack.runtime.commandline import (
    ALLOCATION_HELP,
    CONFIG_HELP,
    CONTROLLER_HELP,
    EXIT_BAD_INPUT,
    EXIT_FAILURE,
    EXIT_OK,
    LOCKSTEP_HELP,
    PLANNED_HELP,
    add_link_arguments,
    add_path_arguments,
    add_plant_arguments,
    link_argv,
    link_model,
    load_or_exit,
    plant_arguments_problem,
    refuse_unavailable,
    trajectory_name,
)
from flightstack.runtime.cpu_usage import CpuMeter, cores_over, cpu_line
from flightstack.runtime.scheduling import pin_process
from flightstack.wire.ports import GCS_PORT

EXIT_ABORTED = -1  # inside this module: a child failed; mars fly exits EXIT_FAILURE
KEEP_OUTPUT_ENV = "MARS_KEEP_OUTPUT"  # set: every process's stdout and stderr are kept
# a completed flight whose truth tracked worse than this (mean over the tracking window) exits
# 1: ten times the default flight's 4-5 mm mean
FLY_TRUTH_MEAN_LIMIT_M = 0.05
STOP_GRACE_S = 1.5  # an interrupted flight's children get this long together, then are killed
LOST_UNIT_SETTLE_S = 6.0  # after the leader, for a lost unit's own PX4 to land and disarm
END_GRACE_S = 10.0  # a finished flight's: they write their summaries and flush their recordings

REPO_LOGS = Path("logs")


def _judge_clearance(summary: dict, map_name: str, cfg, truth_path: Path) -> None:
    """The truth's closest approach to the plan's obstacles, with the true footprint; a flight
    that came closer than the map's margin did not complete its task."""
    from flightstack.planning.collision import flown_clearance
    from flightstack.planning.maps import resolve_map
    from flightstack.records.tables import truth_poses

    obstacle_map = resolve_map(map_name)
    try:
        t, states = truth_poses([truth_path])
    except ValueError as exc:
        summary["min_clearance_error"] = str(exc)
        return
    clearance, at_s = flown_clearance(obstacle_map, cfg, t, states)
    summary.update(margin_m=obstacle_map.margin_m, min_clearance_m=clearance,
                   min_clearance_at_sim_s=at_s)
    if summary["outcome"] == "completed" and clearance < obstacle_map.margin_m:
        summary["outcome"] = (f"completed, but the truth came within {clearance:.3f} m of an "
                              f"obstacle (the map's margin {obstacle_map.margin_m:g} m)")


def add_fly_arguments(p: argparse.ArgumentParser) -> None:
    from flightstack.control.choices import ALLOCATIONS, CONTROLLERS
    from flightstack.docking.interface import SEPARATION_TURN_DEG

    p.add_argument("config", nargs="?", default="2x1", help=CONFIG_HELP)
    p.add_argument("--trajectory", type=trajectory_name, default="circle", help=PLANNED_HELP)
    add_path_arguments(p, None, "circle laps flown (default 2, about 30 s in all)",
                       altitude=False)
    p.add_argument("--duration", type=DURATION_S,
                   help="approximate flight time, s (sets the laps)")
    p.add_argument("--lockstep", action="store_true", help=LOCKSTEP_HELP)
    p.add_argument("--mission", metavar="NAME|FILE", help="a docking mission (dock-separate, "
                   "assemble-L3 or a TOML file): the units take off apart, dock, fly, separate; "
                   "judged on the simulator's truth")
    p.add_argument("--no-repulsion", action="store_true",
                   help="--mission: separation turns the rings to neutral: the units fly apart")
    p.add_argument("--repulsion-turn", type=number(above=15, at_most=30, unit="deg"),
                   default=SEPARATION_TURN_DEG,
                   metavar="DEG", help="--mission: the rings' turn for separation, "
                   f"15 < DEG <= 30 (default {SEPARATION_TURN_DEG:g}: polarity reversed, a 3.7 N "
                   "push; 16: a 0.3 N one)")
    add_link_arguments(p, jitter_ms=2.0, loss=0.002, stalls_per_min=1.0)
    p.add_argument("--offboard-loss-action", choices=OFFBOARD_LOSS_ACTIONS, default="land",
                   help="what each simulated unit's PX4 flies when its follower falls silent "
                   "(COM_OBL_RC_ACT, after COM_OF_LOSS_T = 0.5 s): land (default), hold, "
                   "terminate")
    p.add_argument("--controller", choices=CONTROLLERS, default="apc", help=CONTROLLER_HELP)
    p.add_argument("--allocation", choices=ALLOCATIONS, default="balanced", help=ALLOCATION_HELP)
    p.add_argument("--vehicle", default="sim", metavar="sim|mavsdk|px4-dds[:NS[@DOMAIN]]",
                   help="how followers reach their simulated unit: pymavlink (default), MAVSDK "
                        "4.x, or PX4 v1.15's uXRCE-DDS topics (the simulator then speaks DDS; "
                        "namespace template default unit{unit}, domain default 0); the last "
                        "two in real time only")
    p.add_argument("--base-port", type=base_port, default=14540,
                   help="port plan base (default 14540; see docs/processes-and-ports.md)")
    p.add_argument("--log", help="Rerun recording (default logs/fly-CONFIG-TIME.rrd); the "
                   "simulator's truth goes beside it (-truth.rrd), with one .tlog per process")
    p.add_argument("--log-rate", type=RATE_HZ, default=None,
                   metavar="HZ",
                   help="recording rate of the leader and the simulator (default: every "
                        "control step, 500 Hz)")
    p.add_argument("--seed", type=SEED, default=0,
                   help="draws the simulated plant and sensors")
    add_plant_arguments(p)
    p.add_argument("--gcs", nargs="?", type=port, const=GCS_PORT, default=None, metavar="PORT",
                   help="a ground-station link on every simulated unit, as PX4 SITL's: status, "
                   f"parameters and position to this UDP port (default {GCS_PORT}, "
                   "QGroundControl's), answering whoever talks to it there; MAVLink units only")
    p.add_argument("--standby", action="store_true",
                   help="also run a hot-standby leader that takes over when the primary is "
                   "silent for 50 ms")
    p.add_argument("--fault", action="append", default=[], metavar="KIND@T[:ARGS]",
                   help="inject a fault at simulator time T (repeatable): rotor@T:UNIT,MOTOR"
                   "[,FRACTION], follower-kill@T:UNIT, leader-kill@T, leader-overload@T:MS, "
                   "leader-stall@T:S, "
                   "mocap-loss@T[:DURATION], mocap-forge@T, link-burst@T:DURATION[,UNIT], "
                   "link-stall@T:DURATION[,UNIT]")
    p.add_argument("--json", action="store_true", help="stdout: one JSON object")


class _Child:
    def __init__(self, name: str, args: list[str], env: dict[str, str], folder: Path,
                 cpus: set[int] | None = None, pass_fds: tuple[int, ...] = ()) -> None:
        self.name = name
        self.err_path = folder / f"{name}.stderr"
        self.out_path = folder / f"{name}.stdout"
        self._err = self.err_path.open("w")
        self._out = self.out_path.open("w")
        self.popen = subprocess.Popen([sys.executable, *args], stdout=self._out,
                                      stderr=self._err, env=env, pass_fds=pass_fds,
                                      preexec_fn=dies_with_parent())
        if cpus:
            pin_process(self.popen.pid, cpus)

    def alive(self) -> bool:
        return self.popen.poll() is None

    def stop(self, grace_s: float = STOP_GRACE_S) -> None:
        stop_all([self], grace_s)

    def close_files(self) -> None:
        self._err.close()
        self._out.close()

    def json(self) -> dict | None:
        for line in reversed(self.out_path.read_text().splitlines()):
            line = line.strip()
            if line.startswith("{"):
                try:
                    return json.loads(line)
                except json.JSONDecodeError:
                    return None
        return None

    def stderr_tail(self, lines: int = 15) -> str:
        return "\n".join(self.err_path.read_text().splitlines()[-lines:])


@dataclass(frozen=True)
class CpuPlan:
    """Where each process runs in real time: the leader's control loop alone on the last CPU
    (its logger beside it at the lowest priority), the simulator (the world, which does not
    wait) on the others, and the followers anywhere: at a priority below both, the kernel runs
    each where the CPU is free, beside the leader or the simulator."""

    leader: int | None = None
    world: set[int] | None = None
    followers: set[int] | None = None


def stop_all(children: list[_Child], grace_s: float = STOP_GRACE_S) -> None:
    """Ask every child still running to end (SIGTERM, the last started first), give them
    ``grace_s`` together, kill what is left; every child has ended when this returns."""
    for c in reversed(children):
        if c.alive():
            c.popen.terminate()
    deadline = time.monotonic() + grace_s
    for c in reversed(children):
        try:
            c.popen.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            c.popen.kill()
            c.popen.wait()
        c.close_files()


def _cpu_plan(lockstep: bool) -> CpuPlan:
    """The real-time plan (this launcher moves beside the simulator); on one CPU, or in lockstep
    where nothing waits on the wall clock, no pinning."""
    n_cpus = os.cpu_count() or 1
    if n_cpus < 2 or lockstep:
        return CpuPlan()
    world = set(range(n_cpus - 1))
    pin_process(0, world)
    return CpuPlan(n_cpus - 1, world, set(range(n_cpus)))


def _follower_vehicle(vehicle: str, dds, port: int) -> str:
    """A follower's ``--vehicle`` for the flight's choice (its own MAVSDK port, the DDS
    target)."""
    if dds is not None:
        return f"px4-dds:{dds.spec()}"
    return "sim" if vehicle == "sim" else f"mavsdk:udpin://127.0.0.1:{port}"


def run_fly(args: argparse.Namespace) -> int:
    """``mars fly``: the processes of one flight, started, watched and ended; the summary
    judged on the simulator's truth. Docking missions go to ``run_docking_fly``."""
    try:
        link_model(args, args.seed)
    except ValueError as exc:
        print(f"error: --link-loss: {exc}", file=sys.stderr)  # the flags' types check the rest
        return EXIT_BAD_INPUT
    return _in_scratch(_run_fly, args)


def _in_scratch(fly: Callable[[argparse.Namespace, Path], int],
                args: argparse.Namespace) -> int:
    """Run ``fly`` with a scratch folder for the children's output, removed afterwards unless
    a child failed (then its path is printed with the error, for the full output) or
    ``$MARS_KEEP_OUTPUT`` is set."""
    folder = Path(tempfile.mkdtemp(prefix="mars-fly-"))
    kept = bool(os.environ.get(KEEP_OUTPUT_ENV))

    try:
        with terminated_as_interrupt():  # SIGTERM ends the flight as Ctrl-C does
            code = fly(args, folder)
        kept = kept or code == EXIT_ABORTED
        if kept and code != EXIT_ABORTED:
            print(f"mars fly: every process's output kept in {folder}", file=sys.stderr)
        return EXIT_FAILURE if code == EXIT_ABORTED else code
    finally:
        if not kept:
            shutil.rmtree(folder, ignore_errors=True)


def _run_fly(args: argparse.Namespace, folder: Path) -> int:
    import numpy as np

    if args.mission:
        return run_docking_fly(args, folder)
    cfg = load_or_exit(args.config)
    if args.log_rate is not None and not 0 < args.log_rate <= 500.0:
        print(f"error: --log-rate: expected a rate in (0, 500] Hz (the control rate), got "
              f"{args.log_rate:g}", file=sys.stderr)
        return EXIT_BAD_INPUT
    problem = plant_arguments_problem(args)
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return EXIT_BAD_INPUT
    from flightstack.mission.faults import parse_fault, process_arguments

    try:
        faults = [parse_fault(text, cfg.n_units) for text in args.fault]
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.gcs is not None and args.vehicle.startswith("px4-dds"):
        print("error: --gcs: a ground-station link is MAVLink; --vehicle px4-dds units speak "
              "DDS", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.lockstep and any(f.kind == "leader-stall" for f in faults):
        print("error: --fault leader-stall: real time only (in lockstep time waits for the "
              "leader anyway)", file=sys.stderr)
        return EXIT_BAD_INPUT
    fault_args = process_arguments(faults, cfg.n_units)
    killed = {f"follower{int(f.args[0])}" for f in faults if f.kind == "follower-kill"}
    if any(f.kind == "leader-kill" for f in faults):
        killed.add("leader")
    dds = None
    if args.vehicle == "px4-dds" or args.vehicle.startswith("px4-dds:"):
        from flightstack.wire.px4_msgs import parse_dds_target

        try:
            dds = parse_dds_target(args.vehicle[len("px4-dds:"):])
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return EXIT_BAD_INPUT
    elif args.vehicle not in ("sim", "mavsdk"):
        print(f"error: --vehicle: expected sim, mavsdk or px4-dds[:NAMESPACE[@DOMAIN]], got "
              f"{args.vehicle!r}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.vehicle != "sim" and args.lockstep:
        print(f"error: --vehicle {args.vehicle} runs in real time only (only the MAVLink "
              "simulator endpoints carry the lockstep tick)", file=sys.stderr)
        return EXIT_BAD_INPUT
    laps = args.laps
    if laps is None:
        if args.duration is not None:
            lap_s = 2 * math.pi * args.radius / args.speed
            laps = max(0.25, (args.duration - 12.0) / lap_s)
        else:
            laps = 2.0
    stamp = time.strftime("%Y%m%d-%H%M%S")
    log_path = Path(args.log) if args.log else REPO_LOGS / f"fly-{cfg.name}-{stamp}.rrd"
    log_path.parent.mkdir(parents=True, exist_ok=True)
    stem = log_path.with_suffix("")
    truth_path = Path(f"{stem}-truth.rrd")
    standby_log = Path(f"{stem}-standby.rrd")
    tlogs = {"sim": Path(f"{stem}-sim.tlog")} | {
        f"follower{i}": Path(f"{stem}-follower{i}.tlog") for i in range(cfg.n_units)}
    rate_args = ["--log-rate", str(args.log_rate)] if args.log_rate is not None else []
    env = dict(os.environ, MARS_SIGNING_KEY=secrets.token_hex(32), PYTHONUNBUFFERED="1")
    b = args.base_port
    common = ["--base-port", str(b)] + (["--lockstep"] if args.lockstep else [])
    cpus = _cpu_plan(args.lockstep)
    children: list[_Child] = []
    recording = str(uuid.uuid4())
    t_start = time.monotonic()
    meter = CpuMeter()
    stalls = [f for f in faults if f.kind == "leader-stall"]
    stall = _Stall(stalls[0].args[0]) if stalls else None
    try:
        sim_args = ["-m", "flightstack.cli", "sim", args.config, "--base-port", str(b),
                    "--sim-port", str(b + 40), "--mocap-port", str(b - 10),
                    *(["--mocap-port", str(b - 11)] if args.standby else []),
                    *(["--accept-unsigned-commands"] if args.vehicle == "mavsdk" else []),
                    *(["--dds", dds.spec()] if dds is not None else []),
                    *(["--gcs", str(args.gcs)] if args.gcs is not None else []),
                    *fault_args["sim"],
                    "--log", str(truth_path), "--recording-id", recording,
                    "--tlog", str(tlogs["sim"]), "--profile", args.profile,
                    *(["--ulog", str(stem)] if dds is None else []),
                    "--offboard-loss-action", args.offboard_loss_action, "--seed",
                    str(args.seed), *(["--mismatch", str(args.mismatch)]
                                      if args.mismatch is not None else []), *rate_args]
        # the simulator stands in for the world, which does not wait: on the CPU it shares with
        # the followers it runs first (they have a period of slack, it has none)
        children.append(_Child("sim", sim_args + (["--lockstep"] if args.lockstep else []),
                               env, folder, cpus.world))
        for i in range(cfg.n_units):
            children.append(_Child(f"follower{i}", [
                "-m", "follower", args.config, "--unit", str(i), *common,
                *link_argv(args), "--tlog", str(tlogs[f"follower{i}"]),
                "--vehicle", _follower_vehicle(args.vehicle, dds, b + i),
                *fault_args[f"follower{i}"]],
                env, folder, cpus.followers))
        leader_args = [
            "-m", "leader", args.config, *common, "--trajectory", args.trajectory,
            "--laps", str(laps), "--speed", str(args.speed), "--radius", str(args.radius),
            "--controller", args.controller, "--allocation", args.allocation,
            "--link-delay-ms", str(args.link_delay_ms), "--recording-id", recording,
            *rate_args, "--state", "truth" if args.profile == "ideal" else "estimate"]
        standby = None
        if args.standby:
            standby = _Child("standby", [*leader_args, "--standby", "--log",
                                         str(standby_log)], env, folder, cpus.world)
            children.append(standby)
        leader = _Child("leader", [
            *leader_args, "--log", str(log_path), *fault_args["leader"],
            *(["--stall-fd", str(stall.write_fd)] if stall is not None else []),
            *([] if args.standby else ["--no-standby-feed"]),
            *(["--cpu", str(cpus.leader)] if cpus.leader is not None else [])], env, folder,
            pass_fds=(stall.write_fd,) if stall is not None else ())
        children.append(leader)
        if stall is not None:
            stall.target = leader
        leaders = [c for c in (leader, standby) if c is not None]
        if not args.json:
            print(f"mars fly: {cfg.name}, {args.trajectory}, {len(children)} processes "
                  f"({'lockstep' if args.lockstep else 'real time'}), log {log_path}"
                  + (f", faults {', '.join(map(str, faults))}" if faults else ""),
                  file=sys.stderr, flush=True)
        timeout_s = 600.0 + 10 * laps * 2 * math.pi * args.radius / args.speed
        followers_c = [c for c in children if c.name.startswith("follower")]

        def check(c: _Child) -> None:
            # an injected kill, a follower that landed on its own, or a leader ending the
            # mission (in success or failure) are expected ends; anything else is not
            if c.alive() or c.name in killed or c in leaders:
                return
            if c in followers_c and c.popen.returncode == 0:
                return
            raise RuntimeError(f"{c.name} exited early (status {c.popen.returncode}):"
                               f"\n{c.stderr_tail()}")

        _watch(children, lambda: any(c.alive() for c in leaders) or (
            any(c.name in killed for c in leaders)
            and not any(c.popen.returncode in (0, 1) for c in leaders)
            and any(c.alive() for c in followers_c)), check, t_start, timeout_s, meter, stall)
        _leaders_ended(leaders, killed)
        if any(name.startswith("follower") for name in killed):
            # a unit whose follower died flies its own PX4 landing, and its land detector
            # disarms it some 4-5 s after touchdown: the simulator runs on that long
            time.sleep(LOST_UNIT_SETTLE_S)
    except (KeyboardInterrupt, RuntimeError) as exc:
        return _abort(children, exc, folder)
    finally:
        if stall is not None:
            stall.close()
    stop_all(children, END_GRACE_S)
    primary = leader.json() or {}
    backup = (standby.json() or {}) if standby is not None else {}
    took_over = backup.get("outcome") not in (None, "standby, not needed")
    # the account of the leader that flew the mission to its end
    lead = backup if took_over else primary
    followers = [c.json() or {} for c in children if c.name.startswith("follower")]
    sim_stats = children[0].json() or {}
    refused = sum(v for f in followers for k, v in f.items() if k.startswith("refused_"))
    summary = {
        **{k: lead.get(k) for k in ("config", "mode", "mean_position_error_m",
                                    "max_position_error_m", "max_attitude_error_deg",
                                    "control_rate_hz", "deadline_misses", "deadline_miss_pct",
                                    "controller_ms_median", "controller_ms_p99",
                                    "silent_followers", "unit_losses", "log_samples_dropped",
                                    "estimator",
                                    "apc_restarts", "overload", "command_chatter_rms_n",
                                    "command_jump_max_n")},
        "link": {"sent": lead.get("commands_sent", 0),
                 "delivered": sum(f.get("delivered", 0) for f in followers),
                 "superseded": sum(f.get("superseded", 0) for f in followers),
                 "dropped": sum(f.get("dropped", 0) for f in followers),
                 "refused": refused,
                 "mean_delay_ms": float(np.mean([f.get("mean_delay_ms", 0.0)
                                                 for f in followers])) if followers else 0.0},
        "followers": followers,
        # what each simulated vehicle applied and refused, counted by the simulator itself
        "vehicles": sim_stats.get("units", []),
        "profile": args.profile,
        "seed": args.seed,
        "faults": [str(f) for f in faults],
        "leader_stopped_s": None if stall is None or stall.stopped_s is None else
        stall.stopped_s[1] - stall.stopped_s[0],
        "outcome": lead.get("outcome", "leader lost: followers' own descent"),
        "crashed": False,
        "crash_reason": "",
        "leader_exit": leader.popen.returncode,
        "standby": None if standby is None else {
            "exit": standby.popen.returncode, "takeover": backup.get("takeover"),
            "outcome": backup.get("outcome"), "log": str(standby_log)},
        "rotor_failures": lead.get("rotor_failures", []),
        "state_lost_at_sim_s": lead.get("state_lost_at_sim_s"),
        "refused_by_leader": lead.get("refused", {}),
        "sim": {k: sim_stats.get(k) for k in ("outcome", "forged_sent", "sim_time_s")},
        **_cpu_figures(meter, lead),
        "wall_s": time.monotonic() - t_start,
        "log": str(log_path),
        "truth_log": str(truth_path),
        "tlogs": {k: str(v) for k, v in tlogs.items()},
        "ulogs": sim_stats.get("ulogs") or [],  # each unit's PX4 log, as the simulator wrote
    }
    # a crash is the simulator's truth, whatever the leader believes it flew
    crash = str((sim_stats.get("outcome") or {}).get("crash_reason") or "")
    if crash:
        summary.update(crashed=True, crash_reason=crash, outcome=f"crashed: {crash}")
    window = lead.get("tracking_window_sim_s") or primary.get("tracking_window_sim_s")
    flown_log = standby_log if took_over else log_path
    if window and truth_path.is_file() and flown_log.is_file():
        from flightstack.records.tables import truth_tracking

        try:  # the flight judged on the simulator's truth, not on the leader's estimate
            takeoff = lead.get("takeoff_window_sim_s") or primary.get("takeoff_window_sim_s")
            summary["truth"] = truth_tracking([flown_log, truth_path], tuple(window),
                                              tuple(takeoff) if takeoff else None)
        except ValueError as exc:
            summary["truth"] = {"error": str(exc)}
    if args.trajectory.startswith(PLAN_PREFIX) and truth_path.is_file():
        _judge_clearance(summary, args.trajectory.removeprefix(PLAN_PREFIX), cfg, truth_path)
    truth_mean = (summary.get("truth") or {}).get("mean_position_error_m")
    summary["truth_limit_m"] = FLY_TRUTH_MEAN_LIMIT_M
    if summary["outcome"] == "completed" and truth_mean is not None and \
            not truth_mean <= FLY_TRUTH_MEAN_LIMIT_M:
        summary["outcome"] = (f"completed, but the truth's mean position error "
                              f"{truth_mean:.3f} m is above {FLY_TRUTH_MEAN_LIMIT_M} m")
    if args.json:
        print(json.dumps(summary))
    else:
        truth = summary.get("truth", {})
        if "mean_position_error_m" in truth:
            print(f"{summary['config']} ({summary['mode']}, {args.profile} plant, seed "
                  f"{args.seed}), judged on the simulator's truth: "
                  f"position error mean {1e3 * truth['mean_position_error_m']:.2f} mm, max "
                  f"{1e3 * truth['max_position_error_m']:.2f} mm; max tilt "
                  f"{truth['max_tilt_deg']:.1f} deg (take-off "
                  f"{truth.get('takeoff_max_tilt_deg', math.nan):.1f} deg)")
        outcome = (summary["sim"].get("outcome") or {})
        if summary["crashed"]:
            print(f"  CRASHED (simulator's truth): {summary['crash_reason']}")
        if faults or summary["outcome"] != "completed":
            speed = outcome.get("touchdown_speed_mps")
            print(f"  outcome: {summary['outcome']}; faults {', '.join(summary['faults']) or '-'}"
                  f"; first touchdown "
                  f"{'-' if speed is None else f'{speed:.2f} m/s'}, max tilt "
                  f"{outcome.get('max_tilt_deg', math.nan):.1f} deg (simulator's truth)")
        for loss in summary.get("unit_losses") or []:
            print(f"  unit {loss['unit']} lost at {loss['sim_time_s']:.2f} s: {loss['verdict']}")
        if "min_clearance_m" in summary:
            print(f"  plan through map {args.trajectory.removeprefix(PLAN_PREFIX)}: closest "
                  f"to an obstacle {summary['min_clearance_m']:.3f} m at "
                  f"{summary['min_clearance_at_sim_s']:.1f} s (the map's margin "
                  f"{summary['margin_m']:g} m; simulator's truth)")
        if lead:
            print(f"  the leader's own estimate: position error mean "
                  f"{1e3 * summary['mean_position_error_m']:.2f} mm, max "
                  f"{1e3 * summary['max_position_error_m']:.2f} mm; max attitude error "
                  f"{summary['max_attitude_error_deg']:.2f} deg")
            pace = " on the wall clock, lockstep" if args.lockstep else ""
            print(f"  control rate {summary['control_rate_hz']:.0f} Hz (median{pace}), deadline "
                  f"misses {summary['deadline_misses']} ({summary['deadline_miss_pct']:.2f} %), "
                  f"APC {summary['controller_ms_median']:.3f} ms median")
            print(f"  rotor commands while tracking: {chatter_text(summary)}")
        if summary["cpu_cores"]:
            print(f"  CPU over the {summary['cpu_window']} (share of one core): "
                  f"{cpu_line(summary['cpu_cores'], os.cpu_count() or 1)}")
        lk = summary["link"]
        print(f"  link: sent {lk['sent']}, delivered {lk['delivered']}, superseded by a newer "
              f"command {lk['superseded']}, dropped {lk['dropped']}, refused {lk['refused']}, "
              f"mean delay {lk['mean_delay_ms']:.1f} ms")
        print(f"  recording: {log_path} and the simulator's truth {truth_path.name} (open both: "
              f"mars view {log_path} {truth_path}); MAVLink logs: {stem}-*.tlog"
              + (f"; each unit's PX4 log (ULog): {stem}-unit*.ulg" if summary["ulogs"] else ""))
    # a fault that ends the mission early (a landing), a crash or tracking beyond the limit is
    # reported, and the exit says so
    return EXIT_OK if summary["outcome"] == "completed" else EXIT_FAILURE


# what each child is called in the CPU figures, and its multiprocessing worker
_CPU_NAMES = {"sim": ("simulator", "simulator_worker"), "leader": ("leader", "logger"),
              "standby": ("standby", "standby_logger")}


class _Stall:
    """The ``leader-stall`` fault: when the leader says its clock has reached the fault's time
    (a byte on this pipe), its process is stopped (SIGSTOP) for ``duration_s`` and continued
    (SIGCONT); the wall-clock span it was stopped for is kept for the summary."""

    def __init__(self, duration_s: float) -> None:
        self.duration_s = duration_s
        self.read_fd, self.write_fd = os.pipe()
        self.target: _Child | None = None
        self.stopped_s: tuple[float, float] | None = None  # monotonic: stopped, continued

    def wait(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for the leader's word; stall it when it comes."""
        ready, _, _ = select.select([self.read_fd], [], [], timeout_s)
        if not ready or self.target is None or self.stopped_s is not None:
            return
        os.read(self.read_fd, 64)
        pid = self.target.popen.pid
        t0 = time.monotonic()
        os.kill(pid, signal.SIGSTOP)
        try:
            time.sleep(self.duration_s)
        finally:  # continued whatever happens here (Ctrl-C included)
            os.kill(pid, signal.SIGCONT)
        self.stopped_s = (t0, time.monotonic())

    def close(self) -> None:
        for fd in (self.read_fd, self.write_fd):
            with contextlib.suppress(OSError):
                os.close(fd)


def _watch(children: list[_Child], running: Callable[[], bool],
           check: Callable[[_Child], None], t_start: float, timeout_s: float,
           meter: CpuMeter, stall: _Stall | None = None) -> None:
    """While ``running()``: every 0.2 s, ``check`` each child (it raises RuntimeError for one
    that ended when it should not have) and sample their CPU into ``meter``; a ``stall`` is
    carried out when its time comes; RuntimeError ``timeout_s`` after ``t_start``
    (monotonic)."""
    for c in children:
        name, worker = _CPU_NAMES.get(c.name, (c.name, f"{c.name}_worker"))
        meter.watch(name, c.popen.pid, worker)
    meter.watch_own("launcher")  # its own watching and waiting is the flight's too
    while running():
        if stall is not None:
            stall.wait(0.2)
        else:
            time.sleep(0.2)
        meter.sample()
        for c in children:
            check(c)
        if time.monotonic() - t_start > timeout_s:
            raise RuntimeError(f"the flight did not finish within {timeout_s:.0f} s")
    meter.sample()


def _cpu_figures(meter: CpuMeter, lead: dict) -> dict[str, object]:
    """Each process's share of a core over the leader's tracking window (or, when it flew none,
    its whole flight), from the operating system's account."""
    for key, window in (("tracking_window_wall_s", "tracking window"),
                        ("flight_wall_s", "flight")):
        span = lead.get(key)
        if span:
            cores = cores_over(meter.samples, *span)
            if cores:
                return {"cpu_cores": cores, "cpu_window": window,
                        "cpu_window_s": span[1] - span[0]}
    return {"cpu_cores": {}, "cpu_window": None, "cpu_window_s": 0.0}


def _leaders_ended(leaders: list[_Child], killed: set[str]) -> None:
    """A leader ends in success (0) or a failed mission (1); anything else, unless it was
    killed on purpose, is a failure of the flight."""
    for c in leaders:
        if c.popen.returncode not in (0, 1) and c.name not in killed:
            raise RuntimeError(f"{c.name} failed (status {c.popen.returncode}):\n"
                               f"{c.stderr_tail()}")


def _abort(children: list[_Child], exc: BaseException, folder: Path) -> int:
    """End every child (the last started first) and say why the flight stopped; a failure
    keeps the children's output in ``folder`` (EXIT_ABORTED)."""
    stop_all(children)
    if isinstance(exc, KeyboardInterrupt):
        print("mars fly: interrupted; every process ended", file=sys.stderr)
        return 130
    print(f"error: mars fly: {exc}\n(every process's output: {folder})", file=sys.stderr)
    return EXIT_ABORTED


def run_docking_fly(args: argparse.Namespace, folder: Path) -> int:
    """`mars fly --mission NAME [--lockstep]`: a docking mission through the processes (the
    fleet's simulator, one follower per unit, the docking leader), judged on the truth."""
    import numpy as np

    from flightstack.docking.figures import TruthRows, first_crash, judged
    from flightstack.docking.missions import fleet_config, load_docking_mission
    from flightstack.docking.recording import write_docking_recording
    from flightstack.model.rotations import tilt_deg

    try:
        mission = load_docking_mission(args.mission)
        cfg = fleet_config(mission)
    except ValueError as exc:
        print(f"error: --mission: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if refuse_unavailable(f"--mission {mission.name}", (
        ("--standby", args.standby), ("--fault", bool(args.fault)),
        ("--vehicle", args.vehicle != "sim"),
        ("--controller/--allocation",
         (args.controller, args.allocation) != ("apc", "balanced"))), "a docking mission"):
        return EXIT_BAD_INPUT
    problem = plant_arguments_problem(args)
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return EXIT_BAD_INPUT
    stamp = time.strftime("%Y%m%d-%H%M%S")
    log_path = Path(args.log) if args.log else REPO_LOGS / f"fly-{mission.name}-{stamp}.rrd"
    log_path.parent.mkdir(parents=True, exist_ok=True)
    truth_path, refs_path = folder / "truth.npz", folder / "references.npz"
    env = dict(os.environ, MARS_SIGNING_KEY=secrets.token_hex(32), PYTHONUNBUFFERED="1")
    b = args.base_port
    repulsion = ["--no-repulsion"] if args.no_repulsion else []
    if not 15.0 < args.repulsion_turn <= 30.0:
        print(f"error: --repulsion-turn: expected 15 < DEG <= 30, got {args.repulsion_turn:g}",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    children: list[_Child] = []
    t_start = time.monotonic()
    meter = CpuMeter()
    try:
        lockstep = ["--lockstep"] if args.lockstep else []
        cpus = _cpu_plan(args.lockstep)
        children.append(_Child("sim", [
            "-m", "flightstack.cli", "sim", "--mission", args.mission, *lockstep,
            "--base-port", str(b), "--sim-port", str(b + 40), "--mocap-port", str(b - 10),
            "--truth", str(truth_path), "--profile", args.profile, "--seed", str(args.seed),
            "--offboard-loss-action", args.offboard_loss_action,
            *(["--mismatch", str(args.mismatch)] if args.mismatch is not None else []),
            *(["--gcs", str(args.gcs)] if args.gcs is not None else []),
            "--ulog", str(log_path.with_suffix("")),
            "--repulsion-turn", str(args.repulsion_turn), *repulsion], env, folder, cpus.world))
        for i in range(cfg.n_units):
            children.append(_Child(f"follower{i}", [
                "-m", "follower", "--docking", args.mission, "--unit", str(i), *lockstep,
                "--base-port", str(b), *link_argv(args), "--seed", str(args.seed)],
                env, folder, cpus.followers))
        leader = _Child("leader", [
            "-m", "leader", "--docking", args.mission, *lockstep, "--base-port", str(b),
            "--link-delay-ms", str(args.link_delay_ms), "--references", str(refs_path),
            "--state", "truth" if args.profile == "ideal" else "estimate", *repulsion,
            *(["--cpu", str(cpus.leader)] if cpus.leader is not None else [])], env, folder)
        children.append(leader)
        if not args.json:
            print(f"mars fly: docking mission {mission.name}, {len(children)} processes "
                  f"({'lockstep' if args.lockstep else 'real time'}), {args.profile} plant, "
                  f"seed {args.seed}", file=sys.stderr, flush=True)

        def check(c: _Child) -> None:  # any child but the leader ending in error fails it
            if c is not leader and not c.alive() and c.popen.returncode != 0:
                raise RuntimeError(f"{c.name} exited early (status {c.popen.returncode}):"
                                   f"\n{c.stderr_tail()}")

        _watch(children, leader.alive, check, t_start, 1800.0, meter)
        _leaders_ended([leader], set())
    except (KeyboardInterrupt, RuntimeError) as exc:
        return _abort(children, exc, folder)
    stop_all(children, END_GRACE_S)
    lead = leader.json() or {}
    sim_stats = children[0].json() or {}
    followers = [c.json() or {} for c in children if c.name.startswith("follower")]
    if not truth_path.is_file() or not refs_path.is_file():
        print(f"error: mars fly: the simulator's truth or the leader's references are missing "
              f"(every process's output: {folder})", file=sys.stderr)
        return EXIT_ABORTED
    truth = np.load(truth_path)
    refs = np.load(refs_path)
    period = float(truth["period_s"])
    # the leader's references at the simulator's periods (both on the simulator's clock)
    k_ref = np.round(refs["t_s"] / period).astype(int)
    k_sim = np.round(truth["t_s"] / period).astype(int)
    shared, i_sim, i_ref = np.intersect1d(k_sim, k_ref, return_indices=True)
    rows = TruthRows(truth["t_s"][i_sim], truth["x"][i_sim], refs["ref_m"][i_ref], period)
    events = json.loads(str(truth["events"]))
    docks, separations = judged(rows, lead.get("docks", []), lead.get("separations", []),
                                events)
    x = rows.x
    tilts = [tilt_deg(q) for q in x[:, :, 3:7].reshape(-1, 4)]
    err = np.linalg.norm(x[:, :, 0:3] - rows.ref_m, axis=2) if len(x) else np.zeros(0)
    crash = first_crash(rows)
    summary: dict[str, object] = {
        "mission": mission.name,
        "mode": "lockstep" if args.lockstep else "real time",
        "profile": args.profile,
        "seed": args.seed,
        "repulsion": not args.no_repulsion,
        "repulsion_turn_deg": None if args.no_repulsion else args.repulsion_turn,
        "outcome": lead.get("outcome", "leader lost"),
        "completed": lead.get("outcome") == "completed" and not crash,
        "crashed": bool(crash),
        "crash_reason": crash,
        "docks": docks,
        "separations": separations,
        "switches": lead.get("switches", []),
        "truth": {"mean_position_error_m": float(err.mean()) if err.size else None,
                  "max_position_error_m": float(err.max()) if err.size else None,
                  "max_tilt_deg": max(tilts) if tilts else None,
                  "units_at_start_m": x[0, :, 0:3].tolist() if len(x) else None,
                  "units_at_end_m": x[-1, :, 0:3].tolist() if len(x) else None,
                  "periods": len(shared)},
        "sim": {k: sim_stats.get(k) for k in ("sim_time_s", "steps", "topology_at_end",
                                              "outcome")},
        "vehicles": sim_stats.get("units", []),
        "followers": followers,
        "leader": {k: lead.get(k) for k in ("control_steps", "step_ms_median", "step_ms_max",
                                            "commands_sent", "refused", "servo_acks",
                                            "silent_followers", "topology_at_end",
                                            "periods_missed", "missed_pct", "overload",
                                            "loop_cpu_ms_per_period")},
        **{k: lead.get(k) for k in ("command_chatter_rms_n", "command_jump_max_n")},
        "events": sorted(lead.get("pilot_events", []) + [{"source": "sim", **e}
                                                         for e in events],
                         key=lambda e: e["t_s"]),
        **_cpu_figures(meter, lead),
        "wall_s": time.monotonic() - t_start,
        "log": str(log_path),
        "ulogs": sim_stats.get("ulogs") or [],  # each unit's PX4 log
    }
    bodies = [tuple(int(v) for v in row) for row in truth["bodies"][i_sim]]
    write_docking_recording(log_path, rows, bodies, cfg.unit.size_m, summary)
    if args.json:
        print(json.dumps(summary, default=float))
    else:
        print(f"{mission.name} ({summary['profile']} plant, seed {args.seed}, {summary['mode']}, "
              f"{len(children)} processes): {summary['outcome']}, judged on the simulator's "
              "truth:")
        for d in docks:
            print(f"  dock {d['units']}: {'ok' if d['success'] else 'FAILED'}; height error "
                  f"{d.get('height_error_m', math.nan):.3f} m, peak x/y acceleration "
                  f"{d.get('peak_xy_accel_mps2', math.nan):.2f} m/s^2 (z "
                  f"{d.get('peak_z_accel_mps2', math.nan):.2f}), time to lock "
                  f"{d.get('time_to_lock_s')} s from capture, {d.get('seated_to_lock_s')} s "
                  "from full insertion (the latch's delay: an input, the paper's figure)")
        for sep in separations:
            print(f"  separation {sep['units']}: {'ok' if sep['success'] else 'FAILED'}; max "
                  f"tilt {sep.get('max_tilt_deg', math.nan):.1f} deg, stable after "
                  f"{sep.get('time_to_stable_s')} s")
        lead_s = summary["leader"]
        cpu = lead_s.get("loop_cpu_ms_per_period") or {}
        print(f"  leader: {lead_s.get('missed_pct') or 0.0:.2f} % of periods missed, "
              f"{sum(cpu.values()):.2f} ms of CPU a period; rotor commands: "
              f"{chatter_text(summary)}")
        if summary["cpu_cores"]:
            print(f"  CPU over the {summary['cpu_window']} (share of one core): "
                  f"{cpu_line(summary['cpu_cores'], os.cpu_count() or 1)}")
        if crash:
            print(f"  CRASHED: {crash}")
        print(f"  recording: {log_path}" + (f"; each unit's PX4 log (ULog): "
              f"{log_path.with_suffix('')}-unit*.ulg" if summary["ulogs"] else ""))
    ok = summary["completed"] and all(d.get("success") for d in docks) and \
        all(sep.get("success") for sep in separations)
    return EXIT_OK if ok else EXIT_FAILURE
