"""Simulated Wi-Fi between leader and followers: delay, jitter, loss and the reordering they cause.

`LinkModel` is the link's parameters (a value); `LinkChannel` one direction of it, which draws
each packet's fate in turn from its own seeded generator, so a run is reproducible whether time is
the wall clock or the simulator's, and a packet costs a microsecond. The same model serves the
in-memory link (in-process experiments) and the receiving side of the UDP link (processes).
"""

from __future__ import annotations

import heapq
import random
from dataclasses import dataclass, field
from typing import Generic, TypeVar

T = TypeVar("T")


@dataclass(frozen=True)
class LinkModel:
    delay_s: float = 0.010
    jitter_s: float = 0.0  # standard deviation of the extra delay (never below zero in total)
    loss: float = 0.0  # probability that a packet is lost
    seed: int = 0

    def __post_init__(self) -> None:
        if self.delay_s < 0 or self.jitter_s < 0:
            raise ValueError("link: delay and jitter must not be negative")
        if not 0.0 <= self.loss < 1.0:
            raise ValueError(f"link: loss must be in [0, 1), got {self.loss}")

    def channel(self) -> LinkChannel:
        """One direction of this link, from its first packet."""
        return LinkChannel(self)


class LinkChannel:
    """The packets of one direction, one after another: each one's delay (or loss)."""

    def __init__(self, model: LinkModel) -> None:
        self.model = model
        self._rng = random.Random(model.seed)

    def fate(self) -> float | None:
        """Delay of the next packet in seconds, or None when it is lost."""
        m = self.model
        if m.loss > 0 and self._rng.random() < m.loss:
            return None
        extra = self._rng.gauss(0.0, m.jitter_s) if m.jitter_s > 0 else 0.0
        return max(0.0, m.delay_s + extra)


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

    def send(self, now_s: float, payload: T) -> None:
        seq = self._seq
        self._seq += 1
        self.stats.sent += 1
        delay = self._channel.fate()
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
