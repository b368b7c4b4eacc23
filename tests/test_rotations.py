"""The one quaternion module: the numpy and CasADi wrappers of the same formulas against
independent facts (rotation matrices composed by hand, the identity, stacked rows)."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from flightstack.model.rotations import (
    quat_conjugate,
    quat_conjugate_sx,
    quat_from_euler,
    quat_multiply,
    quat_multiply_sx,
    rotation_matrix,
    rotation_matrix_sx,
)

pytestmark = pytest.mark.concurrent  # judges nothing on the wall clock


def _random_quats(n: int, seed: int = 0) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_product_composes_rotations() -> None:
    """R(a * b) = R(a) R(b): the Hamilton product is rotation composition (body-to-world)."""
    for a, b in zip(_random_quats(20, 1), _random_quats(20, 2), strict=True):
        np.testing.assert_allclose(rotation_matrix(quat_multiply(a, b)),
                                   rotation_matrix(a) @ rotation_matrix(b), atol=1e-12)


def test_rotation_matrix_of_a_yaw_against_the_closed_form() -> None:
    yaw = 0.7
    c, s = np.cos(yaw), np.sin(yaw)
    np.testing.assert_allclose(rotation_matrix(quat_from_euler(0.0, 0.0, yaw)),
                               [[c, -s, 0], [s, c, 0], [0, 0, 1]], atol=1e-12)


def test_stacked_rows_match_one_by_one_and_conjugate_inverts() -> None:
    qs, r = _random_quats(7, 3), _random_quats(1, 4)[0]
    rows = quat_multiply(qs, r)
    assert rows.shape == (7, 4)
    for q, got in zip(qs, rows, strict=True):
        np.testing.assert_allclose(got, quat_multiply(q, r), atol=1e-15)
    np.testing.assert_allclose(quat_multiply(r, quat_conjugate(r)), [1, 0, 0, 0], atol=1e-12)


def test_casadi_variants_evaluate_like_numpy() -> None:
    a, b = ca.SX.sym("a", 4), ca.SX.sym("b", 4)
    f = ca.Function("f", [a, b], [quat_multiply_sx(quat_conjugate_sx(a), b),
                                  ca.reshape(rotation_matrix_sx(a), 9, 1)])
    for qa, qb in zip(_random_quats(5, 5), _random_quats(5, 6), strict=True):
        prod, rot = f(qa, qb)
        np.testing.assert_allclose(np.array(prod).ravel(),
                                   quat_multiply(quat_conjugate(qa), qb), atol=1e-12)
        np.testing.assert_allclose(np.array(rot).reshape(3, 3, order="F"), rotation_matrix(qa),
                                   atol=1e-12)


@pytest.mark.parametrize("bad", [np.zeros(3), np.zeros((2, 3))])
def test_wrong_shapes_are_refused(bad) -> None:
    with pytest.raises((ValueError, TypeError)):
        quat_multiply(bad, np.array([1.0, 0, 0, 0]))
