"""How the operating system runs the processes of a flight: priority and CPU placement.

Real time is what a flight stack on Linux asks for (PX4 on a companion runs its loops
``SCHED_FIFO``): a loop in the real-time class runs as soon as it wakes, whatever else the
computer does, and the kernel still keeps 5 % of every second for the rest (RT throttling). Where
the user may not (``ulimit -r`` is 0), the loop gets a raised niceness instead. Both, and CPU
placement, work where the platform and the user's rights allow them (Linux) and are skipped
silently elsewhere: they improve timing, they are not needed for correctness.
"""

from __future__ import annotations

import contextlib
import os


def set_priority(pid: int = 0, niceness: int = -10) -> None:
    """Set the niceness of process ``pid`` (0: the caller) and all its threads: negative runs
    it first (as an autopilot's rate loop is), 19 only when nothing else wants the CPU. On Linux
    a thread's niceness is its own, so each thread is set."""
    with contextlib.suppress(OSError, AttributeError):
        os.setpriority(os.PRIO_PROCESS, pid, niceness)
    tasks = f"/proc/{pid or os.getpid()}/task"
    with contextlib.suppress(OSError, AttributeError):
        for tid in os.listdir(tasks):
            with contextlib.suppress(OSError):
                os.setpriority(os.PRIO_PROCESS, int(tid), niceness)


# real-time priorities of a flight on one computer: the leader's control loop first, then the
# simulated world (it has no slack), then the followers (they have a period of it)
LEADER_RT = 50
SIM_RT = 45
FOLLOWER_RT = 40
SIM_NICENESS = -5  # without real-time rights: the simulator before the followers (leader -10)
# how soon a Python thread holding the interpreter lock hands it to a waiting one (Python's own
# default is 5 ms: a whole control period and more)
GIL_SWITCH_S = 0.0005


def set_realtime(priority: int, pid: int = 0, fallback_niceness: int = -10) -> str:
    """Put the thread ``pid`` (0: the calling thread; a process id: its main thread) in the
    ``SCHED_FIFO`` class at ``priority``; where that is not allowed, set its niceness to
    ``fallback_niceness``. Returns what was done ("fifo N", "nice N" or "default")."""
    try:
        os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(priority))
        return f"fifo {priority}"
    except (OSError, AttributeError):
        pass
    try:
        os.setpriority(os.PRIO_PROCESS, pid, fallback_niceness)
        return f"nice {fallback_niceness}"
    except (OSError, AttributeError):
        return "default"


def set_helper(pid: int = 0) -> str:
    """Thread ``pid`` (0: the caller), a helper of the leader's control loop (a controller build,
    the log queue's feeder), just below the loop: ``SCHED_FIFO`` at ``LEADER_RT - 1``. It runs
    only while the loop waits, and when it holds the interpreter lock the loop wants, nothing
    but the loop comes before it, so it hands the lock over within a switch interval. (At the
    lowest priority, a real-time follower on the same CPU could keep it from running while it
    holds the lock, and stall the loop behind it: a priority inversion.)"""
    return set_realtime(LEADER_RT - 1, pid, fallback_niceness=-9)


def set_helpers(pid: int = 0) -> None:
    """Every thread of process ``pid`` (0: this one) but the calling thread to `set_helper`."""
    own = os.getpid() if pid == 0 else pid
    with contextlib.suppress(OSError):
        me = int(os.readlink("/proc/thread-self").rsplit("/", 1)[1])  # the caller's thread id
        for tid in os.listdir(f"/proc/{own}/task"):
            if int(tid) != me:
                set_helper(int(tid))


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


LOGGER_NICENESS = 19  # a logging process runs only when the control loop does not


def pin_loop(cpu: int, logger_pid: int | None) -> None:
    """The calling control loop runs on ``cpu``; its logging process (if any) shares that CPU at
    the lowest priority (it works in bursts of samples and never holds up a period: the
    scheduler runs the control loop first whenever it wakes). The flight's other processes keep
    the other CPUs."""
    pin_process(0, {cpu})
    if logger_pid is not None:
        pin_process(logger_pid, {cpu})
        set_priority(logger_pid, LOGGER_NICENESS)
