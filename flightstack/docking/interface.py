"""Docking geometry: how far a male interface is from entering its female, and the capture rule.

Both the simulator (capture or collision at the funnel's mouth) and the leader (detecting a dock
from motion capture) judge the same `Misalignment`: the female port's offset from the male port
in the male unit's axes, split into the axial gap (positive: apart) and the lateral offset, the
female's attitude relative to the male as roll, pitch and yaw (ZYX, male axes; docked: all zero)
and the closing speed along the docking axis. `CaptureTolerance` holds the paper's limits
(lateral 35 mm, roll 12.5 deg, pitch 10 deg, yaw 15.5 deg); the largest closing speed the latch
takes is ours (the paper gives none).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flightstack.model.rotations import rotation_matrix
from flightstack.model.topology import Dock, side_normal

# the male ring's separation angle, deg: 30 deg reverses every magnet pair (the magnets sized for
# a gentle capture push with 3.7 N, `sim_bridge.interface`); 15 deg is neutral
SEPARATION_TURN_DEG = 30.0

@dataclass(frozen=True)
class Misalignment:
    """The female port relative to the male port (male unit's axes)."""

    gap_m: float  # along the docking axis; 0 at full insertion, positive apart
    lateral_m: float  # across the axis
    roll_deg: float
    pitch_deg: float
    yaw_deg: float
    closing_speed_mps: float  # positive when the ports approach

    def to_dict(self) -> dict[str, float]:
        return {k: round(float(v), 6) for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class CaptureTolerance:
    """What the funnel captures (edges included); beyond any limit the interfaces collide."""

    lateral_m: float = 0.035
    roll_deg: float = 12.5
    pitch_deg: float = 10.0
    yaw_deg: float = 15.5
    closing_speed_mps: float = 0.30  # faster bounces off the funnel instead of seating

    def violations(self, mis: Misalignment) -> list[str]:
        """Every limit ``mis`` exceeds, named (empty: captured)."""
        out = []
        for name in ("lateral_m", "roll_deg", "pitch_deg", "yaw_deg"):
            value = abs(getattr(mis, name))
            if value > getattr(self, name) + 1e-12:
                out.append(f"{name} {value:.4g} > {getattr(self, name):.4g}")
        if mis.closing_speed_mps > self.closing_speed_mps + 1e-12:
            out.append(f"closing_speed_mps {mis.closing_speed_mps:.3f} > "
                       f"{self.closing_speed_mps:.3f}")
        return out

    def admits(self, mis: Misalignment) -> bool:
        return not self.violations(mis)


def ports_world(dock: Dock, size_m: float, p_male: np.ndarray, q_male: np.ndarray,
                p_female: np.ndarray, q_female: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World positions of the male and the female port (side centres in the rotor plane),
    from the two units' centres and attitudes."""
    n = side_normal(dock.side)
    male_port = np.asarray(p_male, float) + rotation_matrix(q_male) @ (0.5 * size_m * n)
    female_port = np.asarray(p_female, float) - rotation_matrix(q_female) @ (0.5 * size_m * n)
    return male_port, female_port


def misalignment(dock: Dock, size_m: float, p_male: np.ndarray, q_male: np.ndarray,
                 p_female: np.ndarray, q_female: np.ndarray,
                 v_male_port: np.ndarray | None = None,
                 v_female_port: np.ndarray | None = None) -> Misalignment:
    """The `Misalignment` of ``dock`` for the units' poses (centres, world) and, optionally, the
    ports' world velocities (for the closing speed)."""
    r_m = rotation_matrix(q_male)
    male_port, female_port = ports_world(dock, size_m, p_male, q_male, p_female, q_female)
    n = side_normal(dock.side)
    d = r_m.T @ (female_port - male_port)
    gap = float(d @ n)
    lateral = float(np.linalg.norm(d - gap * n))
    rel = r_m.T @ rotation_matrix(q_female)
    yaw = math.degrees(math.atan2(rel[1, 0], rel[0, 0]))
    pitch = math.degrees(math.asin(max(-1.0, min(1.0, -float(rel[2, 0])))))
    roll = math.degrees(math.atan2(rel[2, 1], rel[2, 2]))
    closing = 0.0
    if v_male_port is not None and v_female_port is not None:
        closing = -float((r_m @ n) @ (np.asarray(v_female_port) - np.asarray(v_male_port)))
    return Misalignment(gap, lateral, roll, pitch, yaw, closing)


@dataclass(frozen=True)
class DockedPose:
    """How close to the docked pose counts as docked for the leader's detector."""

    gap_m: float = 0.004
    lateral_m: float = 0.004
    angle_deg: float = 2.0
    hold_s: float = 0.2  # for this long without a break

    def holds(self, mis: Misalignment) -> bool:
        return (abs(mis.gap_m) <= self.gap_m and mis.lateral_m <= self.lateral_m
                and max(abs(mis.roll_deg), abs(mis.pitch_deg), abs(mis.yaw_deg))
                <= self.angle_deg)


class DockDetector:
    """The leader's dock detection: the docked pose held for ``hold_s`` (from motion capture)."""

    def __init__(self, pose: DockedPose | None = None) -> None:
        self.pose = pose or DockedPose()
        self.since_s: float | None = None

    def update(self, t_s: float, mis: Misalignment) -> bool:
        """True once the docked pose has held for ``hold_s`` up to ``t_s``."""
        if not self.pose.holds(mis):
            self.since_s = None
            return False
        if self.since_s is None:
            self.since_s = t_s
        return t_s - self.since_s >= self.pose.hold_s - 1e-9
