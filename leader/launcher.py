"""`mars fly`: the simulator, one follower per unit and the leader as separate OS processes over
UDP, a mission flown to the end, every process ended, and a summary.

The same processes can be started by hand on different machines (`mars sim`, `mars follower`,
`mars leader` with matching ``--base-port`` and ``--host``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import secrets
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

from flightstack.commandline import (
    EXIT_BAD_INPUT,
    EXIT_FAILURE,
    EXIT_OK,
    add_plant_arguments,
    load_or_exit,
    plant_arguments_problem,
)
from leader.scheduling import pin_process

REPO_LOGS = Path("logs")


def add_fly_arguments(p: argparse.ArgumentParser) -> None:
    from flightstack.control import ALLOCATIONS, CONTROLLERS
    from flightstack.trajectory import TRAJECTORIES

    p.add_argument("config", nargs="?", default="2x1")
    p.add_argument("--trajectory", choices=TRAJECTORIES, default="circle")
    p.add_argument("--laps", type=float, default=None, help="default: 2 (about 30 s in all)")
    p.add_argument("--duration", type=float, help="approximate flight time, s (sets the laps)")
    p.add_argument("--speed", type=float, default=1.0)
    p.add_argument("--radius", type=float, default=1.5)
    p.add_argument("--lockstep", action="store_true")
    p.add_argument("--link-delay-ms", type=float, default=10.0)
    p.add_argument("--link-jitter-ms", type=float, default=2.0)
    p.add_argument("--link-loss", type=float, default=0.0)
    p.add_argument("--controller", choices=CONTROLLERS, default="apc")
    p.add_argument("--allocation", choices=ALLOCATIONS, default="balanced")
    p.add_argument("--vehicle", choices=("sim", "mavsdk"), default="sim",
                   help="how followers reach their simulated unit: pymavlink or MAVSDK 4.x "
                        "(real time only)")
    p.add_argument("--base-port", type=int, default=14540)
    p.add_argument("--log", help="Rerun recording (default logs/fly-CONFIG-TIME.rrd); the "
                   "simulator's truth goes beside it (-truth.rrd), with one .tlog per process")
    p.add_argument("--log-rate", type=float, default=None, metavar="HZ",
                   help="recording rate of the leader and the simulator (default: every "
                        "control step, 500 Hz)")
    p.add_argument("--seed", type=int, default=0, help="draws the simulated plant and sensors")
    add_plant_arguments(p)
    p.add_argument("--json", action="store_true", help="stdout: one JSON object")


class _Child:
    def __init__(self, name: str, args: list[str], env: dict[str, str], folder: Path,
                 cpus: set[int] | None = None) -> None:
        self.name = name
        self.err_path = folder / f"{name}.stderr"
        self.out_path = folder / f"{name}.stdout"
        self._err = self.err_path.open("w")
        self._out = self.out_path.open("w")
        self.popen = subprocess.Popen([sys.executable, *args], stdout=self._out,
                                      stderr=self._err, env=env)
        if cpus:
            pin_process(self.popen.pid, cpus)

    def alive(self) -> bool:
        return self.popen.poll() is None

    def stop(self, grace_s: float = 5.0) -> None:
        if self.alive():
            self.popen.terminate()
            try:
                self.popen.wait(grace_s)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(grace_s)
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


def run_fly(args: argparse.Namespace) -> int:
    import numpy as np

    cfg = load_or_exit(args.config)
    if args.link_delay_ms < 0 or args.link_jitter_ms < 0 or not 0 <= args.link_loss < 1:
        print("error: --link-delay-ms and --link-jitter-ms must be >= 0, --link-loss in [0, 1)",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.log_rate is not None and not 0 < args.log_rate <= 500.0:
        print(f"error: --log-rate: expected a rate in (0, 500] Hz (the control rate), got "
              f"{args.log_rate:g}", file=sys.stderr)
        return EXIT_BAD_INPUT
    problem = plant_arguments_problem(args)
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.vehicle == "mavsdk" and args.lockstep:
        print("error: --vehicle mavsdk runs in real time only (MAVSDK does not forward the "
              "simulator's lockstep tick)", file=sys.stderr)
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
    tlogs = {"sim": Path(f"{stem}-sim.tlog")} | {
        f"follower{i}": Path(f"{stem}-follower{i}.tlog") for i in range(cfg.n_units)}
    rate_args = ["--log-rate", str(args.log_rate)] if args.log_rate is not None else []
    env = dict(os.environ, MARS_SIGNING_KEY=secrets.token_hex(32), PYTHONUNBUFFERED="1")
    b = args.base_port
    common = ["--base-port", str(b)] + (["--lockstep"] if args.lockstep else [])
    folder = Path(tempfile.mkdtemp(prefix="mars-fly-"))
    # real time: the leader's control loop gets the last CPU to itself, everything else the rest
    # (on one CPU, or in lockstep where nothing waits on the wall clock, no pinning)
    n_cpus = os.cpu_count() or 1
    leader_cpu = n_cpus - 1 if n_cpus >= 2 and not args.lockstep else None
    others = set(range(n_cpus - 1)) if leader_cpu is not None else None
    children: list[_Child] = []
    recording = str(uuid.uuid4())
    t_start = time.monotonic()
    try:
        sim_args = ["-m", "flightstack.cli", "sim", args.config, "--base-port", str(b),
                    "--sim-port", str(b + 40), "--mocap-port", str(b - 10),
                    "--log", str(truth_path), "--recording-id", recording,
                    "--tlog", str(tlogs["sim"]), "--profile", args.profile, "--seed",
                    str(args.seed), *(["--mismatch", str(args.mismatch)]
                                      if args.mismatch is not None else []), *rate_args]
        children.append(_Child("sim", sim_args + (["--lockstep"] if args.lockstep else []),
                               env, folder, others))
        for i in range(cfg.n_units):
            children.append(_Child(f"follower{i}", [
                "-m", "follower", args.config, "--unit", str(i), *common,
                "--link-delay-ms", str(args.link_delay_ms),
                "--link-jitter-ms", str(args.link_jitter_ms),
                "--link-loss", str(args.link_loss), "--tlog", str(tlogs[f"follower{i}"]),
                "--vehicle", "sim" if args.vehicle == "sim"
                else f"mavsdk:udpin://127.0.0.1:{b + i}"], env, folder, others))
        leader = _Child("leader", [
            "-m", "leader", args.config, *common, "--trajectory", args.trajectory,
            "--laps", str(laps), "--speed", str(args.speed), "--radius", str(args.radius),
            "--controller", args.controller, "--allocation", args.allocation,
            "--link-delay-ms", str(args.link_delay_ms), "--log", str(log_path),
            "--recording-id", recording, *rate_args,
            "--state", "truth" if args.profile == "ideal" else "estimate",
            *(["--cpu", str(leader_cpu)] if leader_cpu is not None else [])], env, folder)
        children.append(leader)
        if not args.json:
            print(f"mars fly: {cfg.name}, {args.trajectory}, {len(children)} processes "
                  f"({'lockstep' if args.lockstep else 'real time'}), log {log_path}",
                  file=sys.stderr, flush=True)
        timeout_s = 600.0 + 10 * laps * 2 * math.pi * args.radius / args.speed
        while leader.alive():
            time.sleep(0.2)
            for c in children[:-1]:
                if not c.alive():
                    raise RuntimeError(f"{c.name} exited early (status {c.popen.returncode}):"
                                       f"\n{c.stderr_tail()}")
            if time.monotonic() - t_start > timeout_s:
                raise RuntimeError(f"the flight did not finish within {timeout_s:.0f} s")
        if leader.popen.returncode != 0:
            raise RuntimeError(f"leader failed (status {leader.popen.returncode}):\n"
                               f"{leader.stderr_tail()}")
    except KeyboardInterrupt:
        for c in reversed(children):
            c.stop()
        print("mars fly: interrupted; every process ended", file=sys.stderr)
        return 130
    except RuntimeError as exc:
        for c in reversed(children):
            c.stop()
        print(f"error: mars fly: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    for c in reversed(children):
        c.stop()
    lead = leader.json() or {}
    followers = [c.json() or {} for c in children if c.name.startswith("follower")]
    sim_stats = children[0].json() or {}
    refused = sum(v for f in followers for k, v in f.items() if k.startswith("refused_"))
    summary = {
        **{k: lead.get(k) for k in ("config", "mode", "mean_position_error_m",
                                    "max_position_error_m", "max_attitude_error_deg",
                                    "control_rate_hz", "deadline_misses", "deadline_miss_pct",
                                    "controller_ms_median", "controller_ms_p99",
                                    "silent_followers", "log_samples_dropped", "estimator",
                                    "apc_restarts")},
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
        "wall_s": time.monotonic() - t_start,
        "log": str(log_path),
        "truth_log": str(truth_path),
        "tlogs": {k: str(v) for k, v in tlogs.items()},
    }
    window = lead.get("tracking_window_sim_s")
    if window and truth_path.is_file() and log_path.is_file():
        from flightstack.recording_tables import truth_tracking

        try:  # the flight judged on the simulator's truth, not on the leader's estimate
            summary["truth"] = truth_tracking([log_path, truth_path], tuple(window))
        except ValueError as exc:
            summary["truth"] = {"error": str(exc)}
    if args.json:
        print(json.dumps(summary))
    else:
        truth = summary.get("truth", {})
        if "mean_position_error_m" in truth:
            print(f"{summary['config']} ({summary['mode']}, {args.profile} plant, seed "
                  f"{args.seed}), judged on the simulator's truth: "
                  f"position error mean {1e3 * truth['mean_position_error_m']:.2f} mm, max "
                  f"{1e3 * truth['max_position_error_m']:.2f} mm; max tilt "
                  f"{truth['max_tilt_deg']:.1f} deg")
        print(f"  the leader's own estimate: position error mean "
              f"{1e3 * summary['mean_position_error_m']:.2f} mm, max "
              f"{1e3 * summary['max_position_error_m']:.2f} mm; max attitude error "
              f"{summary['max_attitude_error_deg']:.2f} deg")
        print(f"  control rate {summary['control_rate_hz']:.0f} Hz (median), deadline misses "
              f"{summary['deadline_misses']} ({summary['deadline_miss_pct']:.2f} %), APC "
              f"{summary['controller_ms_median']:.3f} ms median")
        lk = summary["link"]
        print(f"  link: sent {lk['sent']}, delivered {lk['delivered']}, superseded by a newer "
              f"command {lk['superseded']}, dropped {lk['dropped']}, refused {lk['refused']}, "
              f"mean delay {lk['mean_delay_ms']:.1f} ms")
        print(f"  recording: {log_path} and the simulator's truth {truth_path.name} (open both: "
              f"mars view {log_path} {truth_path}); MAVLink logs: {stem}-*.tlog")
    return EXIT_OK
