"""The assembly's footprint against a map's obstacles, by FCL's exact distances.

The footprint is the assembly's own shape: one box per unit (its square side, docking interfaces
included, and ``UNIT_HEIGHT_M`` for frame, propellers and gear), placed about the centre of mass
and turned with the body's whole attitude, so a plan may pass a gap narrower than the assembly's
span by yawing, and a tilted assembly's raised side is counted. A suspended or dragged payload
hangs outside it (the README's known limits).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import fcl
import numpy as np

from flightstack.model.config import MarsConfig
from flightstack.model.geometry import mass_properties
from flightstack.model.rotations import rotation_rows
from flightstack.planning.maps import Box, Cylinder, ObstacleMap

UNIT_HEIGHT_M = 0.2  # frame, propellers above it and landing gear below it


@dataclass(frozen=True)
class Footprint:
    """One box per unit in the body frame (FRD, origin at the centre of mass)."""

    centers_m: np.ndarray  # (n, 3)
    box_m: tuple[float, float, float]

    @classmethod
    def of(cls, cfg: MarsConfig, height_m: float = UNIT_HEIGHT_M) -> Footprint:
        _, centroid, _ = mass_properties(cfg)
        units = np.array([[*u.position_m, 0.0] for u in cfg.units])
        s = cfg.unit.size_m
        return cls(units - centroid, (s, s, height_m))

    @property
    def radius_m(self) -> float:
        """The bounding sphere's radius about the centre of mass."""
        half = 0.5 * math.sqrt(sum(v * v for v in self.box_m))
        return float(np.max(np.linalg.norm(self.centers_m, axis=1))) + half


def _rz(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class Scene:
    """A map's obstacles and one footprint, ready for distance queries."""

    def __init__(self, obstacle_map: ObstacleMap, footprint: Footprint) -> None:
        self.map = obstacle_map
        self.footprint = footprint
        self._obstacles: list[fcl.CollisionObject] = []
        centres, radii = [], []
        for ob in obstacle_map.obstacles:
            if isinstance(ob, Box):
                shape = fcl.Box(*ob.size_m)
                rot = _rz(ob.yaw_rad)
            else:
                assert isinstance(ob, Cylinder)
                shape = fcl.Cylinder(ob.radius, ob.height_m)
                rot = np.eye(3)
            self._obstacles.append(fcl.CollisionObject(
                shape, fcl.Transform(rot, np.array(ob.center_m, dtype=float))))
            centres.append(ob.center_m)
            radii.append(ob.radius_m)
        self._spheres = [(*c, r) for c, r in zip(centres, radii, strict=True)]
        self._units = [fcl.CollisionObject(fcl.Box(*footprint.box_m), fcl.Transform())
                       for _ in footprint.centers_m]
        self._request = fcl.DistanceRequest(enable_signed_distance=True)
        self._radius_m = footprint.radius_m

    def clearance(self, position_m: np.ndarray, rotation: np.ndarray,
                  within_m: float = math.inf) -> float:
        """The smallest distance from the footprint at this pose (``rotation`` body to world)
        to any obstacle; negative when they overlap (the depth). With a finite ``within_m`` the
        answer only tells whether the clearance is below it (the planner's validity test, which
        runs tens of thousands of times a plan): obstacles whose bounding spheres lie farther
        than that from the footprint's are skipped, and the first distance below it is
        returned."""
        px, py, pz = (float(v) for v in position_m)
        radius = self._radius_m
        reach = within_m + radius
        near, bound = [], math.inf
        for i, (cx, cy, cz, r) in enumerate(self._spheres):
            gap = math.sqrt((cx - px) ** 2 + (cy - py) ** 2 + (cz - pz) ** 2) - r
            if gap < reach:
                near.append(i)
            bound = min(bound, gap - radius)
        if not near:
            return bound
        p = np.array([px, py, pz])
        best = math.inf
        for unit, centre in zip(self._units, self.footprint.centers_m, strict=True):
            unit.setTransform(fcl.Transform(rotation, p + rotation @ centre))
            for i in near:
                d = fcl.distance(unit, self._obstacles[i], self._request, fcl.DistanceResult())
                if d < best:
                    best = d
                    if best < within_m < math.inf:
                        return best
        return best

    def clearance_level(self, position_m: np.ndarray, yaw_rad: float,
                        within_m: float = math.inf) -> float:
        """`clearance` of the footprint level at this yaw (the planner's poses)."""
        return self.clearance(position_m, _rz(yaw_rad), within_m)

    def clearances(self, positions_m: np.ndarray, rotations: np.ndarray) -> np.ndarray:
        """`clearance` at every pose of ``(n, 3)`` positions and ``(n, 3, 3)`` rotations."""
        return np.array([self.clearance(p, r) for p, r in zip(positions_m, rotations,
                                                               strict=True)])


def rotations(quaternions: np.ndarray) -> np.ndarray:
    """``(n, 3, 3)`` body-to-world rotations of ``(n, 4)`` quaternions ``[w, x, y, z]``."""
    q = np.asarray(quaternions, dtype=float)
    rows = rotation_rows(q[:, 0], q[:, 1], q[:, 2], q[:, 3])
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=1)


def min_clearance(scene: Scene, states: np.ndarray) -> tuple[float, int]:
    """The smallest clearance along ``(n, 13)`` states ``[p, q, v, w]`` (a flight's truth or a
    plan's reference) and the row where it was."""
    c = scene.clearances(states[:, 0:3], rotations(states[:, 3:7]))
    i = int(np.argmin(c))
    return float(c[i]), i
