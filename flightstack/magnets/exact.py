"""Exact fields and forces of the docking magnets with magpylib (uniformly magnetised cuboids).

The dipole model (`flightstack.magnets.arrays`) is what the optimiser searches with; this module
checks its answers with magpylib's closed-form cuboid fields and computes what the docking model
needs: the force and torque on the male array from the female one as the male is withdrawn along the
axis (``gap``), offset sideways (``lateral``, along x) and turned about the axis (``yaw``). The
force map is a table over those three, written to an ``.npz`` file that `ForceMap.load` reads
back with linear interpolation.

Forces come from magpylib's ``getFT`` (the target magnets are cut into ``meshing`` cells each and
the field gradient is taken by finite differences); ``MESHING = 8`` (2 x 2 x 2 cells) agrees
with 27 cells to about 1 % at contact, where the gradients are steepest.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import magpylib as magpy
import numpy as np
from scipy.interpolate import RegularGridInterpolator
from scipy.spatial.transform import Rotation

from flightstack.magnets.arrays import Arrangement, female_slots, male_slots

MESHING = 8
# the force map's default grid: axial gap and lateral offset [m], yaw about the axis [rad]
MAP_GAPS_M = np.array([0.0, 2.0, 5.0, 10.0, 20.0, 30.0]) * 1e-3
MAP_LATERALS_M = np.array([0.0, 10.0, 20.0, 35.0]) * 1e-3
MAP_YAWS_RAD = np.radians([0.0, 7.5, 15.5])


def cuboids(arr: Arrangement, female: bool = False) -> magpy.Collection:
    """The male array (or its attracting female counterpart) as magpylib cuboids in slots."""
    geom = arr.geometry
    slots = female_slots(geom) if female else male_slots(geom)
    d = arr.female_directions() if female else arr.directions(slots)
    magnets = []
    for centre, axes, direction in zip(slots.centres_m, slots.axes(), d, strict=True):
        magnets.append(magpy.magnet.Cuboid(
            dimension=(geom.magnet_size_m,) * 3,
            polarization=axes @ (geom.remanence_t * direction),  # in the cube's own frame
            position=centre, orientation=Rotation.from_matrix(axes.T)))
    return magpy.Collection(*magnets)


def exact_field(arr: Arrangement, points_m: np.ndarray) -> np.ndarray:
    """Field of the male array at the points (J, 3) [T]."""
    return np.asarray(magpy.getB(cuboids(arr), points_m)).reshape(-1, 3)


def force_on_male(arr: Arrangement, gap_m: float = 0.0, lateral_m: float = 0.0,
                  yaw_rad: float = 0.0, female: Arrangement | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Force [N] and torque [N m] (about the interface origin) on the male array, withdrawn by
    ``gap_m`` along -z, shifted by ``lateral_m`` along x and turned by ``yaw_rad`` about z, from
    the female array of ``female`` (default: the one that attracts ``arr`` in place)."""
    male = cuboids(arr)
    male.rotate_from_angax(math.degrees(yaw_rad), "z", anchor=(0.0, 0.0, 0.0))
    male.move((lateral_m, 0.0, -gap_m))
    fem = cuboids(female or arr, female=True)
    f, t = magpy.getFT(fem, male, pivot=(0.0, 0.0, 0.0), meshing=MESHING)
    return np.asarray(f, dtype=float), np.asarray(t, dtype=float)


def holding_force_n(arr: Arrangement) -> float:
    """Axial attraction at contact [N] (positive: the male is pulled into the female)."""
    return float(force_on_male(arr)[0][2])


def separation(arr: Arrangement) -> dict[str, float]:
    """The servo turn (whole slot pitches) that repels most at contact, and that force [N]."""
    m = arr.geometry.magnets_per_layer
    best_k, best_f = 0, math.inf
    for k in range(1, m):
        f = float(force_on_male(arr.rotated(k), female=arr)[0][2])
        if f < best_f:
            best_k, best_f = k, f
    return {"turn_deg": 360.0 * best_k / m, "axial_force_n": best_f}


@dataclass(frozen=True)
class ForceMap:
    """Force and torque on the male array over (gap, lateral offset, yaw): the docking model's
    magnetic interaction. Arrays: ``force_n`` and ``torque_nm`` of shape (G, L, Y, 3)."""

    gap_m: np.ndarray
    lateral_m: np.ndarray
    yaw_rad: np.ndarray
    force_n: np.ndarray
    torque_nm: np.ndarray
    meta: dict[str, object]

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, gap_m=self.gap_m, lateral_m=self.lateral_m, yaw_rad=self.yaw_rad,
                 force_n=self.force_n, torque_nm=self.torque_nm,
                 meta=np.array(json.dumps(self.meta)))
        return path

    @staticmethod
    def load(path: str | Path) -> ForceMap:
        with np.load(path) as z:
            return ForceMap(z["gap_m"], z["lateral_m"], z["yaw_rad"], z["force_n"],
                            z["torque_nm"], json.loads(str(z["meta"])))

    def at(self, gap_m: float, lateral_m: float, yaw_rad: float) -> tuple[np.ndarray, np.ndarray]:
        """Linear interpolation; beyond the largest gap the force is zero, other axes clamp."""
        if gap_m > self.gap_m[-1]:
            return np.zeros(3), np.zeros(3)
        q = np.array([[np.clip(gap_m, self.gap_m[0], self.gap_m[-1]),
                       np.clip(lateral_m, self.lateral_m[0], self.lateral_m[-1]),
                       np.clip(yaw_rad, self.yaw_rad[0], self.yaw_rad[-1])]])
        axes = (self.gap_m, self.lateral_m, self.yaw_rad)
        f = RegularGridInterpolator(axes, self.force_n)(q)[0]
        t = RegularGridInterpolator(axes, self.torque_nm)(q)[0]
        return f, t


def force_map(arr: Arrangement, gaps_m: np.ndarray, laterals_m: np.ndarray,
              yaws_rad: np.ndarray, progress=None) -> ForceMap:
    """Evaluate `force_on_male` on the grid (each axis increasing; one getFT call per cell)."""
    shape = (len(gaps_m), len(laterals_m), len(yaws_rad), 3)
    force, torque = np.zeros(shape), np.zeros(shape)
    total, done = shape[0] * shape[1] * shape[2], 0
    for i, g in enumerate(gaps_m):
        for j, e in enumerate(laterals_m):
            for k, y in enumerate(yaws_rad):
                force[i, j, k], torque[i, j, k] = force_on_male(arr, g, e, y)
                done += 1
                if progress:
                    progress("force map", done, total)
    meta = {"arrangement": arr.name, "geometry": arr.geometry.__dict__, "meshing": MESHING,
            "frame": "z along the docking axis (male into female); gap: male withdrawn along "
                     "-z; lateral: male shifted along +x; yaw: male turned about +z; force and "
                     "torque (about the interface origin) on the male, newtons / N m"}
    return ForceMap(np.asarray(gaps_m, float), np.asarray(laterals_m, float),
                    np.asarray(yaws_rad, float), force, torque, meta)
