"""Compute time of the abstraction, APC and the balanced allocation against the number of units."""

from __future__ import annotations

import time

import numpy as np

from flightstack.cli.bench import bench_allocation, grid_config
from flightstack.control.apc import APC, APCSettings
from flightstack.control.controllers import model_params
from flightstack.model.abstraction import equal_arm
from sim_bridge.experiments import Context, Report, md_table
from sim_bridge.experiments.paper import ALLOCATION_50_UNITS_MS
from sim_bridge.experiments.plots import plot_scaling

TITLE = "Scaling: abstraction, APC and allocation time against the number of units"


def units(quick: bool) -> list[int]:
    return [1, 10, 50, 100] if quick else [1, 2, 5, 10, 20, 50, 100, 200, 500, 1000]


def apc_step_ms(n_units: int, steps: int) -> float:
    """Median APC iteration on the virtual quadrotor of an ``n_units`` grid, hovering."""
    cfg = grid_config(n_units)
    vq = equal_arm(cfg)
    apc = APC(model_params(vq, cfg.unit.motor_tau_s), APCSettings())
    x = np.zeros(13)
    x[2], x[3] = -1.5, 1.0
    refs = np.tile(x[:, None], (1, apc.N + 1))
    x = np.concatenate([x, np.full(4, vq.mass_kg * 9.80665 / 4)])  # rotors at hover
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        apc.solve(x, refs)
        times.append(time.perf_counter() - t0)
    return float(np.median(times[10:])) * 1e3


def abstraction_ms(n_units: int, repeats: int = 5) -> float:
    cfg = grid_config(n_units)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        equal_arm(cfg)
        times.append(time.perf_counter() - t0)
    return float(np.median(times)) * 1e3


def run(ctx: Context) -> Report:
    ns = units(ctx.quick)
    steps = 100 if ctx.quick else 300
    rows = []
    for k, n in enumerate(ns):
        if ctx.progress:
            ctx.progress("scaling", k, len(ns))
        alloc = bench_allocation([n], steps=steps)[0]
        rows.append({"units": n, "rotors": 4 * n, "allocation_ms": alloc["median_ms"],
                     "allocation_p99_ms": alloc["p99_ms"],
                     "proxsuite_variance_qp_ms": alloc["proxsuite_median_ms"],
                     "apc_ms": apc_step_ms(n, steps), "abstraction_ms": abstraction_ms(n)})
    if ctx.progress:
        ctx.progress("scaling", len(ns), len(ns))
    rep = Report("scaling", TITLE)
    table = md_table(
        ["units", "rotors", "allocation [ms]", "allocation p99 [ms]",
         "proxsuite on the variance QP [ms]", "APC step [ms]", "abstraction (once) [ms]"],
        [[r["units"], r["rotors"], f"{r['allocation_ms']:.4f}", f"{r['allocation_p99_ms']:.4f}",
          f"{r['proxsuite_variance_qp_ms']:.3f}", f"{r['apc_ms']:.3f}",
          f"{r['abstraction_ms']:.2f}"] for r in rows])
    at50 = next((r for r in rows if r["units"] == 50), None)
    rep.sections += [
        "Medians per control step on this machine (one core). Allocation: our dual Newton "
        "solver of the variance QP, beside proxsuite solving the paper's dense formulation in "
        "the same run. APC works on the virtual quadrotor, whose size does not grow with the "
        "assembly, so its time is flat; the abstraction runs once per configuration change.",
        "", table, ""]
    if at50 is not None:
        rep.sections.append(
            f"At 50 units: allocation {at50['allocation_ms']:.4f} ms against the paper's "
            f"{ALLOCATION_50_UNITS_MS} ms (qpOASES on a 2 GHz Jetson Orin; a different "
            "machine, so the ratio to proxsuite in the same run is the fairer comparison: "
            f"{at50['proxsuite_variance_qp_ms'] / at50['allocation_ms']:.0f}x).")
    rep.plots.append(plot_scaling(
        ctx.out / "scaling.png", ns,
        {"balanced allocation (ours)": [r["allocation_ms"] for r in rows],
         "proxsuite, dense variance QP": [r["proxsuite_variance_qp_ms"] for r in rows],
         "APC step": [r["apc_ms"] for r in rows]},
        (50, ALLOCATION_50_UNITS_MS, "paper: allocation at 50 units (0.70 ms)")))
    rep.data = {"rows": rows, "paper_allocation_50_units_ms": ALLOCATION_50_UNITS_MS}
    return rep
