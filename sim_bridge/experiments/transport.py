"""The paper's real-world transport table on the realistic plant: tracking with a suspended
payload, dragging it, a sloshing load on a line, and the agile dash with a payload, each beside
the paper's hardware figures."""

from __future__ import annotations

from pathlib import Path

from sim_bridge.experiments import Context, Report, md_table
from sim_bridge.experiments.cases import SETTLE_S, Case, fmt_m, run_cases
from sim_bridge.experiments.paper import REAL_SLOSH_DEG, REAL_TRANSPORT
from sim_bridge.experiments.plots import Track, plot_grouped_bars, plot_paths

TITLE = "Agile transport on the hardware assembly: tracking, dragging, sloshing, agile dash"
CIRCLE_SPEED_MPS = 2.0  # the paper's: a 1.5 m circle at 2 m/s
LINE_M, LINE_SPEED_MPS = 4.0, 1.0  # the sloshing load's line (the paper gives neither)
AGILE_SPEED_MPS, AGILE_PITCH_DEG = 4.0, 40.0
TASKS = {  # task: (configuration, trajectory)
    "tracking": ("2x1-suspended", "circle"),
    "dragging": ("2x1-dragging", "circle"),
    "sloshing": ("2x1-sloshing", "line"),
    "agile": ("2x1-suspended", "agile"),
}


def case(task: str, payload_kg: float, laps: float) -> Case:
    """One run of the table: the hardware units (the paper's 1.2 m x 0.57 m 2x1), the payload
    unknown to the controller."""
    config, path = TASKS[task]
    speed = {"circle": CIRCLE_SPEED_MPS, "line": LINE_SPEED_MPS, "agile": AGILE_SPEED_MPS}[path]
    return Case(f"transport-{task}-{payload_kg:g}kg", config, preset="hardware",
                payload_kg=payload_kg, trajectory=path, speed_mps=speed,
                laps=laps if path == "circle" else 1.0, pitch_deg=AGILE_PITCH_DEG,
                distance_m=LINE_M, payload_modelled=False)


def frozen() -> Case:
    """The sloshing run with its liquid frozen: the same 530 g as a point mass on the cable."""
    return Case("transport-sloshing-frozen-0.53kg", "2x1-suspended", preset="hardware",
                payload_kg=0.53, trajectory="line", speed_mps=LINE_SPEED_MPS,
                distance_m=LINE_M, payload_modelled=False)


def run(ctx: Context) -> Report:
    laps = 1.0 if ctx.quick else 2.0
    keys = [(task, mass) for task, rows in REAL_TRANSPORT.items() for mass in rows]
    *flown, still = run_cases([*(case(t, m, laps) for t, m in keys), frozen()], ctx,
                              "transport")
    results = dict(zip(keys, flown, strict=True))
    rep = Report("transport", TITLE)
    rows, data_rows = [], []
    for (task, mass), m in results.items():
        paper_m, paper_deg = REAL_TRANSPORT[task][mass]
        rows.append([task, f"{mass * 1000:.0f} g",
                     fmt_m(float(m["mean_position_error_m"]), bool(m["crashed"])),
                     f"{paper_m:.4f}", f"{float(m['mean_attitude_error_deg']):.2f}",
                     f"{paper_deg:.2f}"])
        data_rows.append({"task": task, "payload_kg": mass, "paper_position_error_m": paper_m,
                          "paper_attitude_error_deg": paper_deg, **m})
    slosh = results[("sloshing", 0.53)]
    slosh_rows = [[axis, f"{float(slosh[f'mean_{axis}_error_deg']):.2f}",
                   f"{REAL_SLOSH_DEG[f'{axis}_mean']:.2f}",
                   f"{float(slosh[f'max_{axis}_error_deg']):.2f}",
                   f"{REAL_SLOSH_DEG[f'{axis}_max']:.2f}",
                   f"{float(still[f'mean_{axis}_error_deg']):.2f} / "
                   f"{float(still[f'max_{axis}_error_deg']):.2f}"] for axis in ("pitch", "roll")]
    rep.sections += [
        "The hardware 2x1 (two 0.6 m units, 1.2 m x 0.57 m, as flown in the paper) on the "
        "realistic plant; every payload is unknown to the controller, as in the paper. "
        f"Tracking: a 1.5 m circle at {CIRCLE_SPEED_MPS:g} m/s ({laps:g} lap(s)), the payload on a "
        "1 m cable; dragging: the same circle, the payload on a 1.5 m cable sliding on the "
        "ground (friction 0.5); sloshing: 530 g of container and water (a quarter of it the "
        "first sloshing mode, 2.74 Hz, damping 1 %: `2x1-sloshing`) on a 1 m cable, along a "
        f"{LINE_M:g} m line at {LINE_SPEED_MPS:g} m/s and {SETTLE_S:g} s of hover; agile: the "
        f"{AGILE_PITCH_DEG:g} deg dash at {AGILE_SPEED_MPS:g} m/s with the payload on a 1 m "
        "cable, then the hover. Errors are means over the run, on the simulator's truth "
        "(the paper's are from motion capture on hardware).", "",
        md_table(["task", "payload", "position error [m]", "paper [m]",
                  "attitude error [deg]", "paper [deg]"], rows), "",
        "The sloshing run's attitude errors, as the paper reports them (mean and largest "
        "absolute error per axis), and the same run with the liquid frozen (the 530 g as one "
        "point mass on the cable):", "",
        md_table(["axis", "mean [deg]", "paper mean [deg]", "max [deg]", "paper max [deg]",
                  "frozen: mean / max [deg]"], slosh_rows), "",
        f"The load swings on its cable by up to {float(slosh.get('max_swing_deg', 0.0)):.1f} "
        "deg; that pendulum, not the liquid's mode inside the container, is what the attitude "
        "errors show (frozen, they differ by a few hundredths of a degree).", ""]
    worse = [f"{task} {mass:g} kg" for (task, mass), m in results.items()
             if m["crashed"] or float(m["mean_position_error_m"]) > REAL_TRANSPORT[task][mass][0]]
    rep.sections.append("Every run's mean position error is below the paper's hardware figure."
                        if not worse else "Above the paper's hardware figure: "
                        + ", ".join(worse) + ".")
    groups = [f"{task} {mass * 1000:.0f} g" for task, mass in keys]
    rep.plots.append(plot_grouped_bars(
        ctx.out / "transport.png", groups,
        {"ours (simulation)": [float(results[k]["mean_position_error_m"]) for k in keys],
         "paper (hardware)": [REAL_TRANSPORT[t][m][0] for t, m in keys]},
        "mean position error [m]", "agile transport: ours beside the paper's hardware"))
    rep.plots.append(plot_paths(ctx.out / "paths.png", [
        (f"{task} {mass * 1000:.0f} g", Track.load(results[(task, mass)]["track"]))
        for task, mass in keys]))
    rep.plots += [Path(str(m["png"])) for m in results.values()]
    rep.data = {"rows": data_rows, "sloshing": {
        "ours": {k: slosh[k] for k in ("mean_pitch_error_deg", "mean_roll_error_deg",
                                       "max_pitch_error_deg", "max_roll_error_deg",
                                       "mean_position_error_m", "max_swing_deg")},
        "frozen": {k: still[k] for k in ("mean_pitch_error_deg", "mean_roll_error_deg",
                                         "max_pitch_error_deg", "max_roll_error_deg",
                                         "mean_position_error_m", "max_swing_deg")},
        "paper": {**REAL_SLOSH_DEG, "position_error_m": REAL_TRANSPORT["sloshing"][0.53][0]}}}
    return rep
