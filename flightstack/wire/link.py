"""Simulated Wi-Fi between leader and followers: delay, its variation, loss, stalls.

`LinkModel` is the link's parameters (a value); `LinkChannel` one direction of it, which draws
each packet's fate in turn from its own seeded generator, so a run is reproducible whether time is
the wall clock or the simulator's, and a packet costs a microsecond. The same model serves the
in-memory link (`mars run`, in-process experiments) and the receiving side of the UDP link
(the followers of `mars fly`).

Two profiles:

- ``wifi`` (the default) is one 802.11 hop between two computers. First in, first out: a packet
  never overtakes an earlier one (the access point and the station each send from one queue).
  The delay varies slowly around its mean (queueing, rate adaptation): an AR(1) process in time
  with the spread ``jitter_s`` and the time constant `WifiShape.correlation_s`, bounded below by
  the wire time. Loss comes in bursts (retries exhausted while the channel is bad): a
  Gilbert-Elliott channel, a good and a bad state switching in continuous time, packets lost in
  the bad one, its share of time set so that the long-run loss is ``loss``. Stalls (a scan, a
  beacon miss, a long retry chain) come at ``stalls_per_min`` on average; what is sent during
  one waits and arrives when it ends, together.
- ``independent`` draws each packet's delay and loss on its own (white jitter): packets overtake
  each other, which a real single hop does not do. Kept for comparison with earlier results.

The Wi-Fi shape is this stack's choice for a dedicated lab access point with a few clients, mild
next to what busy networks show: on a campus network of 47 access points measured over two
months, Pei et al. (IEEE INFOCOM 2016, "WiFi can be the weakest link of round trip network
latency in the wild") found more than half of the TCP packets delayed over 20 ms on the Wi-Fi hop
and 10 % over 100 ms. Here a loss burst lasts 10 ms on average, a stall 20-300 ms (50 ms on
average); `mars fly` flies the hop with 2 ms of slow spread, 0.2 % loss and a stall a minute.
"""

from __future__ import annotations

import heapq
import math
import random
from dataclasses import dataclass, field
from typing import Generic, TypeVar

T = TypeVar("T")

WIFI, INDEPENDENT = "wifi", "independent"
LINK_PROFILES = (WIFI, INDEPENDENT)


@dataclass(frozen=True)
class WifiShape:
    """The Wi-Fi profile's shape (mean delay, spread, loss and stall rate are `LinkModel`'s)."""

    wire_s: float = 0.001  # the delay's floor: air time and the two network stacks
    correlation_s: float = 0.2  # time constant of the slow delay variation (queues, rate)
    burst_s: float = 0.010  # mean length of a loss burst (the bad state)
    burst_loss: float = 0.9  # share of the packets lost while in a burst
    stall_mean_s: float = 0.05  # a stall's length: exponential with this mean, ...
    stall_min_s: float = 0.02  # ... clipped to this ...
    stall_max_s: float = 0.3  # ... and this


@dataclass(frozen=True)
class LinkModel:
    delay_s: float = 0.010  # mean one-way delay
    jitter_s: float = 0.0  # spread (standard deviation) of the delay
    loss: float = 0.0  # long-run share of the packets lost
    seed: int = 0
    profile: str = WIFI
    stalls_per_min: float = 0.0  # wifi: mean rate of stalls
    shape: WifiShape = field(default_factory=WifiShape)

    def __post_init__(self) -> None:
        if not (self.delay_s >= 0 and self.jitter_s >= 0):
            raise ValueError("link: delay and jitter must not be negative")
        if not 0.0 <= self.loss < 1.0:
            raise ValueError(f"link: loss must be in [0, 1), got {self.loss}")
        if self.profile not in LINK_PROFILES:
            raise ValueError(f"link: profile must be one of {', '.join(LINK_PROFILES)}, "
                             f"got {self.profile!r}")
        if not 0.0 <= self.stalls_per_min <= 60.0:
            raise ValueError(f"link: stalls per minute must be in [0, 60], got "
                             f"{self.stalls_per_min}")
        if self.profile == WIFI and self.loss > 0.5 * self.shape.burst_loss:
            raise ValueError(f"a Wi-Fi link loses at most {0.5 * self.shape.burst_loss:g} of its "
                             f"packets (in bursts), got {self.loss:g}")

    def channel(self) -> LinkChannel:
        """One direction of this link, from its first packet."""
        return LinkChannel(self)


class LinkChannel:
    """The packets of one direction, one after another: each one's delay (or loss)."""

    def __init__(self, model: LinkModel) -> None:
        self.model = model
        self._rng = random.Random(model.seed)
        s = model.shape
        # Gilbert-Elliott in continuous time: leave a burst at rate 1 / burst_s, enter one at the
        # rate that makes the bad state's share of time loss / burst_loss
        self._bad_share = model.loss / s.burst_loss if s.burst_loss > 0 else 0.0
        self._switch_rate = 1.0 / (s.burst_s * (1.0 - self._bad_share))  # enter + leave rates
        self._bad = False
        self._x_s = 0.0  # the slow delay variation now
        self._last_s: float | None = None  # the previous packet's send time
        self._last_arrival_s = -math.inf
        self._stall = (math.inf, math.inf)  # the next stall: from, to
        self.stalls: list[tuple[float, float]] = []  # the random stalls drawn so far

    def fate(self, now_s: float, held_s: float = 0.0) -> float | None:
        """Delay of the next packet, sent at ``now_s`` (seconds on the caller's clock), or None
        when it is lost. ``held_s``: the packet waits at least this long (an injected stall)."""
        m = self.model
        if m.profile == INDEPENDENT:
            if m.loss > 0 and self._rng.random() < m.loss:
                return None
            extra = self._rng.gauss(0.0, m.jitter_s) if m.jitter_s > 0 else 0.0
            return max(held_s, m.delay_s + extra, 0.0)
        return self._wifi(now_s, held_s)

    def _wifi(self, now_s: float, held_s: float) -> float | None:
        m, s, rng = self.model, self.model.shape, self._rng
        if self._last_s is None:
            self._last_s = now_s
            self._x_s = rng.gauss(0.0, m.jitter_s) if m.jitter_s > 0 else 0.0
            self._bad = m.loss > 0 and rng.random() < self._bad_share
            self._next_stall(now_s)
        dt = max(0.0, now_s - self._last_s)
        self._last_s = now_s
        if m.jitter_s > 0 and dt > 0:
            a = math.exp(-dt / s.correlation_s)
            self._x_s = a * self._x_s + m.jitter_s * math.sqrt(1.0 - a * a) * rng.gauss(0.0, 1.0)
        if m.loss > 0:
            # the two-state chain's exact transition over dt
            p_bad = self._bad_share + (float(self._bad) - self._bad_share) * \
                math.exp(-self._switch_rate * dt)
            self._bad = rng.random() < p_bad
            if self._bad and rng.random() < s.burst_loss:
                return None
        while now_s >= self._stall[1]:
            self._next_stall(self._stall[1])
        arrival = now_s + max(s.wire_s, m.delay_s + self._x_s, held_s)
        if self._stall[0] <= now_s:  # sent during a stall: it waits for the end
            arrival = max(arrival, self._stall[1] + s.wire_s)
        arrival = max(arrival, self._last_arrival_s)  # first in, first out
        self._last_arrival_s = arrival
        return arrival - now_s

    def _next_stall(self, after_s: float) -> None:
        s, rate_per_s = self.model.shape, self.model.stalls_per_min / 60.0
        if rate_per_s <= 0:
            self._stall = (math.inf, math.inf)
            return
        start = after_s + self._rng.expovariate(rate_per_s)
        length = min(s.stall_max_s, max(s.stall_min_s, self._rng.expovariate(1.0 / s.stall_mean_s)))
        self._stall = (start, start + length)
        self.stalls.append(self._stall)


@dataclass
class LinkStats:
    sent: int = 0
    delivered: int = 0
    dropped: int = 0
    delays_s: list[float] = field(default_factory=list)


class InMemoryLink(Generic[T]):
    """A one-way link in one process: ``send`` now, ``receive`` what is due by a given time."""

    def __init__(self, model: LinkModel) -> None:
        self.model = model
        self._channel = model.channel()
        self._queue: list[tuple[float, int, T]] = []
        self._seq = 0
        self.stats = LinkStats()

    def send(self, now_s: float, payload: T, held_s: float = 0.0) -> None:
        """``payload`` sent at ``now_s``; ``held_s``: at least this long on the way (a stall)."""
        seq = self._seq
        self._seq += 1
        self.stats.sent += 1
        delay = self._channel.fate(now_s, held_s)
        if delay is None:
            self.stats.dropped += 1
            return
        heapq.heappush(self._queue, (now_s + delay, seq, payload))
        self.stats.delays_s.append(delay)

    def receive(self, now_s: float) -> list[T]:
        """Everything delivered by ``now_s``, in arrival order."""
        out = []
        while self._queue and self._queue[0][0] <= now_s + 1e-12:
            out.append(heapq.heappop(self._queue)[2])
            self.stats.delivered += 1
        return out
