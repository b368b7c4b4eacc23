"""The `mars` command line: one subcommand per capability, each a thin wrapper over the library.

Exit status: 0 success, 2 invalid input (configuration, arguments), 1 any other failure.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import textwrap
from collections.abc import Callable, Sequence
from pathlib import Path

from flightstack.runtime.arguments import DURATION_S, LAPS, SEED, no_abbreviations, number
from flightstack.runtime.threads import limit_blas_threads

limit_blas_threads()  # before numpy loads: the processes started from here inherit it

import numpy as np  # noqa: E402

from flightstack.model.config import builtin_names, load_config  # noqa: E402
from flightstack.runtime.commandline import (  # noqa: E402
    EXIT_BAD_INPUT,
    EXIT_FAILURE,
    EXIT_OK,
    load_or_exit,
    run_command,
)

# --------------------------------------------------------------------------------- abstraction


def _add_abstraction(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("abstraction", help="virtual-quadrotor abstraction of a configuration",
                       description="Compute the equal- or unequal-arm virtual quadrotor of a "
                       "configuration (built-in name or TOML path).")
    p.add_argument("config", nargs="?", help="built-in name or path to a TOML file")
    p.add_argument("--all", action="store_true", help="table over the built-in library")
    p.add_argument("--model", choices=("equal", "unequal"), default="equal")
    p.add_argument("--cx", type=number(above=0, at_most=1e6), default=1.0,
                   help="weight of roll torque (default 1)")
    p.add_argument("--cy", type=number(above=0, at_most=1e6), default=1.0,
                   help="weight of pitch torque (default 1)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--plot", metavar="FILE.png", help="draw the units, rotors and virtual rotors "
                   "(with --all: the bar chart of torque capacities)")
    p.set_defaults(run=_run_abstraction)


def _run_abstraction(args: argparse.Namespace) -> int:
    from flightstack.model.abstraction import virtual_quadrotor

    if args.cx < 0 or args.cy < 0 or args.cx + args.cy <= 0:
        print("error: --cx, --cy: must be non-negative and not both zero", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.all:
        if args.config:
            print("error: give a CONFIG or --all, not both", file=sys.stderr)
            return EXIT_BAD_INPUT
        return _abstraction_table(args)
    if not args.config:
        print("error: CONFIG is required (or --all)", file=sys.stderr)
        return EXIT_BAD_INPUT
    cfg = load_or_exit(args.config)
    vq = virtual_quadrotor(cfg, args.model, args.cx, args.cy)
    if args.plot:
        from flightstack.records.plotting import plot_abstraction

        plot_abstraction(cfg, vq, args.plot)
    if args.json:
        print(json.dumps(vq.to_dict(cfg.n_units)))
        return EXIT_OK
    np.set_printoptions(precision=4, suppress=True)

    def block(a: np.ndarray) -> str:
        return textwrap.indent(np.array2string(a), "    ")

    print(f"{cfg.name}: {cfg.n_units} unit(s), {vq.model}-arm virtual quadrotor")
    print(f"  mass {vq.mass_kg:.3f} kg, centroid {np.round(vq.centroid_m, 4).tolist()} m")
    print(f"  inertia about the centroid [kg m^2]:\n{block(vq.inertia_kgm2)}")
    print(f"  yaw offset theta* {np.degrees(vq.theta_z_rad):.2f} deg "
          f"(worst {np.degrees(vq.theta_worst_rad):.2f} deg)")
    print(f"  torque capacity {vq.torque_capacity:.3f} N m  (theta=0: "
          f"{vq.torque_capacity_theta0:.3f}, worst: {vq.torque_capacity_worst:.3f}; "
          f"{vq.improvement_pct:+.2f} % over theta=0)")
    print(f"  virtual rotors (virtual frame, from centroid) [m]:\n"
          f"{block(vq.rotors_m)}")
    print(f"  c_Vz {vq.c_vz_m:.5f} m;  G_V:\n{block(vq.G_V)}")
    if vq.e_approx is not None:
        print(f"  e_approx {vq.e_approx:.4f}")
    if args.plot:
        print(f"  plot: {args.plot}")
    return EXIT_OK


def _abstraction_table(args: argparse.Namespace) -> int:
    from flightstack.model.abstraction import library_rows

    rows = library_rows([load_config(name) for name in builtin_names()], args.cx, args.cy)
    gains = [float(r["improvement_pct"]) for r in rows]
    if args.plot:
        from flightstack.records.plotting import plot_yaw_gains

        plot_yaw_gains(rows, args.plot)
    if args.json:
        print(json.dumps({"rows": rows, "max_gain_pct": max(gains),
                          "mean_gain_pct": float(np.mean(gains))}))
        return EXIT_OK
    head = (f"{'config':<14}{'n':>3}{'mass kg':>9}{'theta*':>8}{'worst':>8}{'cap(0)':>9}"
            f"{'cap(*)':>9}{'cap(w)':>9}{'gain/0':>8}{'gain/w':>8}{'e_approx':>10}")
    print("Equal-arm torque capacity [N m] at theta = 0, theta* and the worst angle; "
          "unequal-arm e_approx")
    print(head)
    print("-" * len(head))
    for r in rows:
        print(f"{r['config']:<14}{r['n_units']:>3}{r['mass']:>9.2f}{r['theta_opt_deg']:>8.1f}"
              f"{r['theta_worst_deg']:>8.1f}{r['torque_capacity_theta0']:>9.2f}"
              f"{r['torque_capacity']:>9.2f}{r['torque_capacity_worst']:>9.2f}"
              f"{r['improvement_pct']:>7.2f}%{r['gain_over_worst_pct']:>7.2f}%"
              f"{r['e_approx']:>10.4f}")
    print(f"yaw-offset gain over theta = 0: max {max(gains):.2f} %, mean {np.mean(gains):.2f} % "
          "(paper: up to 15.94 %, mean 7.63 %)")
    if args.plot:
        print(f"bar chart: {args.plot}")
    return EXIT_OK


# ---------------------------------------------------------------------------------------- main

def _add_bench(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmarks (medians, against references measured in the "
                       "same run)")
    bench_sub = p.add_subparsers(dest="bench", required=True, metavar="WHAT")
    from sim_bridge.cli import add_bench_parser as add_sim_bench

    add_sim_bench(bench_sub)
    from sim_bridge.campaign.cli import add_bench_parser as add_campaign_bench

    add_campaign_bench(bench_sub)
    a = bench_sub.add_parser("apc", help="APC step time (horizon 20) against IPOPT, its QP "
                              "against DAQP and HPIPM")
    a.add_argument("--json", action="store_true")
    a.add_argument("--laps", type=LAPS, default=1.0,
                   help="circle laps flown (default 1)")
    a.set_defaults(run=_run_bench_apc)
    lb = bench_sub.add_parser("leader", help="the leader's whole control step on a recorded "
                              "flight, against the reference implementation and IPOPT")
    lb.add_argument("--json", action="store_true")
    lb.add_argument("--laps", type=LAPS, default=1.0,
                    help="circle laps flown (default 1)")
    lb.set_defaults(run=_run_bench_leader)
    b = bench_sub.add_parser("allocation", help="balanced allocation against proxsuite dense")
    b.add_argument("--units", default="1,2,4,10,50,100,1000",
                   help="comma-separated unit counts (default 1,2,4,10,50,100,1000)")
    b.add_argument("--json", action="store_true")
    b.set_defaults(run=_run_bench_allocation)
    r = bench_sub.add_parser("reconfigure", help="a docked body's controller from the APC pool "
                             "against one built from nothing")
    r.add_argument("--repeats", type=number(integer=True, at_least=1, at_most=10000), default=15,
                   help="timed repetitions (default 15)")
    r.add_argument("--json", action="store_true")
    r.set_defaults(run=_run_bench_reconfigure)
    m = bench_sub.add_parser("magnets", help="magnet objective: vectorised against plain Python "
                             "loops; whole L-layer optimisations")
    m.add_argument("--layers", type=number(integer=True, at_least=1, at_most=20), default=7)
    m.add_argument("--runs", type=number(integer=True, at_least=1, at_most=1000), default=3,
                   help="optimisations timed (default 3)")
    m.add_argument("--json", action="store_true")
    m.set_defaults(run=_run_bench_magnets)
    f = bench_sub.add_parser("fly", help="a short real-time mars fly: each process's share of a "
                             "core (from the operating system) and the periods missed, beside "
                             "the budgets")
    f.add_argument("config", nargs="?", default="2x1", help="the assembly: a built-in "
                   "configuration or a TOML file (default 2x1)")
    f.add_argument("--duration", type=DURATION_S, default=20.0,
                   help="approximate flight time, s (default 20)")
    f.add_argument("--json", action="store_true")
    f.set_defaults(run=_run_bench_fly)


def _run_bench_fly(args: argparse.Namespace) -> int:
    from flightstack.cli.bench import bench_fly
    from flightstack.runtime.cpu_usage import TOTAL

    load_or_exit(args.config)  # a configuration that does not load: exit 2 before anything runs
    try:
        r = bench_fly(args.config, args.duration)
    except RuntimeError as exc:
        print(f"error: mars bench fly: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    if args.json:
        print(json.dumps(r))
        return EXIT_OK if r["exit"] == 0 else EXIT_FAILURE
    cores = r["cpu_cores"]
    budgets = r["budgets_2x1"]
    print(f"mars fly {r['config']} (real time, {r['duration_s']:g} s): {r['outcome']}; "
          f"{r['deadline_miss_pct'] or 0.0:.2f} % of periods missed; share of one core over "
          f"the {r['cpu_window']} ({r['cpu_window_s'] or 0.0:.1f} s), budget of a 2x1 beside:")
    for name, value in cores.items():
        kind = "follower" if name.startswith("follower") else name
        budget = budgets.get(kind)
        if name == TOTAL and r["config"] == "2x2":
            budget = r["total_budget_2x2"]
        print(f"  {name:16s} {value:5.3f}" + (f"   (budget {budget:g})" if budget else ""))
    return EXIT_OK if r["exit"] == 0 else EXIT_FAILURE


def _run_bench_reconfigure(args: argparse.Namespace) -> int:
    from flightstack.cli.bench import bench_reconfigure

    if args.repeats < 1:
        print(f"error: --repeats: expected at least 1, got {args.repeats}", file=sys.stderr)
        return EXIT_BAD_INPUT
    r = bench_reconfigure(args.repeats)
    if args.json:
        print(json.dumps(r))
        return EXIT_OK
    print(f"controller of a new body (medians; budget {r['budget_ms']:.0f} ms)")
    for row in r["rows"]:  # type: ignore[union-attr]
        print(f"  {row['body']:8s} from the pool {row['pooled_ms_median']:7.2f} ms   from "
              f"nothing {row['fresh_ms_median']:7.1f} ms   ratio {row['speedup']:5.0f}x   "
              f"{'within' if row['within_budget'] else 'OVER'} budget")
    return EXIT_OK


def _run_bench_apc(args: argparse.Namespace) -> int:
    from sim_bridge.bench import bench_apc, bench_qp_peers

    r = bench_apc(args.laps)
    r["qp_peers"] = peers = bench_qp_peers(args.laps)
    if args.json:
        print(json.dumps(r))
        return EXIT_OK
    print(f"APC real-time iteration, horizon {r['horizon']} x {r['node_dt_s']} s, "
          f"{r['steps']} steps of a 2x1 circle in the closed loop ({r['profile']} plant)")
    print(f"  median {r['median_ms']:.3f} ms   p99 {r['p99_ms']:.3f} ms   (targets: 1.0 / 2.0)")
    print(f"  state estimator updates: median {r['estimator_median_ms']:.4f} ms   p99 "
          f"{r['estimator_p99_ms']:.4f} ms   (target: median 0.1)")
    print(f"  IPOPT on the same problems: median {r['ipopt_median_ms']:.1f} ms over "
          f"{r['ipopt_solves']} solves  ->  APC is {r['speedup_vs_ipopt']:.0f}x faster")
    print("  the step's QP alone, on the same periods (us; largest difference from ours, N; "
          "ours: the replay against the flight's own solve):")
    names = {"ours": "ours (stage-wise active set)", "daqp": "DAQP, condensed",
             "hpipm_casadi": "HPIPM via CasADi"}
    for case, label in (("mid_flight", "mid-flight, 1 m/s circle"),
                        ("saturated", f"saturated, {peers['saturated_circle_speed_mps']} m/s "
                                      "circle")):
        block = peers[case]
        print(f"    {label}: {block['periods']} periods")
        for key, name in names.items():
            if key in block:
                b = block[key]
                print(f"      {name:30s} median {b['median_us']:7.1f}   p99 {b['p99_us']:7.1f}"
                      f"   failures {b['failures']}   difference {b['max_difference_n']:.1e}")
    return EXIT_OK


LEADER_TARGETS = {"step_ms_median": 0.3, "step_ms_p99": 0.8, "apc_ms_median": 0.15}


def _run_bench_leader(args: argparse.Namespace) -> int:
    from sim_bridge.bench import bench_leader

    if not 0 < args.laps <= 10:
        print(f"error: --laps: expected 0 < LAPS <= 10, got {args.laps}", file=sys.stderr)
        return EXIT_BAD_INPUT
    r = bench_leader(args.laps)
    r["targets"] = LEADER_TARGETS | {"speedup_vs_reference": 5.0}
    if args.json:
        print(json.dumps(r))
        return EXIT_OK
    print(f"the leader's whole step (estimator, APC, allocation, commands, bookkeeping), "
          f"{r['steps']} periods of a recorded {r['config']} circle ({r['profile']} plant)")
    print(f"  compiled:  median {r['step_ms_median']:.3f} ms   p99 {r['step_ms_p99']:.3f} ms   "
          f"(targets {LEADER_TARGETS['step_ms_median']} / {LEADER_TARGETS['step_ms_p99']})")
    print(f"  APC alone: median {r['apc_ms_median']:.3f} ms   p99 {r['apc_ms_p99']:.3f} ms   "
          f"(target {LEADER_TARGETS['apc_ms_median']})")
    print(f"  reference implementation: median {r['reference_step_ms_median']:.3f} ms over "
          f"{r['reference_steps']} periods  ->  compiled is {r['speedup_vs_reference']:.1f}x "
          "faster (target 5)")
    print(f"  IPOPT on the same flight's problems: median {r['ipopt_ms_median']:.1f} ms over "
          f"{r['ipopt_solves']} solves  ->  APC is {r['apc_speedup_vs_ipopt']:.0f}x faster")
    return EXIT_OK


def _run_bench_allocation(args: argparse.Namespace) -> int:
    from flightstack.cli.bench import bench_allocation

    try:
        units = [int(x) for x in args.units.split(",")]
    except ValueError:
        print(f"error: --units: expected comma-separated integers, got {args.units!r}",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    if any(n < 1 for n in units):
        print("error: --units: unit counts must be positive", file=sys.stderr)
        return EXIT_BAD_INPUT
    rows = bench_allocation(units)
    if args.json:
        print(json.dumps({"rows": rows}))
        return EXIT_OK
    print(f"{'units':>6}{'rotors':>8}{'median ms':>11}{'p99 ms':>9}{'proxsuite ms':>14}"
          f"{'solves':>8}{'speed-up':>10}{'max |df| N':>12}")
    for r in rows:
        print(f"{r['units']:>6}{r['rotors']:>8}{r['median_ms']:>11.4f}{r['p99_ms']:>9.4f}"
              f"{r['proxsuite_median_ms']:>14.3f}{r['proxsuite_solves']:>8}"
              f"{r['speedup']:>9.1f}x{r['max_abs_diff_n']:>12.2e}")
    print("targets: median <= 0.05 ms at 50 units, <= 1 ms at 1000 units "
          "(paper: 0.70 ms at 50 units, qpOASES, 2 GHz Jetson Orin)")
    return EXIT_OK


def _run_bench_magnets(args: argparse.Namespace) -> int:
    from flightstack.cli.bench import bench_magnets

    if args.layers < 1 or args.runs < 1:
        print("error: --layers and --runs: expected at least 1", file=sys.stderr)
        return EXIT_BAD_INPUT
    r = bench_magnets(args.layers, args.runs)
    if args.json:
        print(json.dumps(r))
        return EXIT_OK
    print(f"magnet objective, {r['magnets']} magnets x {r['points']} observation points")
    print(f"  vectorised {r['vectorised_evals_per_s']:.0f} evaluations/s (median of 5 batches), "
          f"plain Python loops {r['python_loop_evals_per_s']:.2f}/s  ->  "
          f"{r['speedup']:.0f}x; largest relative difference {r['max_relative_difference']:.1e}")
    print(f"  one optimisation at L = {r['layers']}: median "
          f"{r['optimisation_wall_s_median']:.1f} s over {r['optimisation_runs']} seeds, "
          f"{r['evaluations_per_optimisation']} evaluations (target: under 60 s)")
    return EXIT_OK


# ------------------------------------------------------------------------------------ magnets


def _add_magnets(sub: argparse._SubParsersAction) -> None:
    from flightstack.magnets.arrays import GRADES_T

    p = sub.add_parser("magnets", help="optimise the docking interface's magnet arrangement",
                       description="Layer-wise multi-island GA over the magnet orientations of "
                       "the docking cone (dipole model), against the baseline and a Halbach "
                       "ring, checked with magpylib (exact cuboid fields and forces).")
    p.add_argument("--layers", type=number(integer=True, at_least=1, at_most=20), default=7,
                   help="layers (default 7; with "
                   "--target-field: the most layers tried)")
    p.add_argument("--magnet-size", type=number(above=0, at_most=50, unit="mm"), default=5.0,
                   metavar="MM",
                   help="cube side in mm (default 5)")
    p.add_argument("--grade", choices=sorted(GRADES_T), default="N42")
    p.add_argument("--target-field", type=number(above=0, at_most=2, unit="T"), metavar="T",
                   help="required mean field on "
                   "the contact surface [T]: add layers from 1 until it is met")
    p.add_argument("--seed", type=SEED, default=0,
                   help="draws the GA's populations")
    p.add_argument("--generations", type=number(integer=True, at_least=1, at_most=100000),
                   default=150,
                   help="GA generations per layer (default 150)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--plot", metavar="FILE.png", help="field maps and the optimiser's progress")
    p.add_argument("--force-map", metavar="FILE.npz", help="also write the force map (gap x "
                   "lateral offset x yaw) of the optimised arrangement for the docking model")
    p.set_defaults(run=_run_magnets)


def _run_magnets(args: argparse.Namespace) -> int:
    from flightstack.magnets.arrays import InterfaceGeometry
    from flightstack.magnets.design import design
    from flightstack.magnets.ga import GASettings

    if args.generations < 1:
        print("error: --generations: expected at least 1", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.target_field is not None and not args.target_field > 0:
        print("error: --target-field: expected a positive field in tesla", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        geom = InterfaceGeometry(layers=args.layers, magnet_size_m=args.magnet_size * 1e-3,
                                 grade=args.grade)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    d = design(geom, GASettings(generations=args.generations, seed=args.seed),
               args.target_field)
    reason = d["why_below_paper"]
    if args.plot or args.force_map:
        from flightstack.magnets.design import arrangements

        arrs = arrangements(d, geom)
        if args.plot:
            from flightstack.records.plotting import plot_magnet_design

            plot_magnet_design(arrs, d["history_T"], args.plot)  # type: ignore[arg-type]
            d["plot"] = args.plot
        if args.force_map:
            from flightstack.magnets.exact import (
                MAP_GAPS_M,
                MAP_LATERALS_M,
                MAP_YAWS_RAD,
                force_map,
            )

            fm = force_map(arrs["optimized"], MAP_GAPS_M, MAP_LATERALS_M, MAP_YAWS_RAD)
            d["force_map"] = str(fm.save(args.force_map))
    if args.json:
        print(json.dumps(d))
        return EXIT_OK
    ft, ex = d["objective_T"], d.get("magpylib", {})
    print(f"{d['layers']} layers x {geom.magnets_per_layer} cubes of {args.magnet_size:g} mm "
          f"{args.grade}; seed {args.seed}; {d['evaluations']} evaluations in "
          f"{d['optimisation_wall_s']:.1f} s")
    print(f"{'arrangement':<12}{'dipole |B| T':>14}{'exact |B| T':>13}{'paper obj. T':>14}"
          f"{'holding N':>11}")
    for k in ("baseline", "halbach", "optimized"):
        print(f"{k:<12}{ft[k]:>14.4f}{ex.get('objective_T', {}).get(k, math.nan):>13.4f}"  # type: ignore
              f"{d['objective_paper_T'][k]:>14.4f}"  # type: ignore[index]
              f"{d.get('holding_force_n', {}).get(k, math.nan):>11.1f}")  # type: ignore
    print(f"gain over baseline: {d['gain_vs_baseline_pct']:.1f} % (dipole), "
          f"{ex.get('gain_vs_baseline_pct', math.nan):.1f} % (magpylib); paper 78.80 %")
    if "separation" in d:
        sep = d["separation"]
        print(f"separation: turn {sep['turn_deg']:.0f} deg -> axial force "  # type: ignore[index]
              f"{sep['axial_force_n']:.1f} N")  # type: ignore[index]
    if reason:
        print(textwrap.fill(reason, 100))
    for key in ("plot", "force_map"):
        if key in d:
            print(f"{key.replace('_', ' ')}: {d[key]}")
    return EXIT_OK


def _add_sim(sub: argparse._SubParsersAction) -> None:
    from sim_bridge.cli import add_sim_parser

    add_sim_parser(sub)


def _add_processes(sub: argparse._SubParsersAction) -> None:
    from follower.cli import add_follower_arguments, run_follower
    from leader.cli import add_leader_arguments, run_leader
    from leader.launcher import add_fly_arguments, run_fly

    p = sub.add_parser("leader", help="the leader process (APC + allocation, commands followers)")
    add_leader_arguments(p)
    p.set_defaults(run=run_leader)
    p = sub.add_parser("follower", help="one follower process (forwards to its vehicle)")
    add_follower_arguments(p)
    p.set_defaults(run=run_follower)
    p = sub.add_parser("fly", help="simulator + followers + leader as processes over UDP")
    add_fly_arguments(p)
    p.set_defaults(run=run_fly)


def _add_view(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("view", help="open Rerun recordings in the viewer (and say what they hold)")
    p.add_argument("rrd", nargs="+", help=".rrd files (a flight's files open as one recording)")
    p.add_argument("--png", metavar="OUT.png",
                   help="render the designed view headless (Rerun's web viewer in Chromium, "
                        "software GL) to this PNG instead of opening a viewer")
    p.set_defaults(run=_run_view)
    p = sub.add_parser("export", help="recordings as tables (CSV or Parquet), one per series "
                       "group, time in seconds first")
    p.add_argument("rrd", nargs="+", help=".rrd files of one flight (leader's and truth)")
    p.add_argument("--format", choices=("csv", "parquet"), default="csv")
    p.add_argument("--out", help="folder (default: next to the first file, STEM-tables/)")
    p.set_defaults(run=_run_export)


RRD_MAGIC = b"RRF2"  # the first bytes of every Rerun recording file (this SDK's format)


def _unreadable_recordings(paths: list[str]) -> int | None:
    """EXIT_BAD_INPUT after naming every path that is not a Rerun recording (missing, or a
    file of something else), before anything is opened for good; None when all are."""
    missing = [f for f in paths if not Path(f).is_file()]
    if missing:
        print(f"error: no such recording: {', '.join(missing)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    other = []
    for f in paths:
        with open(f, "rb") as fh:
            if fh.read(len(RRD_MAGIC)) != RRD_MAGIC:
                other.append(f)
    if other:
        print(f"error: not a Rerun recording (.rrd): {', '.join(other)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    return None


def _run_view(args: argparse.Namespace) -> int:
    import shutil
    import subprocess

    from flightstack.records.tables import summary

    if (bad := _unreadable_recordings(args.rrd)) is not None:
        return bad
    if args.png is not None:
        return _view_png(args.rrd, Path(args.png))
    exe = shutil.which("rerun") or str(Path(sys.executable).parent / "rerun")
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
            or sys.platform in ("darwin", "win32")):
        info = summary(args.rrd)
        print(f"{len(info['series'])} series over {info['duration_s']:.1f} s "  # type: ignore
              f"in {', '.join(args.rrd)}:")
        for r in info["series"]:  # type: ignore[attr-defined]
            print(f"  {r['entity']:<36}{r['samples']:>8} samples  {r['rate_hz']:>7.1f} Hz")
        if info["other_entities"]:
            print(f"  static or non-series: {', '.join(info['other_entities'])}")  # type: ignore
        print("no display here: copy the files to a machine with one and run\n"
              f"  rerun {' '.join(args.rrd)}\n"
              f"or serve them to a browser: rerun --web-viewer {' '.join(args.rrd)}")
        return EXIT_OK
    return subprocess.call([exe, *args.rrd])


def _view_png(recordings: list[str], out: Path) -> int:
    """`mars view --png`: refuse an unusable output path before anything starts, then render."""
    from flightstack.cli.snapshot import SnapshotError, render_png
    from flightstack.runtime.children import terminated_as_interrupt

    if out.suffix.lower() != ".png":
        print(f"error: --png {out}: the picture's name must end in .png", file=sys.stderr)
        return EXIT_BAD_INPUT
    if not out.parent.is_dir():
        print(f"error: --png {out}: no such folder {out.parent}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        with terminated_as_interrupt():  # SIGTERM too ends the server and the browser
            shot = render_png(recordings, out)
    except SnapshotError as exc:
        print(f"error: mars view --png: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    except KeyboardInterrupt:
        print("mars view --png: interrupted; the viewer and the browser ended", file=sys.stderr)
        return 130
    state = "settled" if shot.settled else "not settled by the time limit"
    print(f"view of {', '.join(recordings)} written to {shot.path} ({state}, "
          f"{shot.seconds:.0f} s)")
    return EXIT_OK


def _run_export(args: argparse.Namespace) -> int:
    from flightstack.records.tables import export

    if (bad := _unreadable_recordings(args.rrd)) is not None:
        return bad
    first = Path(args.rrd[0])
    out = Path(args.out) if args.out else first.with_name(f"{first.stem}-tables")
    written = export(args.rrd, out, args.format)
    for group, path in written.items():
        print(f"{group}: {path}")
    return EXIT_OK


def _add_run(sub: argparse._SubParsersAction) -> None:
    from sim_bridge.cli import add_dock_parser, add_run_parser

    add_run_parser(sub)
    add_dock_parser(sub)


def _add_experiment(sub: argparse._SubParsersAction) -> None:
    from sim_bridge.experiments.cli import add_experiment_parser

    add_experiment_parser(sub)


def _add_campaign(sub: argparse._SubParsersAction) -> None:
    from sim_bridge.campaign.cli import add_campaign_parser

    add_campaign_parser(sub)


def _add_plan(sub: argparse._SubParsersAction) -> None:
    from flightstack.cli.plan import add_plan_parser

    add_plan_parser(sub)


def _add_mocap_bridge(sub: argparse._SubParsersAction) -> None:
    from mocap.bridge import SYSTEMS

    p = sub.add_parser("mocap-bridge", help="a lab's motion capture to the leader, signed",
                       description="Read one rigid body from a motion-capture system through "
                       "the motioncapture library and send it to the leader's motion-capture "
                       "port(s) as signed pose-only ODOMETRY (system id 200).")
    p.add_argument("--system", choices=SYSTEMS, required=True)
    p.add_argument("--host", default="", help="the motion-capture server")
    p.add_argument("--body", required=True, help="the rigid body's name")
    p.add_argument("--leader", action="append", default=None, metavar="HOST:PORT",
                   help="a leader's motion-capture port (repeat for a standby; default "
                   "127.0.0.1:14530)")
    p.add_argument("--key-file", help="file with the hex signing key (default: "
                   "$MARS_SIGNING_KEY)")
    p.add_argument("--mock-bodies", default="",
                   help="--system mock: the bodies it reports, name(x,y,z,qw,qx,qy,qz)")
    p.add_argument("--duration", type=DURATION_S,
                   help="stop after this many seconds")
    p.set_defaults(run=_run_mocap_bridge)


def _run_mocap_bridge(args: argparse.Namespace) -> int:
    import json

    from flightstack.runtime.commandline import read_key
    from mocap.bridge import BridgeOptions, run_bridge

    key = read_key(args)
    if key is None:
        return EXIT_BAD_INPUT
    peers = []
    for text in args.leader or ["127.0.0.1:14530"]:
        host, _, port = text.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            print(f"error: --leader {text}: expected HOST:PORT", file=sys.stderr)
            return EXIT_BAD_INPUT
        peers.append((host, int(port)))
    opts = BridgeOptions(args.system, args.body, key, args.host, tuple(peers),
                         args.mock_bodies, args.duration)
    try:
        counts = run_bridge(opts)
    except (ConnectionError, ValueError) as exc:
        print(f"error: mocap-bridge: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    except KeyboardInterrupt:
        return 130
    print(json.dumps(counts))
    return EXIT_OK


_COMMANDS: list[Callable[[argparse._SubParsersAction], None]] = [
    _add_abstraction, _add_sim, _add_run, _add_processes, _add_view, _add_bench,
    _add_magnets, _add_experiment, _add_campaign, _add_plan, _add_mocap_bridge]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mars", description="MARS flight stack")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in _COMMANDS:
        add(sub)
    for choice in sub._choices_actions:  # each subcommand's one line, as its description too
        command = sub.choices[choice.dest]
        if not command.description:
            command.description = choice.help
    no_abbreviations(parser)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    return run_command(build_parser().parse_args(argv))

