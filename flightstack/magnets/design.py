"""One docking-interface magnet design end to end: optimise, compare, check exactly.

`design` runs the layer-wise GA, evaluates the baseline, the Halbach ring and the optimised
arrangement with the dipole model (both objectives) and with magpylib (field and holding
force), finds the separation turn, and returns everything `mars magnets --json` prints and
`mars experiment magnets` reports.
"""

from __future__ import annotations

from dataclasses import asdict

import numpy as np

from flightstack.magnets.arrays import (
    Arrangement,
    InterfaceGeometry,
    baseline,
    best_halbach,
    objective_field,
    objective_paper,
    observation_points,
)
from flightstack.magnets.exact import exact_field, holding_force_n, separation
from flightstack.magnets.ga import GASettings, optimise_layerwise

PAPER_GAIN_PCT = 78.80  # optimised over baseline at L = 7 (ANSYS), the paper's figure


def _gain(new: float, ref: float) -> float:
    return 100.0 * (new / ref - 1.0)


def design(geom: InterfaceGeometry, settings: GASettings | None = None,
           target_t: float | None = None, exact: bool = True) -> dict[str, object]:
    """Optimise at ``geom.layers`` (or the fewest layers up to it that reach ``target_t``)."""
    settings = settings or GASettings()
    outer = optimise_layerwise(geom, geom.layers, target_t, settings)
    best = outer.final
    geom = best.arrangement.geometry
    pts = observation_points(geom)
    arrangements = {"baseline": baseline(geom), "halbach": best_halbach(geom, pts),
                    "optimized": best.arrangement}
    field_t = {k: objective_field(a, pts) for k, a in arrangements.items()}
    paper_t = {k: objective_paper(a, pts) for k, a in arrangements.items()}
    out: dict[str, object] = {
        "geometry": asdict(geom), "layers": geom.layers, "seed": settings.seed,
        "ga": asdict(settings),
        "objective": "mean over the contact surface of |sum of the magnets' dipole fields|",
        "objective_T": field_t,
        "objective_paper_T": paper_t,
        "gain_vs_baseline_pct": _gain(field_t["optimized"], field_t["baseline"]),
        "halbach_gain_vs_baseline_pct": _gain(field_t["halbach"], field_t["baseline"]),
        "paper_objective_gain_vs_baseline_pct": _gain(paper_t["optimized"], paper_t["baseline"]),
        "arrangement": best.arrangement.to_dict(),
        "observation_points_m": pts.tolist(),
        "target_field_T": target_t, "target_met": outer.met,
        "layer_runs": [{"layers": r.arrangement.geometry.layers, "objective_T": r.objective_t,
                        "evaluations": r.evaluations, "wall_s": r.wall_s} for r in outer.runs],
        "history_T": best.history_t, "evaluations": best.evaluations,
        "optimisation_wall_s": best.wall_s,
        "paper": {"gain_vs_baseline_pct": PAPER_GAIN_PCT, "layers": 7},
    }
    if exact:
        exact_t = {k: float(np.linalg.norm(exact_field(a, pts), axis=1).mean())
                   for k, a in arrangements.items()}
        out["magpylib"] = {
            "objective_T": exact_t,
            "dipole_relative_error": {k: field_t[k] / exact_t[k] - 1.0 for k in exact_t},
            "gain_vs_baseline_pct": _gain(exact_t["optimized"], exact_t["baseline"]),
            "halbach_gain_vs_baseline_pct": _gain(exact_t["halbach"], exact_t["baseline"])}
        out["holding_force_n"] = {k: holding_force_n(a) for k, a in arrangements.items()}
        out["separation"] = separation(best.arrangement)
    out["why_below_paper"] = below_paper_reason(out)
    return out


def arrangements(d: dict[str, object], geom: InterfaceGeometry) -> dict[str, Arrangement]:
    """Baseline, Halbach and the optimised arrangement of a `design` result, as objects (the
    optimised one from its JSON; ``geom`` is widened to the design's layer count)."""
    g = geom.with_layers(int(d["layers"]))  # type: ignore[arg-type]
    opt = np.array([m["orientation"] for m in d["arrangement"]["magnets"]])  # type: ignore
    return {"baseline": baseline(g), "halbach": best_halbach(g),
            "optimized": Arrangement(g, opt, "optimized")}


def below_paper_reason(d: dict[str, object]) -> str | None:
    """Why the gain is below the paper's, in a sentence, or None when it is not."""
    gain = float(d["gain_vs_baseline_pct"])  # type: ignore[arg-type]
    if gain >= PAPER_GAIN_PCT:
        return None
    g = d["geometry"]
    return (f"The optimised gain ({gain:.1f} %) is below the paper's {PAPER_GAIN_PCT:.2f} %. The "
            "paper does not give the interface's geometry, the baseline's orientations or where "
            "its observation points lie; the gain depends on all three (alternating patterns gain "
            "most close to the magnets, where their fields do not yet cancel). Ours: "
            f"{g['layers']} layers of {g['magnets_per_layer']} cubes of "
            f"{1e3 * g['magnet_size_m']:g} mm ({g['grade']}), a cone of "
            f"{g['half_angle_deg']:g} deg half-angle with a contact radius of "
            f"{1e3 * g['base_radius_m']:g} mm at the first layer, layers "
            f"{1e3 * g['layer_pitch_m']:g} mm apart, a {1e3 * g['wall_m']:g} mm wall between "
            "magnet faces and the contact surface, observation points on that surface; the "
            "baseline has every north pole facing it.")
