"""Matplotlib drawings of assemblies and their virtual quadrotors (files only, no display)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Rectangle

from flightstack.model.abstraction import VirtualQuadrotor
from flightstack.model.config import MarsConfig
from flightstack.model.geometry import geometry

DPI = 110


def save_figure(fig: plt.Figure, path: str | Path, dpi: int = DPI) -> Path:
    """Write ``fig`` (PNG by the file's ending), close it, return the path."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return out


def draw_assembly(ax: plt.Axes, cfg: MarsConfig, vq: VirtualQuadrotor | None = None) -> None:
    """Top view (x up the page, y to the right, as seen from above in FRD)."""
    geo = geometry(cfg)
    s = cfg.unit.size_m
    for i, u in enumerate(cfg.units):
        x, y = u.position_m
        ax.add_patch(Rectangle((y - s / 2, x - s / 2), s, s, facecolor="0.9", edgecolor="0.4"))
        ax.text(y, x, str(i), ha="center", va="center", color="0.5", fontsize=9)
    ccw = geo.spin > 0
    xy = geo.rotor_xy_m
    ax.scatter(xy[ccw, 1], xy[ccw, 0], marker="o", c="tab:green", s=30, label="rotor, CCW")
    ax.scatter(xy[~ccw, 1], xy[~ccw, 0], marker="o", facecolors="none", edgecolors="tab:green",
               s=30, label="rotor, CW")
    c = geo.centroid_m
    ax.plot(c[1], c[0], "k+", ms=12, label="centroid")
    if vq is not None:
        rot = vq.rotation[:2, :2]
        pts = (rot @ vq.rotors_m.T).T + c[:2]
        for j in (0, 1):  # arms 1-2 and 3-4 of the X
            a, b = pts[2 * j], pts[2 * j + 1]
            ax.plot([a[1], b[1]], [a[0], b[0]], color="tab:blue", lw=2)
        ax.scatter(pts[:, 1], pts[:, 0], s=160, facecolors="none", edgecolors="tab:blue",
                   lw=2, label=f"virtual rotor ({vq.model}-arm)")
        for k, p in enumerate(pts):
            ax.annotate(str(k + 1), (p[1], p[0]), textcoords="offset points", xytext=(6, 6),
                        color="tab:blue", fontsize=8)
        head = rot @ np.array([0.25 * s, 0.0]) + c[:2]
        ax.annotate("", (head[1], head[0]), (c[1], c[0]),
                    arrowprops={"arrowstyle": "->", "color": "tab:blue"})
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_xlabel("y [m] (right)")
    ax.set_ylabel("x [m] (forward)")


def plot_abstraction(cfg: MarsConfig, vq: VirtualQuadrotor, path: str | Path) -> Path:
    """Write a PNG of the assembly with its virtual quadrotor."""
    fig, ax = plt.subplots(figsize=(6, 6))
    draw_assembly(ax, cfg, vq)
    title = f"{cfg.name}: {vq.model}-arm virtual quadrotor"
    if vq.model == "equal":
        title += f", theta* = {np.degrees(vq.theta_z_rad):.1f} deg (+{vq.improvement_pct:.1f} %)"
    else:
        title += f", e_approx = {vq.e_approx:.3f}"
    ax.set_title(title, fontsize=10)
    ax.legend(loc="upper left", fontsize=7, bbox_to_anchor=(1.0, 1.0))
    return save_figure(fig, path)


def plot_yaw_gains(rows: list[dict[str, object]], path: str | Path) -> Path:
    """Bar chart of torque capacity at theta = 0, theta* and the worst angle per configuration."""
    names = [str(r["config"]) for r in rows]
    k = np.arange(len(names))
    fig, ax = plt.subplots(figsize=(max(6, 0.6 * len(names)), 4))
    for off, key, label in ((-0.27, "torque_capacity_worst", "worst theta"),
                            (0.0, "torque_capacity_theta0", "theta = 0"),
                            (0.27, "torque_capacity", "theta*")):
        ax.bar(k + off, [float(r[key]) for r in rows], width=0.27, label=label)
    for i, r in enumerate(rows):
        ax.text(i + 0.27, float(r["torque_capacity"]), f"+{float(r['improvement_pct']):.1f}%",
                ha="center", va="bottom", fontsize=7, rotation=90)
    ax.set_xticks(k, names, rotation=45, ha="right")
    ax.set_ylabel("max net torque [N m]")
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def plot_magnet_design(arrangements: dict, history_t: list[float], path: str | Path) -> Path:
    """Field magnitude on the contact surface (unrolled: azimuth across, height up) of each
    arrangement (dipole model), and the optimiser's best objective against generations."""
    from flightstack.magnets.arrays import dipole_field, male_slots, observation_points

    names = list(arrangements)
    fig, axes = plt.subplots(1, len(names) + 1, figsize=(4.2 * (len(names) + 1), 3.6))
    vmax = 0.0
    maps = {}
    for name in names:
        arr = arrangements[name]
        g = arr.geometry
        pts = observation_points(g)
        b = np.linalg.norm(dipole_field(male_slots(g).centres_m, arr.moments_am2(), pts), axis=1)
        maps[name] = (b.reshape(g.layers * g.points_per_layer, g.points_azimuth), g)
        vmax = max(vmax, float(b.max()))
    for ax, name in zip(axes, names, strict=False):
        grid, g = maps[name]
        im = ax.imshow(grid, origin="lower", aspect="auto", vmin=0.0, vmax=vmax, cmap="magma",
                       extent=(0.0, 360.0, -0.5e3 * g.layer_pitch_m,
                               1e3 * g.layer_pitch_m * (g.layers - 0.5)))
        ax.set_title(f"{name}: mean |B| {grid.mean():.3f} T", fontsize=9)
        ax.set_xlabel("azimuth [deg]")
        ax.set_ylabel("height along the axis [mm]")
    fig.colorbar(im, ax=axes[len(names) - 1], label="|B| [T]")
    ax = axes[-1]
    ax.plot(np.arange(len(history_t)), history_t, color="tab:orange")
    ax.set_xlabel("generation")
    ax.set_ylabel("best objective [T]")
    ax.set_title("optimiser", fontsize=9)
    ax.grid(alpha=0.3)
    return save_figure(fig, path)


def plot_force_curves(curves: dict[str, tuple[np.ndarray, np.ndarray]], xlabel: str,
                      path: str | Path, title: str = "") -> Path:
    """Force curves: one line per label, ``x`` against ``force`` [N]."""
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for label, (x, f) in curves.items():
        ax.plot(x, f, marker="o", ms=3, label=label)
    ax.axhline(0.0, color="0.6", lw=0.8)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("axial force on the male [N] (+: attraction)")
    if title:
        ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure(fig, path)
