"""`mars experiment NAME [--quick] [--out DIR] [--jobs N] [--json]`."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from flightstack.runtime.arguments import SEED, number
from flightstack.runtime.commandline import EXIT_BAD_INPUT, EXIT_OK
from sim_bridge.experiments import NAMES

DEFAULT_ROOT = Path("logs") / "experiments"


def add_experiment_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("experiment", help="the paper's simulation results, ours beside the paper's")
    p.add_argument("name", choices=(*NAMES, "all"))
    p.add_argument("--quick", action="store_true", help="one lap and a reduced grid")
    p.add_argument("--out", help="output folder (default logs/experiments/NAME; with 'all', "
                                 "one sub-folder per experiment)")
    p.add_argument("--jobs", type=number(integer=True, at_least=1, at_most=256),
                   default=os.cpu_count() or 1,
                   help="parallel runs (default: the number of CPUs)")
    p.add_argument("--profile", choices=("realistic", "ideal"), default="realistic",
                   help="the plant the closed-loop cases fly against (default realistic)")
    p.add_argument("--seed", type=SEED, default=0,
                   help="draws the true plant and its sensors")
    p.add_argument("--json", action="store_true", help="stdout: one JSON object")
    p.set_defaults(run=run_experiment_command)


def run_experiment_command(args: argparse.Namespace) -> int:
    from sim_bridge.experiments import Context, run_experiment
    from sim_bridge.experiments.cases import text_progress

    if args.jobs < 1:
        print(f"error: --jobs: expected at least 1, got {args.jobs}", file=sys.stderr)
        return EXIT_BAD_INPUT
    # "all": the paper's simulation experiments; "faults" flies real processes, "docking"
    # flies many minute-long docking missions and "transport" is the paper's hardware table:
    # each runs on its own
    names = [n for n in NAMES if n not in ("faults", "docking", "transport")] \
        if args.name == "all" \
        else [args.name]
    root = Path(args.out) if args.out else None
    progress = text_progress()
    out: dict[str, object] = {}
    for name in names:
        if root is None:
            folder = DEFAULT_ROOT / name
        else:
            folder = root / name if args.name == "all" else root
        ctx = Context(folder, args.quick, args.jobs, progress, args.profile, args.seed)
        report = run_experiment(name, ctx)
        out[name] = report.data
        if not args.json:
            print(f"{name}: {folder / 'report.md'}", flush=True)
    if args.json:
        print(json.dumps(out[names[0]] if len(names) == 1 else {"experiments": out},
                         default=str))
    return EXIT_OK
