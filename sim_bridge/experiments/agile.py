"""Agile transport: a 4 m/s minimum-snap dash tilting to 40 degrees with a suspended payload."""

from __future__ import annotations

from pathlib import Path

from sim_bridge.experiments import Context, Report, md_table
from sim_bridge.experiments.cases import SETTLE_S, STABLE_FINAL_ERROR_M, Case, run_cases
from sim_bridge.experiments.paper import AGILE, ROPE_KG
from sim_bridge.experiments.plots import Track, plot_paths

TITLE = "Agile transport: minimum-snap dash at 4 m/s, 40 degree pitch, suspended payload"
CABLE_M = 1.0  # the paper gives the rope's mass (450 g), not its length


def case(payload_kg: float) -> Case:
    mass = payload_kg + ROPE_KG
    return Case(f"agile-2x1-{payload_kg:g}kg", "2x1-suspended", payload_kg=mass, cable_m=CABLE_M,
                trajectory="agile", speed_mps=4.0, pitch_deg=40.0)


BARE = Case("agile-2x1-no-payload", "2x1", trajectory="agile", speed_mps=4.0, pitch_deg=40.0)


def run(ctx: Context) -> Report:
    masses = tuple(AGILE)
    *results, bare = run_cases([*(case(m) for m in masses), BARE], ctx, "agile")
    rep = Report("agile", TITLE)
    rows, data_rows = [], []
    for mass, m in zip(masses, results, strict=True):
        paper = AGILE[mass]
        stable = "stable" if m["stable"] else ("crashed" if m["crashed"] else "unstable")
        rows.append([f"{mass:g}", "ours: APC", f"{float(m['mean_xy_error_m']):.4f}",
                     f"{float(m['max_height_error_m']):.4f}", stable,
                     f"{float(m['max_pitch_deg']):.1f}", f"{float(m.get('max_swing_deg', 0)):.1f}"])
        rows.append(["", "paper: APC", f"{paper['xy_error_m']:.4f}",
                     f"{paper['max_height_error_m']:.4f}",
                     "stable" if paper["stable"] else "unstable", "40 (reached)", ""])
        rows.append(["", "ModQuad", "n/a", "n/a", "n/a (not applicable, as in the paper)", "",
                     ""])
        data_rows.append({"payload_kg": mass, "paper": paper, **m})
    rep.sections += [
        "2x1 Iris assembly; a rest-to-rest minimum-snap dash whose peak acceleration is "
        "g tan(40 deg) at a peak speed of 4 m/s, then a hover of "
        f"{SETTLE_S:g} s. The payload hangs on a {CABLE_M:g} m cable (length not given in the "
        f"paper); the rope's {ROPE_KG * 1000:.0f} g is lumped into the swinging mass, which "
        "makes the pendulum heavier than a distributed rope would. XY error is the mean over "
        "the run, height error the maximum; stable = no crash and back within "
        f"{STABLE_FINAL_ERROR_M} m of the hover point at the end.", "",
        md_table(["payload [kg]", "method", "XY error [m]", "max height error [m]",
                  "stability", "max pitch [deg]", "max swing [deg]"], rows), "",
        f"Without a payload the same dash reaches {float(bare['max_pitch_deg']):.1f} deg of "
        f"pitch (XY error {float(bare['mean_xy_error_m']):.4f} m, "
        f"{int(bare['unmet_wrench_steps'])} saturated steps). With the payload the maximum "
        "pitch is " + " and ".join(
            f"{float(m['max_pitch_deg']):.1f} deg ({mass:g} kg)"
            for mass, m in zip(masses, results, strict=True))
        + ": the thrust needed at 40 deg is 1.31 times the weight, the loaded Iris assembly "
        "has 1.46 (0.95 kg) or 1.33 (1.45 kg) of it, and the unmodelled pendulum pulls back on "
        "top (the estimator takes its pull for an external force, swinging with it), so the "
        "allocation saturates (the steps counted in the JSON): APC trades pitch for height "
        "where it must and overshoots it where the swing helps. The paper reports the target "
        "pitch reached in both cases; its rope and units may differ from ours in ways its text "
        "does not give.", ""]
    for mass, m in zip(masses, results, strict=True):
        p = AGILE[mass]
        if float(m["mean_xy_error_m"]) > p["xy_error_m"] or (p["stable"] and not m["stable"]):
            rep.sections.append(f"- {mass:g} kg: worse than the paper "
                                f"({m['crash_reason'] or 'larger XY error'}).")
    rep.plots.append(plot_paths(ctx.out / "paths.png", [
        (f"{mass:g} kg", Track.load(m["track"])) for mass, m in zip(masses, results,
                                                                   strict=True)]))
    rep.plots += [Path(str(m["png"])) for m in results]
    rep.data = {"rows": data_rows, "no_payload": bare, "cable_m": CABLE_M, "rope_kg": ROPE_KG}
    return rep
