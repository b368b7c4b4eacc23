"""Mid-air docking and separation (the paper's docking-locking-separation experiments): two units
dock in the air and separate again, over approach errors (lateral offset across the docking axis,
yaw) and seeds, with repulsion and without; success rates and the paper's figures beside ours.

Each run is `sim_bridge.docking_loop` on the ``dock-separate`` mission without its circle (take
off apart, dock, hold, separate, land apart), the errors put into the final approach's reference.
"""

from __future__ import annotations

import multiprocessing as mp
from dataclasses import replace

import numpy as np

from flightstack.records.plotting import save_figure
from sim_bridge.experiments import Context, Report, md_table
from sim_bridge.experiments.plots import DPI, plt

TITLE = "Mid-air docking and separation (free and docked bodies, magnets' force map)"
# the paper's figures (MARS-Dragonfly, mid-air docking and separation experiments)
PAPER = {"height_error_m": 0.042, "peak_xy_accel_mps2": 3.47, "peak_z_accel_mps2": 12.63,
         "tilt_repulsion_deg": 5.8,
         "stable_repulsion_s": 0.5, "tilt_no_repulsion_deg": 7.2, "stable_no_repulsion_s": 2.9,
         "modquad_height_error_m": 0.577, "modquad_peak_accel_mps2": 4.9,
         "time_to_lock_s": 1.003}


def _fly(job: tuple[str, int, float, float, bool]) -> dict[str, object]:
    from flightstack.docking.missions import load_docking_mission
    from sim_bridge.docking_loop import DockingRunSpec, fly_docking
    from sim_bridge.interface import InterfaceModel
    from sim_bridge.plant import profile

    prof, seed, lateral_mm, yaw_deg, repulsion = job
    m = load_docking_mission("dock-separate")
    m = replace(m, steps=tuple(s for s in m.steps if s.kind != "fly"))
    out = fly_docking(DockingRunSpec(m, profile(prof, seed=seed),
                                     InterfaceModel(repulsion=repulsion),
                                     approach_lateral_m=lateral_mm * 1e-3,
                                     approach_yaw_deg=yaw_deg))
    dock = out["docks"][0] if out["docks"] else {"success": False}  # type: ignore[index]
    sep = out["separations"][0] if out["separations"] else {"success": False}  # type: ignore[index]
    return {"seed": seed, "lateral_mm": lateral_mm, "yaw_deg": yaw_deg, "repulsion": repulsion,
            "completed": out["completed"], "crashed": out["crashed"],
            "crash_reason": out["crash_reason"],
            "dock": {k: v for k, v in dock.items() if k != "units"},  # type: ignore[union-attr]
            "separation": {k: v for k, v in sep.items() if k != "units"},  # type: ignore[union-attr]
            "wall_s": out["wall_s"]}


def _median(rows: list[dict[str, object]], part: str, key: str) -> float:
    vals = [r[part].get(key) for r in rows if r[part].get("success")]  # type: ignore[union-attr]
    vals = [float(v) for v in vals if v is not None]
    return float(np.median(vals)) if vals else float("nan")


def run(ctx: Context) -> Report:
    laterals = [0.0, 35.0] if ctx.quick else [0.0, 10.0, 20.0, 30.0, 35.0]
    yaws = [0.0, 15.0] if ctx.quick else [0.0, 5.0, 10.0, 15.0]
    seeds = [ctx.seed] if ctx.quick else [ctx.seed, ctx.seed + 1]
    grid = [(e, y) for e in laterals for y in yaws]
    if ctx.quick:
        grid = [(0.0, 0.0), (35.0, 15.0)]
    jobs = [(ctx.profile, s, e, y, True) for s in seeds for e, y in grid]
    jobs += [(ctx.profile, s, 0.0, 0.0, False) for s in seeds]
    total = len(jobs)
    if ctx.progress:
        ctx.progress("docking", 0, total)
    rows: list[dict[str, object]] = []
    if ctx.jobs <= 1:
        for k, j in enumerate(jobs):
            rows.append(_fly(j))
            if ctx.progress:
                ctx.progress("docking", k + 1, total)
    else:
        with mp.get_context("spawn").Pool(min(ctx.jobs, total)) as pool:
            for k, r in enumerate(pool.imap(_fly, jobs)):
                rows.append(r)
                if ctx.progress:
                    ctx.progress("docking", k + 1, total)
    rep = [r for r in rows if r["repulsion"]]
    norep = [r for r in rows if not r["repulsion"]]
    cells = []
    for e, y in grid:
        rs = [r for r in rep if r["lateral_mm"] == e and r["yaw_deg"] == y]
        docked = sum(bool(r["dock"].get("success")) for r in rs)  # type: ignore[union-attr]
        cells.append([f"{e:.0f}", f"{y:.1f}", f"{docked}/{len(rs)}",
                      f"{_median(rs, 'dock', 'height_error_m'):.3f}",
                      f"{_median(rs, 'dock', 'peak_xy_accel_mps2'):.1f}",
                      f"{_median(rs, 'dock', 'attempts'):.0f}"])
    summary = [
        ["dock: height deviation [m]", f"{_median(rep, 'dock', 'height_error_m'):.3f}",
         f"{PAPER['height_error_m']}", f"{PAPER['modquad_height_error_m']}"],
        ["dock: peak x/y acceleration [m/s^2]",
         f"{_median(rep, 'dock', 'peak_xy_accel_mps2'):.2f}", f"{PAPER['peak_xy_accel_mps2']}",
         f"{PAPER['modquad_peak_accel_mps2']}"],
        ["dock: peak z acceleration [m/s^2]",
         f"{_median(rep, 'dock', 'peak_z_accel_mps2'):.2f}", f"{PAPER['peak_z_accel_mps2']}",
         ""],
        # the latch's delay is an input set to the paper's figure (the twist-lock is not
        # modelled): shown as such, never as a result
        ["dock: full insertion to lock [s] (input: the paper's figure, not modelled)",
         f"{_median(rep, 'dock', 'seated_to_lock_s'):.3f} (input)", f"{PAPER['time_to_lock_s']}",
         ""],
        ["dock: capture to lock [s]", f"{_median(rep, 'dock', 'time_to_lock_s'):.3f}", "", ""],
        ["separation, repulsion: max tilt [deg]",
         f"{_median(rep, 'separation', 'max_tilt_deg'):.1f}", f"{PAPER['tilt_repulsion_deg']}",
         ""],
        ["separation, repulsion: time to stable [s]",
         f"{_median(rep, 'separation', 'time_to_stable_s'):.2f}",
         f"{PAPER['stable_repulsion_s']}", ""],
        ["separation, no repulsion: max tilt [deg]",
         f"{_median(norep, 'separation', 'max_tilt_deg'):.1f}",
         f"{PAPER['tilt_no_repulsion_deg']}", ""],
        ["separation, no repulsion: time to stable [s]",
         f"{_median(norep, 'separation', 'time_to_stable_s'):.2f}",
         f"{PAPER['stable_no_repulsion_s']}", ""],
    ]
    ok_dock = sum(bool(r["dock"].get("success")) for r in rep)  # type: ignore[union-attr]
    ok_sep = sum(bool(r["separation"].get("success")) for r in rows)  # type: ignore[union-attr]
    sections = [
        f"{len(rows)} flights: approach errors {laterals} mm x {yaws} deg over seeds {seeds} "
        "with repulsion, and the aligned approach without repulsion. Medians over successful "
        "docks / separations; the figures are the simulator's truth.", "",
        f"Docks: {ok_dock} of {len(rep)}; separations: {ok_sep} of {len(rows)}.", "",
        md_table(["figure", "ours (median)", "paper", "ModQuad-Vi (paper's comparison)"],
                 summary), "",
        "Per approach error (with repulsion):", "",
        md_table(["lateral [mm]", "yaw [deg]", "docked", "height dev. [m]",
                  "peak x/y acc. [m/s^2]", "approaches"], cells)]
    report = Report("docking", TITLE, sections, {"runs": rows, "paper": PAPER})
    ctx.out.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4), dpi=DPI)
    for r in rep:
        d = r["dock"]
        if d.get("success"):  # type: ignore[union-attr]
            axes[0].scatter(r["lateral_mm"], d["height_error_m"], c="tab:blue")  # type: ignore[index]
    axes[0].axhline(PAPER["height_error_m"], color="tab:red", ls="--", label="paper")
    axes[0].set_xlabel("approach lateral error [mm]")
    axes[0].set_ylabel("height deviation [m]")
    axes[0].legend()
    for r in rows:
        s = r["separation"]
        if s.get("success"):  # type: ignore[union-attr]
            axes[1].scatter(s["time_to_stable_s"], s["max_tilt_deg"],  # type: ignore[index]
                            c="tab:blue" if r["repulsion"] else "tab:orange")
    axes[1].scatter([PAPER["stable_repulsion_s"]], [PAPER["tilt_repulsion_deg"]], marker="x",
                    c="tab:red", label="paper, repulsion")
    axes[1].scatter([PAPER["stable_no_repulsion_s"]], [PAPER["tilt_no_repulsion_deg"]],
                    marker="+", c="tab:red", label="paper, none")
    axes[1].set_xlabel("time to stable [s]")
    axes[1].set_ylabel("max tilt [deg]")
    axes[1].legend(fontsize=7)
    report.plots.append(save_figure(fig, ctx.out / "docking.png"))
    if ctx.progress:
        ctx.progress("docking", total, total)
    return report
