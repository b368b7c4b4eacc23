"""Matplotlib drawings of assemblies and their virtual quadrotors (files only, no display)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Rectangle

from flightstack.abstraction import VirtualQuadrotor
from flightstack.config import MarsConfig
from flightstack.geometry import geometry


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
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return out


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
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return out
