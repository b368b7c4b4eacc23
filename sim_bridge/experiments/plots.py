"""PNG figures of the experiments (matplotlib, files only)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from flightstack.model.rotations import euler_from_quat
from flightstack.records.plotting import save_figure

if TYPE_CHECKING:
    from sim_bridge.closed_loop import RunResult

DPI = 80  # small files: docs/results/ commits them


@dataclass(frozen=True)
class Track:
    """The paths of one run, decimated: what the summary figures need (saved as .npz)."""

    p: np.ndarray  # (K, 3) flown position, NED
    ref_p: np.ndarray  # (K, 3)
    payload: np.ndarray | None  # (K, 3) cable payload position
    crashed: bool

    @classmethod
    def of(cls, r: RunResult, every: int = 10) -> Track:
        return cls(r.states[::every, 0:3], r.ref_p[::every],
                   None if r.payload is None else r.payload[::every], r.crashed)

    def save(self, path: Path) -> Path:
        extra = {} if self.payload is None else {"payload": self.payload}
        np.savez_compressed(path, p=self.p, ref_p=self.ref_p, crashed=self.crashed, **extra)
        return path

    @classmethod
    def load(cls, path: str | Path) -> Track:
        with np.load(path) as z:
            return cls(z["p"], z["ref_p"], z.get("payload"),
                       bool(z["crashed"]))


def top_view(ax: plt.Axes, r: Track, title: str = "") -> None:
    """Reference and flown path seen from above: east (y) to the right, north (x) up."""
    ax.plot(r.ref_p[:, 1], r.ref_p[:, 0], color="tab:blue", lw=1.2, label="reference")
    ax.plot(r.p[:, 1], r.p[:, 0], color="tab:orange", lw=0.9, label="flown")
    if r.payload is not None:
        ax.plot(r.payload[:, 1], r.payload[:, 0], color="tab:purple", lw=0.6, alpha=0.7,
                label="payload")
    if r.crashed:
        ax.plot(r.p[-1, 1], r.p[-1, 0], "rx", ms=10, label="crash")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    if title:
        ax.set_title(title, fontsize=9)


def plot_run(path: Path, title: str, r: RunResult) -> Path:
    """Four panels: top view, position error, attitude against reference, rotor forces; the
    run's ``title`` and outcome above them."""
    fig, axes = plt.subplots(2, 2, figsize=(10, 7))
    top_view(axes[0, 0], Track.of(r, 1), "top view")
    axes[0, 0].legend(fontsize=7)
    ax = axes[0, 1]
    ax.plot(r.t, r.position_error, lw=0.9)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("position error [m]")
    ax.set_title(f"mean {r.position_error.mean():.4f} m", fontsize=9)
    ax = axes[1, 0]
    att = np.degrees(np.array([euler_from_quat(q) for q in r.states[:, 3:7]]))
    ref = np.degrees(np.array([euler_from_quat(q) for q in r.ref_q]))
    for k, (name, color) in enumerate((("roll", "tab:red"), ("pitch", "tab:green"),
                                       ("yaw", "tab:blue"))):
        ax.plot(r.t, att[:, k], color=color, lw=0.9, label=name)
        ax.plot(r.t, ref[:, k], color=color, lw=0.7, ls="--")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("attitude [deg] (dashed: reference)")
    ax.legend(fontsize=7)
    ax = axes[1, 1]
    ax.plot(r.t, r.forces, lw=0.5)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("rotor force [N]")
    ax.set_title(f"{r.forces.shape[1]} rotors", fontsize=9)
    status = f"crashed: {r.crash_reason}" if r.crashed else "completed"
    fig.suptitle(f"{title}: {status}", fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path, DPI)


def plot_paths(path: Path, panels: Sequence[tuple[str, Track]]) -> Path:
    """Top views side by side (the paper's figure of the five tracking configurations)."""
    fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels), 3.4), squeeze=False)
    for ax, (title, r) in zip(axes[0], panels, strict=True):
        top_view(ax, r, title)
    axes[0, 0].legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    return save_figure(fig, path, DPI)


def plot_grouped_bars(path: Path, groups: Sequence[str], series: dict[str, Sequence[float]],
                      ylabel: str, title: str, log: bool = False) -> Path:
    """Grouped bars: one group per task or configuration, one bar per series."""
    fig, ax = plt.subplots(figsize=(max(6.5, 1.6 * len(groups) + 2.5), 3.6))
    k = np.arange(len(groups))
    width = 0.8 / max(1, len(series))
    for i, (name, values) in enumerate(series.items()):
        ax.bar(k + (i - (len(series) - 1) / 2) * width, values, width=width, label=name)
    ax.set_xticks(k, groups, rotation=20, ha="right")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    if log:
        ax.set_yscale("log")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    return save_figure(fig, path, DPI)


def plot_scaling(path: Path, units: Sequence[int], curves: dict[str, Sequence[float]],
                 mark: tuple[int, float, str] | None = None) -> Path:
    """Solve time against the number of units, log-log, with the paper's figure marked."""
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, values in curves.items():
        ax.loglog(units, values, marker="o", ms=3, label=name)
    if mark is not None:
        n, ms, label = mark
        ax.loglog([n], [ms], "r*", ms=12, label=label)
    ax.set_xlabel("units")
    ax.set_ylabel("time per control step [ms] (median)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path, DPI)
