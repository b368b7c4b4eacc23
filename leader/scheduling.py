"""How the operating system runs the processes of a flight: priority and CPU placement.

Both work where the platform and the user's rights allow them (Linux, raised priorities) and are
skipped silently elsewhere: they improve timing, they are not needed for correctness.
"""

from __future__ import annotations

import contextlib
import os


def raise_priority(pid: int = 0, niceness: int = -10) -> None:
    """Ask the scheduler to run process ``pid`` (0: the caller) first (as an autopilot's rate
    loop is)."""
    with contextlib.suppress(OSError, AttributeError):
        os.setpriority(os.PRIO_PROCESS, pid, niceness)


def pin_process(pid: int, cpus: set[int]) -> None:
    """Restrict process ``pid`` (0: the caller) to ``cpus``: every one of its threads, since the
    affinity of a process id moves only its main thread (a logging process's encoder threads,
    started earlier, would otherwise stay free to run on the control loop's CPU)."""
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setaffinity(pid, cpus)
    tasks = f"/proc/{pid or os.getpid()}/task"
    with contextlib.suppress(OSError, AttributeError):
        for tid in os.listdir(tasks):
            with contextlib.suppress(OSError):
                os.sched_setaffinity(int(tid), cpus)
