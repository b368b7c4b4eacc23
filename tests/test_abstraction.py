"""Virtual-quadrotor abstraction against independent calculations.

Independent references: brute-force yaw scans, the torque sums of the physical rotors, a separate
bounded least-squares solve (scipy BVLS) for every virtual vertex, and the paper's vertex forms.
"""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import lsq_linear

from flightstack.model.abstraction import (
    containment,
    equal_arm,
    optimal_yaw,
    torque_capacity,
    torque_profile,
    unequal_arm,
)
from flightstack.model.config import builtin_names, load_config, parse_config
from flightstack.model.geometry import effectiveness, geometry
from tests.conftest import polyomino, run_mars

pytestmark = pytest.mark.concurrent  # judges nothing on the wall clock

LIBRARY = builtin_names()


@pytest.mark.parametrize("model", ["equal", "unequal"])
def test_single_unit_is_its_own_virtual_quadrotor(model: str) -> None:
    cfg = load_config("1")
    vq = equal_arm(cfg) if model == "equal" else unequal_arm(cfg)
    assert vq.theta_z_rad == 0.0
    np.testing.assert_allclose(vq.rotors_m, np.asarray(cfg.unit.rotors_m), atol=1e-9)
    np.testing.assert_allclose(vq.G_V, effectiveness(cfg), atol=1e-9)
    assert vq.c_vz_m == pytest.approx(cfg.unit.c_z_m, abs=1e-9)
    if model == "unequal":
        assert vq.e_approx == pytest.approx(0.0, abs=1e-9)


def test_single_iris_unit_keeps_its_unequal_arms() -> None:
    cfg = parse_config({"name": "iris1", "unit": {"preset": "iris"},
                        "units": [{"position": [0.0, 0.0]}]})
    vq = unequal_arm(cfg)
    np.testing.assert_allclose(vq.rotors_m, np.asarray(cfg.unit.rotors_m), atol=1e-9)
    np.testing.assert_allclose(vq.G_V, effectiveness(cfg), atol=1e-9)


@pytest.mark.parametrize("name", LIBRARY)
@pytest.mark.parametrize("weights", [(1.0, 1.0), (1.0, 2.5)])
def test_equal_arm_torque_equivalence(name: str, weights: tuple[float, float]) -> None:
    """eq. rotors_position: virtual rotors at f_sum/4 reproduce the four one-sided torque sums."""
    cfg = load_config(name)
    vq = equal_arm(cfg, *weights)
    geo = geometry(cfg)
    ones = np.ones(geo.n_rotors)
    phys = torque_profile(geo.rotor_rel_m, ones, vq.theta_z_rad)
    virt = torque_profile(vq.rotors_m, np.full(4, geo.n_rotors / 4.0), 0.0)
    for field in ("x_plus", "x_minus", "y_plus", "y_minus"):
        assert getattr(virt, field) == pytest.approx(getattr(phys, field), abs=1e-9)
    # G_V is the effectiveness of those rotors in the virtual frame
    np.testing.assert_allclose(vq.G_V[1], -vq.rotors_m[:, 1])
    np.testing.assert_allclose(vq.G_V[2], vq.rotors_m[:, 0])
    np.testing.assert_allclose(vq.G_V[3], [vq.c_vz_m, vq.c_vz_m, -vq.c_vz_m, -vq.c_vz_m])
    # Quad-X quadrants are kept
    signs = np.sign(vq.rotors_m)
    np.testing.assert_array_equal(signs, [[1, 1], [-1, -1], [1, -1], [-1, 1]])


def _scan(rel: np.ndarray, cx: float, cy: float, k: int = 200_001) -> tuple[np.ndarray, np.ndarray]:
    theta = np.linspace(-np.pi / 2, np.pi / 2, k)
    c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
    vx = c * rel[:, 0] + s * rel[:, 1]
    vy = -s * rel[:, 0] + c * rel[:, 1]
    return theta, cx * np.abs(vy).sum(axis=1) + cy * np.abs(vx).sum(axis=1)


def _virtual_wrench_with_pinned(vq, forces_v: np.ndarray) -> np.ndarray:
    """The re-derived model's wrench (assembly frame): its virtual rotors' and the pinned
    rotors' part beyond their credited share."""
    to_assembly = np.eye(4)
    to_assembly[1:4, 1:4] = vq.rotation
    return to_assembly @ vq.G_V @ forces_v + vq.fixed_wrench


@pytest.mark.parametrize("name", [n for n in LIBRARY if load_config(n).n_units >= 2])
def test_a_lost_units_virtual_quadrotor_makes_the_full_models_wrench(name: str) -> None:
    """Each unit's four rotors pinned at forces of their own (a lost unit): with every other
    rotor at one force c, the full model's wrench (the physical rotors' G_M) is the re-derived
    virtual quadrotor's at its equal-share forces, (n_healthy c + pinned thrust) / 4 each, with
    the pinned rotors' torque beyond that share, to rounding. Without that part an end unit's
    loss is off by its moment about the centre of mass (the 3x1: 9.4 N m of roll at 2.6 N a
    rotor), and the model cannot hover where the assembly can."""
    cfg = load_config(name)
    geo = geometry(cfg)
    rng = np.random.default_rng(7)
    for unit in range(cfg.n_units):
        pinned = {4 * unit + k: float(rng.uniform(0.0, geo.f_max_n[0])) for k in range(4)}
        vq = equal_arm(cfg, fixed=pinned)
        assert vq.fixed_wrench[0] == pytest.approx(0.0, abs=1e-12)  # thrust is credited
        for c in (0.5, 3.0, 6.0):
            f = np.full(geo.n_rotors, c)
            for rotor, force in pinned.items():
                f[rotor] = force
            share = ((geo.n_rotors - 4) * c + sum(pinned.values())) / 4.0
            np.testing.assert_allclose(_virtual_wrench_with_pinned(vq, np.full(4, share)),
                                       geo.G_M @ f, atol=1e-9, err_msg=f"unit {unit}, c {c}")


def test_one_pinned_rotor_leaves_only_the_yaw_of_the_unbalanced_spins() -> None:
    """One rotor of the 2x2 pinned: thrust, roll and pitch as the full model's; yaw differs by
    what the healthy rotors' unbalanced spins make at equal forces (one more of one direction:
    c c_z), which the equal-arm rectangle, two rotors each way, cannot show (by hand)."""
    cfg = load_config("2x2")
    geo = geometry(cfg)
    vq = equal_arm(cfg, fixed={5: 3.0})
    for c in (1.0, 4.0):
        f = np.full(geo.n_rotors, c)
        f[5] = 3.0
        diff = geo.G_M @ f - _virtual_wrench_with_pinned(vq, np.full(4, (15 * c + 3.0) / 4))
        np.testing.assert_allclose(diff[:3], 0.0, atol=1e-9)
        assert abs(diff[3]) == pytest.approx(c * geo.c_z_m[5], rel=1e-9)


@settings(max_examples=25, deadline=None)
@given(n=st.integers(1, 9), seed=st.integers(0, 10_000),
       cx=st.floats(0.2, 3.0), cy=st.floats(0.2, 3.0))
def test_optimal_yaw_matches_brute_force_scan(n: int, seed: int, cx: float, cy: float) -> None:
    rel = geometry(parse_config(polyomino(n, seed))).rotor_rel_m
    search = optimal_yaw(rel, cx, cy)
    theta, values = _scan(rel, cx, cy)
    best = torque_capacity(rel, np.ones(len(rel)), search.theta_opt, cx, cy)
    worst = torque_capacity(rel, np.ones(len(rel)), search.theta_worst, cx, cy)
    # The exact optimum is never beaten by the scan, and the scan comes within its resolution:
    # |dJ/dtheta| <= sum(w |r|), so a grid step h loses at most sum(w |r|) h / 2.
    lipschitz = max(cx, cy) * 2 * np.linalg.norm(rel, axis=1).sum()
    slack = lipschitz * (theta[1] - theta[0]) / 2
    assert best >= values.max() - 1e-9
    assert best <= values.max() + slack
    assert worst <= values.min() + 1e-9
    assert worst >= values.min() - slack


def test_4x1_line_has_the_largest_yaw_gain_of_the_library() -> None:
    gains = {name: equal_arm(load_config(name)).improvement_pct for name in LIBRARY}
    best = max(gains, key=gains.get)
    assert best in ("4x1",)
    # the paper reports up to 15.94 %; our 4x1 of hardware units: 15.54 %
    assert 15.0 <= gains["4x1"] <= 16.5
    assert equal_arm(load_config("4x1")).theta_z_rad == pytest.approx(np.pi / 4, abs=1e-9)
    for name in ("1", "2x2"):  # symmetric shapes gain nothing
        assert gains[name] == pytest.approx(0.0, abs=1e-9)


def test_torque_capacity_of_single_unit_by_hand() -> None:
    cfg = load_config("1")
    vq = equal_arm(cfg)
    a, f = cfg.unit.rotors_m[0][0], cfg.unit.f_max_n
    assert vq.torque_capacity_theta0 == pytest.approx(4 * (a + a) * f)  # |x| + |y| per rotor
    assert vq.torque_capacity_worst == pytest.approx(4 * np.sqrt(2) * a * f)  # at 45 degrees
    assert abs(vq.theta_worst_rad) == pytest.approx(np.pi / 4)


def _attainable(cfg, wrench: np.ndarray) -> float:
    """Distance to the closest attainable wrench, by bounded least squares (not HiGHS)."""
    geo = geometry(cfg)
    res = lsq_linear(geo.G_M, wrench, bounds=(geo.f_min_n, geo.f_max_n), method="bvls",
                     tol=1e-12)
    return float(np.linalg.norm(geo.G_M @ res.x - wrench))


@pytest.mark.parametrize("name", ["1", "2x1", "3x1", "L3", "T4", "irregular6"])
def test_unequal_arm_box_is_attainable_vertex_by_vertex(name: str) -> None:
    cfg = load_config(name)
    vq = unequal_arm(cfg)
    lo, hi = vq.f_rotor_min_n, vq.f_rotor_max_n


    for v in itertools.product((lo, hi), repeat=4):
        wrench = vq.G_V @ np.array(v)
        assert _attainable(cfg, wrench) < 1e-6 * max(1.0, np.linalg.norm(wrench))


def test_unequal_arm_box_is_tight() -> None:
    """Pushing the virtual rotors 2 % outward makes some vertex unattainable."""
    cfg = load_config("L3")
    vq = unequal_arm(cfg)


    bigger = vq.G_V.copy()
    bigger[1:3] *= 1.02
    worst = max(_attainable(cfg, bigger @ np.array(v))
                for v in itertools.product((vq.f_rotor_min_n, vq.f_rotor_max_n), repeat=4))
    assert worst > 1e-4


@pytest.mark.parametrize("name", ["1", "2x1"])
def test_polynomial_lp_equals_the_papers_full_vertex_form(name: str) -> None:
    cfg = load_config(name)
    lp = containment(cfg, "lp")
    vertex = containment(cfg, "vertex")
    assert lp.objective == pytest.approx(vertex.objective, rel=1e-7)
    assert lp.c_vz_m == pytest.approx(vertex.c_vz_m, rel=1e-6)


@pytest.mark.parametrize("name", ["2x1", "3x1", "2x2", "L3", "T4", "P5"])
def test_reduced_vertex_form_equals_its_polynomial_lp(name: str) -> None:
    cfg = load_config(name)
    assert containment(cfg, "reduced").objective == pytest.approx(
        containment(cfg, "reduced-lp").objective, rel=1e-7)


@pytest.mark.parametrize("name", ["2x1", "3x1", "2x2", "L3", "L4", "P5", "irregular6"])
def test_full_lp_never_below_the_reduced_form(name: str) -> None:
    """Lumping a unit's rotors at its centre only removes attainable wrenches."""
    cfg = load_config(name)
    full = containment(cfg, "lp", yaw_fraction=0.0)
    assert full.objective >= containment(cfg, "reduced").objective - 1e-7


@pytest.mark.parametrize("name", ["2x1", "L3", "2x2"])
def test_full_lp_meets_reduced_form_when_rotors_shrink_to_unit_centres(name: str) -> None:
    cfg = load_config(name).with_unit(rotors_m=((1e-7, 1e-7), (-1e-7, -1e-7), (1e-7, -1e-7),
                                                (-1e-7, 1e-7)))
    full = containment(cfg, "lp", yaw_fraction=0.0)
    reduced = containment(cfg, "reduced")
    assert full.objective == pytest.approx(reduced.objective, rel=1e-5)


def test_e_approx_by_hand_for_2x1() -> None:
    # yaw_fraction 0.5 halves the x lever arm of 2x1 (see containment docstring):
    # virtual rotors at x = +-a/2, y = +-0.3: e = mean(|0.3/0.3 - 1|, .., |(a/2)/a - 1|, ..) = 0.25
    cfg = load_config("2x1")
    vq = unequal_arm(cfg)
    a = cfg.unit.rotors_m[0][0]
    np.testing.assert_allclose(np.abs(vq.rotors_m), [[a / 2, 0.3]] * 4, atol=1e-7)
    assert vq.e_approx == pytest.approx(0.25, abs=1e-6)
    assert vq.c_vz_m == pytest.approx(cfg.unit.c_z_m / 2, rel=1e-6)


def test_wrench_rotation_round_trip() -> None:
    vq = equal_arm(load_config("4x1"))
    u = np.array([50.0, 1.0, -2.0, 0.3])
    ua = vq.wrench_to_assembly(u)
    assert ua[0] == u[0] and ua[3] == u[3]
    assert np.linalg.norm(ua[1:3]) == pytest.approx(np.linalg.norm(u[1:3]))
    # virtual x axis is 45 degrees towards +y: a pure virtual roll has equal assembly parts
    np.testing.assert_allclose(vq.wrench_to_assembly(np.array([0, 1.0, 0, 0]))[1:3],
                               [np.sqrt(0.5), np.sqrt(0.5)], atol=1e-12)


def test_cli_json_has_the_documented_keys() -> None:
    keys = {"config", "model", "n_units", "mass", "inertia", "centroid", "theta_opt_deg",
            "torque_capacity", "torque_capacity_theta0", "torque_capacity_worst",
            "improvement_pct", "virtual_rotors", "c_vz", "G_V", "e_approx"}
    for model in ("equal", "unequal"):
        result = run_mars("abstraction", "L4", "--model", model, "--json")
        assert result.returncode == 0, result.stderr
        data = json.loads(result.stdout)
        assert keys <= set(data)
        assert data["n_units"] == 4 and data["model"] == model
        assert np.asarray(data["inertia"]).shape == (3, 3)
        assert np.asarray(data["G_V"]).shape == (4, 4)
        assert np.asarray(data["virtual_rotors"]).shape == (4, 2)
        assert (data["e_approx"] is None) == (model == "equal")
        # the paper's measure (the optimal yaw's torque capacity against the unrotated one's),
        # and its value for the L4 as computed here on 2026-12-25 (a stored result: the
        # equal-arm model within the paper's "up to 15.94 %")
        assert data["improvement_pct"] == pytest.approx(
            100.0 * (data["torque_capacity"] / data["torque_capacity_theta0"] - 1.0), abs=1e-9)
        assert data["improvement_pct"] == pytest.approx(
            {"equal": 4.4957, "unequal": -5.5184}[model], abs=1e-3)


def test_cli_table_and_plots(tmp_path) -> None:
    result = run_mars("abstraction", "--all", "--plot", str(tmp_path / "bars.png"))
    assert result.returncode == 0, result.stderr
    for name in LIBRARY:
        assert f"\n{name} " in result.stdout
    assert (tmp_path / "bars.png").stat().st_size > 10_000
    result = run_mars("abstraction", "T4", "--plot", str(tmp_path / "t4.png"))
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "t4.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_unequal_lp_scales_to_a_50_unit_grid() -> None:
    units = [{"position": [0.6 * i, 0.6 * j]} for i in range(5) for j in range(10)]
    cfg = parse_config({"name": "grid50", "unit": {"preset": "hardware"}, "units": units})
    vq = unequal_arm(cfg)
    assert vq.G_V.shape == (4, 4) and 0.0 <= vq.e_approx < 1.0
    # the grid is symmetric about its centroid: so is the virtual rotor rectangle
    np.testing.assert_allclose(vq.rotors_m[0], -vq.rotors_m[1], atol=1e-6)
