"""`mars campaign SPEC`: Monte Carlo flights on a Dask cluster, reported."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from flightstack.runtime.arguments import number
from flightstack.runtime.commandline import EXIT_BAD_INPUT, EXIT_FAILURE, EXIT_OK


def add_campaign_parser(sub: argparse._SubParsersAction) -> None:
    from sim_bridge.campaign.spec import BUILTIN

    p = sub.add_parser("campaign", help="Monte Carlo flights on dask.distributed, reported",
                       description="Fly a campaign: per run, sample its distributions, fly the "
                       "in-process closed loop (deterministic from the run's seed) on a Dask "
                       "worker, stream the result to OUT/results.csv; then report crash rate, "
                       "error percentiles and the worst runs. Rerunning into the same folder "
                       "flies only the missing seeds. Built-in campaigns: "
                       + ", ".join(BUILTIN) + ".")
    p.add_argument("spec", help="a built-in campaign or a campaign TOML file")
    p.add_argument("--runs", type=number(integer=True, at_least=1, at_most=1000000),
                   help="how many runs (seeds first_seed ..; default: the "
                   "campaign's)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="a running Dask scheduler, e.g. "
                   "tcp://10.0.0.5:8786 (default: a local cluster)")
    p.add_argument("--workers", type=number(integer=True, at_least=1, at_most=256), default=None,
                   help="local cluster's worker processes (default: the CPU count)")
    p.add_argument("--out", help="results folder (default logs/campaigns/NAME)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(run=run_campaign_command)


def run_campaign_command(args: argparse.Namespace) -> int:
    from flightstack.mission.trajectories import TrajectoryInfeasible
    from flightstack.model.config import ConfigError
    from sim_bridge.campaign.report import write_report
    from sim_bridge.campaign.runner import ClusterChoice, run_campaign
    from sim_bridge.campaign.spec import CampaignError, load_campaign
    from sim_bridge.run_options import load_spec

    try:
        spec = load_campaign(args.spec)
        if args.runs is not None and args.runs < 1:
            raise CampaignError(f"--runs: expected a whole number >= 1, got {args.runs}")
        if args.workers is not None and args.workers < 1:
            raise CampaignError(f"--workers: expected a whole number >= 1, got {args.workers}")
        if args.workers is not None and args.scheduler:
            raise CampaignError("--workers: only for the local cluster (the scheduler's "
                                "workers are its own)")
        runs = spec.runs if args.runs is None else args.runs
        for seed in spec.seeds(runs)[:1]:  # nothing is started for options that cannot fly
            load_spec(spec.options(seed))
    except TrajectoryInfeasible as exc:
        print(f"error: {args.spec}: flight: trajectory infeasible: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except (CampaignError, ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    out = Path(args.out) if args.out else Path("logs") / "campaigns" / spec.name
    choice = ClusterChoice(args.scheduler, args.workers or os.cpu_count() or 1)
    bar = None if args.no_progress else _bar(spec.name, runs)
    try:
        result = run_campaign(spec, runs, out, choice, bar)
    except CampaignError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except ConnectionError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    finally:
        if bar is not None:
            bar.close()
    summary, md, _ = write_report(result)
    if args.json:
        print(json.dumps(summary))
    else:
        lo, hi = summary["crash_rate_ci95"]  # type: ignore[misc]
        rate = summary["crash_rate"]
        print(f"{spec.name}: {summary['runs']} runs ({result.flown} flown now, "
              f"{result.skipped} before) on {result.workers} worker(s), {result.wall_s:.0f} s")
        if rate is not None:
            print(f"  crashes {summary['crashes']} ({100 * rate:.1f} %, 95 % CI "  # type: ignore[operator]
                  f"{100 * lo:.1f} to {100 * hi:.1f} %)")
        if summary["error_p50_m"] is not None:
            print(f"  mean position error p50 {1e3 * summary['error_p50_m']:.2f} mm, p95 "  # type: ignore[operator]
                  f"{1e3 * summary['error_p95_m']:.2f} mm, p99 "  # type: ignore[operator]
                  f"{1e3 * summary['error_p99_m']:.2f} mm (truth)")  # type: ignore[operator]
        if summary["command_chatter_rms_n_p50"] is not None:
            print(f"  rotor commands' change per period p50 "
                  f"{summary['command_chatter_rms_n_p50']:.3f} N RMS, p95 "
                  f"{summary['command_chatter_rms_n_p95']:.3f} N; largest "
                  f"{summary['command_jump_max_n_max']:.3f} N")
        for w in summary["worst"][:3]:  # type: ignore[index]
            print(f"  worst: seed {w['seed']}, {1e3 * w['mean_position_error_m']:.2f} mm: "
                  f"{w['command']}")
        print(f"  report: {md}")
    if summary["errors"]:
        print(f"error: {summary['errors']} run(s) raised; see {md}", file=sys.stderr)
        return EXIT_FAILURE
    return EXIT_OK


def add_bench_parser(bench_sub: argparse._SubParsersAction) -> None:
    p = bench_sub.add_parser("campaign", help="campaign runs per minute on Dask (1 and 2 "
                             "workers) against a plain process pool")
    p.add_argument("--runs", type=number(integer=True, at_least=1, at_most=1000000), default=8,
                   help="flights per batch (default 8)")
    p.add_argument("--seconds", type=number(above=0, at_most=3600, unit="s"), default=2.0,
                   help="simulated s per flight")
    p.add_argument("--repeats", type=number(integer=True, at_least=1, at_most=1000), default=3,
                   help="batches per case (default 3)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(run=_run_bench)


def _run_bench(args: argparse.Namespace) -> int:
    from sim_bridge.campaign.bench import BenchSettings, bench, print_bench

    if args.runs < 1 or args.repeats < 1 or not args.seconds > 0:
        print("error: --runs and --repeats: whole numbers >= 1; --seconds: > 0",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    result = bench(BenchSettings(args.runs, args.seconds, args.repeats))
    if args.json:
        print(json.dumps(result))
    else:
        print_bench(result)
    return EXIT_OK


class _Bar:
    """tqdm on stderr, fed (done, total, crashes)."""

    def __init__(self, name: str, total: int) -> None:
        from tqdm import tqdm

        self.tqdm = tqdm(total=total, desc=name, unit="run", file=sys.stderr,
                         dynamic_ncols=True)

    def __call__(self, done: int, total: int, crashes: int) -> None:
        self.tqdm.set_postfix(crashes=crashes, refresh=False)
        self.tqdm.update(done - self.tqdm.n)

    def close(self) -> None:
        self.tqdm.close()


def _bar(name: str, total: int) -> _Bar:
    return _Bar(name, total)
