"""Geometry of a docked assembly: rotor positions, mass properties and the effectiveness `G_M`.

Frames are FRD (x forward, y right, z down). Rotors are ordered unit by unit in configuration
order, and within a unit by PX4 motor number 1..4. A rotor's thrust acts along body -z, so its
torque about the centroid is ``tau_x = -(y - y_V) f`` and ``tau_y = (x - x_V) f``. Its reaction
yaw torque is ``spin * c_z * f`` about +z (down): a counter-clockwise rotor (seen from above, as
motors 1 and 2 spin) pushes the body clockwise from above, which is positive yaw in FRD.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flightstack.model.config import QUAD_X_SPIN, MarsConfig


@dataclass(frozen=True)
class Geometry:
    """Rigid-body and rotor data of one assembly, everything in the assembly frame (SI)."""

    rotor_xy_m: np.ndarray  # (4n, 2) rotor positions
    spin: np.ndarray  # (4n,) +1 counter-clockwise from above (motors 1, 2), -1 clockwise
    c_z_m: np.ndarray  # (4n,) yaw moment per newton
    f_min_n: np.ndarray  # (4n,)
    f_max_n: np.ndarray  # (4n,)
    mass_kg: float  # rigid body: units plus a rigid payload
    centroid_m: np.ndarray  # (3,) centre of mass of the rigid body
    inertia_kgm2: np.ndarray  # (3, 3) about the centroid
    G_M: np.ndarray  # (4, 4n) rotor forces -> [F, Mx, My, Mz] about the centroid

    @property
    def n_rotors(self) -> int:
        return self.rotor_xy_m.shape[0]

    @property
    def rotor_rel_m(self) -> np.ndarray:
        """Rotor positions relative to the centroid (x, y)."""
        return self.rotor_xy_m - self.centroid_m[:2]


def _point_mass_inertia(mass: float, offset: np.ndarray) -> np.ndarray:
    """Parallel-axis term ``m (|d|^2 I - d d^T)`` of a mass displaced by ``offset``."""
    return mass * (float(offset @ offset) * np.eye(3) - np.outer(offset, offset))


def rotor_positions(cfg: MarsConfig) -> np.ndarray:
    """(4n, 2) rotor positions in the assembly frame, unit by unit, motors 1..4."""
    rotors = np.asarray(cfg.unit.rotors_m, dtype=float)
    return np.vstack([np.asarray(u.position_m) + rotors for u in cfg.units])


def mass_properties(cfg: MarsConfig) -> tuple[float, np.ndarray, np.ndarray]:
    """Mass, centroid (3,) and inertia (3, 3) about the centroid of the rigid body.

    Units sit in the plane z = 0; a rigid payload is included with its own inertia; suspended and
    dragging payloads are not part of the rigid body.
    """
    masses = [cfg.unit.mass_kg] * cfg.n_units
    points = [np.array([u.position_m[0], u.position_m[1], 0.0]) for u in cfg.units]
    own = [np.diag(cfg.unit.inertia_kgm2)] * cfg.n_units
    if cfg.payload is not None and cfg.payload.kind == "rigid":
        masses.append(cfg.payload.mass_kg)
        points.append(np.asarray(cfg.payload.position_m, dtype=float))
        own.append(np.diag(cfg.payload.inertia_kgm2))
    m = np.asarray(masses)
    p = np.vstack(points)
    total = float(m.sum())
    centroid = (m[:, None] * p).sum(axis=0) / total
    inertia = sum(
        (j + _point_mass_inertia(mi, pi - centroid) for mi, pi, j in zip(m, p, own, strict=True)),
        start=np.zeros((3, 3)),
    )
    return total, centroid, inertia


def effectiveness_matrix(rotor_rel_xy: np.ndarray, yaw_coeff: np.ndarray) -> np.ndarray:
    """(4, k) map from rotor forces to ``[F, Mx, My, Mz]`` for rotors at ``rotor_rel_xy``.

    ``yaw_coeff`` is ``spin * c_z`` per rotor. Used for both the physical and the virtual rotors.
    """
    rel = np.asarray(rotor_rel_xy, dtype=float)
    return np.vstack([np.ones(rel.shape[0]), -rel[:, 1], rel[:, 0], np.asarray(yaw_coeff)])


def geometry(cfg: MarsConfig) -> Geometry:
    """Compute every geometric quantity of the assembly once."""
    n = cfg.n_units
    xy = rotor_positions(cfg)
    spin = np.tile(np.asarray(QUAD_X_SPIN, dtype=float), n)
    c_z = np.full(4 * n, cfg.unit.c_z_m)
    mass, centroid, inertia = mass_properties(cfg)
    G_M = effectiveness_matrix(xy - centroid[:2], spin * c_z)
    return Geometry(
        rotor_xy_m=xy,
        spin=spin,
        c_z_m=c_z,
        f_min_n=np.full(4 * n, cfg.unit.f_min_n),
        f_max_n=np.full(4 * n, cfg.unit.f_max_n),
        mass_kg=mass,
        centroid_m=centroid,
        inertia_kgm2=inertia,
        G_M=G_M,
    )


def effectiveness(cfg: MarsConfig) -> np.ndarray:
    """`G_M` (4 x 4n): rotor forces to the wrench ``[F, Mx, My, Mz]`` about the centroid."""
    return geometry(cfg).G_M
