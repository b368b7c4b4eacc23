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
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace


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
    """Expected rotor forces from the commands sent; ESC reports in; failures out.

    Reports come a tenth to a fifth as often as commands and a few rotors at a time, so the
    work is done per report, on plain floats: the commands sent since the last report go
    through the believed delay and lag together (`_through_lag`), as one block of the history
    holding their times and each rotor's lowest and highest expected force (lagged or as sent);
    a report's band is the blocks' extremes in its window (speeds are the square root of
    forces: the window's extreme speeds are its extreme forces'). A block is taken whole when
    any of it is in the window: the band is at most a report interval wider than the window."""

    def __init__(self, n_rotors: int, k_f: float, speed_max_rps: float, delay_s: float,
                 tau_s: float, period_s: float, initial_force_n: float,
                 settings: RotorHealthSettings | None = None,
                 to_force: Callable[[Sequence[float]], list[float]] | None = None) -> None:
        self.s = settings or RotorHealthSettings()
        if delay_s < 0 or tau_s < 0 or period_s <= 0:
            raise ValueError(f"delay_s ({delay_s}) and tau_s ({tau_s}) must be >= 0 and "
                             f"period_s ({period_s}) > 0")
        # what `commanded` is handed, as forces (default: forces already)
        self._to_force = to_force
        self.k_f = k_f
        self.speed_max = speed_max_rps
        self.period_s = period_s
        # the believed delay line and lag (`ActuatorModel.push`'s: ``arriving + (output -
        # arriving) * decay`` each command)
        self._decay = math.exp(-period_s / tau_s) if tau_s > 0 else 0.0
        start = [float(initial_force_n)] * n_rotors
        self._on_the_way: deque[list[float]] = deque([start] * round(delay_s / period_s))
        self._lagged = start
        # blocks of the history, one per report: (first time, last time, lowest and highest
        # expected force of each rotor)
        self._blocks: deque[tuple[float, float, list[float], list[float]]] = deque(
            maxlen=math.ceil((self.s.window_s + self.s.lead_s) / period_s) + 2)
        self._pending: list[tuple[float, Sequence[float]]] = []  # sent since the last block
        self.bad = [0] * n_rotors
        self.failed: dict[int, RotorFailure] = {}
        self.reports = 0

    def commanded(self, time_s: float, forces_n: Sequence[float]) -> None:
        """The rotor forces sent at ``time_s`` (the clock the ESC reports are stamped with; or
        commands, with ``to_force``). Kept as they come; they go through the believed lag when
        a report needs them."""
        self._pending.append((time_s, forces_n))
        if len(self._pending) >= 64:  # no report for a while: a block of its own
            self._through_lag()

    def _through_lag(self) -> None:
        """The commands kept since the last report through the delay line and the lag, into
        one block of the history."""
        if not self._pending:
            return
        line, decay, to_force = self._on_the_way, self._decay, self._to_force
        lagged = self._lagged
        lo = hi = None
        for _, forces_n in self._pending:
            sent = to_force(forces_n) if to_force is not None else [float(f) for f in forces_n]
            if line:
                line.append(sent)
                arriving = line.popleft()
            else:
                arriving = sent
            lagged = [a + (o - a) * decay for o, a in zip(lagged, arriving, strict=True)]
            if lo is None:
                lo = [min(x, y) for x, y in zip(lagged, sent, strict=True)]
                hi = [max(x, y) for x, y in zip(lagged, sent, strict=True)]
            else:
                lo = [min(b, x, y) for b, x, y in zip(lo, lagged, sent, strict=True)]
                hi = [max(b, x, y) for b, x, y in zip(hi, lagged, sent, strict=True)]
        self._lagged = lagged
        assert lo is not None and hi is not None
        self._blocks.append((self._pending[0][0], self._pending[-1][0], lo, hi))
        self._pending.clear()

    def observe(self, first_rotor: int, rpm: Sequence[float], time_s: float
                ) -> list[RotorFailure]:
        """One ESC report of rotors ``first_rotor ..``; returns rotors newly found failed, and
        failed rotors whose force has moved (a dead rotor spinning down)."""
        self._through_lag()
        speeds = [float(r) * (2 * math.pi / 60.0) for r in rpm]
        if not all(math.isfinite(v) for v in speeds):
            return []
        s = self.s
        t0, t1 = time_s - s.window_s, time_s + s.lead_s
        end = first_rotor + len(speeds)
        inside = [(lo[first_rotor:end], hi[first_rotor:end])
                  for a, b, lo, hi in self._blocks if b >= t0 and a <= t1]
        if not inside:
            return []  # nothing commanded around then (before the flight, or a stale report)
        self.reports += 1
        lows = [min(col) for col in zip(*(b[0] for b in inside), strict=True)]
        highs = [max(col) for col in zip(*(b[1] for b in inside), strict=True)]
        k_f, top, new = self.k_f, self.speed_max, []
        for j, speed in enumerate(speeds):
            i = first_rotor + j
            lo = math.sqrt(max(lows[j], 0.0) / k_f)
            hi = math.sqrt(max(highs[j], 0.0) / k_f)
            slow = (lo - speed) / top > s.threshold and lo / top >= s.slow_floor
            off = slow or (speed - hi) / top > s.threshold
            self.bad[i] = self.bad[i] + 1 if off else 0
            if self.bad[i] < s.samples and i not in self.failed:
                continue  # the usual case: a healthy rotor
            force = k_f * speed ** 2
            if i not in self.failed:
                self.failed[i] = RotorFailure(i, time_s, speed / top, force)
                new.append(self.failed[i])
            elif abs(force - self.failed[i].force_n) > s.force_update_n:
                # stays failed; its force follows its measured speed
                self.failed[i] = replace(self.failed[i], force_n=force,
                                         speed_fraction=speed / top)
                new.append(self.failed[i])
        return new
