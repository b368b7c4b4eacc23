"""A campaign's report: crash rate with its exact (Clopper-Pearson) 95 % interval, position-error
percentiles over the runs that did not crash, the worst runs and the crashes with the command
line of each, and error against every sampled dimension.

Errors are the simulator's truth against the reference (the mean over a run of the distance
from the reference point), never the controller's estimate. Runs that raised are counted apart
(``errors``) and left out of the crash rate: they are defects, not outcomes.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from sim_bridge.campaign.runner import (
    STATUS_CRASHED,
    STATUS_ERROR,
    STATUS_LANDED,
    STATUS_OK,
    CampaignRun,
)

WORST_LISTED = 5


def crash_rate_ci95(crashes: int, runs: int) -> tuple[float, float]:
    """Exact binomial 95 % interval of the crash probability (scipy's Clopper-Pearson)."""
    from scipy.stats import binomtest

    if runs == 0:
        return (math.nan, math.nan)
    ci = binomtest(crashes, runs).proportion_ci(0.95, method="exact")
    return (float(ci.low), float(ci.high))


def summarise(run: CampaignRun) -> dict[str, object]:
    """Every figure of the report, as JSON values."""
    rows = run.rows
    ok = [r for r in rows if r["status"] == STATUS_OK]
    crashed = [r for r in rows if r["status"] == STATUS_CRASHED]
    errors = [r for r in rows if r["status"] == STATUS_ERROR]
    landed = [r for r in rows if r["status"] == STATUS_LANDED]
    flown = len(ok) + len(crashed) + len(landed)
    means = np.array([float(r["mean_position_error_m"]) for r in ok])  # type: ignore[arg-type]
    maxes = np.array([float(r["max_position_error_m"]) for r in ok])  # type: ignore[arg-type]
    chatter = np.array([float(r["command_chatter_rms_n"]) for r in ok  # type: ignore[arg-type]
                        if r.get("command_chatter_rms_n") is not None])
    jumps = np.array([float(r["command_jump_max_n"]) for r in ok  # type: ignore[arg-type]
                      if r.get("command_jump_max_n") is not None])

    def pct(values: np.ndarray, q: float) -> float | None:
        return float(np.percentile(values, q)) if values.size else None

    worst = sorted(ok, key=lambda r: -float(r["mean_position_error_m"]))[:WORST_LISTED]  # type: ignore[arg-type]
    lo, hi = crash_rate_ci95(len(crashed), flown)
    return {
        "campaign": run.spec.name, "digest": run.spec.digest, "source": run.spec.source,
        "runs": len(rows), "flown_now": run.flown, "finished_before": run.skipped,
        "crashes": len(crashed), "landings": len(landed), "errors": len(errors),
        "crash_rate": len(crashed) / flown if flown else None,
        "crash_rate_ci95": [lo, hi],
        "error_p50_m": pct(means, 50), "error_p95_m": pct(means, 95),
        "error_p99_m": pct(means, 99), "max_error_p95_m": pct(maxes, 95),
        "command_chatter_rms_n_p50": pct(chatter, 50), "command_chatter_rms_n_p95":
        pct(chatter, 95), "command_jump_max_n_max": float(jumps.max()) if jumps.size else None,
        "worst": [{"seed": r["seed"], "mean_position_error_m": r["mean_position_error_m"],
                   "max_position_error_m": r["max_position_error_m"],
                   "max_tilt_deg": r["max_tilt_deg"], "command": r["command"]} for r in worst],
        "worst_recording": run.worst,
        "crashed_runs": [{"seed": r["seed"], "reason": r["crash_reason"],
                          "command": r["command"],
                          "recording": str(run.recordings[int(r["seed"])])  # type: ignore[call-overload]
                          if int(r["seed"]) in run.recordings else None}  # type: ignore[call-overload]
                         for r in crashed],
        "error_runs": [{"seed": r["seed"], "error": r["error"], "command": r["command"]}
                       for r in errors],
        "landed_runs": [{"seed": r["seed"], "outcome": r.get("outcome"), "command": r["command"]}
                        for r in landed],
        "scheduler": run.scheduler, "workers": run.workers, "wall_s": run.wall_s,
        "runs_per_minute": 60.0 * run.flown / run.wall_s if run.flown and run.wall_s else None,
    }


def _n(value: object) -> str:
    return "n/a" if value is None else f"{float(value):.3f} N"  # type: ignore[arg-type]


def _m(value: object) -> str:
    return "n/a" if value is None else f"{1e3 * float(value):.2f} mm"  # type: ignore[arg-type]


def markdown(run: CampaignRun, s: dict[str, object], plot: Path | None) -> str:
    spec = run.spec
    lo, hi = s["crash_rate_ci95"]  # type: ignore[misc]
    rate = s["crash_rate"]
    lines = [f"# Campaign {spec.name}", "", spec.description, "",
             f"Source: `{spec.source}` (digest {spec.digest}); seeds {spec.first_seed} to "
             f"{spec.first_seed + len(run.rows) - 1}; sampled: "
             f"{', '.join(spec.dimensions) or 'nothing'}. {run.flown} run(s) flown now on "
             f"{run.workers} worker(s) at {run.scheduler} in {run.wall_s:.0f} s, "
             f"{run.skipped} finished before.", "",
             "Errors are the simulator's truth against the reference; percentiles are over the "
             "runs flown to their end (not those that crashed or that a failsafe landed).", "",
             "| runs | crashes | failsafe landings | crash rate (95 % CI, exact) | error p50 | p95 "
             "| p99 | max-error p95 | errors |", "|---|---|---|---|---|---|---|---|---|",
             f"| {s['runs']} | {s['crashes']} | {s['landings']} | "
             + ("n/a" if rate is None else f"{100 * float(rate):.1f} % ({100 * lo:.1f} to "  # type: ignore[arg-type]
                f"{100 * hi:.1f} %)")
             + f" | {_m(s['error_p50_m'])} | {_m(s['error_p95_m'])} | {_m(s['error_p99_m'])} | "
             f"{_m(s['max_error_p95_m'])} | {s['errors']} |", "",
             "Rotor commands' chatter (RMS change of a rotor's force from one period to the "
             "next, after the first 2 s): p50 " + _n(s["command_chatter_rms_n_p50"]) + ", p95 "
             + _n(s["command_chatter_rms_n_p95"]) + "; the largest single-period change "
             + _n(s["command_jump_max_n_max"]) + ".", ""]
    worst = s["worst"]
    if worst:
        lines += ["## Worst runs", "", "| seed | mean error | max error | max tilt | fly it "
                  "again |", "|---|---|---|---|---|"]
        for w in worst:  # type: ignore[attr-defined]
            lines.append(f"| {w['seed']} | {_m(w['mean_position_error_m'])} | "
                         f"{_m(w['max_position_error_m'])} | {float(w['max_tilt_deg']):.1f} deg "
                         f"| `{w['command']}` |")
        rec = s["worst_recording"]
        if rec:
            lines += ["", f"Recording of the worst run (control rate): `{rec['recording']}`"  # type: ignore[index]
                      + ("" if rec["reproduced"] is None else  # type: ignore[index]
                         f"; flown again for it, same figures: {rec['reproduced']}."), ""]  # type: ignore[index]
    crashed = s["crashed_runs"]
    if crashed:
        lines += ["## Crashes", "", "| seed | what | recording | fly it again |",
                  "|---|---|---|---|"]
        for c in crashed:  # type: ignore[attr-defined]
            lines.append(f"| {c['seed']} | {c['reason']} | {c['recording'] or 'n/a'} | "
                         f"`{c['command']}` |")
        lines.append("")
    landed = s["landed_runs"]
    if landed:
        lines += ["## Failsafe landings", "", "| seed | outcome | fly it again |", "|---|---|---|"]
        lines += [f"| {r['seed']} | {r['outcome']} | `{r['command']}` |"  # type: ignore[index]
                  for r in landed]  # type: ignore[attr-defined]
        lines.append("")
    errors = s["error_runs"]
    if errors:
        lines += ["## Runs that raised (defects)", ""]
        lines += [f"- seed {e['seed']}: {e['error']} (`{e['command']}`)" for e in errors]  # type: ignore[attr-defined]
        lines.append("")
    if plot is not None:
        lines += [f"![error against the sampled dimensions]({plot.name})", ""]
    return "\n".join(lines)


def plot_dimensions(path: Path, run: CampaignRun) -> Path | None:
    """Mean position error of each run against each sampled dimension; crashes in red at the
    top of each panel."""
    dims = run.spec.dimensions
    if not dims:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r for r in run.rows if r["status"] == STATUS_OK]
    crashed = [r for r in run.rows if r["status"] == STATUS_CRASHED]
    cols = min(3, len(dims))
    rows_n = math.ceil(len(dims) / cols)
    fig, axes = plt.subplots(rows_n, cols, figsize=(4.2 * cols, 3.2 * rows_n), squeeze=False)
    errors = [1e3 * float(r["mean_position_error_m"]) for r in ok]  # type: ignore[arg-type]
    top = max(errors, default=1.0) * 1.5
    rng = np.random.default_rng(0)
    for ax, dim in zip(axes.flat, dims, strict=False):
        values = [r.get(dim) for r in run.rows]
        numeric = all(isinstance(v, int | float) and not isinstance(v, bool) for v in values)
        if numeric:
            def xs(group, d=dim):
                return [float(r[d]) for r in group]
        else:
            cats = sorted({str(v) for v in values})
            ax.set_xticks(range(len(cats)), cats)

            def xs(group, d=dim, cats=cats):
                return [cats.index(str(r[d])) + rng.uniform(-0.2, 0.2) for r in group]
        ax.scatter(xs(ok), errors, s=10, color="tab:blue", label="flown")
        if crashed:
            ax.scatter(xs(crashed), [top] * len(crashed), marker="x", color="tab:red",
                       label="crashed")
        ax.set_xlabel(dim)
        ax.set_ylabel("mean position error (mm)")
        ax.set_yscale("log")
        ax.grid(True, alpha=0.3)
    for ax in list(axes.flat)[len(dims):]:
        ax.set_visible(False)
    axes.flat[0].legend(fontsize=8)
    fig.suptitle(f"{run.spec.name}: {len(run.rows)} runs (truth)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_report(run: CampaignRun) -> tuple[dict[str, object], Path, Path]:
    """``report.md``, ``summary.json`` and the plot in the campaign's folder."""
    folder = run.folder
    plot = plot_dimensions(folder / "error-vs-sampled.png", run)
    s = summarise(run)
    s.update(results_csv=str(folder / "results.csv"), report=str(folder / "report.md"),
             plot=str(plot) if plot else None)
    md = folder / "report.md"
    md.write_text(markdown(run, s, plot))
    js = folder / "summary.json"
    js.write_text(json.dumps(s, indent=1))
    return s, md, js
