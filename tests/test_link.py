"""The simulated link (`flightstack.wire.link`): each profile's statistics against the hand
calculation of its model, the order of the packets, stalls and reproducibility."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightstack.mission.faults import window_left_s
from flightstack.wire.link import INDEPENDENT, WIFI, InMemoryLink, LinkModel

pytestmark = pytest.mark.concurrent  # judges nothing on the wall clock

PERIOD_S = 0.002  # the control rate's packet spacing


def _fates(model: LinkModel, seconds: float, stalls=()) -> tuple[np.ndarray, np.ndarray]:
    """Send times and delays (NaN: lost) of a packet every 2 ms for ``seconds``."""
    ch = model.channel()
    t = np.arange(round(seconds / PERIOD_S)) * PERIOD_S
    d = np.array([np.nan if (x := ch.fate(s, window_left_s(s, stalls))) is None else x for s in t])
    return t, d


def _loss_runs(lost: np.ndarray) -> np.ndarray:
    """Lengths of the runs of consecutive lost packets."""
    edges = np.diff(np.concatenate(([0], lost.astype(int), [0])))
    return np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)


def test_independent_link_delays_drops_and_reorders_deterministically() -> None:
    model = LinkModel(delay_s=0.010, jitter_s=0.002, loss=0.1, seed=5, profile=INDEPENDENT)
    link = InMemoryLink(model)
    for k in range(1000):
        link.send(k * PERIOD_S, k)
    got = link.receive(10.0)
    assert link.stats.dropped == 1000 - len(got)
    assert 60 < link.stats.dropped < 140  # 10 % of 1000, within 3 sigma (sigma = 9.5)
    assert np.mean(link.stats.delays_s) == pytest.approx(0.010, abs=0.0003)
    again = InMemoryLink(model)
    for k in range(1000):
        again.send(k * PERIOD_S, k)
    assert again.receive(10.0) == got
    assert got != sorted(got)  # 2 ms white jitter on 2 ms spacing reorders some packets


def test_wifi_link_is_first_in_first_out_with_a_slowly_varying_delay() -> None:
    """10 min at 500 Hz, 10 ms mean, 2 ms spread, no loss or stall. The AR(1) delay (time
    constant tau = 0.2 s) has mean 10 ms and spread 2 ms; two packets 2 ms apart differ by
    sigma * sqrt(2 (1 - exp(-dt / tau))) = 0.282 ms, against sigma * sqrt(2) = 2.83 ms for
    independent draws (hand calculations)."""
    wifi = LinkModel(0.010, 0.002, profile=WIFI, seed=3)
    t, d = _fates(wifi, 600.0)
    arrival = t + d
    assert np.all(np.diff(arrival) >= 0)  # no packet overtakes an earlier one
    # the mean's standard error: sigma / sqrt(T / (2 tau)) = 2 ms / sqrt(1500) = 0.05 ms
    assert d.mean() == pytest.approx(0.010, abs=0.0002)
    assert d.std() == pytest.approx(0.002, rel=0.1)  # measured 1.99 ms
    step = 0.002 * math.sqrt(2 * (1 - math.exp(-PERIOD_S / 0.2)))
    assert np.diff(d).std() == pytest.approx(step, rel=0.05)  # measured within 1 %
    _, white = _fates(LinkModel(0.010, 0.002, profile=INDEPENDENT, seed=3), 600.0)
    assert np.diff(white).std() == pytest.approx(0.002 * math.sqrt(2), rel=0.05)
    # the same packets through an in-memory link come out in the order sent
    link = InMemoryLink(LinkModel(0.010, 0.005, profile=WIFI, seed=4))
    for k in range(5000):
        link.send(k * PERIOD_S, k)
    assert link.receive(100.0) == list(range(5000))


def test_wifi_link_loses_in_bursts_at_the_set_share() -> None:
    """1 % loss, 10 min at 500 Hz. The Gilbert-Elliott chain is bad pi = 0.01 / 0.9 of the
    time, leaves a burst at 100 /s and switches at (lambda + mu) = 1 / (0.01 s (1 - pi)); the
    packet after a lost one is bad with q = pi + (1 - pi) exp(-(lambda + mu) 2 ms) = 0.819 and
    lost with 0.9 q, so a run of losses is 1 / (1 - 0.9 q) = 3.80 packets long on average (hand
    calculation); independent losses make runs of 1 / (1 - 0.01) = 1.01."""
    _, d = _fates(LinkModel(0.010, 0.002, loss=0.01, profile=WIFI, seed=7), 600.0)
    lost = np.isnan(d)
    # about 670 bursts of ~4.5 losses: the share's relative standard error is ~5 %
    assert lost.mean() == pytest.approx(0.01, rel=0.2)
    runs = _loss_runs(lost)
    assert runs.mean() == pytest.approx(3.80, rel=0.15)  # ~780 runs: standard error ~4 %
    _, white = _fates(LinkModel(0.010, 0.002, loss=0.01, profile=INDEPENDENT, seed=7), 600.0)
    assert _loss_runs(np.isnan(white)).mean() == pytest.approx(1.01, abs=0.03)
    with pytest.raises(ValueError, match=r"at most 0\.45"):
        LinkModel(loss=0.6, profile=WIFI)


def test_a_stall_holds_every_packet_sent_during_it_until_it_ends() -> None:
    """An injected stall from 1.0 s for 0.2 s: what is sent meanwhile arrives at 1.2 s or later
    (its own delay may end later), in order; before and after, the 10 ms delay alone."""
    t, d = _fates(LinkModel(0.010, 0.0, profile=WIFI), 2.0, stalls=((1.0, 0.2),))
    arrival = t + d
    during = (t >= 1.0) & (t < 1.2)
    assert np.all(arrival[during] >= 1.2 - 1e-12)
    assert np.allclose(arrival[during], np.maximum(1.2, t[during] + 0.010))
    assert np.allclose(d[~during], 0.010)
    assert np.all(np.diff(arrival) >= 0)
    assert window_left_s(1.05, ((1.0, 0.2),)) == pytest.approx(0.15)
    assert window_left_s(1.2, ((1.0, 0.2),)) == 0


def test_random_stalls_come_at_their_rate_with_their_lengths() -> None:
    """6 stalls a minute for 10 min: about 60 (Poisson, sigma 7.7); each 20-300 ms, the mean of
    an exponential of 50 ms clipped to that range being 53.4 ms (hand integral); every packet
    sent during one arrives after its end."""
    model = LinkModel(0.010, 0.002, profile=WIFI, stalls_per_min=6.0, seed=11)
    ch = model.channel()
    t = np.arange(300_000) * PERIOD_S
    arrival = np.array([s + ch.fate(s) for s in t])
    stalls = [(a, b) for a, b in ch.stalls if a < t[-1]]
    assert 60 - 23 <= len(stalls) <= 60 + 23
    lengths = np.array([b - a for a, b in stalls])
    assert lengths.min() >= 0.02 - 1e-12 and lengths.max() <= 0.3 + 1e-12
    assert lengths.mean() == pytest.approx(0.0534, abs=0.02)  # 3.4 standard errors
    for a, b in stalls:
        inside = (t >= a) & (t < b)
        assert np.all(arrival[inside] >= b)
    assert np.all(np.diff(arrival) >= 0)
    again = model.channel()
    assert [s + again.fate(s) for s in t[:20000]] == pytest.approx(arrival[:20000].tolist())
