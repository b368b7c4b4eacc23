"""Rotor-failure detection from ESC telemetry: each rotor's reported speed against the speeds its
commands can have produced around the report's time, in fractions of the top speed. The
follower runs it on its own unit, against what it sends its vehicle.

The commanded forces, as sent and through the believed delay and lag (`ActuatorModel`), are kept
with their times; a report at time ``t`` is compared with the band these span over
``[t - window_s, t + lead_s]``, which absorbs the uncertain lag (a motor faster or slower than
believed stays inside), the unequal spin-up and spin-down, and the report's own delay. A rotor
whose speed stays outside the band by more than ``threshold`` for ``samples`` reports in a row
is failed: stuck, dead or not following (too slow is judged only where the band lies above
``slow_floor`` of the top speed). Its force is then what its measured speed gives; the leader
pins it there and re-derives the virtual quadrotor of the rest. What this cannot see: a rotor
that spins as commanded but thrusts less (a chipped blade), and a rotor stuck at the very speed
it is commanded to (harmless until the command moves).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from flightstack.control.actuators import ActuatorModel


@dataclass(frozen=True)
class RotorHealthSettings:
    threshold: float = 0.2  # speed outside the expected band, fraction of the top speed
    samples: int = 3  # consecutive reports beyond it (30 ms at 100 Hz)
    window_s: float = 0.05  # the band: expected speeds this long before the report ...
    lead_s: float = 0.01  # ... to this long after it
    # "too slow" is judged only where the band lies above this fraction of the top speed: near
    # idle the true thrust curve departs most from the believed one, and a rotor at idle
    # thrust does little either way
    slow_floor: float = 0.3
    force_update_n: float = 0.25  # a failed rotor's force re-estimated when it moves this much


@dataclass(frozen=True)
class RotorFailure:
    rotor: int  # index in the assembly (unit-major, motors 1..4)
    time_s: float  # the report's time that confirmed it (the ESC's clock)
    speed_fraction: float  # measured speed over the top speed
    force_n: float  # what that speed produces


class RotorMonitor:
    """Expected rotor forces from the commands sent; ESC reports in; failures out."""

    def __init__(self, n_rotors: int, k_f: float, speed_max_rps: float, delay_s: float,
                 tau_s: float, period_s: float, initial_force_n: float,
                 settings: RotorHealthSettings | None = None) -> None:
        self.s = settings or RotorHealthSettings()
        self.k_f = k_f
        self.speed_max = speed_max_rps
        self.period_s = period_s
        self.expected = ActuatorModel(delay_s, tau_s, period_s, np.full(n_rotors, initial_force_n))
        n_hist = math.ceil((self.s.window_s + self.s.lead_s) / period_s) + 2
        # the expected forces, lagged and as sent, one row a period (speeds are worked out
        # from them for a report's window only)
        self._lagged = np.full((n_hist, n_rotors), float(initial_force_n))
        self._sent = self._lagged.copy()
        self._times = np.full(n_hist, -math.inf)
        self._head = 0
        self.bad = np.zeros(n_rotors, dtype=int)
        self.failed: dict[int, RotorFailure] = {}
        self.reports = 0

    def commanded(self, time_s: float, forces_n: np.ndarray) -> None:
        """The rotor forces sent at ``time_s`` (the clock the ESC reports are stamped with)."""
        self.expected.push(forces_n)
        self._head = (self._head + 1) % self._times.size
        self._times[self._head] = time_s
        self._lagged[self._head] = self.expected.output
        self._sent[self._head] = forces_n

    def observe(self, first_rotor: int, rpm: list[float] | np.ndarray, time_s: float
                ) -> list[RotorFailure]:
        """One ESC report of rotors ``first_rotor ..``; returns rotors newly found failed, and
        failed rotors whose force has moved (a dead rotor spinning down)."""
        speeds = np.asarray(rpm, dtype=float) * (2 * math.pi / 60.0)
        if not np.all(np.isfinite(speeds)):
            return []
        s = self.s
        inside = (self._times >= time_s - s.window_s) & (self._times <= time_s + s.lead_s)
        if not inside.any():
            return []  # nothing commanded around then (before the flight, or a stale report)
        self.reports += 1
        idx = np.arange(first_rotor, first_rotor + speeds.size)
        lagged = np.sqrt(np.maximum(self._lagged[inside][:, idx], 0.0) / self.k_f)
        sent = np.sqrt(np.maximum(self._sent[inside][:, idx], 0.0) / self.k_f)
        lo = np.minimum(lagged.min(axis=0), sent.min(axis=0))
        hi = np.maximum(lagged.max(axis=0), sent.max(axis=0))
        top = self.speed_max
        slow = (lo - speeds) / top > s.threshold
        slow &= lo / top >= s.slow_floor
        off = slow | ((speeds - hi) / top > s.threshold)
        self.bad[idx] = np.where(off, self.bad[idx] + 1, 0)
        new = []
        bad = self.bad[idx].tolist()
        for k, (i, speed) in enumerate(zip(idx.tolist(), speeds.tolist(), strict=True)):
            if bad[k] < s.samples and i not in self.failed:
                continue  # the usual case: a healthy rotor
            force = self.k_f * speed ** 2
            if i not in self.failed:
                self.failed[i] = RotorFailure(i, time_s, speed / self.speed_max, force)
                new.append(self.failed[i])
            elif abs(force - self.failed[i].force_n) > s.force_update_n:
                # stays failed; its force follows its measured speed
                self.failed[i] = replace(self.failed[i], force_n=force,
                                         speed_fraction=speed / self.speed_max)
                new.append(self.failed[i])
        return new
