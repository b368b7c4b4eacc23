"""Flying a campaign's runs on dask.distributed and keeping their results.

Each run is a task (`fly_run`) on a Dask worker: a `LocalCluster` of ``workers`` single-threaded
processes when no scheduler address is given, else whatever cluster the address names (its
workers need this package installed). Rows stream to ``results.csv`` as runs finish, flushed one
by one, so a campaign that dies loses nothing finished; a rerun into the same folder flies only
the seeds missing there. A crash's recording comes back with its result (the bytes, so workers
need no shared disk); the worst run is flown again at the end, with its recording.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flightstack.control.chatter import STEADY_AFTER_S, command_chatter
from sim_bridge.campaign.spec import CampaignError, CampaignSpec
from sim_bridge.run_options import RunOptions

RECORDING_RATE_HZ = 500.0  # crashes and the worst run are recorded at the control rate
# what a run yields, in CSV order after the seed and the sampled dimensions
METRICS = ("status", "mean_position_error_m", "max_position_error_m", "max_tilt_deg",
           "max_attitude_error_deg", "command_chatter_rms_n", "command_jump_max_n", "crashed",
           "crash_reason", "sim_s", "wall_s",
           "rotor_failures", "first_detection_s", "landing_required_at_s", "error", "outcome")
# what must be equal when a run is flown again (everything but timings)
DETERMINISTIC = ("status", "mean_position_error_m", "max_position_error_m", "max_tilt_deg",
                 "max_attitude_error_deg", "command_chatter_rms_n", "command_jump_max_n",
                 "crashed", "crash_reason", "sim_s",
                 "rotor_failures", "first_detection_s", "landing_required_at_s", "outcome")
# a run flown to its end, crashed, landed by a failsafe (the leader's: motion capture lost, too
# little headroom after a rotor failure), or one that raised
STATUS_OK, STATUS_CRASHED, STATUS_LANDED, STATUS_ERROR = "ok", "crashed", "landed", "error"
# A run flown twice in one process gives the same bits; in two processes its figures agree to
# about 1e-11 relative (small matrix products in numpy/OpenBLAS round differently from one
# process to the next), so a second flight "reproduces" a run to this relative tolerance.
REPRODUCE_REL = 1e-9


@dataclass
class RunOutcome:
    """What one task sends back: its row, and a recording when asked for or crashed."""

    row: dict[str, object]
    recording: bytes | None = None


def fly_run(opts: RunOptions, record: bool = False) -> RunOutcome:
    """Fly one run in this process (a Dask task). An exception becomes a row with status
    ``error``, so one broken run does not end the campaign."""
    from sim_bridge.closed_loop import run
    from sim_bridge.run_options import load_spec

    row: dict[str, object] = {"seed": opts.seed}
    try:
        spec = load_spec(opts)
        result = run(spec)
    except Exception as exc:  # reported per run; the campaign goes on
        row.update(status=STATUS_ERROR, error=f"{type(exc).__name__}: {exc}")
        return RunOutcome(row)
    q = result.states[:, 3:7]
    tilt = np.degrees(np.arccos(np.clip(1 - 2 * (q[:, 1] ** 2 + q[:, 2] ** 2), -1, 1)))
    failures = result.rotor_failures
    row.update(
        status=STATUS_CRASHED if result.crashed else
        STATUS_OK if result.outcome == "completed" else STATUS_LANDED,
        mean_position_error_m=float(result.position_error.mean()),
        max_position_error_m=float(result.position_error.max()),
        max_tilt_deg=float(tilt.max()),
        max_attitude_error_deg=float(result.attitude_error_deg.max()),
        **command_chatter(result.forces, result.t >= STEADY_AFTER_S).as_dict(),
        crashed=result.crashed, crash_reason=result.crash_reason,
        sim_s=float(result.t[-1]), wall_s=result.wall_s,
        rotor_failures=len(failures),
        first_detection_s=min((f["time_s"] for f in failures), default=None),
        landing_required_at_s=result.landing_required_at_s, error="", outcome=result.outcome)
    recording = None
    if record or result.crashed:
        from sim_bridge.experiments.recording import write_recording

        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "run.rrd"
            write_recording(path, spec.config, result, RECORDING_RATE_HZ)
            recording = path.read_bytes()
    return RunOutcome(row, recording)


class ResultStore:
    """``results.csv`` and ``campaign.json`` in the campaign's folder."""

    def __init__(self, folder: Path, spec: CampaignSpec) -> None:
        self.folder = folder
        self.spec = spec
        self.columns = ["seed", *spec.dimensions, *METRICS, "command"]
        self.csv = folder / "results.csv"
        self.meta = folder / "campaign.json"
        self.recordings = folder / "recordings"

    def open(self) -> dict[int, dict[str, object]]:
        """Create the folder or check it holds this campaign; the finished rows by seed."""
        self.folder.mkdir(parents=True, exist_ok=True)
        if self.meta.exists():
            meta = json.loads(self.meta.read_text())
            if meta.get("digest") != self.spec.digest or meta.get("columns") != self.columns:
                raise CampaignError(f"--out {self.folder}: holds results of another campaign "
                                    f"({meta.get('name')!r}, digest {meta.get('digest')}); "
                                    "choose another folder or delete it")
        else:
            self.meta.write_text(json.dumps({"name": self.spec.name, "digest": self.spec.digest,
                                             "source": self.spec.source,
                                             "columns": self.columns}, indent=1))
        rows = self._read()
        with self.csv.open("w", newline="") as fh:  # rewritten: a torn last line is dropped
            writer = csv.DictWriter(fh, self.columns)
            writer.writeheader()
            for row in rows.values():
                writer.writerow(_cells(row))
        return rows

    def _read(self) -> dict[int, dict[str, object]]:
        if not self.csv.exists():
            return {}
        rows: dict[int, dict[str, object]] = {}
        with self.csv.open(newline="") as fh:
            reader = csv.DictReader(fh)
            if reader.fieldnames != self.columns:
                return {}
            for raw in reader:
                if None in raw or any(v is None for v in raw.values()):
                    continue  # torn
                try:
                    row = parse_row(raw)
                except ValueError:
                    continue
                rows[int(row["seed"])] = row  # type: ignore[call-overload]
        return rows

    def append(self, row: dict[str, object]) -> None:
        with self.csv.open("a", newline="") as fh:
            csv.DictWriter(fh, self.columns).writerow(_cells(row))
            fh.flush()

    def keep_recording(self, name: str, data: bytes) -> Path:
        self.recordings.mkdir(exist_ok=True)
        path = self.recordings / name
        path.write_bytes(data)
        return path


def _cells(row: dict[str, object]) -> dict[str, str]:
    out = {}
    for key, value in row.items():
        if value is None:
            out[key] = ""
        elif isinstance(value, float):
            out[key] = repr(value)
        else:
            out[key] = str(value)
    return out


_INTS = {"seed", "rotor_failures", "fault_unit", "fault_motor"}
_TEXT = {"status", "crash_reason", "error", "outcome", "command", "fault", "config", "trajectory",
         "controller", "allocation", "model", "profile", "state", "believe"}


def parse_row(raw: dict[str, str]) -> dict[str, object]:
    """A CSV row back into values (ValueError when it is not one of ours)."""
    row: dict[str, object] = {}
    for key, text in raw.items():
        if key in _TEXT:
            row[key] = text
        elif key == "crashed":
            if text not in ("True", "False", ""):
                raise ValueError(text)
            row[key] = text == "True" if text else None
        elif text == "":
            row[key] = None
        elif key in _INTS:
            row[key] = int(text)
        else:
            row[key] = float(text)
    if row.get("status") not in (STATUS_OK, STATUS_CRASHED, STATUS_LANDED, STATUS_ERROR):
        raise ValueError("status")
    return row


@dataclass
class CampaignRun:
    """A finished invocation: every row of the requested seeds, and how they were flown."""

    spec: CampaignSpec
    folder: Path
    rows: list[dict[str, object]]
    skipped: int  # finished before this invocation
    flown: int
    wall_s: float
    scheduler: str
    workers: int
    recordings: dict[int, Path] = field(default_factory=dict)  # crashes' recordings by seed
    worst: dict[str, object] | None = None  # the worst run flown again: seed, path, reproduced


@dataclass(frozen=True)
class ClusterChoice:
    """Where runs go: a scheduler's address, or a local cluster of ``workers`` processes."""

    address: str | None = None
    workers: int = 2


def connect(choice: ClusterChoice):
    """A Dask client (and the local cluster it owns, or None)."""
    from dask.distributed import Client, LocalCluster

    if choice.address:
        try:
            client = Client(choice.address, timeout="20s")
        except OSError as exc:
            raise ConnectionError(f"--scheduler {choice.address}: {exc}") from None
        try:
            client.wait_for_workers(1, timeout=60)
        except TimeoutError:
            client.close()
            raise ConnectionError(f"--scheduler {choice.address}: no worker joined within 60 s"
                                  ) from None
        return client, None
    cluster = LocalCluster(n_workers=choice.workers, threads_per_worker=1, processes=True,
                           dashboard_address=None, silence_logs=logging.ERROR)
    return Client(cluster), cluster


def run_campaign(spec: CampaignSpec, runs: int, out: Path, choice: ClusterChoice,
                 progress: Callable[[int, int, int], None] | None = None,
                 record_worst: bool = True) -> CampaignRun:
    """Fly the seeds of ``runs`` runs not yet in ``out``; ``progress(done, total, crashes)``."""
    from dask.distributed import as_completed

    store = ResultStore(out, spec)
    seeds = spec.seeds(runs)
    options = {seed: spec.options(seed) for seed in seeds}
    done = store.open()
    todo = [s for s in seeds if s not in done]
    skipped = len(seeds) - len(todo)
    t0 = time.monotonic()
    recordings = {s: p for s in seeds
                  if (p := store.recordings / f"crash-seed-{s}.rrd").exists()}
    client, cluster = connect(choice)
    try:
        address = str(client.scheduler.address)
        n_workers = len(client.scheduler_info().get("workers", {}))
        crashes = sum(1 for s in seeds if s in done and done[s]["status"] == STATUS_CRASHED)
        if progress:
            progress(skipped, len(seeds), crashes)
        futures = [client.submit(fly_run, options[s], False, key=_key(spec, s), pure=False)
                   for s in todo]
        finished = skipped
        for future in as_completed(futures):
            outcome: RunOutcome = future.result()
            seed = int(outcome.row["seed"])  # type: ignore[call-overload]
            row = _full_row(spec, options[seed], outcome.row)
            store.append(row)
            done[seed] = row
            if outcome.recording is not None:
                recordings[seed] = store.keep_recording(f"crash-seed-{seed}.rrd",
                                                        outcome.recording)
            crashes += row["status"] == STATUS_CRASHED
            finished += 1
            if progress:
                progress(finished, len(seeds), crashes)
            future.release()
        rows = [done[s] for s in seeds]
        worst = _record_worst(client, spec, options, rows, store) if record_worst else None
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return CampaignRun(spec, out, rows, skipped, len(todo), time.monotonic() - t0, address,
                       n_workers, recordings, worst)


def _key(spec: CampaignSpec, seed: int) -> str:
    return f"mars-{spec.name}-{spec.digest[:8]}-seed-{seed}"


def _full_row(spec: CampaignSpec, opts: RunOptions, row: dict[str, object]
              ) -> dict[str, object]:
    """The task's row with the sampled values and the command line."""
    drawn = spec.draw(opts.seed)
    out: dict[str, object] = {"seed": opts.seed, **{d: drawn[d] for d in spec.dimensions}}
    out.update({m: row.get(m) for m in METRICS})
    out["command"] = opts.command_line()
    return out


def worst_row(rows: list[dict[str, object]]) -> dict[str, object] | None:
    """The completed run with the largest mean position error."""
    ok = [r for r in rows if r["status"] == STATUS_OK]
    return max(ok, key=lambda r: float(r["mean_position_error_m"]),  # type: ignore[arg-type]
               default=None)


def _record_worst(client, spec: CampaignSpec, options: dict[int, RunOptions],
                  rows: list[dict[str, object]], store: ResultStore) -> dict[str, object] | None:
    """Fly the worst run again with its recording (unless it is kept already), and check the
    second flight gives the same figures."""
    row = worst_row(rows)
    if row is None:
        return None
    seed = int(row["seed"])  # type: ignore[call-overload]
    path = store.recordings / f"worst-seed-{seed}.rrd"
    if store.recordings.exists():
        for old in store.recordings.glob("worst-seed-*.rrd"):
            if old != path:
                old.unlink()
    if path.exists():
        return {"seed": seed, "recording": str(path), "reproduced": None}
    outcome: RunOutcome = client.submit(fly_run, options[seed], True, pure=False,
                                        key=_key(spec, seed) + "-recorded").result()
    again = _full_row(spec, options[seed], outcome.row)
    reproduced = same_result(again, row)
    if outcome.recording is not None:
        store.keep_recording(path.name, outcome.recording)
    return {"seed": seed, "recording": str(path), "reproduced": reproduced}


def same_result(a: dict[str, object], b: dict[str, object]) -> bool:
    """Two flights of one run agree: outcome, crash reason and detections exactly, figures to
    ``REPRODUCE_REL`` (see there)."""
    for key in DETERMINISTIC:
        x, y = a.get(key), b.get(key)
        if isinstance(x, float) and isinstance(y, float):
            if not math.isclose(x, y, rel_tol=REPRODUCE_REL, abs_tol=1e-12):
                return False
        elif x != y:
            return False
    return True
