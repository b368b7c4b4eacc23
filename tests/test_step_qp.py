"""The APC step's QP as data (`flightstack.control.step_qp`) and the solvers it is held against.

The compiled step's QP is exported from a real solve and checked three independent ways: its
solution meets the optimality conditions of the condensed problem (written out by hand: a
projected gradient of zero), DAQP finds the same solution on the condensed problem, and the
stage-wise form is the same function as the condensed one (equal objective at arbitrary inputs,
its dynamics met by the states the inputs produce). The same on a copy of the QP whose upper
bounds are pulled below the solution, so that inputs sit on their bounds.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from flightstack.control.apc import APC, APCSettings
from flightstack.control.controllers import model_params
from flightstack.control.qp_peers import HpipmOcp, solve_daqp
from flightstack.control.step_qp import StepQP, condensed, ocp_form
from flightstack.mission.trajectories import Circle, ReferenceTable
from flightstack.model.abstraction import equal_arm
from flightstack.model.config import load_config
from flightstack.model.rotations import quat_from_euler

pytestmark = pytest.mark.concurrent  # judges nothing on the wall clock

# Over 779 flown periods (`mars bench apc`) DAQP differed from ours by at most 2.2e-13 N; the
# optimality conditions hold to the active-set iteration's own tolerances (1e-9 on the gradient).
AGREE_N = 1e-8
KKT_TOL = 1e-7
# HPIPM through CasADi ("speed_abs" mode) differed by at most 6.3e-6 N mid-flight and 9.8e-3 N
# on saturated periods over the same sample.
HPIPM_AGREE_N = 2e-2


@pytest.fixture(scope="module")
def step_qp() -> tuple[APC, StepQP]:
    """The QP of one step from a perturbed state on the circle, input-change costs on."""
    vq = equal_arm(load_config("2x1"))
    params = model_params(vq, motor_tau_s=0.03)
    s = APCSettings(r_rate=20.0, r_step=100.0)
    table = ReferenceTable(Circle([0.0, 0.0, -1.5], 1.5, 1.0), vq.mass_kg)
    refs = table.at(3.0 + np.arange(s.horizon + 1) * s.dt_s).T
    x0 = refs[:, 0].copy()
    x0[0:3] += [0.3, -0.2, 0.15]
    x0[3:7] = quat_from_euler(0.1, -0.05, 0.2)
    x0 = np.concatenate([x0, vq.mass_kg * 9.80665 / 4 * np.array([0.8, 1.1, 0.9, 1.2])])
    apc = APC(params, s)
    active0 = apc.active_set
    apc.solve(x0, refs)
    return apc, apc.export_qp(active0)


def _tightened(qp: StepQP) -> StepQP:
    """The same QP with every other input's upper bound 0.3 N below the solution."""
    hi = qp.hi.copy()
    hi[:, ::2] = qp.du[:, ::2] - 0.3
    return replace(qp, hi=hi, active0=np.zeros_like(qp.active0))


def _kkt_violation(qp: StepQP, du: np.ndarray) -> float:
    """The largest violation of the condensed QP's optimality conditions at ``du``: bounds, and
    the gradient zero where free, pointing out of the box where on a bound."""
    c = condensed(qp)
    v = du.ravel()
    g = c.h @ v + c.f
    scale = 1.0 + np.abs(g).max()
    tol = 1e-9 * (1.0 + c.hi - c.lo)
    at_lo, at_hi = v <= c.lo + tol, v >= c.hi - tol
    free = ~(at_lo | at_hi)
    return max(float(np.max(c.lo - v, initial=0.0)), float(np.max(v - c.hi, initial=0.0)),
               float(np.max(np.abs(g[free]), initial=0.0)) / scale,
               float(np.max(-g[at_lo], initial=0.0)) / scale,
               float(np.max(g[at_hi], initial=0.0)) / scale)


def test_a_replayed_qp_is_solved_as_the_step_solved_it(step_qp) -> None:
    apc, qp = step_qp
    replay = APC(apc.params, apc.s)
    du, seconds, iterations, ok = replay.replay_qp(qp)
    assert ok and iterations >= 1 and seconds > 0
    np.testing.assert_array_equal(du, qp.du)
    # a strictly convex QP has one solution, whatever active set the iteration starts from
    start = np.ones_like(qp.active0)
    du_other, *_ = replay.replay_qp(replace(qp, active0=start))
    np.testing.assert_allclose(du_other, qp.du, atol=AGREE_N)


def test_the_step_solution_meets_the_condensed_optimality_conditions(step_qp) -> None:
    _, qp = step_qp
    assert _kkt_violation(qp, qp.du) < KKT_TOL
    # and a perturbed point does not (the check can fail)
    assert _kkt_violation(qp, qp.du + 0.01) > 100 * KKT_TOL


def test_daqp_finds_the_step_solution(step_qp) -> None:
    _, qp = step_qp
    peer = solve_daqp(condensed(qp), qp.active0)
    assert peer.ok and peer.seconds > 0
    np.testing.assert_allclose(peer.du, qp.du, atol=AGREE_N)


def test_on_saturated_inputs_ours_daqp_and_the_conditions_agree(step_qp) -> None:
    apc, qp = step_qp
    tight = _tightened(qp)
    du, _, _, ok = APC(apc.params, apc.s).replay_qp(tight)
    assert ok
    solved = replace(tight, du=du)
    assert solved.saturated and np.sum(du >= tight.hi - 1e-9) >= 10
    assert _kkt_violation(tight, du) < KKT_TOL
    peer = solve_daqp(condensed(tight), tight.active0)
    assert peer.ok
    np.testing.assert_allclose(peer.du, du, atol=AGREE_N)


def test_the_stage_wise_form_is_the_same_problem(step_qp) -> None:
    _, qp = step_qp
    c, o = condensed(qp), ocp_form(qp)

    def stage_wise(v: np.ndarray) -> tuple[np.ndarray, float]:
        """The states the inputs produce, the previous input's step beside each; the
        objective there."""
        w = np.zeros_like(o.g)
        dx = np.zeros(17)
        for k in range(qp.n):
            w[25 * k + 21:25 * k + 25] = v[k]
            dx = qp.a[k] @ dx + qp.b[k] @ v[k] + qp.c[k]
            w[25 * (k + 1):25 * (k + 1) + 17] = dx
            w[25 * (k + 1) + 17:25 * (k + 1) + 21] = v[k]
        return w, float(0.5 * w @ o.h @ w + o.g @ w)

    _, j_zero = stage_wise(np.zeros((qp.n, 4)))  # the constant condensing drops
    rng = np.random.default_rng(4)
    for _ in range(3):
        v = rng.normal(0.0, 0.5, (qp.n, 4))
        w, j_ocp = stage_wise(v)
        np.testing.assert_allclose(o.a @ w, o.lba, atol=1e-9)
        assert j_ocp - j_zero == pytest.approx(c.objective(v.ravel()), rel=1e-10)
        np.testing.assert_array_equal(o.du(w, qp.n), v)


@pytest.mark.parametrize("case", ["as flown", "saturated"])
def test_hpipm_through_casadi_finds_the_step_solution(step_qp, case) -> None:
    apc, qp = step_qp
    if case == "saturated":
        qp = _tightened(qp)
        du, *_ = APC(apc.params, apc.s).replay_qp(qp)
        qp = replace(qp, du=du)
    peer = HpipmOcp(qp.n).solve(ocp_form(qp))
    assert peer.ok
    np.testing.assert_allclose(peer.du, qp.du, atol=HPIPM_AGREE_N)
