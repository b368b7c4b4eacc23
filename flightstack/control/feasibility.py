"""Can an assembly that lost rotors (a unit's follower gone, its rotors flown by its own PX4;
rotors failed) still hover and hold its attitude, and with what margin? An exact answer from
the remaining rotors' attainable wrench set, by linear programmes (scipy's HiGHS).

The pinned rotors push with the forces given for them (a lost unit's PX4 lands it near its own
hover thrust: `flightstack.control.failsafe.pinned_rotors`); every other rotor may take any force
in its range. Hover means the weight carried with no roll, pitch or yaw torque left over. The
margins are the largest torque the free rotors can add, in each direction, while still
carrying the weight: roll and pitch (the smaller of the four signed axes) and yaw (of the two).
A margin is compared with the intact assembly's own, so that "enough" means the same on every
configuration: the rest can fly when the hover exists and the roll/pitch margin is at least
`MIN_ROLL_PITCH_SHARE` of the intact one's; without a yaw margin it can hover but will turn.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linprog

from flightstack.model.config import GRAVITY_MPS2, MarsConfig
from flightstack.model.geometry import geometry

MIN_ROLL_PITCH_SHARE = 0.10  # of the intact assembly's roll/pitch margin at hover
TOLERANCE_NM = 1e-9  # a margin this close to zero is zero (the LPs' rounding)


@dataclass(frozen=True)
class HoverVerdict:
    """What the rotors left can do at hover (N m; a margin is negative when even the hover
    fails on that axis)."""

    hover: bool  # the weight carried with roll, pitch and yaw torque balanced
    level: bool  # the weight carried with roll and pitch balanced (yaw left free)
    roll_pitch_margin_nm: float  # the least of +-Mx, +-My attainable at hover
    yaw_margin_nm: float  # the lesser of +-Mz attainable at hover (roll, pitch held)
    intact_roll_pitch_margin_nm: float

    @property
    def flyable(self) -> bool:
        """Level flight to a landing: the hover, and enough roll/pitch authority around it."""
        return self.level and self.roll_pitch_margin_nm >= \
            MIN_ROLL_PITCH_SHARE * self.intact_roll_pitch_margin_nm

    def text(self) -> str:
        share = self.roll_pitch_margin_nm / self.intact_roll_pitch_margin_nm
        if not self.level:
            return "the remaining rotors cannot carry the weight level: landing as softly as " \
                   "they can"
        rp = f"{self.roll_pitch_margin_nm:.2f} N m of roll/pitch left ({100 * share:.0f} % " \
             "of the intact assembly's)"
        if not self.flyable:
            return f"hover possible but only {rp}: landing as softly as it can"
        yaw = f"{self.yaw_margin_nm:.2f} N m of yaw" if self.hover else \
            "no yaw balance (it will turn)"
        return f"can hover and hold attitude: {rp}, {yaw}"


def _max_torque(g_free: np.ndarray, lo: np.ndarray, hi: np.ndarray, target: np.ndarray,
                axis: int, sign: float, held: tuple[int, ...]) -> float:
    """The largest ``sign`` torque on ``axis`` the free rotors give while the thrust equals
    ``target[0]`` and the ``held`` axes equal their targets; -inf when none does."""
    rows = (0, *held)
    a_eq = g_free[list(rows)]
    b_eq = target[list(rows)]
    res = linprog(-sign * g_free[axis], A_eq=a_eq, b_eq=b_eq, bounds=list(zip(lo, hi,
                                                                               strict=True)),
                  method="highs")
    if res.status != 0:
        return -np.inf
    return float(sign * (g_free[axis] @ res.x) - sign * target[axis])


def hover_verdict(cfg: MarsConfig, pinned_n: dict[int, float]) -> HoverVerdict:
    """The verdict for the assembly with ``pinned_n`` (rotor index -> its force, N) pushing as
    given and every other rotor free in its range."""
    geo = geometry(cfg)
    weight = geo.mass_kg * GRAVITY_MPS2
    free = np.array([i for i in range(geo.n_rotors) if i not in pinned_n], dtype=int)
    pinned = np.array(sorted(pinned_n), dtype=int)
    w_pinned = geo.G_M[:, pinned] @ np.array([pinned_n[i] for i in pinned]) if len(pinned) \
        else np.zeros(4)
    target = np.array([weight, 0.0, 0.0, 0.0]) - w_pinned  # what the free rotors must give
    g, lo, hi = geo.G_M[:, free], geo.f_min_n[free], geo.f_max_n[free]

    def margins(g_: np.ndarray, lo_: np.ndarray, hi_: np.ndarray, t_: np.ndarray
                ) -> tuple[float, float]:
        rp = min(_max_torque(g_, lo_, hi_, t_, axis, sign, held)
                 for axis, held in ((1, (2,)), (2, (1,))) for sign in (1.0, -1.0))
        yaw = min(_max_torque(g_, lo_, hi_, t_, 3, sign, (1, 2)) for sign in (1.0, -1.0))
        return rp, yaw

    rp, yaw = margins(g, lo, hi, target)
    intact_rp, _ = margins(geo.G_M, geo.f_min_n, geo.f_max_n,
                           np.array([weight, 0.0, 0.0, 0.0]))
    # level: roll and pitch balanced with the weight carried (each signed roll/pitch margin
    # >= 0 says so); hover: the yaw too
    level = bool(np.isfinite(rp) and rp >= -TOLERANCE_NM)
    return HoverVerdict(hover=level and yaw >= -TOLERANCE_NM, level=level,
                        roll_pitch_margin_nm=rp,
                        yaw_margin_nm=yaw, intact_roll_pitch_margin_nm=intact_rp)
