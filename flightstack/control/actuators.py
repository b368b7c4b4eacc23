"""What the rotors are believed to produce: the link delay, then a first-order lag.

The controller's bookkeeping of its own commands. Each control period the achieved wrench of the
allocation goes in (`push`); it reaches the rotors ``delay_s`` later and the rotors follow it with
time constant ``tau_s``. `output` is the wrench believed to act on the body now (the estimator's
input); `pending` are the commands still on their way, oldest first (APC's forward prediction).
Both arrays are allocated once and changed in place (the compiled control step reads and
advances them: `flightstack.control.compiled_step`); the period itself is compiled
(``act_push`` in ``native/flight_step.c``).
"""

from __future__ import annotations

import ctypes
import math

import numpy as np

from flightstack.control import native

_LIB: ctypes.CDLL | None = None


def step_library() -> ctypes.CDLL:
    """``native/flight_step.c``: the actuator model's period and the compiled control step."""
    global _LIB
    if _LIB is None:
        lib = native.load("flight_step")
        p, d = ctypes.c_void_p, ctypes.c_double
        lib.act_push.argtypes = [p, p, ctypes.c_int, d, p, ctypes.c_int]
        lib.act_push.restype = None
        lib.flight_step.argtypes = [p, d, p, p, ctypes.c_int, d]
        lib.flight_finish.argtypes = [p, p]
        lib.flight_finish.restype = None
        _LIB = lib
    return _LIB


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
        start = np.asarray(initial, dtype=float)
        self.size = start.size
        self.output = np.zeros(self.size)
        # the commands on their way, oldest first (one row a period; one spare row, never read,
        # so that the buffer has an address when there is no delay)
        self._buffer = np.zeros((self.delay_steps + 1, self.size))
        self.pending = self._buffer[:self.delay_steps]
        self._lib = step_library()
        self._command = np.zeros(self.size)
        self._args = (self.output.ctypes.data, self._buffer.ctypes.data, self.delay_steps,
                      self.decay, self._command.ctypes.data, self.size)
        self.reset(start)

    def reset(self, initial: np.ndarray) -> None:
        """Everything settled at ``initial`` (e.g. the hover wrench before take-off)."""
        start = np.asarray(initial, dtype=float)
        self.output[:] = start
        self.pending[:] = start

    def push(self, command: np.ndarray) -> None:
        """The command of this period; advances the rotors by one period."""
        self._command[:] = command
        self._lib.act_push(*self._args)
