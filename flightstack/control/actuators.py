"""What the rotors are believed to produce: the link delay, then a first-order lag.

The controller's bookkeeping of its own commands. Each control period the achieved wrench of the
allocation goes in (`push`); it reaches the rotors ``delay_s`` later and the rotors follow it with
time constant ``tau_s``. `output` is the wrench believed to act on the body now (the estimator's
input); `pending` are the commands still on their way, oldest first (APC's forward prediction).
"""

from __future__ import annotations

import math

import numpy as np


class ActuatorModel:
    """Delay line plus exact first-order lag, one step per control period."""

    def __init__(self, delay_s: float, tau_s: float, period_s: float,
                 initial: np.ndarray) -> None:
        if delay_s < 0 or tau_s < 0 or period_s <= 0:
            raise ValueError(f"delay_s ({delay_s}) and tau_s ({tau_s}) must be >= 0 and "
                             f"period_s ({period_s}) > 0")
        self.period_s = period_s
        self.delay_steps = round(delay_s / period_s)
        self.decay = math.exp(-period_s / tau_s) if tau_s > 0 else 0.0
        self.reset(initial)

    def reset(self, initial: np.ndarray) -> None:
        """Everything settled at ``initial`` (e.g. the hover wrench before take-off)."""
        start = np.asarray(initial, dtype=float)
        self.output = start.copy()
        # the commands on their way, oldest first (one row a period)
        self.pending = np.tile(start, (self.delay_steps, 1))

    def push(self, command: np.ndarray) -> None:
        """The command of this period; advances the rotors by one period."""
        command = np.asarray(command, dtype=float)
        if self.delay_steps:
            arriving = self.pending[0].copy()
            self.pending[:-1] = self.pending[1:]
            self.pending[-1] = command
        else:
            arriving = command
        self.output = arriving + (self.output - arriving) * self.decay
