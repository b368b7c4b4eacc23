"""Where a result came from: the code's commit (and whether the tree had changes beside it),
the day and the machine, so that a table can say what made it."""

from __future__ import annotations

import os
import platform
import subprocess
import time
from dataclasses import asdict, dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]  # sim_bridge/experiments/ -> the checkout


@dataclass(frozen=True)
class Provenance:
    commit: str  # the short hash, "unknown" outside a git checkout
    modified: bool  # tracked files differed from the commit
    date: str  # UTC, YYYY-MM-DD
    machine: str  # CPU model and count

    def text(self) -> str:
        change = " with uncommitted changes" if self.modified else ""
        return f"commit {self.commit}{change}, {self.date}, {self.machine}"

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


def _git(*args: str) -> str | None:
    try:
        r = subprocess.run(["git", "-C", str(REPO), *args], capture_output=True, text=True,
                           timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return r.stdout.strip() if r.returncode == 0 else None


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def provenance() -> Provenance:
    """This checkout's commit and state, today, this machine."""
    commit = _git("rev-parse", "--short=12", "HEAD") or "unknown"
    status = _git("status", "--porcelain", "--untracked-files=no")
    return Provenance(commit, bool(status), time.strftime("%Y-%m-%d", time.gmtime()),
                      f"{_cpu_model()}, {os.cpu_count()} cores")
