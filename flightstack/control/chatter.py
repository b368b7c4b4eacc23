"""How much the rotor commands chatter: their change from one control period to the next.

A smooth pipeline gives rotor forces that follow the trajectory's needs (a few tenths of a
newton over a 1 m/s circle); a noisy one gives a band, changing by as much every period. Two
figures, over a flight's steady part, all rotors together: the RMS change per period
(``command_chatter_rms_n``) and the largest single-period change (``command_jump_max_n``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# an in-process flight starts at its trajectory's first point: its chatter is judged after this,
# past the estimator's and the start's transients
STEADY_AFTER_S = 2.0


@dataclass(frozen=True)
class Chatter:
    rms_n: float  # RMS change of a rotor's commanded force from one period to the next, N
    jump_max_n: float  # the largest such change, N
    periods: int  # period-to-period changes counted

    def as_dict(self) -> dict[str, float | None]:
        """The two figures under their summary keys (None when no change was counted)."""
        if self.periods == 0:
            return {"command_chatter_rms_n": None, "command_jump_max_n": None}
        return {"command_chatter_rms_n": self.rms_n, "command_jump_max_n": self.jump_max_n}


def chatter_text(summary: dict) -> str:
    """The figures of a summary holding `Chatter.as_dict`'s keys, as a line's words."""
    rms, jump = summary.get("command_chatter_rms_n"), summary.get("command_jump_max_n")
    if rms is None or jump is None:
        return "no steady part to judge"
    return f"change per period {rms:.3f} N RMS, largest {jump:.3f} N"


def command_chatter(forces_n: np.ndarray, steady: np.ndarray | None = None) -> Chatter:
    """Chatter of consecutive rows of ``forces_n`` (periods x rotors); ``steady`` (a boolean per
    period) keeps the changes whose both ends are in the steady part. NaN without any change."""
    f = np.asarray(forces_n, dtype=float)
    if f.ndim != 2:
        raise ValueError(f"forces: expected (periods, rotors), got shape {f.shape}")
    d = np.diff(f, axis=0)
    if steady is not None:
        keep = np.asarray(steady, dtype=bool)
        d = d[keep[1:] & keep[:-1]]
    if d.size == 0:
        return Chatter(math.nan, math.nan, 0)
    return Chatter(float(np.sqrt(np.mean(d * d))), float(np.max(np.abs(d))), int(d.shape[0]))
