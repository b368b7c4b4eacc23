"""Magnet-arrangement optimisation of the docking interface (the paper's "Self-locking Arrangement
Optimization"): baseline, Halbach ring and the layer-wise GA's arrangement, checked with
magpylib, with the layer sweep of the paper's algorithm, force curves and the force map that the
docking model loads."""

from __future__ import annotations

import math

import numpy as np

from flightstack.magnets.arrays import InterfaceGeometry
from flightstack.magnets.design import PAPER_GAIN_PCT, arrangements, design
from flightstack.magnets.exact import (
    MAP_GAPS_M,
    MAP_LATERALS_M,
    MAP_YAWS_RAD,
    force_map,
    force_on_male,
    holding_force_n,
)
from flightstack.magnets.ga import GASettings, optimise
from flightstack.records.plotting import plot_force_curves, plot_magnet_design
from sim_bridge.experiments import Context, Report, md_table

TITLE = "Docking interface: magnet-arrangement optimisation (dipole model, GA, magpylib check)"


def run(ctx: Context) -> Report:
    layers = 3 if ctx.quick else 7
    generations = 40 if ctx.quick else 150
    settings = GASettings(generations=generations, seed=0)
    geom = InterfaceGeometry(layers=layers)
    steps = 5
    if ctx.progress:
        ctx.progress("magnets", 0, steps)
    d = design(geom, settings)
    arrs = arrangements(d, geom)
    if ctx.progress:
        ctx.progress("magnets", 1, steps)
    # the paper's outer loop, one GA run per layer count
    sweep = []
    for n_layers in range(1, layers):
        g = geom.with_layers(n_layers)
        res = optimise(g, settings)
        sweep.append({"layers": n_layers, "magnets": g.n_magnets, "objective_T": res.objective_t,
                      "holding_force_n": holding_force_n(res.arrangement)})
    sweep.append({"layers": layers, "magnets": geom.n_magnets,  # the design above
                  "objective_T": d["objective_T"]["optimized"],  # type: ignore[index]
                  "holding_force_n": d["holding_force_n"]["optimized"]})  # type: ignore[index]
    if ctx.progress:
        ctx.progress("magnets", 2, steps)
    gaps_mm = np.array([0.0, 2.0, 5.0, 10.0, 20.0, 30.0] if not ctx.quick else [0.0, 5.0, 20.0])
    sep_turn = round(float(d["separation"]["turn_deg"]) / 360.0  # type: ignore[index]
                     * geom.magnets_per_layer)
    curves = {name: (gaps_mm, np.array([force_on_male(a, g * 1e-3)[0][2] for g in gaps_mm]))
              for name, a in arrs.items()}
    turned = arrs["optimized"].rotated(sep_turn)
    curves[f"optimized, turned {d['separation']['turn_deg']:.0f} deg (separation)"] = (  # type: ignore[index]
        gaps_mm, np.array([force_on_male(turned, g * 1e-3, female=arrs["optimized"])[0][2]
                           for g in gaps_mm]))
    pull_out = {name: float(curves[name][1].max()) for name in arrs}
    lateral_mm = np.array([0.0, 5.0, 10.0, 20.0, 35.0] if not ctx.quick else [0.0, 35.0])
    lateral = {name: (lateral_mm, np.array([force_on_male(a, 0.0, e * 1e-3)[0][2]
                                            for e in lateral_mm]))
               for name, a in arrs.items()}
    if ctx.progress:
        ctx.progress("magnets", 3, steps)
    grid = (MAP_GAPS_M, MAP_LATERALS_M, MAP_YAWS_RAD)
    fm = force_map(arrs["optimized"], *(a[[0, -1]] if ctx.quick else a for a in grid))
    map_path = fm.save(ctx.out / "force_map.npz")
    if ctx.progress:
        ctx.progress("magnets", 4, steps)
    rep = Report("magnets", TITLE)
    rep.plots.append(plot_magnet_design(arrs, d["history_T"], ctx.out / "fields.png"))  # type: ignore[arg-type]
    rep.plots.append(plot_force_curves(curves, "axial gap [mm]", ctx.out / "force_vs_gap.png",
                                       "force on the male array as it is withdrawn"))
    rep.plots.append(plot_force_curves(lateral, "lateral offset at contact [mm]",
                                       ctx.out / "force_vs_lateral.png",
                                       "axial force at contact, male offset sideways"))
    ft, pt, ex = d["objective_T"], d["objective_paper_T"], d["magpylib"]
    hold = d["holding_force_n"]
    rows = [[k, f"{ft[k]:.4f}", f"{ex['objective_T'][k]:.4f}",  # type: ignore[index]
             f"{100 * ex['dipole_relative_error'][k]:+.1f} %", f"{pt[k]:.4f}",  # type: ignore
             f"{hold[k]:.1f}", f"{pull_out[k]:.1f}"]  # type: ignore[index]
            for k in ("baseline", "halbach", "optimized")]
    gains = md_table(["figure", "ours (dipole)", "ours (magpylib)", "paper (ANSYS)"], [
        ["optimised over baseline", f"{d['gain_vs_baseline_pct']:.1f} %",
         f"{ex['gain_vs_baseline_pct']:.1f} %", f"{PAPER_GAIN_PCT:.2f} %"],  # type: ignore
        ["Halbach over baseline", f"{d['halbach_gain_vs_baseline_pct']:.1f} %",
         f"{ex['halbach_gain_vs_baseline_pct']:.1f} %", "not given"],  # type: ignore
        ["paper's literal objective, optimised over baseline",
         f"{d['paper_objective_gain_vs_baseline_pct']:.1f} %", "", ""]])
    g = d["geometry"]
    rep.sections += [
        f"Geometry (none of it is given in the paper; every dimension is ours): {layers} layers "
        f"of {g['magnets_per_layer']} cube magnets of {1e3 * g['magnet_size_m']:g} mm, grade "
        f"{g['grade']} ({geom.remanence_t:.2f} T), on a cone of {g['half_angle_deg']:g} deg "
        f"half-angle whose contact surface has a radius of {1e3 * g['base_radius_m']:g} mm at the "
        f"first layer, layers {1e3 * g['layer_pitch_m']:g} mm apart along the axis, a "
        f"{1e3 * g['wall_m']:g} mm wall between each magnet's face and the contact surface. "
        f"Observation points: {len(d['observation_points_m'])} on the contact surface "  # type: ignore[arg-type]
        f"({g['points_per_layer']} rings per layer, {g['points_azimuth']} per ring). Baseline: "
        "every north pole facing the contact surface. Halbach: the moment turns by 90 degrees "
        "from slot to slot in the plane of the normal and the ring's tangent, in the sense that "
        "is strong on the contact side. GA: "
        f"{settings.islands} islands x {settings.population}, {generations} generations, ring "
        f"migration every {settings.migration_every}, seed {settings.seed}; "
        f"{d['evaluations']} evaluations in {d['optimisation_wall_s']:.1f} s.", "",
        "**Objective.** The paper's objective, read literally, sums each magnet's field "
        "magnitude; reversing a magnet does not change its magnitude, so that objective cannot "
        "tell any polarity pattern from the baseline (the last row of the gains below) and "
        "ignores that neighbouring fields cancel. We optimise the mean magnitude of the summed "
        "field on the contact surface, which is what an exact solver (the paper's ANSYS check, "
        "magpylib here) measures, and report both.", "",
        md_table(["arrangement", "dipole: mean abs(B) [T]", "magpylib: mean abs(B) [T]",
                  "dipole error", "paper's objective [T]", "axial force at contact [N]",
                  "pull-out force [N]"], rows), "",
        "Axial force at contact: with every layer facing its counterpart; pull-out force: the "
        "largest axial pull as the male is withdrawn (the layers pull back into line, so it "
        "peaks within a layer pitch; see the force curves).", "", gains, "",
        f"Separation: turning the male ring by {d['separation']['turn_deg']:.0f} deg "  # type: ignore[index]
        f"reverses the facing polarities; the axial force at contact becomes "
        f"{d['separation']['axial_force_n']:.1f} N (repulsion).", "",  # type: ignore[index]
        "**The paper's layer-wise loop** (the optimum per layer count; the mean field is an "
        "areal mean over the contact surface, so it grows only as the weaker edge rings count "
        "for less, while the holding force grows with the number of magnets):", "",
        md_table(["layers", "magnets", "optimised mean abs(B) [T] (dipole)",
                  "holding force [N] (magpylib)"],
                 [[r["layers"], r["magnets"], f"{r['objective_T']:.4f}",
                   f"{r['holding_force_n']:.1f}"] for r in sweep]), "",
        f"Force map for the docking model: `{map_path.name}` (gap {fm.gap_m[0] * 1e3:g}-"
        f"{fm.gap_m[-1] * 1e3:g} mm x lateral {fm.lateral_m[0] * 1e3:g}-"
        f"{fm.lateral_m[-1] * 1e3:g} mm x yaw {math.degrees(fm.yaw_rad[0]):g}-"
        f"{math.degrees(fm.yaw_rad[-1]):g} deg; `flightstack.magnets.exact.ForceMap.load`)."]
    reason = d["why_below_paper"]
    if reason:
        rep.sections += ["", reason]
    d.pop("observation_points_m")  # in `mars magnets --json`; too long for the report's JSON
    rep.data = {**d, "layer_sweep": sweep, "pull_out_force_n": pull_out,
                "force_vs_gap": {k: {"gap_mm": v[0].tolist(), "force_n": v[1].tolist()}
                                 for k, v in curves.items()},
                "force_vs_lateral": {k: {"lateral_mm": v[0].tolist(), "force_n": v[1].tolist()}
                                     for k, v in lateral.items()},
                "force_map": str(map_path)}
    if ctx.progress:
        ctx.progress("magnets", steps, steps)
    return rep
