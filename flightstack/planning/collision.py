"""The assembly's footprint against a map's obstacles, by FCL's exact distances.

The footprint is the assembly's own shape: one box per unit (its square side, docking interfaces
included, and ``UNIT_HEIGHT_M`` for frame, propellers and gear), placed about the centre of mass
and turned with the body's whole attitude, so a plan may pass a gap narrower than the assembly's
span by yawing, and a tilted assembly's raised side is counted. A suspended or dragged payload
hangs outside it (docs/known-limits.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import fcl
import numpy as np

from flightstack.model.config import MarsConfig
from flightstack.model.geometry import mass_properties
from flightstack.model.rotations import rotation_matrices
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
    def unit_half_diagonal_m(self) -> float:
        """A unit box's half-diagonal: its centre's distance less this bounds the box's."""
        return 0.5 * math.sqrt(sum(v * v for v in self.box_m))


def level_rotation(yaw: float) -> np.ndarray:
    """The body-to-world rotation of a level body at ``yaw``."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class Scene:
    """A map's obstacles and one footprint, ready for distance queries."""

    def __init__(self, obstacle_map: ObstacleMap, footprint: Footprint) -> None:
        self.map = obstacle_map
        self.footprint = footprint
        self._obstacles: list[fcl.CollisionObject] = []
        # per obstacle what a point's exact distance to it needs (a cheap lower bound for a
        # unit's box: that distance from the box's centre less its half-diagonal)
        boxes, cylinders = [], []
        for ob in obstacle_map.obstacles:
            if isinstance(ob, Box):
                shape = fcl.Box(*ob.size_m)
                rot = level_rotation(ob.yaw_rad)
                boxes.append((*ob.center_m, ob.yaw_rad, *(v / 2 for v in ob.size_m)))
            else:
                assert isinstance(ob, Cylinder)
                shape = fcl.Cylinder(ob.radius, ob.height_m)
                rot = np.eye(3)
                cylinders.append((*ob.center_xy_m, ob.radius, ob.height_m))
            self._obstacles.append(fcl.CollisionObject(
                shape, fcl.Transform(rot, np.array(ob.center_m, dtype=float))))
        self._boxes = np.array(boxes, dtype=float).reshape(-1, 7)
        self._cylinders = np.array(cylinders, dtype=float).reshape(-1, 4)
        self._units = [fcl.CollisionObject(fcl.Box(*footprint.box_m), fcl.Transform())
                       for _ in footprint.centers_m]
        self._unit_radius_m = footprint.unit_half_diagonal_m
        self._request = fcl.DistanceRequest(enable_signed_distance=True)

    def point_distances(self, points_m: np.ndarray) -> np.ndarray:
        """``(m, n_obstacles)`` exact distances of ``(m, 3)`` points to every obstacle (0 inside;
        boxes first, then cylinders, as the map lists them)."""
        pts = np.asarray(points_m, dtype=float).reshape(-1, 3)
        b = self._boxes
        d = pts[:, None, 0:2] - b[None, :, 0:2]
        c, s = np.cos(b[:, 3]), np.sin(b[:, 3])
        lx = c * d[..., 0] + s * d[..., 1]
        ly = -s * d[..., 0] + c * d[..., 1]
        qx = np.maximum(np.abs(lx) - b[:, 4], 0.0)
        qy = np.maximum(np.abs(ly) - b[:, 5], 0.0)
        qz = np.maximum(np.abs(pts[:, None, 2] - b[:, 2]) - b[:, 6], 0.0)
        box = np.sqrt(qx * qx + qy * qy + qz * qz)
        cy = self._cylinders
        across = np.maximum(np.hypot(pts[:, None, 0] - cy[:, 0], pts[:, None, 1] - cy[:, 1])
                            - cy[:, 2], 0.0)
        z = pts[:, None, 2]
        along = np.maximum(np.maximum(-cy[:, 3] - z, z), 0.0)  # from the floor up to -height
        return np.concatenate([box, np.hypot(across, along)], axis=1)

    def _bounds(self, positions_m: np.ndarray, rotations: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
        """Every unit's centre, ``(n, units, 3)``, and its lower bounds against every obstacle,
        ``(n, units, obstacles)``, at ``n`` poses."""
        centres = positions_m[:, None, :] + np.einsum("nij,uj->nui", rotations,
                                                      self.footprint.centers_m)
        n, u, _ = centres.shape
        bounds = self.point_distances(centres.reshape(-1, 3)).reshape(n, u, -1)
        return centres, bounds - self._unit_radius_m

    def _measured(self, centres: np.ndarray, rotation: np.ndarray, bounds: np.ndarray,
                  within_m: float) -> float:
        """One pose's clearance from its bounds, FCL measuring only the pairs whose bound
        could matter, nearest first: below ``within_m`` the first found; above, the least."""
        order = np.argsort(bounds, axis=None)
        best, placed = math.inf, set()
        n_ob = bounds.shape[1]
        for flat in order.tolist():
            bound = float(bounds.flat[flat])
            if bound >= best or bound >= within_m:
                return min(best, bound)
            u, i = divmod(flat, n_ob)
            if u not in placed:
                self._units[u].setTransform(fcl.Transform(rotation, centres[u]))
                placed.add(u)
            d = fcl.distance(self._units[u], self._obstacles[i], self._request,
                             fcl.DistanceResult())
            if d < best:
                best = d
                if best < within_m < math.inf:
                    return best
        return best

    def clearance(self, position_m: np.ndarray, rotation: np.ndarray,
                  within_m: float = math.inf) -> float:
        """The smallest distance from the footprint at this pose (``rotation`` body to world)
        to any obstacle; negative when they overlap (the depth). With a finite ``within_m`` the
        answer only tells whether the clearance is below it (the planner's validity test, which
        runs tens of thousands of times a plan): the first distance below it is returned.

        Each unit against each obstacle is bounded from below by the distance of the unit's
        centre less its half-diagonal; FCL measures only the pairs whose bound could matter."""
        if not self._obstacles:
            return math.inf
        rot = np.asarray(rotation, dtype=float)
        centres, bounds = self._bounds(np.asarray(position_m, dtype=float)[None], rot[None])
        return self._measured(centres[0], rot, bounds[0], within_m)

    def clearance_level(self, position_m: np.ndarray, yaw_rad: float,
                        within_m: float = math.inf) -> float:
        """`clearance` of the footprint level at this yaw (the planner's poses)."""
        return self.clearance(position_m, level_rotation(yaw_rad), within_m)

    def clearances(self, positions_m: np.ndarray, rotations: np.ndarray,
                   within_m: float = math.inf) -> np.ndarray:
        """`clearance` at every pose of ``(n, 3)`` positions and ``(n, 3, 3)`` rotations (the
        bounds for all poses at once; FCL only where they come below ``within_m``)."""
        if not self._obstacles:
            return np.full(len(positions_m), math.inf)
        rot = np.asarray(rotations, dtype=float)
        centres, bounds = self._bounds(np.asarray(positions_m, dtype=float), rot)
        out = bounds.min(axis=(1, 2))
        for k in np.flatnonzero(out < within_m):
            out[k] = self._measured(centres[k], rot[k], bounds[k], within_m)
        return out


def flown_clearance(obstacle_map: ObstacleMap, cfg: MarsConfig, times_s: np.ndarray,
                    states: np.ndarray) -> tuple[float, float]:
    """A flight's closest approach to a map's obstacles, the assembly's own footprint at its
    true poses ``(n, 13)``: the clearance and when it was (both judges of a planned flight)."""
    clearance, row = min_clearance(Scene(obstacle_map, Footprint.of(cfg)), states)
    return clearance, float(times_s[row])


def min_clearance(scene: Scene, states: np.ndarray) -> tuple[float, int]:
    """The smallest clearance along ``(n, 13)`` states ``[p, q, v, w]`` (a flight's truth or a
    plan's reference) and the row where it was: poses in the order of their lower bounds, until
    a bound exceeds the least clearance measured."""
    if not scene.map.obstacles:
        return math.inf, 0
    rot = rotation_matrices(states[:, 3:7])
    centres, bounds = scene._bounds(np.asarray(states[:, 0:3], dtype=float), rot)
    lower = bounds.min(axis=(1, 2))
    best, where = math.inf, 0
    for k in np.argsort(lower).tolist():
        if lower[k] >= best:
            break
        c = scene._measured(centres[k], rot[k], bounds[k], math.inf)
        if c < best:
            best, where = c, k
    return best, where
