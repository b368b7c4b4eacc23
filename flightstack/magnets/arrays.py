"""Magnet arrays of the docking interface: geometry, the dipole field and the arrangement objective.

The paper ("Self-locking Arrangement Optimization") embeds identical cube magnets in the outer
surface of the male cone and the inner surface of the female funnel; each magnet's moment takes
one of six orientations of its slot. Its objective is the mean, over observation points on the
contact surface, of the summed field magnitudes of the magnets (eq. ``magnet optimize``), with
the point-dipole field ``B = mu0/(4 pi) (3 r (d.r)/|r|^5 - d/|r|^3)`` (eq. ``dipole``).

The paper does not give the interface's dimensions; every one is a field of `InterfaceGeometry`
with the value chosen here. Frame: the docking axis is z; the male cone points along +z into
the female and narrows towards +z. Slot ``k`` of layer ``l`` sits at azimuth ``2 pi k / M`` and
height ``l * pitch``; its frame is the outward cone normal ``n``, the azimuthal tangent ``t`` and
``s = n x t`` (along the cone, towards its base). Orientation indices: 0 ``+n``, 1 ``-n``,
2 ``+t``, 3 ``-t``, 4 ``+s``, 5 ``-s`` (``o ^ 1`` is the opposite moment).

Two objectives, both in tesla:

* ``objective_paper``: the paper's literal one, ``mean_j sum_i |B_i(r_j)|``. A magnet's field
  magnitude does not change when its moment is reversed, so this objective cannot tell a polarity
  pattern from any other (the baseline and every layer-wise grouping with the same axes score
  alike), and it ignores that neighbouring fields cancel.
* ``objective_field``: ``mean_j |sum_i B_i(r_j)|``, the magnitude of the field the array makes,
  which is what an exact field solver (the paper's ANSYS check, magpylib here) measures. This
  is the one the optimiser maximises; reports give both.

The layer-wise parametrisation (the paper's Algorithm): each layer's magnets form two groups of
equal size with opposite moments; a layer is one orientation and a mask of who is in group A.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

MU0 = 4e-7 * math.pi  # vacuum permeability [T m / A] (the SI value to 1e-10)
GRADES_T = {  # nominal remanence of sintered NdFeB grades [T] (mid-range of the usual tolerance)
    "N35": 1.19, "N38": 1.24, "N40": 1.27, "N42": 1.30, "N45": 1.34, "N48": 1.39, "N50": 1.42,
    "N52": 1.45}
N_ORIENTATIONS = 6


@dataclass(frozen=True)
class InterfaceGeometry:
    """The docking cone and its magnet slots (every dimension the paper leaves open, chosen)."""

    layers: int = 7
    magnet_size_m: float = 0.005  # cube side
    grade: str = "N42"
    magnets_per_layer: int = 12  # even: two groups of equal size
    base_radius_m: float = 0.024  # contact-surface radius at the first layer
    half_angle_deg: float = 8.0  # cone half-angle
    layer_pitch_m: float = 0.006  # along the axis
    wall_m: float = 0.001  # shell between a magnet's face and the contact surface
    points_per_layer: int = 3  # observation rings per layer (along the axis)
    points_azimuth: int = 72  # observation points per ring

    def __post_init__(self) -> None:
        checks = [
            ("layers", self.layers >= 1, "at least 1"),
            ("magnet_size_m", self.magnet_size_m > 0, "positive"),
            ("grade", self.grade in GRADES_T, f"one of {', '.join(GRADES_T)}"),
            ("magnets_per_layer", self.magnets_per_layer >= 2 and self.magnets_per_layer % 2 == 0,
             "an even number of at least 2"),
            ("half_angle_deg", 0.0 <= self.half_angle_deg < 45.0, "in [0, 45)"),
            ("layer_pitch_m", self.layer_pitch_m >= self.magnet_size_m,
             "at least the magnet size (slots would overlap)"),
            ("wall_m", self.wall_m >= 0, "non-negative"),
            ("points_per_layer", self.points_per_layer >= 1, "at least 1"),
            ("points_azimuth", self.points_azimuth >= 4, "at least 4"),
        ]
        for name, ok, what in checks:
            if not ok:
                raise ValueError(f"magnet geometry: {name} = {getattr(self, name)!r}: "
                                 f"must be {what}")
        top = float(self.contact_radius_m((self.layers - 1) * self.layer_pitch_m))
        tip = top - self.wall_m - self.magnet_size_m
        if tip <= 0:
            raise ValueError(f"magnet geometry: layers = {self.layers}: the cone closes before the "
                             "last layer (raise base_radius_m or lower half_angle_deg)")
        # neighbours in a ring must not touch: centre chord at least the cube's face diagonal
        r_centre = top - self.wall_m - self.magnet_size_m / 2
        chord = 2 * r_centre * math.sin(math.pi / self.magnets_per_layer)
        if chord < math.sqrt(2) * self.magnet_size_m:
            raise ValueError(
                f"magnet geometry: magnets_per_layer = {self.magnets_per_layer}: magnets of the "
                f"last layer would touch (centre chord {chord * 1e3:.2f} mm < "
                f"{math.sqrt(2) * self.magnet_size_m * 1e3:.2f} mm)")

    @property
    def remanence_t(self) -> float:
        return GRADES_T[self.grade]

    @property
    def moment_am2(self) -> float:
        """Dipole moment of one uniformly magnetised cube: ``Br a^3 / mu0``."""
        return self.remanence_t * self.magnet_size_m**3 / MU0

    @property
    def n_magnets(self) -> int:
        return self.layers * self.magnets_per_layer

    def contact_radius_m(self, z_m: float | np.ndarray) -> float | np.ndarray:
        """Radius of the contact surface at height ``z_m`` (layer index times pitch)."""
        return self.base_radius_m - np.asarray(z_m) * math.tan(math.radians(self.half_angle_deg))

    def with_layers(self, layers: int) -> InterfaceGeometry:
        from dataclasses import replace

        return replace(self, layers=layers)


@dataclass(frozen=True)
class Slots:
    """Every slot of one side: centre (N, 3) and its frame ``n, t, s`` (N, 3 each), in metres."""

    centres_m: np.ndarray
    normal: np.ndarray
    tangent: np.ndarray
    along: np.ndarray
    layer: np.ndarray  # (N,) layer index of each slot

    def axes(self) -> np.ndarray:
        """(N, 3, 3): the slot frame, row k = the direction of orientation axis k."""
        return np.stack([self.normal, self.tangent, self.along], axis=1)


def _frames(geom: InterfaceGeometry) -> tuple[np.ndarray, ...]:
    m = geom.magnets_per_layer
    layer = np.repeat(np.arange(geom.layers), m)
    phi = np.tile(2 * np.pi * np.arange(m) / m, geom.layers)
    a = math.radians(geom.half_angle_deg)
    z = layer * geom.layer_pitch_m
    rho = geom.contact_radius_m(z)
    contact = np.column_stack([rho * np.cos(phi), rho * np.sin(phi), z])
    normal = np.column_stack([math.cos(a) * np.cos(phi), math.cos(a) * np.sin(phi),
                              np.full_like(phi, math.sin(a))])
    tangent = np.column_stack([-np.sin(phi), np.cos(phi), np.zeros_like(phi)])
    along = np.cross(normal, tangent)
    return contact, normal, tangent, along, layer


def male_slots(geom: InterfaceGeometry) -> Slots:
    """Slots of the male cone: inside the contact surface by the wall and half a magnet."""
    contact, n, t, s, layer = _frames(geom)
    depth = geom.wall_m + geom.magnet_size_m / 2
    return Slots(contact - depth * n, n, t, s, layer)


def female_slots(geom: InterfaceGeometry) -> Slots:
    """Slots of the female funnel: outside the contact surface, facing the male's slots."""
    contact, n, t, s, layer = _frames(geom)
    depth = geom.wall_m + geom.magnet_size_m / 2
    return Slots(contact + depth * n, n, t, s, layer)


def observation_points(geom: InterfaceGeometry) -> np.ndarray:
    """Points on the contact surface over the height of the layers (J, 3) [m]."""
    pitch = geom.layer_pitch_m
    nz = geom.layers * geom.points_per_layer
    z = -pitch / 2 + (np.arange(nz) + 0.5) * pitch / geom.points_per_layer
    phi = 2 * np.pi * (np.arange(geom.points_azimuth) + 0.5) / geom.points_azimuth
    zz, pp = np.meshgrid(z, phi, indexing="ij")
    rho = geom.contact_radius_m(zz)
    return np.column_stack([(rho * np.cos(pp)).ravel(), (rho * np.sin(pp)).ravel(), zz.ravel()])


# ------------------------------------------------------------------------------------- field


def dipole_field_each(positions_m: np.ndarray, moments_am2: np.ndarray,
                      points_m: np.ndarray) -> np.ndarray:
    """Field of every dipole at every point (N, J, 3) [T], the paper's eq. ``dipole``."""
    r = points_m[None, :, :] - positions_m[:, None, :]
    dist = np.linalg.norm(r, axis=-1, keepdims=True)
    d = moments_am2[:, None, :]
    dot = np.sum(d * r, axis=-1, keepdims=True)
    return MU0 / (4 * np.pi) * (3 * r * dot / dist**5 - d / dist**3)


def dipole_field(positions_m: np.ndarray, moments_am2: np.ndarray,
                 points_m: np.ndarray) -> np.ndarray:
    """Summed field of the dipoles at every point (J, 3) [T]."""
    return dipole_field_each(positions_m, moments_am2, points_m).sum(axis=0)


# ---------------------------------------------------------------------------- arrangements


@dataclass(frozen=True)
class Arrangement:
    """One side's magnets: the geometry and an orientation index (0..5) per slot."""

    geometry: InterfaceGeometry
    orientation: np.ndarray  # (N,) ints
    name: str = "arrangement"

    def __post_init__(self) -> None:
        o = np.asarray(self.orientation)
        if o.shape != (self.geometry.n_magnets,) or o.min() < 0 or o.max() >= N_ORIENTATIONS:
            raise ValueError(f"{self.name}: expected {self.geometry.n_magnets} orientation "
                             f"indices in 0..5, got shape {o.shape}")

    def directions(self, slots: Slots | None = None) -> np.ndarray:
        """Unit moment directions (N, 3) in the interface frame."""
        slots = slots or male_slots(self.geometry)
        o = np.asarray(self.orientation)
        sign = np.where(o % 2 == 0, 1.0, -1.0)
        return sign[:, None] * slots.axes()[np.arange(len(o)), o // 2]

    def moments_am2(self) -> np.ndarray:
        return self.geometry.moment_am2 * self.directions()

    def female_directions(self) -> np.ndarray:
        """The female counterpart that attracts: the male moment mirrored through the contact
        surface and reversed, ``d_f = (2 n n^T - I) d_m`` (facing normal moments aligned,
        side-by-side tangential ones opposed)."""
        slots = male_slots(self.geometry)
        d = self.directions(slots)
        n = slots.normal
        return 2 * np.sum(n * d, axis=1, keepdims=True) * n - d

    def rotated(self, steps: int) -> Arrangement:
        """The male ring turned by ``steps`` slot pitches about the axis (the separation servo)."""
        m = self.geometry.magnets_per_layer
        o = np.asarray(self.orientation).reshape(self.geometry.layers, m)
        return Arrangement(self.geometry, np.roll(o, steps, axis=1).ravel(),
                           f"{self.name} turned {steps}")

    def to_dict(self) -> dict[str, object]:
        """Every magnet's position [m], moment direction and moment [A m^2]: enough to recompute
        the field without this module."""
        slots = male_slots(self.geometry)
        d = self.directions(slots)
        return {"name": self.name, "moment_am2": self.geometry.moment_am2,
                "magnets": [{"position_m": [float(v) for v in c], "moment_direction":
                             [float(v) for v in di], "layer": int(layer), "orientation": int(o)}
                            for c, di, layer, o in zip(slots.centres_m, d, slots.layer,
                                                       self.orientation, strict=True)]}


def baseline(geom: InterfaceGeometry) -> Arrangement:
    """The plain arrangement: every north pole facing the contact surface (+n)."""
    return Arrangement(geom, np.zeros(geom.n_magnets, dtype=int), "baseline")


HALBACH_CYCLES = ((0, 2, 1, 3), (0, 3, 1, 2))  # +n, +t, -n, -t and its mirror, along the ring


def halbach(geom: InterfaceGeometry, cycle: tuple[int, int, int, int] = HALBACH_CYCLES[0]
            ) -> Arrangement:
    """A hand-designed Halbach ring: the moment turns by 90 degrees from slot to slot in the
    n-t plane (`best_halbach` picks the sense that is strong on the contact side)."""
    m = geom.magnets_per_layer
    row = np.array([cycle[k % 4] for k in range(m)])
    return Arrangement(geom, np.tile(row, geom.layers), "halbach")


def best_halbach(geom: InterfaceGeometry, points_m: np.ndarray | None = None) -> Arrangement:
    pts = observation_points(geom) if points_m is None else points_m
    return max((halbach(geom, c) for c in HALBACH_CYCLES),
               key=lambda a: objective_field(a, pts))


def layerwise(geom: InterfaceGeometry, orientation_per_layer: np.ndarray,
              group_a: np.ndarray, name: str = "optimized") -> Arrangement:
    """The paper's parametrisation: layer ``l``'s group A (mask row ``l``) takes orientation
    ``orientation_per_layer[l]``, group B the opposite one."""
    o = np.asarray(orientation_per_layer, dtype=int)
    mask = np.asarray(group_a, dtype=bool).reshape(geom.layers, geom.magnets_per_layer)
    if o.shape != (geom.layers,) or np.any(mask.sum(axis=1) != geom.magnets_per_layer // 2):
        raise ValueError("layer-wise arrangement: one orientation per layer and a group-A mask "
                         "with half of each layer's magnets")
    per = np.where(mask, o[:, None], o[:, None] ^ 1)
    return Arrangement(geom, per.ravel(), name)


# ------------------------------------------------------------------------------- objectives


def objective_field(arr: Arrangement, points_m: np.ndarray) -> float:
    """``mean_j |sum_i B_i(r_j)|`` [T]: the magnitude of the array's field on the surface."""
    b = dipole_field(male_slots(arr.geometry).centres_m, arr.moments_am2(), points_m)
    return float(np.linalg.norm(b, axis=1).mean())


def objective_paper(arr: Arrangement, points_m: np.ndarray) -> float:
    """``mean_j sum_i |B_i(r_j)|`` [T], the paper's eq. ``magnet optimize`` as printed."""
    b = dipole_field_each(male_slots(arr.geometry).centres_m, arr.moments_am2(), points_m)
    return float(np.linalg.norm(b, axis=2).sum(axis=0).mean())


@dataclass
class FieldTable:
    """The field of every slot's magnet along each slot axis at every point, precomputed, so that
    any arrangement's field is a signed sum of rows: a population is one matrix product."""

    geometry: InterfaceGeometry
    points_m: np.ndarray
    table: np.ndarray = field(init=False)  # (3N, 3J): row 3 i + k = magnet i along axis k

    def __post_init__(self) -> None:
        slots = male_slots(self.geometry)
        axes = slots.axes()  # (N, 3, 3)
        n = self.geometry.n_magnets
        pos = np.repeat(slots.centres_m, 3, axis=0)
        mom = self.geometry.moment_am2 * axes.reshape(3 * n, 3)
        self.table = dipole_field_each(pos, mom, self.points_m).reshape(3 * n, -1)

    def weights(self, orientations: np.ndarray) -> np.ndarray:
        """(P, 3N) signed one-hot rows of a population of orientation vectors (P, N)."""
        o = np.atleast_2d(orientations)
        p, n = o.shape
        w = np.zeros((p, 3 * n))
        rows = np.repeat(np.arange(p), n)
        cols = (3 * np.arange(n))[None, :] + o // 2
        w[rows, cols.ravel()] = np.where(o % 2 == 0, 1.0, -1.0).ravel()
        return w

    def objective(self, orientations: np.ndarray) -> np.ndarray:
        """``objective_field`` of every row of a population (P, N) -> (P,) [T]."""
        b = (self.weights(orientations) @ self.table).reshape(len(np.atleast_2d(orientations)),
                                                               -1, 3)
        return np.linalg.norm(b, axis=2).mean(axis=1)
