"""The control step's benchmarks: `mars bench apc` (APC's step in the closed loop against IPOPT
on the same problems, and its QP against DAQP and HPIPM on the same periods) and
`mars bench leader` (the leader's whole step on a recorded flight, against the reference
implementation and IPOPT); each measured in one run, so that the ratios survive a noisy, shared
machine."""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np

from flightstack.control.allocation import BalancedAllocator
from flightstack.control.apc import APC, FullNLP
from flightstack.control.controllers import model_params
from flightstack.control.flight import FlightController, make_flight_controller
from flightstack.control.qp_peers import HpipmOcp, solve_daqp
from flightstack.control.step_qp import StepQP, condensed, ocp_form
from flightstack.mission.trajectories import Circle
from flightstack.model.abstraction import equal_arm
from flightstack.model.config import load_config
from flightstack.model.thrust_curve import force_to_command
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
    ipopt_times = _ipopt_times(FullNLP(model_params(vq, cfg.unit.motor_tau_s), settings),
                               samples, ipopt_samples)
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


SATURATING_SPEED_MPS = 4.5  # a 1.5 m circle at 13.5 m/s^2: about half its periods saturate


def _flown_qps(speed_mps: float, laps: float, every: int) -> tuple[list[StepQP], APC]:
    """Every ``every``-th period's QP of a 2x1 circle flown in the in-process loop at
    ``speed_mps``, with the active set each started from; and the flight's APC."""
    cfg = load_config("2x1")
    spec = RunSpec(cfg, Circle([0.0, 0.0, -1.5], 1.5, speed_mps, laps))
    fc = make_flight_controller(cfg, spec.control, equal_arm(cfg))
    apc, step = fc.controller.apc, fc.step
    qps: list[StepQP] = []
    periods = [0]

    def on_step(t, traj, x=None):
        periods[0] += 1
        if periods[0] % every:
            return step(t, traj, x)
        active0 = apc.active_set
        out = step(t, traj, x)
        qps.append(apc.export_qp(active0))
        return out

    fc.step = on_step
    run(spec, fc)
    return qps, apc


def _hold_qps(qps: list[StepQP], flown: APC, hpipm: HpipmOcp) -> dict[str, object]:
    """Ours (replayed from the same active set, timed in C), DAQP and HPIPM on ``qps``: each
    one's median and p99 time (us), failures, and the largest difference of its solution from
    ours (N)."""
    ours = APC(flown.params, flown.s)  # replays on an instance that does not fly
    times: dict[str, list[float]] = {"ours": [], "daqp": [], "hpipm_casadi": []}
    diffs: dict[str, list[float]] = {k: [] for k in times}
    failed = dict.fromkeys(times, 0)
    for qp in qps:
        du, seconds, _iterations, ok = ours.replay_qp(qp)
        times["ours"].append(seconds)
        diffs["ours"].append(float(np.abs(du - qp.du).max()))
        failed["ours"] += not ok
        for name, peer in (("daqp", solve_daqp(condensed(qp), qp.active0)),
                           ("hpipm_casadi", hpipm.solve(ocp_form(qp)))):
            times[name].append(peer.seconds)
            diffs[name].append(float(np.abs(peer.du - du).max()))
            failed[name] += not peer.ok
    return {"periods": len(qps),
            **{name: {"median_us": float(np.median(t)) * 1e6,
                      "p99_us": float(np.percentile(t, 99)) * 1e6,
                      "failures": failed[name],
                      "max_difference_n": max(diffs[name])} for name, t in times.items()}}


def bench_qp_peers(laps: float = 1.0) -> dict[str, object]:
    """The APC step's QP held against DAQP (condensed, warm-started alike) and CasADi's HPIPM
    plugin (stage-wise) on the same periods: every 10th of the default 2x1 circle at 1 m/s
    (mid-flight) and the saturated ones among every 5th of a circle at 4.5 m/s."""
    mid, flown = _flown_qps(1.0, laps, 10)
    fast, fast_apc = _flown_qps(SATURATING_SPEED_MPS, laps, 5)
    saturated = [qp for qp in fast if qp.saturated]
    hpipm = HpipmOcp(flown.N)
    out = {"mid_flight": _hold_qps(mid, flown, hpipm)}
    out["saturated"] = (_hold_qps(saturated, fast_apc, hpipm) if saturated
                        else {"periods": 0})
    out["saturated_circle_speed_mps"] = SATURATING_SPEED_MPS
    return out


def _ipopt_times(nlp: FullNLP, samples: list, n: int) -> list[float]:
    """IPOPT's solve times (s) on ``n`` of the recorded (state, references) samples, spread
    over the flight: the same problems the RTI step solved."""
    times = []
    for x0, refs in samples[:: max(1, len(samples) // n)][:n]:
        t0 = time.perf_counter()
        nlp.solve(x0, refs)
        times.append(time.perf_counter() - t0)
    return times


class _Recorder:
    """What a flight's leader step took in, period by period: the motion-capture samples and
    gyro readings fused before it, and its time (the closed loop calls these in this order)."""

    def __init__(self, fc: FlightController) -> None:
        self.periods: list[tuple[float, list[tuple], list[np.ndarray]]] = []
        self._poses: list[tuple] = []
        self._gyros: list[np.ndarray] = []
        est, step = fc.estimator, fc.step
        assert est is not None
        pose, gyro = est.correct_pose, est.correct_gyro

        def on_pose(t_s, p, q):
            self._poses.append((t_s, np.array(p), np.array(q)))
            return pose(t_s, p, q)

        def on_gyro(w, noise=None):
            self._gyros.append(np.array(w))
            return gyro(w, noise)

        def on_step(t, traj, x=None):
            self.periods.append((t, self._poses, self._gyros))
            self._poses, self._gyros = [], []
            return step(t, traj, x)

        est.correct_pose, est.correct_gyro, fc.step = on_pose, on_gyro, on_step


def _replay(fc: FlightController, traj, periods, thrust: tuple[float, float, float]
            ) -> tuple[np.ndarray, np.ndarray]:
    """The leader's whole step, period by period, on the recorded inputs: the period's samples
    into the estimator, the control step, every rotor's motor command and the tracking error
    the leader keeps. Returns each period's wall time (s) and APC's own solve time (s)."""
    est = fc.estimator
    assert est is not None
    est.initialise(0.0, traj.start, np.array([1.0, 0.0, 0.0, 0.0]))
    table = fc.controller.table_for(traj)
    f_min, f_max, fac = thrust
    walls, solves = np.zeros(len(periods)), np.zeros(len(periods))
    apc = fc.controller.apc
    for k, (t, poses, gyros) in enumerate(periods):
        t0 = time.perf_counter()
        for t_s, p, q in poses:
            est.correct_pose(t_s, p, q)
        for w in gyros:
            est.correct_gyro(w)
        step = fc.step(t, traj)
        force_to_command(step.allocation.f, f_min, f_max, fac)
        ref = table.at_time(t)
        d = step.state[0:3] - ref[0:3]
        math.sqrt(float(d @ d))
        walls[k] = time.perf_counter() - t0
        solves[k] = apc.stats.last_solve_s
    return walls, solves


def bench_leader(laps: float = 1.0, ipopt_samples: int = 15) -> dict[str, object]:
    """`mars bench leader`: the leader's whole step (estimator updates, APC, allocation, motor
    commands, bookkeeping) replayed on a recorded realistic flight (2x1 circle), compiled
    against the reference implementation (numpy APC with proxsuite, proxsuite allocation, the
    step part by part) on the same inputs, and IPOPT on problems of the same flight; all in one
    run, so that the ratios hold on a shared machine."""
    cfg = load_config("2x1")
    traj = Circle([0.0, 0.0, -1.5], 1.5, 1.0, laps)
    spec = RunSpec(cfg, traj)
    vq = equal_arm(cfg)
    flown = make_flight_controller(cfg, spec.control, vq)
    recorder = _Recorder(flown)
    result = run(spec, flown)
    periods = recorder.periods
    u = cfg.unit
    thrust = (u.f_min_n, u.f_max_n, u.thr_mdl_fac)
    compiled = make_flight_controller(cfg, spec.control, vq)
    assert compiled.compiled is not None
    apc_s = compiled.controller.apc.s
    compiled.controller.apc.record_every = 37
    walls, solves = _replay(compiled, traj, periods, thrust)
    reference_spec = replace(spec.control, apc=replace(apc_s, implementation="reference"))
    reference = make_flight_controller(cfg, reference_spec, vq)
    reference.allocator = BalancedAllocator(reference.allocator.G, reference.allocator.lo,
                                            reference.allocator.hi, method="proxsuite")
    every = 10  # the reference is slow: every tenth period of the same flight, in order
    ref_walls, _ = _replay(reference, traj, periods[::every], thrust)
    ipopt = _ipopt_times(FullNLP(model_params(vq, cfg.unit.motor_tau_s), apc_s),
                         compiled.controller.apc.stats.samples, ipopt_samples)
    step_ms = float(np.median(walls)) * 1e3
    ref_ms = float(np.median(ref_walls)) * 1e3
    apc_ms = float(np.median(solves)) * 1e3
    return {
        "config": cfg.name, "profile": result.profile, "steps": len(periods),
        "step_ms_median": step_ms, "step_ms_p99": float(np.percentile(walls, 99)) * 1e3,
        "apc_ms_median": apc_ms, "apc_ms_p99": float(np.percentile(solves, 99)) * 1e3,
        "reference_step_ms_median": ref_ms, "reference_steps": len(ref_walls),
        "speedup_vs_reference": ref_ms / step_ms,
        "ipopt_ms_median": float(np.median(ipopt)) * 1e3, "ipopt_solves": len(ipopt),
        "apc_speedup_vs_ipopt": float(np.median(ipopt)) * 1e3 / apc_ms,
        "flight_mean_position_error_m": float(result.position_error.mean()),
    }
