"""The leader's flight log in a process of its own, fed through a queue, so that writing the
Rerun recording never stalls the control loop."""

from __future__ import annotations

from pathlib import Path

from flightstack.model.config import MarsConfig
from flightstack.records.flight_log import FlightLog


class FlightLogWorker:
    """A `FlightLog` in its own process, fed through a queue: logging never stalls the loop.

    ``call(name, *args)`` forwards to the `FlightLog` method of that name; ``close()`` drains
    the queue, closes the file and joins the process.
    """

    def __init__(self, path: str | Path, cfg: MarsConfig, recording_id: str) -> None:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        self._queue = ctx.Queue(maxsize=10_000)
        self._proc = ctx.Process(target=_log_worker, args=(str(path), cfg, recording_id,
                                                           self._queue), daemon=True)
        self._proc.start()
        # the queue's feeder thread starts with the first message: now, so that it does not
        # inherit the real-time class the control loop takes later
        self._queue.put(("__start__", ()))
        self.dropped = 0

    @property
    def pid(self) -> int:
        return int(self._proc.pid or 0)

    def call(self, name: str, *args) -> None:
        import queue

        try:
            self._queue.put_nowait((name, args))
        except queue.Full:
            self.dropped += 1

    def close(self, timeout_s: float = 20.0) -> None:
        self._queue.put(("__close__", ()))
        self._proc.join(timeout_s)
        if self._proc.is_alive():
            self._proc.terminate()


def _log_worker(path: str, cfg: MarsConfig, recording_id: str, q) -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when logging ends
    log = FlightLog(path, cfg, recording_id)
    log.static_scene()
    last_flush = 0
    count = 0
    while True:
        name, args = q.get()
        if name == "__close__":
            break
        if name == "__start__":
            continue
        getattr(log, name)(*args)
        count += 1
        if count - last_flush >= 200:  # keep the file current for a killed run
            log.flush()
            last_flush = count
    log.close()
