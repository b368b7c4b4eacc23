"""Which part matters: simplified model + PID + rule allocation, APC + rule allocation, and APC +
balanced dynamic allocation, on the paper's three ablation tasks."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from sim_bridge.experiments import Context, Report, agile, md_table, payload, tracking
from sim_bridge.experiments.cases import Case, fmt_m, run_cases
from sim_bridge.experiments.paper import ABLATION_CRASHED, ABLATION_M
from sim_bridge.experiments.plots import plot_grouped_bars

TITLE = "Ablation: model + controller and allocation"

METHODS = {"pid_rule": ("pid", "rule", "Simplified model + PID", "rule-based"),
           "apc_rule": ("apc", "rule", "APC (virtual quadrotor)", "rule-based"),
           "apc_balanced": ("apc", "balanced", "APC (virtual quadrotor)", "balanced dynamic")}
# The paper's ablation figures are its cells for: tracking configuration (a) (2x1, 1 m/s);
# 2x1 with a 1.5 kg suspended payload at 2 m/s; 2x1 dragging 1.5 kg at 1 m/s.
TASKS = ("tracking", "payload", "dragging")
# Not in the paper's table: the agile dash with 1.0 kg on the rope, where rotors saturate; the
# allocations can differ only there (see the report).
EXTRA = "agile (saturating)"


def task_case(task: str, controller: str, allocation: str, quick: bool) -> Case:
    if task == EXTRA:
        base = agile.case(1.0)
        return replace(base, key=f"{base.key}-{controller}-{allocation}", controller=controller,
                       allocation=allocation)
    if task == "tracking":
        return tracking.case(tracking.CONFIGS["a"], tracking.laps(quick), controller, allocation)
    _, _, laps = payload.grid(quick)
    if task == "payload":
        return payload.case("2x1", 2.0, 1.5, laps, controller, allocation)
    return payload.case("2x1 dragging", 1.0, 1.5, laps, controller, allocation)


def _chatter(m: dict) -> str:
    """A run's command chatter as a cell: RMS change per period / largest change (N)."""
    if m.get("command_chatter_rms_n") is None:
        return "n/a"
    return f"{float(m['command_chatter_rms_n']):.3f} / {float(m['command_jump_max_n']):.2f}"


def _jump(m: dict) -> str:
    """A run's largest single-period command change, N (or n/a)."""
    j = m.get("command_jump_max_n")
    return "n/a" if j is None else f"{float(j):.2f} N"


def run(ctx: Context) -> Report:
    keys = [(meth, task) for meth in METHODS for task in (*TASKS, EXTRA)]
    cases = [task_case(task, METHODS[meth][0], METHODS[meth][1], ctx.quick)
             for meth, task in keys]
    results = dict(zip(keys, run_cases(cases, ctx, "ablation"),
                       strict=True))
    rep = Report("ablation", TITLE)
    rows, data_rows = [], []
    averages: dict[str, float] = {}
    for meth, (_, _, model, alloc) in METHODS.items():
        errs = [float(results[(meth, t)]["mean_position_error_m"]) for t in TASKS]
        averages[meth] = float(np.mean(errs))
        cells = [fmt_m(e, bool(results[(meth, t)]["crashed"])) for e, t in zip(errs, TASKS,
                                                                                 strict=True)]
        paper = [f"{ABLATION_M[meth][t]:.4f}{'*' if (meth, t) in ABLATION_CRASHED else ''}"
                 for t in TASKS]
        extra = results[(meth, EXTRA)]
        chat = [_chatter(results[(meth, t)]) for t in (*TASKS, EXTRA)]
        rows.append([model, alloc, *cells, f"{averages[meth]:.4f}",
                     fmt_m(float(extra["mean_position_error_m"]), bool(extra["crashed"]))])
        rows.append(["", "chatter: RMS / largest, N", *chat[:-1], "", chat[-1]])
        rows.append(["paper", "", *paper, f"{ABLATION_M[meth]['average']:.4f}", "n/a"])
        for t in TASKS:
            data_rows.append({"method": meth, "task": t, "paper_m": ABLATION_M[meth][t],
                              "paper_crashed": (meth, t) in ABLATION_CRASHED,
                              **results[(meth, t)]})
        data_rows.append({"method": meth, "task": EXTRA, "paper_m": None, **extra})
    pid_worst = averages["pid_rule"] > max(averages["apc_rule"], averages["apc_balanced"])
    balanced_best = averages["apc_balanced"] < min(averages["pid_rule"], averages["apc_rule"])
    gap_mm = 1e3 * (averages["apc_rule"] - averages["apc_balanced"])
    order_ok = pid_worst and balanced_best
    rel_pct = 100.0 * (averages["apc_rule"] / averages["apc_balanced"] - 1.0)
    extra_err = {k: float(results[(k, EXTRA)]["mean_position_error_m"])
                 for k in ("apc_rule", "apc_balanced")}
    extra_pct = 100.0 * (extra_err["apc_balanced"] / extra_err["apc_rule"] - 1.0)
    chatter_avg = {k: float(np.mean([float(results[(k, t)]["command_chatter_rms_n"] or np.nan)
                                     for t in TASKS])) for k in METHODS}
    rep.sections += [
        "Iris units. Tasks: tracking = configuration (a) of the tracking experiment (2x1, "
        "circle at 1 m/s); payload = 2x1 with a 1.5 kg suspended load at 2 m/s; dragging = 2x1 "
        "dragging 1.5 kg at 1 m/s (the cells the paper's ablation quotes). Mean absolute "
        "position error in metres, * = crashed; under each method its rotor commands' "
        "chatter (RMS change of a rotor's force from one 2 ms period to the next, and the "
        "largest such change, after the first 2 s).", "",
        md_table(["model + controller", "allocation", *TASKS, "average (paper's three)",
                  EXTRA], rows), "",
        f"PID + rule worst: {'yes' if pid_worst else '**no**'}. APC + balanced best: "
        f"{'yes' if balanced_best else '**no**'} (APC + rule is {gap_mm:+.4f} mm above it on "
        f"average). Averages {averages['pid_rule']:.4f} / {averages['apc_rule']:.4f} / "
        f"{averages['apc_balanced']:.4f} m against the paper's 1.2096 / 0.7504 / 0.2350 m.",
        "",
        "What orders the three methods here. The model and controller first: APC on the "
        f"virtual quadrotor is {averages['pid_rule'] / averages['apc_balanced']:.0f} times "
        "better than the near-hover PID on the paper's three tasks. The allocation second, "
        "and only through saturation: both allocations meet the requested wrench exactly "
        "whenever no rotor saturates (the rule's shares by lever-arm sign solve G_M f = u on "
        "these layouts, up to the Iris rotors' slight front/back asymmetry), so the body gets "
        "the same wrench and the two differ only by where the rotors run on their nonlinear "
        f"speed and ESC curves: {rel_pct:+.1f} % (rule against balanced) on the paper's three "
        "tasks. The extra column saturates "
        f"({int(results[('apc_balanced', EXTRA)]['unmet_wrench_steps'])} saturated steps with "
        "balanced allocation), and there the balanced allocation's prioritised handling "
        "(thrust and roll/pitch before yaw, the rest balanced) is "
        f"{extra_pct:+.1f} % against the rule's drop-yaw-then-clip. The paper's larger "
        "allocation gap comes from effects of its Gazebo and PX4 setup that ours lacks and "
        "from its rule, which its text does not specify.", "",
        "On the commands' chatter (the paper's claim of smooth, trackable commands), averaged "
        "over the paper's three tasks: "
        + ", ".join(f"{METHODS[k][2]} + {METHODS[k][3]} {chatter_avg[k]:.3f} N RMS a period"
                    for k in METHODS)
        + ". Where no rotor saturates the two allocations command the same wrench, so their "
        "chatter differs little; in saturation it does not: in the extra column the largest "
        "single-period change is "
        f"{_jump(results[('apc_rule', EXTRA)])} with the rule's drop-yaw-then-clip against "
        f"{_jump(results[('apc_balanced', EXTRA)])} with the balanced allocation's prioritised "
        "handling.", ""]
    for meth, t in keys:
        if t == EXTRA:
            continue
        m = results[(meth, t)]
        if float(m["mean_position_error_m"]) > ABLATION_M[meth][t] and not m["crashed"]:
            rep.sections.append(f"- {meth}, {t}: ours {float(m['mean_position_error_m']):.4f} m "
                                f"above the paper's {ABLATION_M[meth][t]:.4f} m.")
    rep.plots.append(plot_grouped_bars(
        ctx.out / "ablation.png", [*TASKS, EXTRA],
        {f"{METHODS[k][2]} + {METHODS[k][3]}":
         [float(results[(k, t)]["mean_position_error_m"]) for t in (*TASKS, EXTRA)]
         for k in METHODS},
        "mean position error [m]", "ablation (ours)", log=True))
    rep.data = {"rows": data_rows, "averages": averages,
                "paper_averages": {k: v["average"] for k, v in ABLATION_M.items()},
                "chatter_rms_n_averages": chatter_avg, "pid_rule_worst": pid_worst,
                "apc_balanced_best": balanced_best,
                "ordering_reproduced": order_ok}
    return rep
