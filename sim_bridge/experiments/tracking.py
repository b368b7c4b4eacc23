"""Circle of radius 1.5 m at 1 m/s for ten laps on five Iris-unit configurations."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sim_bridge.experiments import Context, Report, md_table
from sim_bridge.experiments.cases import Case, fmt_m, run_cases
from sim_bridge.experiments.paper import TRACKING_M, TRACKING_MEAN_M
from sim_bridge.experiments.plots import Track, plot_paths

TITLE = "Trajectory tracking: 1.5 m circle at 1 m/s, five configurations"

# The paper's figure (a)-(e) is not in its source text; the text says the assemblies reach
# 1.95 m (three Iris units in a line) and that some carry a payload. Our five, in order of
# expected difficulty: two units; a square of four; a line of three (1.95 m); the asymmetric
# L tromino; two units with a rigidly attached 0.5 kg payload.
CONFIGS = {"a": "2x1", "b": "2x2", "c": "3x1", "d": "L3", "e": "2x1-rigid"}


def laps(quick: bool) -> float:
    return 1.0 if quick else 10.0


def case(name: str, laps: float, controller: str = "apc", allocation: str = "balanced") -> Case:
    return Case(f"track-{name}-{controller}-{allocation}-{laps:g}laps", name, laps=laps,
                controller=controller, allocation=allocation)


def cases(quick: bool) -> dict[str, Case]:
    return {k: case(name, laps(quick)) for k, name in CONFIGS.items()}


def run(ctx: Context) -> Report:
    by_label = cases(ctx.quick)
    results = run_cases(list(by_label.values()), ctx, "tracking")
    rep = Report("tracking", TITLE)
    rows, data_rows = [], []
    for (label, case), m in zip(by_label.items(), results, strict=True):
        ours = float(m["mean_position_error_m"])
        paper = TRACKING_M[label]
        rows.append([f"({label})", case.config, fmt_m(ours, bool(m["crashed"])), f"{paper:.4f}",
                     fmt_m(float(m["max_position_error_m"])),
                     f"{float(m['max_attitude_error_deg']):.2f}",
                     "yes" if ours <= paper / 2 else "**no**"])
        data_rows.append({"label": label, "config": case.config, "paper_m": paper, **m})
    mean = float(np.mean([float(m["mean_position_error_m"]) for m in results]))
    rows.append(["average", "", fmt_m(mean), f"{TRACKING_MEAN_M:.4f}", "", "",
                 "yes" if mean <= TRACKING_MEAN_M / 2 else "**no**"])
    laps = next(iter(by_label.values())).laps
    rep.sections += [
        f"Iris units (1.5 kg, 0.65 m), APC + balanced allocation, {laps:g} lap(s), 10 ms link "
        "delay, motor lag 20 ms. Mean absolute position error over the whole run (speed ramps "
        "included).", "",
        md_table(["", "configuration", "ours: mean error [m]", "paper [m]", "ours: max [m]",
                  "ours: max attitude error [deg]", "at most half the paper's"], rows), "",
        *(["On the realistic plant the controller does not know the truth: each unit's mass, "
           "centre of mass, inertia, rotor constants and motor lags are drawn around the "
           "configuration's (mismatch 1), rotors have speed dynamics and a nonlinear ESC curve, "
           "rotor drag and body drag act, and the state comes from 120 Hz motion capture 8 ms "
           "late through the estimator. What still separates our figures from the paper's "
           "Gazebo + PX4 runs is the rest of their chain (PX4's estimator and inner loops, "
           "Gazebo's contact and rotor models). The offset-free estimate is what takes out "
           "the slowly turning drag and the mismatch: `mars run 2x1 --state truth` (the exact "
           "state, so no disturbance estimate) is about ten times worse than these figures."]
          if ctx.profile == "realistic" else
          ["On the ideal plant the simulator is the controller's own model up to a first-order "
           "motor lag, with the exact state: the figures isolate the controller and the "
           "abstraction and are far below any physical run."])]
    worse = [r for r in data_rows if float(r["mean_position_error_m"]) > r["paper_m"] / 2]
    for r in worse:
        rep.sections += ["", f"Above half the paper's figure on ({r['label']}) {r['config']}: "
                         f"{r['crash_reason'] or 'larger error'}."]
    # the paper's figure: the paths, one panel per configuration
    panels = [(f"({label}) {case.config}", Track.load(m["track"]))
              for (label, case), m in zip(by_label.items(), results, strict=True)]
    rep.plots.append(plot_paths(ctx.out / "paths.png", panels))
    rep.plots += [Path(str(m["png"])) for m in results]
    rep.data = {"rows": data_rows, "mean_m": mean, "paper_mean_m": TRACKING_MEAN_M,
                "all_at_most_half_paper": not worse and mean <= TRACKING_MEAN_M / 2}
    return rep
