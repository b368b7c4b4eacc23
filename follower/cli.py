"""Command line of a follower (`python -m follower --unit I`, `mars follower`)."""

from __future__ import annotations

import argparse
import signal
import sys

from flightstack.runtime.arguments import SEED, TIME_S, number, vector
from flightstack.runtime.commandline import (
    EXIT_BAD_INPUT,
    EXIT_FAILURE,
    EXIT_OK,
    add_flight_arguments,
    add_link_arguments,
    flight_config,
    link_model,
    read_key,
    run_command,
)
from flightstack.wire.ports import MAX_UNITS


def add_follower_arguments(p: argparse.ArgumentParser) -> None:
    add_flight_arguments(p)
    p.add_argument("--unit", type=number(integer=True, at_least=0, at_most=MAX_UNITS - 1),
                   required=True, help="unit index (0-based)")
    p.add_argument("--vehicle", default="sim",
                   help="'sim' (pymavlink, default), 'mavsdk:udpin://0.0.0.0:14540' (PX4 v1.13 "
                   "and older), or 'px4-dds[:NAMESPACE[@DOMAIN]]' (PX4 v1.15+ through the "
                   "Micro XRCE-DDS Agent; NAMESPACE may hold {unit} or {sysid}, default "
                   "unit{unit}; DOMAIN default 0)")
    add_link_arguments(p, jitter_ms=0.0, loss=0.0, stalls_per_min=0.0)
    p.add_argument("--seed", type=SEED, default=0,
                   help="draws the link's delays and losses")
    p.add_argument("--hold", type=number(above=0, at_most=60, unit="s"), default=0.3,
                   help="s of leader silence before failsafe")
    p.add_argument("--tlog", help="write every MAVLink frame sent and received to this .tlog")
    p.add_argument("--exit-at", type=TIME_S, default=None,
                   metavar="T_S",
                   help="fault injection: vanish (no goodbye) at this vehicle time")
    p.add_argument("--link-burst", type=vector(2, at_least=0, at_most=86400, unit="s"),
                   action="append", default=[], metavar="FROM_S,DURATION_S",
                   help="fault injection: lose every leader packet for a while (vehicle time)")
    p.add_argument("--link-stall", type=vector(2, at_least=0, at_most=86400, unit="s"),
                   action="append", default=[], metavar="FROM_S,DURATION_S",
                   help="fault injection: the link stalls for a while (vehicle time): every "
                   "leader packet sent meanwhile arrives when it ends")


def run_follower(args: argparse.Namespace) -> int:
    from flightstack.wire.ports import PortPlan
    from follower.app import Follower, FollowerOptions, print_summary

    cfg = flight_config(args)
    if cfg is None:
        return EXIT_BAD_INPUT
    key = read_key(args)
    if key is None:
        return EXIT_BAD_INPUT
    try:
        link = link_model(args, args.seed * 1000 + args.unit)
        opts = FollowerOptions(PortPlan(args.base_port, args.host), key, link, args.vehicle,
                               args.lockstep, args.hold, tlog_path=args.tlog,
                               exit_at_s=args.exit_at, link_bursts=tuple(args.link_burst),
                               link_stalls=tuple(args.link_stall),
                               docking=args.docking is not None)
        for flag, spans in (("--link-burst", opts.link_bursts), ("--link-stall", opts.link_stalls)):
            if any(len(b) != 2 or b[1] <= 0 for b in spans):
                raise ValueError(f"{flag}: expected FROM_S,DURATION_S with a positive duration")
        follower = Follower(cfg, args.unit, opts)
    except (OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    signal.signal(signal.SIGTERM, lambda *_: follower.stop())
    try:
        summary = follower.run()
    except TimeoutError as exc:
        print(f"error: follower {args.unit}: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    except KeyboardInterrupt:
        summary = follower.summary()
    finally:
        follower.close()
    print_summary(summary)
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m follower",
                                     description="the follower process of one unit",
                                     allow_abbrev=False)
    add_follower_arguments(parser)
    parser.set_defaults(run=run_follower)
    return run_command(parser.parse_args(sys.argv[1:] if argv is None else argv))
