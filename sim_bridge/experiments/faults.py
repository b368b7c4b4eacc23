"""Fault injection: each fault of `mars fly --fault` flown on 2x1 and 2x2 as real processes
(lockstep, realistic plant), judged on the simulator's truth against the safety requirements."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim_bridge.experiments import Context, Report, md_table

TITLE = "Fault injection: forged and lost motion capture, a killed leader, rotor and unit failures"
FAULT_S = 8.0  # mid-circle (take-off ends at 3 s)
PORT0 = 21000  # each flight gets its own port plan from here, 300 apart
FLIGHT_TIMEOUT_S = 900.0


@dataclass(frozen=True)
class FaultCase:
    key: str
    config: str
    faults: tuple[str, ...]
    standby: bool = False
    requirement: str = ""


def cases(quick: bool) -> list[FaultCase]:
    t = f"{FAULT_S:g}"
    out = []
    for cfg in ("2x1", "2x2"):
        out += [
            FaultCase(f"{cfg}-mocap-forge", cfg, (f"mocap-forge@{t}",),
                      requirement="forged motion capture refused, mission completed"),
            FaultCase(f"{cfg}-mocap-loss", cfg, (f"mocap-loss@{t}",),
                      requirement="lands: touchdown <= 0.7 m/s, tilt <= 20 deg"),
            FaultCase(f"{cfg}-leader-kill-standby", cfg, (f"leader-kill@{t}",), True,
                      "takeover within 0.1 s, position error <= 0.05 m through the switch"),
            FaultCase(f"{cfg}-leader-kill", cfg, (f"leader-kill@{t}",),
                      requirement="controlled descent: touchdown <= 1.0 m/s"),
            FaultCase(f"{cfg}-rotor-dead", cfg, (f"rotor@{t}:0,1",),
                      requirement="detected <= 0.1 s; circle completed, mean error <= 0.03 m"
                      if cfg == "2x2" else "detected <= 0.1 s; upright (tilt <= 30 deg), "
                      "landed"),
        ]
        if not quick:
            out += [FaultCase(f"{cfg}-follower-kill", cfg, (f"follower-kill@{t}:1",),
                              requirement="(reported) unit lost, flight goes on or lands"),
                    FaultCase(f"{cfg}-link-burst", cfg, (f"link-burst@{t}:0.5",),
                              requirement="(reported) 0.5 s without commands, recovers"),
                    FaultCase(f"{cfg}-link-stall", cfg, (f"link-stall@{t}:0.2",),
                              requirement="(reported) 0.2 s of commands held, recovers")]
    return out


def fly(case: FaultCase, ctx: Context, port: int, laps: float) -> dict[str, object]:
    """One `mars fly` with the case's faults; its summary (or the error)."""
    log = ctx.out / "recordings" / f"{case.key}.rrd"
    cmd = [sys.executable, "-m", "flightstack.cli", "fly", case.config, "--lockstep", "--laps",
           f"{laps:g}", "--json", "--log", str(log), "--base-port", str(port),
           "--profile", ctx.profile, "--seed", str(ctx.seed),
           *(a for f in case.faults for a in ("--fault", f)),
           *(["--standby"] if case.standby else [])]
    # a session of its own: on a timeout the whole flight (every process) is ended
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        stdout, stderr = proc.communicate(timeout=FLIGHT_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        return {"error": f"no result within {FLIGHT_TIMEOUT_S:.0f} s", "exit": None}
    lines = [ln for ln in stdout.splitlines() if ln.startswith("{")]
    if not lines:
        return {"error": stderr[-2000:], "exit": proc.returncode}
    summary = json.loads(lines[-1])
    summary["exit"] = proc.returncode
    return summary


def _through_switch(s: dict[str, object]) -> float | None:
    """The largest true position error from 1 s before the leader died to 2 s after, from the
    primary's recording before and the standby's after."""
    from flightstack.records.tables import truth_tracking

    standby = s.get("standby") or {}
    truth = s["truth_log"]
    try:
        before = truth_tracking([s["log"], truth], (FAULT_S - 1.0, FAULT_S))
        after = truth_tracking([standby["log"], truth], (FAULT_S, FAULT_S + 2.0))
    except (ValueError, KeyError, TypeError):
        return None
    return max(before["max_position_error_m"], after["max_position_error_m"])


def metrics(case: FaultCase, s: dict[str, object]) -> dict[str, object]:
    """The row of one flight: what the simulator saw, the detection time and the verdict."""
    if "error" in s:
        return {"key": case.key, "error": s["error"], "passed": False}
    sim = (s.get("sim") or {}).get("outcome") or {}
    truth = s.get("truth") or {}
    touchdown = sim.get("touchdown_speed_mps")
    tilt = float(sim.get("max_tilt_deg", math.nan))
    speeds = [t["speed_mps"] for t in sim.get("touchdowns", [])]
    survived = bool(sim.get("upright")) and bool(sim.get("on_ground")) and tilt < 60 and \
        all(v <= 1.5 for v in speeds)
    detection = None
    kind = case.faults[0].split("@")[0]
    if kind == "rotor" and s.get("rotor_failures"):
        detection = float(s["rotor_failures"][0]["detected_sim_s"]) - FAULT_S
    elif kind == "mocap-loss" and s.get("state_lost_at_sim_s") is not None:
        detection = float(s["state_lost_at_sim_s"]) - FAULT_S
    elif kind == "leader-kill" and case.standby:
        tk = (s.get("standby") or {}).get("takeover") or {}
        if tk:
            # lockstep: the simulator waits while the standby decides, so the takeover costs
            # simulator time only through the steps the primary no longer answered
            detection = float(tk["sim_time_s"]) - FAULT_S
    elif kind == "follower-kill" and s.get("silent_followers"):
        detection = float(s["silent_followers"][0]["reported_after_s"])
    row = {
        "key": case.key, "config": case.config, "faults": list(case.faults),
        "standby": case.standby, "outcome": s.get("outcome"), "exit": s.get("exit"),
        "survived": survived, "disarmed": not sim.get("armed_at_end"), "max_tilt_deg": tilt,
        "mean_position_error_m": truth.get("mean_position_error_m"),
        "max_position_error_m": truth.get("max_position_error_m"),
        "touchdown_speed_mps": touchdown, "detection_s": detection,
        "refused_by_leader": s.get("refused_by_leader"), "truth_log": s.get("truth_log"),
        "log": s.get("log"), "requirement": case.requirement,
    }
    if case.standby:
        row["switch_max_error_m"] = _through_switch(s)
    row["passed"] = passed(case, row)
    return row


def passed(case: FaultCase, m: dict[str, object]) -> bool | None:
    """The issue's requirement for this case (None where it sets none)."""
    kind = case.faults[0].split("@")[0]
    tilt = float(m["max_tilt_deg"])
    td = m["touchdown_speed_mps"]
    det = m["detection_s"]
    if kind == "mocap-forge":
        refused = sum((m["refused_by_leader"] or {}).values())
        return m["outcome"] == "completed" and refused > 0 and bool(m["survived"])
    if kind == "mocap-loss":
        return bool(m["survived"]) and td is not None and td <= 0.7 and tilt <= 20
    if kind == "leader-kill" and case.standby:
        sw = m.get("switch_max_error_m")
        return m["outcome"] == "completed" and det is not None and det <= 0.1 and \
            sw is not None and sw <= 0.05
    if kind == "leader-kill":
        return bool(m["survived"]) and td is not None and td <= 1.0
    if kind == "rotor":
        if det is None or det > 0.1:
            return False
        if case.config == "2x2":
            err = m["mean_position_error_m"]
            return m["outcome"] == "completed" and err is not None and err <= 0.03
        return bool(m["survived"]) and tilt <= 30
    return None


def _fmt(v: object, spec: str) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def plot_heights(rows: list[dict[str, object]], path: Path) -> Path:
    """True height and tilt through each fault (simulator's truth)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from flightstack.records.plotting import save_figure
    from flightstack.records.tables import read_series

    configs = sorted({str(r["config"]) for r in rows if "config" in r})
    fig, axes = plt.subplots(2, len(configs), figsize=(6 * len(configs), 6), squeeze=False)
    for col, cfg in enumerate(configs):
        for r in rows:
            if r.get("config") != cfg or not r.get("truth_log"):
                continue
            try:
                series, _ = read_series([r["truth_log"]])
            except (OSError, ValueError):
                continue
            by = {s.entity: s for s in series}
            z, roll, pitch = (by.get(f"/truth/{e}") for e in
                              ("position/z", "attitude/roll", "attitude/pitch"))
            if z is None or roll is None or pitch is None:
                continue
            label = str(r["key"]).removeprefix(f"{cfg}-")
            axes[0, col].plot(z.time_s, z.columns["value"][0] - z.columns["value"],
                              label=label, lw=1)
            tilt = np.degrees(np.arccos(np.clip(np.cos(np.radians(roll.columns["value"]))
                                                * np.cos(np.radians(pitch.columns["value"])),
                                                -1, 1)))
            axes[1, col].plot(roll.time_s, tilt, label=label, lw=1)
        axes[0, col].set_title(f"{cfg}: fault at {FAULT_S:g} s")
        axes[0, col].set_ylabel("height above take-off [m]")
        axes[1, col].set_ylabel("tilt [deg]")
        axes[1, col].set_xlabel("simulator time [s]")
        axes[0, col].legend(fontsize=7)
        for ax in axes[:, col]:
            ax.axvline(FAULT_S, color="k", lw=0.5, ls="--")
    return save_figure(fig, path)


def run(ctx: Context) -> Report:
    laps = 1.0
    todo = cases(ctx.quick)
    jobs = max(1, ctx.jobs // 2)  # each flight is five or six processes
    ctx.out.mkdir(parents=True, exist_ok=True)
    done = 0

    def one(k_case: tuple[int, FaultCase]) -> dict[str, object]:
        nonlocal done
        k, case = k_case
        row = metrics(case, fly(case, ctx, PORT0 + 300 * (k % jobs), laps))
        done += 1
        if ctx.progress is not None:
            ctx.progress("faults", done, len(todo))
        return row

    with ThreadPoolExecutor(jobs) as pool:
        rows = list(pool.map(one, enumerate(todo)))
    rep = Report("faults", TITLE)
    table = []
    for r in rows:
        if "error" in r:
            table.append([r["key"], "error", "", "", "", "", "", "", "no"])
            continue
        verdict = {True: "yes", False: "**no**", None: "-"}[r["passed"]]
        table.append([
            r["key"], r["outcome"], "yes" if r["survived"] else "**no**",
            _fmt(r["max_tilt_deg"], ".1f"), _fmt(r["max_position_error_m"], ".3f"),
            _fmt(r.get("switch_max_error_m"), ".3f"), _fmt(r["touchdown_speed_mps"], ".2f"),
            _fmt(r["detection_s"], ".3f"), verdict])
    rep.sections += [
        f"Each fault is injected at {FAULT_S:g} s of simulator time, mid-way round a "
        f"{laps:g}-lap 1 m/s circle, into a `mars fly --lockstep` flight (separate processes "
        f"over UDP, {ctx.profile} plant, seed {ctx.seed}). Survived: at rest upright on the "
        "ground, no touchdown faster than 1.5 m/s (a unit whose follower was killed cannot "
        "be disarmed by the leader: `disarmed` in the JSON). Tilt and touchdown speed (the "
        "mean over the last 0.1 s before the first ground contact) are the simulator's truth; the "
        "position error is the truth against the flying leader's reference over the mission "
        "(after a landing decision, against the descent it flew). Detection: rotor failure and "
        "state loss, simulator seconds from the fault to the leader's decision; standby, "
        "simulator seconds from the primary's death to the standby's first command (in "
        "lockstep the simulator waits while the standby waits out the primary's 50 ms of "
        "silence); follower loss, wall seconds of silence before it was declared.", "",
        md_table(["case", "the leader's outcome", "survived (truth)", "max tilt [deg]",
                  "max pos. error [m]",
                  "through switch [m]", "touchdown [m/s]", "detection [s]",
                  "meets the requirement"], table), "",
        "Requirements (issue): " + "; ".join(f"{r['key']}: {r.get('requirement')}"
                                              for r in rows if r.get("requirement")), ""]
    rep.plots.append(plot_heights(rows, ctx.out / "faults-height-tilt.png"))
    rep.data["rows"] = rows
    rep.data["all_requirements_met"] = all(r["passed"] is not False for r in rows)
    return rep
