"""The unit's thrust curve: normalised motor command ``u`` in [0, 1] to rotor force (newtons).

Linear in force, ``f = f_min + u (f_max - f_min)``: what the simulator applies and what the
leader inverts. Works on scalars and numpy arrays alike.
"""

from __future__ import annotations

import numpy as np


def command_to_force(u: np.ndarray | float, f_min_n: np.ndarray | float,
                     f_max_n: np.ndarray | float) -> np.ndarray:
    return f_min_n + np.clip(u, 0.0, 1.0) * (np.asarray(f_max_n) - f_min_n)


def force_to_command(f_n: np.ndarray | float, f_min_n: np.ndarray | float,
                     f_max_n: np.ndarray | float) -> np.ndarray:
    return np.clip((np.asarray(f_n) - f_min_n) / (np.asarray(f_max_n) - f_min_n), 0.0, 1.0)
