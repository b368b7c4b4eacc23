"""`mars bench campaign`: campaign throughput on Dask against a plain process pool, measured in
the same run: runs per minute with 1 and 2 workers, and the scheduler's overhead per run.

Every batch flies the same short runs (a seeded 2x1 hover) in fresh worker processes; the pool
or cluster is started before the clock runs (its start-up is reported apart), so a batch's time
is the runs plus the engine's own cost of handing them out and bringing results back.
"""

from __future__ import annotations

import statistics
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context

from sim_bridge.campaign.runner import ClusterChoice, connect, fly_run
from sim_bridge.run_options import RunOptions


@dataclass(frozen=True)
class BenchSettings:
    runs: int = 8  # flights per batch
    seconds: float = 2.0  # simulated seconds per flight
    repeats: int = 3  # batches per engine and worker count (medians quoted)
    workers: tuple[int, ...] = (1, 2)


def _runs(s: BenchSettings) -> list[RunOptions]:
    return [RunOptions("2x1", trajectory="hover", duration=s.seconds, seed=k, mismatch=1.0)
            for k in range(s.runs)]


def _pool_batch(workers: int, runs: list[RunOptions]) -> tuple[float, float]:
    t0 = time.perf_counter()
    with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool:
        list(pool.map(_noop, range(workers)))  # the processes are up (as a cluster's are)
        t1 = time.perf_counter()
        list(pool.map(fly_run, runs))
        t2 = time.perf_counter()
    return t1 - t0, t2 - t1


def _dask_batch(workers: int, runs: list[RunOptions]) -> tuple[float, float]:
    t0 = time.perf_counter()
    client, cluster = connect(ClusterChoice(None, workers))
    try:
        client.wait_for_workers(workers, timeout=60)
        t1 = time.perf_counter()
        futures = [client.submit(fly_run, r, False, pure=False) for r in runs]
        client.gather(futures)
        t2 = time.perf_counter()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return t1 - t0, t2 - t1


def _noop(_: int) -> None:
    return None


def bench(s: BenchSettings) -> dict[str, object]:
    runs = _runs(s)
    out: dict[str, object] = {"runs_per_batch": s.runs, "simulated_s_per_run": s.seconds,
                              "repeats": s.repeats, "cases": []}
    medians: dict[tuple[str, int], float] = {}
    for workers in s.workers:
        for engine, batch in (("process pool", _pool_batch), ("dask", _dask_batch)):
            starts, walls = [], []
            for _ in range(s.repeats):
                start, wall = batch(workers, runs)
                starts.append(start)
                walls.append(wall)
            wall = statistics.median(walls)
            medians[(engine, workers)] = wall
            out["cases"].append({  # type: ignore[attr-defined]
                "engine": engine, "workers": workers, "batch_wall_s_median": wall,
                "runs_per_minute": 60.0 * s.runs / wall,
                "startup_s_median": statistics.median(starts), "batch_walls_s": walls})
    out["dask_overhead_s_per_run"] = {
        str(w): (medians[("dask", w)] - medians[("process pool", w)]) / s.runs
        for w in s.workers}
    if 1 in s.workers and 2 in s.workers:
        out["dask_speedup_2_over_1"] = medians[("dask", 1)] / medians[("dask", 2)]
    return out


def print_bench(r: dict[str, object]) -> None:
    print(f"campaign throughput: {r['runs_per_batch']} runs of {r['simulated_s_per_run']:g} s "
          f"(2x1 hover) per batch, median of {r['repeats']} batches")
    print(f"{'engine':<14}{'workers':>8}{'batch s':>10}{'runs/min':>10}{'start-up s':>12}")
    for c in r["cases"]:  # type: ignore[attr-defined]
        print(f"{c['engine']:<14}{c['workers']:>8}{c['batch_wall_s_median']:>10.2f}"
              f"{c['runs_per_minute']:>10.1f}{c['startup_s_median']:>12.2f}")
    for w, o in r["dask_overhead_s_per_run"].items():  # type: ignore[attr-defined]
        print(f"dask overhead against the pool, {w} worker(s): {1e3 * o:+.0f} ms per run")
    if "dask_speedup_2_over_1" in r:
        print(f"dask, 2 workers over 1: {r['dask_speedup_2_over_1']:.2f}x")
