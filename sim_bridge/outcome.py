"""How a flight ended, judged on the simulator's truth: the largest tilt, every touchdown with its
speed, whether the assembly came to rest upright and disarmed, and the first crash
(`flightstack.mission.crash`: flipped over, a state not finite, a touchdown too fast)."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from flightstack.mission.crash import FLIP_TILT_DEG, impact_reason
from flightstack.model.rotations import tilt_deg_xy

AIRBORNE_M = 0.10  # higher than this above the ground: flying
CONTACT_M = 0.01  # within this of the ground: touching
SPEED_WINDOW_S = 0.1  # touchdown speed: the mean over this long before contact


@dataclass
class TouchdownMonitor:
    """Fed the true pose every control period; ``ground_z_m`` is the reference point's height
    (NED z) at rest on the ground."""

    ground_z_m: float
    max_tilt_deg: float = 0.0
    touchdowns: list[dict[str, float]] = field(default_factory=list)
    airborne: bool = False
    tilt_deg: float = 0.0
    on_ground: bool = True
    armed: bool = False
    crash: str = ""  # the first crash's reason and time ("" while there is none)
    _recent: deque = field(default_factory=deque)

    def observe(self, t_s: float, position_m: np.ndarray, quaternion: np.ndarray,
                armed: bool) -> None:
        """One period's true pose (plain floats inside: it runs every period)."""
        px, py, pz = np.asarray(position_m, dtype=float).tolist()
        qw, qx, qy, qz = np.asarray(quaternion, dtype=float).tolist()
        recent = self._recent
        recent.append((t_s, px, py, pz))
        while recent[0][0] < t_s - SPEED_WINDOW_S - 1e-9:
            recent.popleft()
        self.tilt_deg = tilt_deg_xy(qx, qy)
        self.max_tilt_deg = max(self.max_tilt_deg, self.tilt_deg)
        height = self.ground_z_m - pz
        if not self.crash:
            # one non-finite component makes the sum non-finite (the tilt reads NaN as level)
            if not math.isfinite(px + py + height + qw + qx + qy + qz):
                self.crash = f"state not finite at t = {t_s:.2f} s"
            elif self.tilt_deg > FLIP_TILT_DEG:
                self.crash = f"flipped over at t = {t_s:.2f} s"
        self.armed = armed
        if height > AIRBORNE_M:
            self.airborne = True
            self.on_ground = False
        elif self.airborne and height < CONTACT_M:
            t0, x0, y0, z0 = recent[0]
            dt = max(t_s - t0, 1e-9)
            v = np.array([px - x0, py - y0, pz - z0]) / dt
            speed = float(np.linalg.norm(v))
            self.touchdowns.append({"t_s": t_s, "speed_mps": speed,
                                    "vertical_mps": float(v[2]), "tilt_deg": self.tilt_deg})
            self.crash = self.crash or impact_reason(t_s, speed)
            self.airborne = False
            self.on_ground = True

    def report(self) -> dict[str, object]:
        first = self.touchdowns[0] if self.touchdowns else None
        return {"max_tilt_deg": self.max_tilt_deg, "touchdowns": self.touchdowns,
                "touchdown_speed_mps": first["speed_mps"] if first else None,
                "on_ground": self.on_ground, "upright": self.tilt_deg < 30.0,
                "armed_at_end": self.armed, "crashed": bool(self.crash),
                "crash_reason": self.crash}
