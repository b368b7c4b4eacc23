"""APC benchmark (`mars bench apc`): step times in the closed loop against IPOPT on the same
problems, measured in the same run so that the ratio survives a noisy, shared machine."""

from __future__ import annotations

import time

import numpy as np

from flightstack.control.apc import FullNLP
from flightstack.control.controllers import model_params
from flightstack.control.flight import make_flight_controller
from flightstack.mission.trajectories import Circle
from flightstack.model.abstraction import equal_arm
from flightstack.model.config import load_config
from sim_bridge.closed_loop import RunSpec, run


def bench_apc(laps: float = 1.0, ipopt_samples: int = 15) -> dict[str, float]:
    """APC step times over a 2x1 circle in the in-process loop, and IPOPT on the same problems."""
    cfg = load_config("2x1")
    spec = RunSpec(cfg, Circle([0.0, 0.0, -1.5], 1.5, 1.0, laps))
    vq = equal_arm(cfg)
    fc = make_flight_controller(cfg, spec.control, vq)
    apc = fc.controller.apc
    apc.record_every = 37
    est = fc.estimator
    if est is not None:
        est.record_times = True
    result = run(spec, fc)
    step_times = apc.stats.solve_times_s
    samples = apc.stats.samples
    settings = apc.s
    nlp = FullNLP(model_params(vq, cfg.unit.motor_tau_s), settings)
    picks = samples[:: max(1, len(samples) // ipopt_samples)][:ipopt_samples]
    ipopt_times = []
    for x0, refs in picks:
        t0 = time.perf_counter()
        nlp.solve(x0, refs)
        ipopt_times.append(time.perf_counter() - t0)
    med = float(np.median(step_times)) * 1e3
    return {"horizon": settings.horizon, "node_dt_s": settings.dt_s, "steps": len(step_times),
            "median_ms": med, "p99_ms": float(np.percentile(step_times, 99)) * 1e3,
            "ipopt_median_ms": float(np.median(ipopt_times)) * 1e3,
            "ipopt_solves": len(ipopt_times),
            "speedup_vs_ipopt": float(np.median(ipopt_times)) * 1e3 / med,
            "flight_mean_position_error_m": float(result.position_error.mean()),
            "profile": result.profile,
            "estimator_median_ms": float(np.median(est.update_times_s)) * 1e3 if est else 0.0,
            "estimator_p99_ms": float(np.percentile(est.update_times_s, 99)) * 1e3
            if est else 0.0}
