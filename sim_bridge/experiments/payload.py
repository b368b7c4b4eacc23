"""Circle tracking with unmodelled payloads: suspended, attached and dragged; APC against the
ModQuad-style baseline (near-hover PID + rule allocation)."""

from __future__ import annotations

from itertools import product

import numpy as np

from sim_bridge.experiments import Context, Report, md_table
from sim_bridge.experiments.cases import Case, fmt_m, run_cases
from sim_bridge.experiments.paper import (
    PAYLOAD_AVG_M,
    PAYLOAD_CRASHED,
    PAYLOAD_M,
    PAYLOAD_MASSES_KG,
)
from sim_bridge.experiments.plots import plot_grouped_bars

TITLE = "Payload transport: unmodelled suspended, attached and dragged loads"

CONFIGS = {"2x1": "2x1-suspended", "3x1": "3x1-suspended", "2x1 attached": "2x1-rigid",
           "2x1 dragging": "2x1-dragging", "3x1 dragging": "3x1-dragging"}
METHODS = {"apc": ("apc", "balanced"), "modquad": ("pid", "rule")}


def grid(quick: bool) -> tuple[tuple[float, ...], tuple[float, ...], float]:
    """Speeds (m/s), payload masses (kg) and laps."""
    return ((2.0,), (1.5,), 1.0) if quick else ((1.0, 2.0), (0.5, 1.0, 1.5), 3.0)


def case(label: str, speed: float, mass: float, laps: float, controller: str = "apc",
         allocation: str = "balanced") -> Case:
    slug = CONFIGS[label]
    return Case(f"payload-{slug}-{speed:g}mps-{mass:g}kg-{controller}-{allocation}-{laps:g}laps",
                slug, payload_kg=mass, speed_mps=speed, laps=laps, controller=controller,
                allocation=allocation, payload_modelled=False)


def run(ctx: Context) -> Report:
    speeds, masses, laps = grid(ctx.quick)
    keys = list(product(CONFIGS, speeds, masses, METHODS))
    cases = [case(c, v, m, laps, *METHODS[meth]) for c, v, m, meth in keys]
    results = dict(zip(keys, run_cases(cases, ctx, "payload"),
                       strict=True))
    rep = Report("payload", TITLE)
    rows, data_rows, remarks = [], [], []
    for label, speed in product(CONFIGS, speeds):
        for method in METHODS:
            cells = []
            for mass in masses:
                m = results[(label, speed, mass, method)]
                cells.append(fmt_m(float(m["mean_position_error_m"]), bool(m["crashed"])))
                paper = PAYLOAD_M[label][speed][PAYLOAD_MASSES_KG.index(mass)]
                data_rows.append({"config": label, "speed_mps": speed, "payload_kg": mass,
                                  "method": method, "paper_apc_m": paper,
                                  "paper_crashed": (label, speed, mass) in PAYLOAD_CRASHED,
                                  **m})
                if method == "apc" and (m["crashed"] or
                                        float(m["mean_position_error_m"]) > paper):
                    remarks.append(
                        f"- {label}, {speed:g} m/s, {mass:g} kg: ours "
                        f"{float(m['mean_position_error_m']):.4f} m against the paper's "
                        f"{paper:.4f} m: "
                        + (f"crashed ({m['crash_reason']})." if m["crashed"] else
                           "larger error (see the run's plot)."))
            name = "ours: APC + balanced" if method == "apc" else "ModQuad-style: PID + rule"
            rows.append([label, name, f"{speed:g}", *cells])
        paper_cells = []
        for mass in masses:
            star = "*" if (label, speed, mass) in PAYLOAD_CRASHED else ""
            paper_cells.append(
                f"{PAYLOAD_M[label][speed][PAYLOAD_MASSES_KG.index(mass)]:.4f}{star}")
        rows.append([label, "paper: APC", f"{speed:g}", *paper_cells])
    # per configuration and method: the mean over speeds and masses (table and figure)
    mean = {(label, method): float(np.mean([
        float(results[(label, v, m, method)]["mean_position_error_m"])
        for v, m in product(speeds, masses)])) for label in CONFIGS for method in METHODS}
    avg_rows = []
    for label in CONFIGS:
        base = [results[(label, v, m, "modquad")] for v, m in product(speeds, masses)]
        avg_rows.append([label, f"{mean[(label, 'apc')]:.4f}", f"{PAYLOAD_AVG_M[label]:.4f}",
                         f"{mean[(label, 'modquad')]:.4f}",
                         f"{sum(bool(b['crashed']) for b in base)} of {len(base)}"])
    rep.sections += [
        f"Iris units, circle of 1.5 m, {laps:g} lap(s) per run; as in the paper, neither "
        "controller models the payload, attached ones included (both fly the bare assembly's "
        "model; APC its virtual quadrotor). Suspended loads hang on a "
        "1 m cable from the shared edge, dragged loads on a 1.5 m cable slide on the ground "
        "(friction 0.5), attached loads are rigid 0.2 m below the shared edge. Mean absolute "
        "position error in metres; * marks a run that took off but crashed (the paper's "
        "convention; the paper's ModQuad crashed in every cell).", "",
        md_table(["configuration", "method", "speed [m/s]",
                  *[f"{m:g} kg" for m in masses]], rows), "",
        md_table(["configuration", "ours: APC average [m]", "paper: APC average [m]",
                  "ModQuad-style average [m]", "ModQuad-style crashes"], avg_rows), ""]
    if remarks:
        rep.sections += ["Where we are worse than the paper:", "", *remarks, ""]
    else:
        rep.sections += ["Every APC cell is at or below the paper's. The simulated cable is a "
                         "stiff, massless link and the rope's mass is lumped into the load; the "
                         "paper's Gazebo rope and contact models add disturbances ours does not "
                         "have. On the realistic plant the estimator takes the payload's pull "
                         "for an external force and APC flies against it (offset-free); the "
                         "baseline's integrators do the same more slowly.", ""]
    labels = list(CONFIGS)
    rep.plots.append(plot_grouped_bars(
        ctx.out / "payload.png", labels,
        {"ours: APC": [mean[(c, "apc")] for c in labels],
         "paper: APC": [PAYLOAD_AVG_M[c] for c in labels],
         "ModQuad-style": [mean[(c, "modquad")] for c in labels]},
        "mean position error [m]", "payload transport: average over speeds and masses",
        log=True))
    rep.data = {"rows": data_rows, "speeds_mps": speeds, "masses_kg": masses, "laps": laps}
    return rep
