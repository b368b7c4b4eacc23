"""Child processes that never outlive the command that started them.

Two ways a command ends without running its clean-up: SIGTERM (Python's default is to die on
the spot, ``finally`` blocks unrun) and SIGKILL (nothing runs). `terminated_as_interrupt` turns
the first into a ``KeyboardInterrupt``, so the clean-up runs as it does for Ctrl-C;
`dies_with_parent` covers the second on Linux: the kernel signals the child itself when the
process that started it ends (``PR_SET_PDEATHSIG``).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import os
import signal
import sys
from collections.abc import Callable, Iterator

_PR_SET_PDEATHSIG = 1


@contextlib.contextmanager
def terminated_as_interrupt() -> Iterator[None]:
    """Within the block, SIGTERM raises ``KeyboardInterrupt`` (the clean-up runs); the
    previous handler afterwards."""

    def interrupt(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def dies_with_parent(sig: int = signal.SIGTERM) -> Callable[[], None] | None:
    """A ``preexec_fn`` for `subprocess.Popen` that has the kernel send ``sig`` to the child
    when its parent ends, however it ends (Linux); None where that is not available. The
    parent must start the child from the thread that lives as long as it (the main thread):
    the signal follows the thread that started it."""
    if not sys.platform.startswith("linux"):
        return None
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    libc = ctypes.CDLL(name, use_errno=True)
    parent = os.getpid()

    def arm() -> None:
        libc.prctl(_PR_SET_PDEATHSIG, sig, 0, 0, 0)
        if os.getppid() != parent:  # the parent ended before the signal was armed
            os._exit(1)

    return arm
