"""One closed-loop run of an experiment (`Case`), its metrics, and running many in parallel.

A case names everything a run depends on, so results are reproducible and can be shared between
experiments in one invocation (the ablation reuses the tracking and payload runs).
"""

from __future__ import annotations

import math
import multiprocessing as mp
import sys
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from flightstack.control.chatter import STEADY_AFTER_S, command_chatter
from flightstack.mission.trajectories import (
    Circle,
    Concatenation,
    Hover,
    Line,
    Trajectory,
    agile_dash,
)
from flightstack.model.config import MarsConfig, load_config
from flightstack.model.rotations import euler_from_quat
from sim_bridge.closed_loop import RunResult, RunSpec, run
from sim_bridge.plant import profile

if TYPE_CHECKING:
    from sim_bridge.experiments import Context

START_NED_M = (0.0, 0.0, -1.5)  # every run starts in hover 1.5 m above the ground
SETTLE_S = 3.0  # hover after an agile dash, to judge stability
STABLE_FINAL_ERROR_M = 0.3  # "stable": no crash and back within this of the hover point


@dataclass(frozen=True)
class Case:
    """Everything one run depends on (the key names its files)."""

    key: str
    config: str  # built-in configuration name
    preset: str = "iris"  # unit type (the paper's simulations use Iris units)
    payload_kg: float | None = None  # replaces the configuration's payload mass
    cable_m: float | None = None  # replaces its cable length
    trajectory: str = "circle"  # circle | agile | line
    speed_mps: float = 1.0  # circle or line speed, or the agile dash's peak speed
    distance_m: float = 4.0  # line only: along +x, then a hover of SETTLE_S
    laps: float = 1.0
    pitch_deg: float = 40.0  # agile only
    controller: str = "apc"  # apc | pid
    allocation: str = "balanced"  # balanced | rule
    payload_modelled: bool = True  # False: the controller flies the bare assembly's model
    profile: str = "realistic"  # the plant: realistic | ideal
    seed: int = 0

    def assembly(self) -> MarsConfig:
        cfg = load_config(self.config).with_preset(self.preset)
        if cfg.payload is not None and (self.payload_kg is not None or self.cable_m is not None):
            p = cfg.payload
            cfg = cfg.with_payload(replace(
                p, mass_kg=p.mass_kg if self.payload_kg is None else self.payload_kg,
                cable_length_m=p.cable_length_m if self.cable_m is None else self.cable_m))
        return cfg

    def path(self) -> Trajectory:
        if self.trajectory == "circle":
            return Circle(START_NED_M, 1.5, self.speed_mps, self.laps)
        if self.trajectory == "agile":
            dash = agile_dash(START_NED_M, self.speed_mps, self.pitch_deg)
            end = dash.flat(dash.duration_s).p
            return Concatenation([dash, Hover(end, SETTLE_S)])
        if self.trajectory == "line":
            start = np.array(START_NED_M)
            line = Line(start, start + np.array([self.distance_m, 0.0, 0.0]), self.speed_mps)
            return Concatenation([line, Hover(line.end, SETTLE_S)])
        raise ValueError(f"case {self.key}: unknown trajectory {self.trajectory!r}")

    def spec(self) -> RunSpec:
        cfg = self.assembly()
        believed = None if self.payload_modelled else cfg.with_payload(None)
        return RunSpec(cfg, self.path(), controller=self.controller, allocation=self.allocation,
                       model_config=believed, plant=profile(self.profile, seed=self.seed))


def metrics(case: Case, r: RunResult) -> dict[str, object]:
    """The figures the reports quote, from one run."""
    pe = r.position_error
    d = r.states[:, 0:3] - r.ref_p
    xy = np.linalg.norm(d[:, 0:2], axis=1)
    euler = np.degrees(np.array([euler_from_quat(q) for q in r.states[:, 3:7]]))
    ref_euler = np.degrees(np.array([euler_from_quat(q) for q in r.ref_q]))
    axis_err = np.abs((euler - ref_euler + 180.0) % 360.0 - 180.0)  # roll, pitch, yaw
    out: dict[str, object] = {
        "case": asdict(case),
        "mean_position_error_m": float(pe.mean()),
        "max_position_error_m": float(pe.max()),
        "mean_xy_error_m": float(xy.mean()),
        "max_height_error_m": float(np.abs(d[:, 2]).max()),
        "mean_attitude_error_deg": float(r.attitude_error_deg.mean()),
        "max_attitude_error_deg": float(r.attitude_error_deg.max()),
        "mean_roll_error_deg": float(axis_err[:, 0].mean()),
        "mean_pitch_error_deg": float(axis_err[:, 1].mean()),
        "max_roll_error_deg": float(axis_err[:, 0].max()),
        "max_pitch_error_deg": float(axis_err[:, 1].max()),
        "max_pitch_deg": float(np.abs(euler[:, 1]).max()),
        "max_tilt_deg": float(np.degrees(np.arccos(np.clip(
            1 - 2 * (r.states[:, 4] ** 2 + r.states[:, 5] ** 2), -1, 1))).max()),
        "crashed": r.crashed,
        "crash_reason": r.crash_reason,
        "flown_s": float(r.t[-1]),
        "planned_s": float(case.path().duration_s),
        "wall_s": r.wall_s,
        "unmet_wrench_steps": int((~r.feasible).sum()),  # saturated (or a rule inexact)
        "steps": len(r.t),
        "controller_ms_median": float(np.median(r.controller_ms)),
        "allocation_ms_median": float(np.median(r.allocation_ms)),
        **command_chatter(r.forces, r.t >= STEADY_AFTER_S).as_dict(),
    }
    if case.trajectory == "agile":
        out["final_error_m"] = float(pe[-1])
        out["stable"] = bool(not r.crashed and pe[-1] < STABLE_FINAL_ERROR_M)
    if r.payload is not None:
        rope = r.payload - r.states[:, 0:3]
        cos = np.clip(rope[:, 2] / np.maximum(np.linalg.norm(rope, axis=1), 1e-9), -1, 1)
        out["max_swing_deg"] = float(np.degrees(np.arccos(cos)).max())
    return out


def fly(case: Case, folder: Path | None) -> tuple[dict[str, object], RunResult]:
    """Run one case; with a folder, also write its Rerun log and its plot there."""
    spec = case.spec()
    result = run(spec)
    m = metrics(case, result)
    if folder is not None:
        from sim_bridge.experiments.plots import Track, plot_run
        from sim_bridge.experiments.recording import write_recording

        folder.mkdir(parents=True, exist_ok=True)
        m["rrd"] = str(write_recording(folder / f"{case.key}.rrd", spec.config, result))
        title = f"{case.key} ({case.controller} + {case.allocation})"
        m["png"] = str(plot_run(folder / f"{case.key}.png", title, result))
        m["track"] = str(Track.of(result).save(folder / f"{case.key}.npz"))
    return m, result


def _worker(job: tuple[Case, str | None]) -> dict[str, object]:
    case, folder = job
    m, _ = fly(case, Path(folder) if folder else None)
    return m


_DONE: dict[Case, dict[str, object]] = {}  # runs of this invocation, shared between experiments


def run_cases(cases: Sequence[Case], ctx: Context, label: str) -> list[dict[str, object]]:
    """Every case on the context's plant (in parallel over ``ctx.jobs`` processes), in the order
    given."""
    cases = [replace(c, profile=ctx.profile, seed=ctx.seed) for c in cases]
    folder, jobs, progress = ctx.out, ctx.jobs, ctx.progress
    todo = [c for c in dict.fromkeys(cases) if c not in _DONE]
    total = len(todo)
    if progress:
        progress(label, 0, total)
    if todo:
        work = [(c, str(folder / "runs")) for c in todo]
        if jobs <= 1 or total == 1:
            results = []
            for k, w in enumerate(work):
                results.append(_worker(w))
                if progress:
                    progress(label, k + 1, total)
        else:
            ctx = mp.get_context("spawn")  # no inherited CasADi / BLAS state
            with ctx.Pool(min(jobs, total)) as pool:
                results = []
                for k, m in enumerate(pool.imap(_worker, work)):
                    results.append(m)
                    if progress:
                        progress(label, k + 1, total)
        for c, m in zip(todo, results, strict=True):
            _DONE[c] = m
    return [_DONE[c] for c in cases]


def text_progress(stream=sys.stderr) -> Callable[[str, int, int], None]:
    """A progress bar on stderr (tqdm), one per experiment stage."""
    from tqdm import tqdm

    bars: dict[str, tqdm] = {}

    def update(label: str, done: int, total: int) -> None:
        bar = bars.get(label)
        if bar is None:
            bar = bars[label] = tqdm(total=total, desc=label, unit="run", file=stream,
                                     leave=True, dynamic_ncols=True)
        if done > bar.n:
            bar.update(done - bar.n)
        if done >= total:
            bar.close()

    return update


def fmt_m(value: float | None, crashed: bool = False) -> str:
    """A metre figure for a table (four decimals as the paper's, two significant digits below a
    millimetre), starred when the run crashed (as the paper marks it)."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    text = f"{value:.4f}" if abs(value) >= 1e-3 or value == 0 else f"{value:.1e}"
    return text + ("*" if crashed else "")
