"""Allocation benchmark (`mars bench allocation`): medians, a reference solver in the same run.

Timings are medians over many calls on this machine; every figure is printed beside a reference
solver measured in the same run, so the ratio survives a noisy, shared machine.
"""

from __future__ import annotations

import json
import math
import time

import numpy as np
import proxsuite

from flightstack.control.allocation import BalancedAllocator
from flightstack.model.config import GRAVITY_MPS2, MarsConfig, UnitPlacement, load_config
from flightstack.model.geometry import geometry


def grid_config(n_units: int) -> MarsConfig:
    """A near-square grid of hardware units (built directly: more units than MAVLink ids)."""
    cols = math.ceil(math.sqrt(n_units))
    base = load_config("1")
    size = base.unit.size_m
    units = tuple(UnitPlacement((size * (k // cols), size * (k % cols)), k + 1)
                  for k in range(n_units))
    return MarsConfig(f"grid{n_units}", base.unit, units)


def wrench_sequence(cfg: MarsConfig, steps: int) -> np.ndarray:
    """A smooth attainable wrench history: thrust +-20 % about hover, torques a fraction of the
    assembly's capacity, sampled at 500 Hz."""
    geo = geometry(cfg)
    hover = cfg.total_mass_kg * GRAVITY_MPS2
    rel = geo.rotor_rel_m
    roll_cap = 0.15 * float(np.abs(rel[:, 1]).sum()) * cfg.unit.f_max_n / 2
    pitch_cap = 0.15 * float(np.abs(rel[:, 0]).sum()) * cfg.unit.f_max_n / 2
    yaw_cap = 0.15 * geo.n_rotors * cfg.unit.c_z_m * cfg.unit.f_max_n / 2
    t = np.arange(steps) * 0.002
    return np.column_stack([hover * (1 + 0.2 * np.sin(1.3 * t)), roll_cap * np.sin(3.0 * t),
                            pitch_cap * np.cos(2.1 * t), yaw_cap * np.sin(0.7 * t)])


def _variance_qp(G: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> proxsuite.proxqp.dense.QP:
    """The paper's formulation verbatim: min Var(f) = f^T (I/N - 11^T/N^2) f, dense."""
    n = G.shape[1]
    h = 2.0 * (np.eye(n) / n - np.ones((n, n)) / n**2)
    qp = proxsuite.proxqp.dense.QP(n, 4, 0, True)
    qp.settings.eps_abs = 1e-9
    qp.settings.verbose = False
    qp.init(h, np.zeros(n), G, np.zeros(4), None, None, None, lo, hi)
    return qp


def bench_allocation(units: list[int], steps: int = 400) -> list[dict[str, float]]:
    rows = []
    for n in units:
        cfg = grid_config(n)
        geo = geometry(cfg)
        us = wrench_sequence(cfg, steps)
        alloc = BalancedAllocator(geo.G_M, geo.f_min_n, geo.f_max_n)
        alloc.solve(us[0])
        times = []
        for u in us:
            t0 = time.perf_counter()
            res = alloc.solve(u)
            times.append(time.perf_counter() - t0)
            assert res.feasible
        # the reference: proxsuite dense on the plain variance QP, fewer solves when it is slow
        qp = _variance_qp(geo.G_M, geo.f_min_n, geo.f_max_n)
        ref_times = []
        worst_diff = 0.0
        budget_s = 20.0
        spent = 0.0
        for k, u in enumerate(us):
            if k >= 50 or (spent > budget_s and k >= 1):
                break
            t0 = time.perf_counter()
            qp.update(b=u)
            qp.solve()
            dt = time.perf_counter() - t0
            spent += dt
            ref_times.append(dt)
            worst_diff = max(worst_diff, float(np.abs(qp.results.x - alloc.solve(u).f).max()))
        med = float(np.median(times)) * 1e3
        ref = float(np.median(ref_times)) * 1e3
        rows.append({"units": n, "rotors": geo.n_rotors, "median_ms": med,
                     "p99_ms": float(np.percentile(times, 99)) * 1e3,
                     "proxsuite_median_ms": ref, "proxsuite_solves": len(ref_times),
                     "speedup": ref / med, "max_abs_diff_n": worst_diff})
    return rows


def _objective_python_loop(positions: list[list[float]], moments: list[list[float]],
                           points: list[list[float]]) -> float:
    """``objective_field`` written as plain Python loops: the reference of `bench_magnets`."""
    k = 1e-7  # mu0 / (4 pi)
    total = 0.0
    for px, py, pz in points:
        bx = by = bz = 0.0
        for (cx, cy, cz), (dx, dy, dz) in zip(positions, moments, strict=True):
            rx, ry, rz = px - cx, py - cy, pz - cz
            r2 = rx * rx + ry * ry + rz * rz
            r = math.sqrt(r2)
            dot = dx * rx + dy * ry + dz * rz
            r3, r5 = r2 * r, r2 * r2 * r
            bx += k * (3 * rx * dot / r5 - dx / r3)
            by += k * (3 * ry * dot / r5 - dy / r3)
            bz += k * (3 * rz * dot / r5 - dz / r3)
        total += math.sqrt(bx * bx + by * by + bz * bz)
    return total / len(points)


def bench_magnets(layers: int = 7, runs: int = 3, population: int = 192,
                  loop_evals: int = 3) -> dict[str, object]:
    """Objective evaluations per second, vectorised (one matrix product per population) against
    plain Python loops on the same arrangements, and the wall time of whole optimisations."""
    from flightstack.magnets.arrays import (
        Arrangement,
        FieldTable,
        InterfaceGeometry,
        male_slots,
        observation_points,
    )
    from flightstack.magnets.ga import GASettings, optimise

    geom = InterfaceGeometry(layers=layers)
    pts = observation_points(geom)
    rng = np.random.default_rng(0)
    pop = rng.integers(0, 6, size=(population, geom.n_magnets))
    table = FieldTable(geom, pts)
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        values = table.objective(pop)
        times.append(time.perf_counter() - t0)
    vec_rate = population / float(np.median(times))
    pos = male_slots(geom).centres_m.tolist()
    pts_list = pts.tolist()
    loop_times, worst = [], 0.0
    for k in range(loop_evals):
        moments = Arrangement(geom, pop[k]).moments_am2().tolist()
        t0 = time.perf_counter()
        v = _objective_python_loop(pos, moments, pts_list)
        loop_times.append(time.perf_counter() - t0)
        worst = max(worst, abs(v - float(values[k])) / float(values[k]))
    loop_rate = 1.0 / float(np.median(loop_times))
    walls = []
    evaluations = 0
    for seed in range(runs):
        res = optimise(geom, GASettings(seed=seed))
        walls.append(res.wall_s)
        evaluations = res.evaluations
    return {"layers": layers, "magnets": geom.n_magnets, "points": len(pts),
            "vectorised_evals_per_s": vec_rate, "python_loop_evals_per_s": loop_rate,
            "speedup": vec_rate / loop_rate, "max_relative_difference": worst,
            "optimisation_runs": runs, "optimisation_wall_s_median": float(np.median(walls)),
            "optimisation_wall_s": walls, "evaluations_per_optimisation": evaluations}


RECONFIGURE_BUDGET_MS = 50.0  # a new body's controller must be ready within this (docking)


def bench_reconfigure(repeats: int = 15) -> dict[str, object]:
    """A docked body's controller built from the APC pool (`Reconfigurator.build`) against a
    controller built from nothing (`make_flight_controller`, a new APC solver), for the bodies
    of an L of three as it is assembled; medians over ``repeats`` builds each."""
    from flightstack.control.estimation import EstimatorSettings
    from flightstack.control.flight import ControlSpec, make_flight_controller
    from flightstack.control.reconfiguration import Reconfigurator
    from flightstack.model.topology import Dock, Ports, Topology, body_config

    unit = load_config("1").unit
    spec = ControlSpec(estimator=EstimatorSettings())
    ports = Ports(({"right": "male", "front": "male"}, {"left": "female"}, {"back": "female"}))
    t1 = Topology(3).with_dock(Dock(0, "right", 1), ports, unit.size_m)
    t2 = t1.with_dock(Dock(0, "front", 2), ports, unit.size_m)
    cases = [("2 units", t1, (0, 1)), ("L of 3", t2, (0, 1, 2)), ("1 unit", t2, (0,))]
    rc = Reconfigurator(unit, spec, pool_size=1)
    rows = []
    for name, topo, body in cases:
        if name == "1 unit":
            topo, body = Topology(3), (0,)
        pooled, fresh = [], []
        for _ in range(repeats):
            flight = rc.build(topo, body)
            pooled.append(flight.build_ms)
            rc.release(flight)
        for _ in range(max(3, repeats // 5)):
            t0 = time.perf_counter()
            make_flight_controller(body_config(unit, topo, body), spec)
            fresh.append((time.perf_counter() - t0) * 1e3)
        p, f = float(np.median(pooled)), float(np.median(fresh))
        rows.append({"body": name, "pooled_ms_median": p, "fresh_ms_median": f,
                     "speedup": f / p, "within_budget": p <= RECONFIGURE_BUDGET_MS})
    return {"budget_ms": RECONFIGURE_BUDGET_MS, "repeats": repeats, "rows": rows}


def bench_fly(config: str, duration_s: float, extra: list[str] | None = None
              ) -> dict[str, object]:
    """One short real-time ``mars fly CONFIG`` as a user runs it (its own processes): where the
    machine went (each process's share of a core over the tracking window, from the operating
    system), the periods the leader missed and the truth's tracking, beside the budgets."""
    import os
    import subprocess
    import sys

    from flightstack.runtime.cpu_usage import BUDGETS_2X1, TOTAL_BUDGET_2X2

    cmd = [sys.executable, "-m", "flightstack.cli", "fly", config, "--duration",
           f"{duration_s:g}", "--json", *(extra or [])]
    done = subprocess.run(cmd, capture_output=True, text=True, env=os.environ.copy(),
                          timeout=600 + 10 * duration_s)
    lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
    if not lines:
        raise RuntimeError(f"mars fly {config} printed no summary (exit {done.returncode}):\n"
                           f"{done.stderr[-2000:]}")
    s = json.loads(lines[-1])
    truth = s.get("truth") or {}
    return {"config": config, "duration_s": duration_s, "exit": done.returncode,
            "outcome": s.get("outcome"), "cpu_cores": s.get("cpu_cores", {}),
            "cpu_window": s.get("cpu_window"), "cpu_window_s": s.get("cpu_window_s"),
            "deadline_misses": s.get("deadline_misses"),
            "deadline_miss_pct": s.get("deadline_miss_pct"),
            "truth_mean_position_error_m": truth.get("mean_position_error_m"),
            "budgets_2x1": BUDGETS_2X1, "total_budget_2x2": TOTAL_BUDGET_2X2}
