"""Where a flight's CPU goes: each process's share of one core over a window of the flight,
measured from the operating system (user plus system time of all the process's threads, through
psutil), not estimated by the processes themselves.

`CpuMeter` samples the cumulative CPU time of named processes (and of the processes they start:
the leader's logging process) at the caller's pace; `cores_over` turns two points of those
cumulative curves into shares of a core. The window's ends are interpolated between samples, so a
sample every 0.2 s puts the share of a 20 s window within a percent of it.
"""

from __future__ import annotations

import bisect
import contextlib
import time
from dataclasses import dataclass, field

import psutil

TOTAL = "total"  # the key of the whole flight's share in `cores_over`'s answer
# each process's budget, share of one core, in a real-time flight of the default 2x1
# (docs/real-time.md): the leader would have a core of its own on hardware and the followers a
# computer each; here they share two cores and leave one for a lab's own tools
BUDGETS_2X1 = {"leader": 0.25, "simulator": 0.20, "follower": 0.06, "logger": 0.05,
               TOTAL: 0.7}
TOTAL_BUDGET_2X2 = 1.0


@dataclass(frozen=True)
class CpuSample:
    """Cumulative CPU seconds (user + system) of each watched process at monotonic ``wall_s``."""

    wall_s: float
    cpu_s: dict[str, float]


def _cpu_seconds(proc: psutil.Process) -> float:
    t = proc.cpu_times()
    return t.user + t.system


@dataclass
class CpuMeter:
    """Watches processes by name; each `sample` reads their CPU times and those of the
    processes they started: a multiprocessing worker (the leader's Rerun logger) under the name
    given to `watch`, any other child under ``<name>_helpers``. A process that has ended keeps
    its last reading."""

    samples: list[CpuSample] = field(default_factory=list)
    _procs: dict[str, tuple[psutil.Process, str]] = field(default_factory=dict)
    _children: dict[int, tuple[psutil.Process, str]] = field(default_factory=dict)
    _last: dict[str, float] = field(default_factory=dict)  # process name -> CPU s
    _child_last: dict[int, float] = field(default_factory=dict)  # child pid -> CPU s
    _own: tuple[psutil.Process, str] | None = None  # the measuring process itself
    # children are looked for this often (s): finding them reads every process of the system,
    # the dearest part of a sample by far
    discover_every_s: float = 1.0
    _discovered_s: float = -1e9

    def watch_own(self, name: str) -> None:
        """Count this process too, as ``name``, without its children (they are watched by
        name): the launcher's own share of the flight."""
        self._own = (psutil.Process(), name)

    def watch(self, name: str, pid: int, worker_name: str | None = None) -> None:
        """Watch process ``pid`` as ``name``; its multiprocessing worker as ``worker_name``
        (default ``<name>_worker``)."""
        with contextlib.suppress(psutil.Error):  # ended before it could be watched: it
            # costs nothing from here
            self._procs[name] = (psutil.Process(pid), worker_name or f"{name}_worker")

    def _child_role(self, child: psutil.Process, name: str, worker_name: str) -> str:
        known = self._children.get(child.pid)
        if known is None:
            worker = any("multiprocessing.spawn" in a for a in child.cmdline())
            known = self._children[child.pid] = (child, worker_name if worker
                                                 else f"{name}_helpers")
        return known[1]

    def sample(self, wall_s: float | None = None) -> CpuSample:
        """Read every watched process and its children."""
        now = time.monotonic() if wall_s is None else wall_s
        cpu = dict(self._last)
        discover = now - self._discovered_s >= self.discover_every_s
        if discover:
            self._discovered_s = now
        for name, (proc, worker_name) in self._procs.items():
            try:
                cpu[name] = _cpu_seconds(proc)
                for child in proc.children(recursive=True) if discover else ():
                    self._child_role(child, name, worker_name)
            except psutil.Error:
                continue
        if self._own is not None:
            cpu[self._own[1]] = _cpu_seconds(self._own[0])
        for pid, (child, _) in self._children.items():
            with contextlib.suppress(psutil.Error):
                self._child_last[pid] = _cpu_seconds(child)
        for _, role in self._children.values():
            cpu[role] = 0.0
        for pid, (_, role) in self._children.items():
            cpu[role] += self._child_last.get(pid, 0.0)
        self._last = cpu
        s = CpuSample(now, cpu)
        self.samples.append(s)
        return s


def cores_over(samples: list[CpuSample], t0_s: float, t1_s: float) -> dict[str, float]:
    """Each process's share of one core between monotonic times ``t0_s`` and ``t1_s`` (its
    cumulative CPU time interpolated at both ends), and their sum under `TOTAL`. Processes with
    no sample in reach of the window are left out; an empty dict when the window is empty or
    not covered by the samples."""
    if t1_s <= t0_s or len(samples) < 2:
        return {}
    walls = [s.wall_s for s in samples]
    if t0_s < walls[0] or t1_s > walls[-1]:
        return {}
    names = sorted({n for s in samples for n in s.cpu_s})
    out: dict[str, float] = {}
    for name in names:
        at = []
        for t in (t0_s, t1_s):
            k = min(max(bisect.bisect_left(walls, t), 1), len(walls) - 1)
            a, b = samples[k - 1], samples[k]
            if name not in a.cpu_s or name not in b.cpu_s:
                break
            f = (t - a.wall_s) / (b.wall_s - a.wall_s) if b.wall_s > a.wall_s else 1.0
            at.append(a.cpu_s[name] + f * (b.cpu_s[name] - a.cpu_s[name]))
        if len(at) == 2:
            out[name] = max(0.0, (at[1] - at[0]) / (t1_s - t0_s))
    if out:
        out[TOTAL] = sum(out.values())
    return out


def cpu_line(cores: dict[str, float], n_cpus: int) -> str:
    """The summary's line: each process's share of a core (followers as a range) and the
    whole flight's share of the machine."""
    followers = [v for k, v in cores.items() if k.startswith("follower") and k[8:].isdigit()]
    parts = []
    for name, label in (("leader", "leader"), ("logger", "its logger"),
                        ("standby", "standby"), ("simulator", "simulator"),
                        ("launcher", "mars fly itself")):
        if name in cores:
            parts.append(f"{label} {cores[name]:.2f}")
    if followers:
        lo, hi = min(followers), max(followers)
        each = f"{lo:.2f}" if round(lo, 2) == round(hi, 2) else f"{lo:.2f}-{hi:.2f}"
        parts.append(f"follower{'s' if len(followers) > 1 else ''} {each}"
                     f"{' each' if len(followers) > 1 else ''}")
    return (f"{', '.join(parts)}; the flight {cores.get(TOTAL, 0.0):.2f} of {n_cpus} "
            f"core{'s' if n_cpus != 1 else ''}")
