"""The unit's thrust curve: normalised motor command ``u`` in [0, 1] to rotor force (newtons).

PX4's ``THR_MDL_FAC`` model: the relative thrust is ``rel = fac u^2 + (1 - fac) u`` and the force
``f = f_min + rel (f_max - f_min)``; ``fac = 0`` is linear in force, ``fac = 1`` is an ESC that
sets rotor speed in proportion to ``u`` (thrust ~ speed^2). The simulator applies it and the
leader inverts it. Works on scalars and numpy arrays alike (and is called for every command of
every period: ``ndarray.clip`` rather than ``np.clip``, a quarter of its cost).
"""

from __future__ import annotations

import numpy as np


def relative_thrust(u: np.ndarray | float, thr_mdl_fac: float = 0.0) -> np.ndarray:
    """Relative thrust in [0, 1] of a command in [0, 1]."""
    u = np.asarray(u, dtype=float).clip(0.0, 1.0)
    return thr_mdl_fac * u * u + (1.0 - thr_mdl_fac) * u


def command_to_force(u: np.ndarray | float, f_min_n: np.ndarray | float,
                     f_max_n: np.ndarray | float, thr_mdl_fac: float = 0.0) -> np.ndarray:
    return f_min_n + relative_thrust(u, thr_mdl_fac) * (np.asarray(f_max_n) - f_min_n)


def commands_to_forces(u: list[float] | tuple[float, ...], f_min_n: float, f_max_n: float,
                       thr_mdl_fac: float = 0.0) -> list[float]:
    """`command_to_force` on plain floats, for a relay that does it for every command (a
    follower's four motors): no array is made."""
    span, fac = f_max_n - f_min_n, thr_mdl_fac
    out = []
    for c in u:
        c = min(1.0, max(0.0, c))
        out.append(f_min_n + (fac * c * c + (1.0 - fac) * c) * span)
    return out


def force_to_command(f_n: np.ndarray | float, f_min_n: np.ndarray | float,
                     f_max_n: np.ndarray | float, thr_mdl_fac: float = 0.0) -> np.ndarray:
    """The inverse of `command_to_force` (the root of the quadratic in [0, 1])."""
    rel = ((np.asarray(f_n) - f_min_n) / (np.asarray(f_max_n) - f_min_n)).clip(0.0, 1.0)
    if thr_mdl_fac <= 0.0:
        return rel
    a, b = thr_mdl_fac, 1.0 - thr_mdl_fac
    # u = 2 rel / (b + sqrt(b^2 + 4 a rel)): the stable form of the positive root (0 at rel = 0,
    # also for fac = 1, where it is 0 / 0: the denominator is kept off zero there)
    denom = b + np.sqrt(b * b + 4.0 * a * rel)
    return (2.0 * rel / np.maximum(denom, 1e-300)).clip(0.0, 1.0)
