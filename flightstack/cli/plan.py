"""`mars plan`: a collision-free plan through an obstacle map, and the built-in maps."""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from flightstack.runtime.arguments import ALTITUDE_M, SPEED_MPS
from flightstack.runtime.commandline import (
    CONFIG_HELP,
    EXIT_BAD_INPUT,
    EXIT_FAILURE,
    EXIT_OK,
    load_or_exit,
)


def add_plan_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plan", help="a collision-free plan through an obstacle map",
                       description="Search a path for the assembly's own footprint (OMPL, FCL), "
                       "then a minimum-snap trajectory in position and yaw, checked for the "
                       "map's margin along its whole length at its reference attitude. Fly it "
                       "with `mars run CONFIG --trajectory plan:MAP`.")
    p.add_argument("map", nargs="?", help="a built-in map (`--list`) or a map TOML file")
    p.add_argument("--config", default="2x1", help=CONFIG_HELP)
    p.add_argument("--altitude", type=ALTITUDE_M, default=1.5,
                   help="m above the take-off point, the origin (default 1.5)")
    p.add_argument("--speed", type=SPEED_MPS, default=1.0, help="mean speed, m/s (default 1)")
    p.add_argument("--list", action="store_true", help="print the built-in maps' names")
    p.add_argument("--json", action="store_true", help="stdout: one JSON object")
    p.set_defaults(run=run_plan)


def run_plan(args: argparse.Namespace) -> int:
    from flightstack.model.config import ConfigError
    from flightstack.planning.maps import builtin_names, resolve_map
    from flightstack.planning.planner import PlanError, plan

    if args.list:
        print(" ".join(builtin_names()))
        return EXIT_OK
    if args.map is None:
        print("error: plan: give a MAP (or --list)", file=sys.stderr)
        return EXIT_BAD_INPUT
    cfg = load_or_exit(args.config)
    try:
        obstacle_map = resolve_map(args.map)
    except ConfigError as exc:
        print(f"error: map: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        planned = plan(cfg, obstacle_map, np.array([0.0, 0.0, -args.altitude]),
                       speed_mps=args.speed)
    except (PlanError, ValueError) as exc:
        print(f"error: no plan for {cfg.name} through map {obstacle_map.name}: {exc}",
              file=sys.stderr)
        return EXIT_FAILURE
    summary = {"config": cfg.name, **planned.summary(), "search_s": round(planned.search_s, 2),
               "waypoints_xyz_yaw_deg": [[*np.round(w[0:3], 3).tolist(),
                                          round(float(np.degrees(w[3])), 1)]
                                         for w in planned.waypoints]}
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{cfg.name} through {obstacle_map.name}: {summary['length_m']} m in "
              f"{summary['duration_s']} s, yaw {summary['yaw_range_deg']} deg, "
              f"{summary['waypoints']} waypoints; closest to an obstacle "
              f"{summary['plan_min_clearance_m']} m (margin {obstacle_map.margin_m:g} m), tilt "
              f"at most {summary['max_tilt_deg']} deg; searched {summary['search_s']} s")
    return EXIT_OK
