"""Docking-interface magnets: the dipole model against closed forms and magpylib, the
arrangements' symmetries, the GA against a deliberately bad start, and `mars magnets` output
recomputed from its JSON alone."""

from __future__ import annotations

import json
import math

import magpylib as magpy
import numpy as np
import pytest

from flightstack.magnets.arrays import (
    MU0,
    Arrangement,
    FieldTable,
    InterfaceGeometry,
    baseline,
    dipole_field,
    halbach,
    layerwise,
    male_slots,
    objective_field,
    objective_paper,
    observation_points,
)
from flightstack.magnets.exact import ForceMap, force_on_male
from flightstack.magnets.ga import GASettings, genome_of, optimise
from tests.conftest import run_mars

pytestmark = pytest.mark.concurrent  # judges nothing on the wall clock

SMALL = InterfaceGeometry(layers=2, points_azimuth=24)


def test_single_dipole_on_and_off_axis_against_the_closed_form() -> None:
    """Axis: B = mu0 2 m / (4 pi r^3) along m; equator: -mu0 m / (4 pi r^3); any angle:
    |B| = mu0 m / (4 pi r^3) sqrt(1 + 3 cos^2 theta)."""
    m, r = 0.13, 0.02
    k = MU0 / (4 * math.pi) * m / r**3
    pos, mom = np.zeros((1, 3)), np.array([[0.0, 0.0, m]])
    on_axis = dipole_field(pos, mom, np.array([[0.0, 0.0, r], [0.0, 0.0, -r]]))
    np.testing.assert_allclose(on_axis, [[0, 0, 2 * k], [0, 0, 2 * k]], rtol=1e-12)
    equator = dipole_field(pos, mom, np.array([[r, 0.0, 0.0], [0.0, -r, 0.0]]))
    np.testing.assert_allclose(equator, [[0, 0, -k], [0, 0, -k]], rtol=1e-12, atol=1e-18)
    theta = np.linspace(0.1, 3.0, 9)
    pts = r * np.column_stack([np.sin(theta), np.zeros_like(theta), np.cos(theta)])
    np.testing.assert_allclose(np.linalg.norm(dipole_field(pos, mom, pts), axis=1),
                               k * np.sqrt(1 + 3 * np.cos(theta) ** 2), rtol=1e-12)


def test_dipole_model_agrees_with_magpylib_beyond_twice_the_magnet_size() -> None:
    """A uniformly magnetised cube's field has no quadrupole term: beyond 2a the dipole is within
    2 % of magpylib's exact cuboid field (measured worst 1.46 % at 2a over 2000 directions,
    0.30 % at 3a)."""
    a, br = 0.005, 1.3
    cube = magpy.magnet.Cuboid(dimension=(a, a, a), polarization=(0.0, 0.0, br))
    d = np.random.default_rng(1).normal(size=(500, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    for dist, tol in ((2.0, 0.02), (3.0, 0.004), (5.0, 0.0006)):
        pts = dist * a * d
        exact = cube.getB(pts)
        dip = dipole_field(np.zeros((1, 3)), np.array([[0.0, 0.0, br * a**3 / MU0]]), pts)
        err = np.linalg.norm(dip - exact, axis=1) / np.linalg.norm(exact, axis=1)
        assert err.max() < tol, (dist, err.max())


def test_population_objective_equals_the_direct_sum() -> None:
    pts = observation_points(SMALL)
    table = FieldTable(SMALL, pts)
    pop = np.random.default_rng(2).integers(0, 6, size=(7, SMALL.n_magnets))
    got = table.objective(pop)
    for row, v in zip(pop, got, strict=True):
        assert v == pytest.approx(objective_field(Arrangement(SMALL, row), pts), rel=1e-12)


def test_the_papers_objective_cannot_see_polarity() -> None:
    """|B_i| does not change when a moment is reversed, so the literal objective scores the
    baseline and every polarity pattern on the same axes alike; the field objective does not."""
    pts = observation_points(SMALL)
    m = SMALL.magnets_per_layer
    alternating = layerwise(SMALL, np.zeros(2, dtype=int), np.tile([1, 0] * (m // 2), 2))
    base = baseline(SMALL)
    assert objective_paper(alternating, pts) == pytest.approx(objective_paper(base, pts),
                                                              rel=1e-12)
    assert objective_field(alternating, pts) > 1.2 * objective_field(base, pts)


def test_female_mirrors_the_male_and_the_pair_attracts_along_the_axis() -> None:
    """Facing normal moments are aligned (attract), tangential ones opposed (attract side by
    side); at zero offset the ring's symmetry leaves only an axial force, and Newton's third law
    holds between the arrays."""
    arr = halbach(SMALL)
    slots = male_slots(SMALL)
    dm, df = arr.directions(slots), arr.female_directions()
    normal_part = np.sum(dm * slots.normal, axis=1)
    np.testing.assert_allclose(np.sum(df * slots.normal, axis=1), normal_part, atol=1e-12)
    np.testing.assert_allclose(np.sum(df * slots.tangent, axis=1),
                               -np.sum(dm * slots.tangent, axis=1), atol=1e-12)
    force, _ = force_on_male(arr)
    assert force[2] > 1.0  # attraction into the female, newtons
    assert np.abs(force[:2]).max() < 1e-6 * force[2]
    from flightstack.magnets.exact import MESHING, cuboids

    back, _ = magpy.getFT(cuboids(arr), cuboids(arr, female=True), pivot=(0, 0, 0),
                          meshing=MESHING)
    np.testing.assert_allclose(back, -force, rtol=0.03, atol=1e-3 * force[2])


def test_a_halbach_row_is_strong_on_one_side() -> None:
    """A straight row of moments turning by 90 degrees from magnet to magnet (y, x, -y, -x along
    x) puts its field on one side: at the same distance one side has several times the field of
    the other, and the opposite sense of rotation swaps the sides."""
    a, m = 0.005, 0.13
    x = a * np.arange(16)
    pos = np.column_stack([x, np.zeros(16), np.zeros(16)])
    cycle = np.array([[0, 1, 0], [1, 0, 0], [0, -1, 0], [-1, 0, 0]])
    plus_y = np.column_stack([x[4:12], np.full(8, a), np.zeros(8)])
    minus_y = plus_y * [1, -1, 1]

    def sides(mom: np.ndarray) -> tuple[float, float]:
        return tuple(float(np.linalg.norm(dipole_field(pos, mom, p), axis=1).mean())
                     for p in (plus_y, minus_y))

    up, down = sides(m * cycle[np.arange(16) % 4])
    up_rev, down_rev = sides(m * cycle[np.arange(16) % 4] * [-1, 1, 1])
    assert max(up, down) > 3 * min(up, down)
    assert (up > down) != (up_rev > down_rev)
    assert up_rev == pytest.approx(down, rel=1e-9) and down_rev == pytest.approx(up, rel=1e-9)


def test_the_ga_improves_a_deliberately_bad_start() -> None:
    """Every island starts from copies of a poor layer-wise arrangement (moments along the cone,
    alternating: 0.092 T, where the best found is 0.22 T); the GA must raise the objective by at
    least half and never fall below its start."""
    pts = observation_points(SMALL)
    m = SMALL.magnets_per_layer
    bad = layerwise(SMALL, np.full(2, 4), np.tile([1, 0] * (m // 2), 2), "bad")
    start = objective_field(bad, pts)
    assert genome_of(bad)[0] == 4
    res = optimise(SMALL, GASettings(islands=2, population=16, generations=40, seed=4),
                   start=[bad], points_m=pts)
    assert res.history_t[0] == pytest.approx(start, rel=1e-12)
    assert all(b >= a - 1e-15 for a, b in zip(res.history_t, res.history_t[1:], strict=False))
    assert res.objective_t >= 1.5 * start
    assert res.objective_t == pytest.approx(objective_field(res.arrangement, pts), rel=1e-12)


def test_force_map_round_trip_and_interpolation(tmp_path) -> None:
    gap, lat, yaw = np.array([0.0, 0.01]), np.array([0.0, 0.02]), np.array([0.0, 0.2])
    f = np.arange(24, dtype=float).reshape(2, 2, 2, 3)
    fm = ForceMap(gap, lat, yaw, f, -f, {"note": "test"})
    back = ForceMap.load(fm.save(tmp_path / "m.npz"))
    np.testing.assert_array_equal(back.force_n, f)
    assert back.meta == {"note": "test"}
    np.testing.assert_allclose(back.at(0.01, 0.0, 0.2)[0], f[1, 0, 1])
    np.testing.assert_allclose(back.at(0.005, 0.0, 0.0)[0], (f[0, 0, 0] + f[1, 0, 0]) / 2)
    assert not back.at(0.02, 0.0, 0.0)[0].any()  # beyond the largest gap: no force


def test_geometry_errors_name_the_field() -> None:
    with pytest.raises(ValueError, match="magnets_per_layer"):
        InterfaceGeometry(magnets_per_layer=7)
    with pytest.raises(ValueError, match="layer_pitch_m"):
        InterfaceGeometry(magnet_size_m=0.01)
    r = run_mars("magnets", "--magnet-size", "9")
    assert r.returncode == 2 and "magnet geometry" in r.stderr


def test_mars_magnets_json_recomputes_from_itself_alone() -> None:
    """The reported objective is recomputed here, with a loop written in this test, from the
    JSON's magnet positions, moment directions, moment and observation points only."""
    r = run_mars("magnets", "--layers", "2", "--generations", "15", "--json", timeout_s=240)
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert set(d["objective_T"]) == {"baseline", "halbach", "optimized"}
    mags = d["arrangement"]["magnets"]
    assert len(mags) == 2 * 12
    k = 1e-7 * d["arrangement"]["moment_am2"]  # mu0 / 4 pi times the moment
    total = 0.0
    for p in d["observation_points_m"]:
        b = np.zeros(3)
        for mag in mags:
            rv = np.array(p) - mag["position_m"]
            dv = np.array(mag["moment_direction"])
            dist = np.linalg.norm(rv)
            b += k * (3 * rv * (dv @ rv) / dist**5 - dv / dist**3)
        total += np.linalg.norm(b)
    recomputed = total / len(d["observation_points_m"])
    assert recomputed == pytest.approx(d["objective_T"]["optimized"], rel=1e-9)
    assert d["gain_vs_baseline_pct"] == pytest.approx(
        100 * (d["objective_T"]["optimized"] / d["objective_T"]["baseline"] - 1), rel=1e-9)
    # the holding forces are those of the arrangements the JSON describes: rebuilt from its
    # orientations and pulled apart with magpylib here; each attracts (positive); only the
    # baseline's ring is symmetric, so only its sideways force vanishes
    from flightstack.magnets.design import arrangements

    rebuilt = arrangements(d, InterfaceGeometry(**{
        k: v for k, v in d["geometry"].items() if k in InterfaceGeometry.__dataclass_fields__}))
    for name, arr in rebuilt.items():
        force = force_on_male(arr)[0]
        assert d["holding_force_n"][name] == pytest.approx(force[2], rel=1e-9), name
        assert force[2] > 0.0, name
    base = force_on_male(rebuilt["baseline"])[0]
    assert np.abs(base[:2]).max() < 1e-6 * base[2]
