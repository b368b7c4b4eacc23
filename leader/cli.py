"""Command line of the leader (`python -m leader`, `mars leader`)."""

from __future__ import annotations

import argparse
import os
import signal
import sys
from pathlib import Path

from flightstack.cli import EXIT_BAD_INPUT, EXIT_FAILURE, EXIT_OK, load_or_exit

KEY_ENV = "MARS_SIGNING_KEY"


def read_key(args: argparse.Namespace) -> bytes | None:
    """The shared signing key: --key-file, else $MARS_SIGNING_KEY (64 hex digits)."""
    text = None
    if getattr(args, "key_file", None):
        try:
            text = Path(args.key_file).read_text().strip()
        except OSError as exc:
            print(f"error: --key-file: {exc}", file=sys.stderr)
            return None
    else:
        text = os.environ.get(KEY_ENV)
    if not text:
        print(f"error: no signing key: give --key-file or set {KEY_ENV} (64 hex digits)",
              file=sys.stderr)
        return None
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != 32:
        print("error: signing key: expected 64 hex digits (32 bytes)", file=sys.stderr)
        return None
    return key


def add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", nargs="?", default="2x1")
    p.add_argument("--base-port", type=int, default=14540, help="port plan base (see README)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--key-file", help=f"file with the hex signing key (default: ${KEY_ENV})")
    p.add_argument("--lockstep", action="store_true")


def add_leader_arguments(p: argparse.ArgumentParser) -> None:
    from flightstack.trajectory import TRAJECTORIES

    add_common(p)
    p.add_argument("--trajectory", choices=TRAJECTORIES, default="circle")
    p.add_argument("--mission", help="mission TOML file (instead of --trajectory)")
    p.add_argument("--laps", type=float, default=2.0)
    p.add_argument("--speed", type=float, default=1.0)
    p.add_argument("--radius", type=float, default=1.5)
    p.add_argument("--altitude", type=float, default=1.5)
    p.add_argument("--rate", type=float, default=500.0)
    p.add_argument("--controller", choices=("apc", "pid"), default="apc")
    p.add_argument("--allocation", choices=("balanced", "rule"), default="balanced")
    p.add_argument("--link-delay-ms", type=float, default=10.0,
                   help="nominal link delay the APC predicts over (default 10)")
    p.add_argument("--log", help="Rerun recording to write (.rrd)")
    p.add_argument("--recording-id", default=None)
    p.add_argument("--cpu", type=int, default=None,
                   help="pin the control loop to this CPU (Linux; its logger goes elsewhere)")
    p.add_argument("--connect-timeout", type=float, default=60.0,
                   help="s to wait for motion capture and followers (default 60)")


def run_leader(args: argparse.Namespace) -> int:
    import uuid

    from flightstack.link import LinkModel
    from flightstack.mission import MissionSpec, Segment, load_mission
    from flightstack.ports import PortPlan
    from leader.app import Leader, LeaderError, LeaderOptions, print_summary

    cfg = load_or_exit(args.config)
    n_cpus = os.cpu_count() or 1
    if args.cpu is not None and not 0 <= args.cpu < n_cpus:
        print(f"error: --cpu: expected 0..{n_cpus - 1} on this machine, got {args.cpu}",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    key = read_key(args)
    if key is None:
        return EXIT_BAD_INPUT
    if args.mission:
        mission = load_mission(args.mission)
    else:
        mission = MissionSpec((Segment(args.trajectory, args.laps, args.speed, args.radius),),
                              altitude_m=args.altitude)
    try:
        opts = LeaderOptions(PortPlan(args.base_port, args.host), key, args.rate, args.lockstep,
                             mission, args.controller, args.allocation,
                             nominal_link=LinkModel(args.link_delay_ms * 1e-3),
                             connect_timeout_s=args.connect_timeout, cpu=args.cpu,
                             log_path=Path(args.log) if args.log else None,
                             recording_id=args.recording_id or str(uuid.uuid4()))
        leader = Leader(cfg, opts)
    except (LeaderError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    try:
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
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    from flightstack.cli import main as mars_main

    return mars_main(["leader", *(sys.argv[1:] if argv is None else argv)])
