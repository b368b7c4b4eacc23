"""When a flight has crashed, judged on true states: the rules every judge of a flight applies
(the docking missions, the simulator's outcome of a `mars fly`), so that "crashed" means one
thing wherever a flight is flown.

A flight has crashed when a body's state is not finite, when a body has turned past
`FLIP_TILT_DEG` (upside down: nothing a multirotor controller recovers from near the ground), when
it strays `CRASH_POSITION_ERROR_M` from its reference (where one is known), or when it meets the
ground faster than `IMPACT_SPEED_MPS`. The last is the gap between a landing and a fall: our
descents touch down at 0.3 m/s or less, PX4's default landing speed (`MPC_LAND_SPEED`) is 0.7 m/s,
and a body dropped from 0.2 m already hits at 2 m/s.
"""

from __future__ import annotations

import numpy as np

from flightstack.model.rotations import tilt_deg

FLIP_TILT_DEG = 90.0
CRASH_POSITION_ERROR_M = 2.0  # a unit this far from its reference has crashed
IMPACT_SPEED_MPS = 2.0


def crash_reason(t_s: float, x: np.ndarray, ref_m: np.ndarray | None = None,
                 limit_m: float = CRASH_POSITION_ERROR_M) -> str:
    """Why the units' true states ``x`` (units, 13) at ``t_s`` are a crash (a state not finite,
    a unit flipped over, one ``limit_m`` from its reference ``ref_m`` (units, 3) when given), or
    "" when they are not."""
    for u in range(len(x)):
        if not np.all(np.isfinite(x[u])):
            return f"unit {u}: state not finite at t = {t_s:.2f} s"
        if tilt_deg(x[u, 3:7]) > FLIP_TILT_DEG:
            return f"unit {u}: flipped over at t = {t_s:.2f} s"
        if ref_m is not None:
            err = float(np.linalg.norm(x[u, 0:3] - ref_m[u]))
            if err > limit_m:
                return (f"unit {u}: {err:.2f} m from its reference at t = {t_s:.2f} s "
                        f"(limit {limit_m} m)")
    return ""


def impact_reason(t_s: float, speed_mps: float) -> str:
    """Why a touchdown at ``speed_mps`` is a crash (faster than `IMPACT_SPEED_MPS`), or ""."""
    if speed_mps > IMPACT_SPEED_MPS:
        return (f"hit the ground at {speed_mps:.1f} m/s at t = {t_s:.2f} s (a landing is "
                f"slower than {IMPACT_SPEED_MPS:g} m/s)")
    return ""
