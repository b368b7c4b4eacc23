"""Balanced allocation: exactness, bounds, agreement with the paper's variance QP in proxsuite,
priorities when unattainable, per-rotor overrides, and smoothness against the rule baseline."""

from __future__ import annotations

import numpy as np
import proxsuite
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightstack.control.allocation import BalancedAllocator, RuleAllocator
from flightstack.model.config import load_config, parse_config
from flightstack.model.geometry import geometry
from tests.conftest import polyomino

pytestmark = pytest.mark.concurrent  # judges nothing on the wall clock


def variance_qp_reference(G: np.ndarray, lo: np.ndarray, hi: np.ndarray, u: np.ndarray
                          ) -> np.ndarray:
    """The paper's eq. op_allocate verbatim: min Var(f) s.t. G f = u, bounds (proxsuite, dense).

    Its Hessian 2 (I/N - 11^T/N^2) differs from the allocator's identity: only the thrust row
    makes the two problems equivalent, which is exactly what this comparison checks.
    """
    n = G.shape[1]
    qp = proxsuite.proxqp.dense.QP(n, 4, 0, True)
    qp.settings.eps_abs = 1e-12
    qp.settings.eps_rel = 0.0
    qp.settings.max_iter = 100_000
    h = 2.0 * (np.eye(n) / n - np.ones((n, n)) / n**2)
    qp.init(h, np.zeros(n), G, u, None, None, None, lo, hi)
    qp.solve()
    return qp.results.x


@st.composite
def assembly_and_wrench(draw):
    n = draw(st.integers(1, 8))
    seed = draw(st.integers(0, 10_000))
    geo = geometry(parse_config(polyomino(n, seed)))
    # an attainable wrench by construction: the wrench of random rotor forces within bounds
    rng = np.random.default_rng(draw(st.integers(0, 10_000)))
    f_true = rng.uniform(geo.f_min_n, geo.f_max_n)
    return geo, geo.G_M @ f_true


@settings(max_examples=60, deadline=None)
@given(case=assembly_and_wrench())
def test_attainable_wrench_is_met_exactly_within_bounds_and_matches_proxsuite(case) -> None:
    geo, u = case
    alloc = BalancedAllocator(geo.G_M, geo.f_min_n, geo.f_max_n)
    res = alloc.solve(u)
    assert res.feasible
    np.testing.assert_allclose(geo.G_M @ res.f, u, atol=1e-8)
    assert np.all(res.f >= geo.f_min_n - 1e-12) and np.all(res.f <= geo.f_max_n + 1e-12)
    ref = variance_qp_reference(geo.G_M, geo.f_min_n, geo.f_max_n, u)
    np.testing.assert_allclose(res.f, ref, atol=1e-6)
    # the proxsuite path of the allocator itself gives the same answer
    prox = BalancedAllocator(geo.G_M, geo.f_min_n, geo.f_max_n, method="proxsuite").solve(u)
    np.testing.assert_allclose(prox.f, res.f, atol=1e-6)


def test_variance_is_minimal_against_random_feasible_alternatives() -> None:
    """Moving along the null space of G_M (staying feasible) never lowers the variance."""
    geo = geometry(load_config("L4"))
    u = np.array([60.0, 1.0, -2.0, 0.1])
    f = BalancedAllocator(geo.G_M, geo.f_min_n, geo.f_max_n).solve(u).f
    _, _, vt = np.linalg.svd(geo.G_M)
    null = vt[4:].T
    rng = np.random.default_rng(0)
    checked = 0
    for _ in range(200):
        g = f + null @ rng.normal(scale=0.2, size=null.shape[1])
        if np.all(g >= geo.f_min_n) and np.all(g <= geo.f_max_n):
            assert np.var(g) >= np.var(f) - 1e-12
            checked += 1
    # the balanced forces lie 2.6-5.2 N inside bounds of 0-8 N and the steps are 0.2 N per
    # null direction: every alternative drawn stays feasible (measured 200 of 200), so every
    # one was judged
    assert checked == 200


@settings(max_examples=30, deadline=None)
@given(n=st.integers(1, 6), seed=st.integers(0, 1000), yaw=st.floats(5.0, 50.0))
def test_unattainable_yaw_gives_way_to_thrust_and_roll_pitch(n: int, seed: int, yaw: float
                                                             ) -> None:
    cfg = parse_config(polyomino(n, seed))
    geo = geometry(cfg)
    hover = cfg.total_mass_kg * 9.80665
    u = np.array([hover, 0.3, -0.2, yaw * n])  # far more yaw than c_z allows
    res = BalancedAllocator(geo.G_M, geo.f_min_n, geo.f_max_n).solve(u)
    assert not res.feasible
    np.testing.assert_allclose(res.achieved[:3], u[:3], atol=1e-5)  # priorities kept
    assert 0 < res.achieved[3] < u[3]  # yaw as large as the rest allows, same sign
    assert np.all(res.f >= geo.f_min_n - 1e-9) and np.all(res.f <= geo.f_max_n + 1e-9)
    # no attainable wrench with the same thrust and roll/pitch has more yaw (checked by an LP)
    from scipy.optimize import linprog

    lp = linprog(-geo.G_M[3], A_eq=geo.G_M[:3], b_eq=u[:3],
                 bounds=list(zip(geo.f_min_n, geo.f_max_n, strict=True)), method="highs")
    assert res.achieved[3] == pytest.approx(-lp.fun, rel=1e-5, abs=1e-6)


def test_unattainable_thrust_is_the_closest_attainable() -> None:
    geo = geometry(load_config("2x1"))
    res = BalancedAllocator(geo.G_M, geo.f_min_n, geo.f_max_n).solve(
        np.array([1000.0, 0.0, 0.0, 0.0]))
    assert not res.feasible
    np.testing.assert_allclose(res.f, geo.f_max_n, atol=1e-6)


def test_failed_rotor_and_lost_unit_overrides() -> None:
    geo = geometry(load_config("2x2"))
    alloc = BalancedAllocator(geo.G_M, geo.f_min_n, geo.f_max_n)
    u = np.array([50.0, 0.5, 0.5, 0.0])
    alloc.override_rotor(5, 0.0, 0.0)  # unit 1, motor 2 dead
    res = alloc.solve(u)
    assert res.feasible and res.f[5] == 0.0
    np.testing.assert_allclose(geo.G_M @ res.f, u, atol=1e-8)
    alloc.override_unit(3)
    res = alloc.solve(u)
    assert np.all(res.f[12:16] == 0.0) and res.feasible
    np.testing.assert_allclose(geo.G_M @ res.f, u, atol=1e-8)
    alloc.clear_overrides()
    assert alloc.solve(u).f[5] > 0


def test_bad_wrench_is_refused() -> None:
    geo = geometry(load_config("1"))
    alloc = BalancedAllocator(geo.G_M, geo.f_min_n, geo.f_max_n)
    with pytest.raises(ValueError, match="finite"):
        alloc.solve(np.array([np.nan, 0.0, 0.0, 0.0]))


def test_smooth_wrench_gives_smooth_forces_unlike_the_rule_baseline() -> None:
    """A slow yaw ramp through the saturation limit: balanced forces change at a bounded rate,
    the rule baseline's forces jump when it drops yaw."""
    cfg = load_config("2x1")
    geo = geometry(cfg)
    hover = cfg.total_mass_kg * 9.80665
    t = np.linspace(0.0, 2.0, 1001)  # 2 ms steps
    yaw = 1.2 * np.sin(np.pi * t / 2.0)  # up to ~3x what stays inside the bounds at hover
    us = np.column_stack([np.full_like(t, hover * 1.6), 0.5 * np.sin(2 * t), 0 * t, yaw])
    balanced = BalancedAllocator(geo.G_M, geo.f_min_n, geo.f_max_n)
    rule = RuleAllocator(geo.G_M, geo.f_min_n, geo.f_max_n)
    fb = np.array([balanced.solve(u).f for u in us])
    fr = np.array([rule.solve(u).f for u in us])
    du = np.abs(np.diff(us, axis=0)).max()
    step_b = np.abs(np.diff(fb, axis=0)).max()
    step_r = np.abs(np.diff(fr, axis=0)).max()
    # balanced: the solution map is piecewise linear and Lipschitz; its slope grows as rotors
    # saturate (here up to 6 of 8 at f_max, about 30 N per N m of yaw), so the per-step change
    # stays within 50 times the wrench's per-step change (0.0038 N m)
    assert step_b < 50 * du
    # rule-based: dropping yaw on saturation moves forces by most of a newton in one step
    assert step_r > 0.5
    assert step_r > 4 * step_b
