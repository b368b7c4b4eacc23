"""MARS configuration: the TOML schema of one assembly, its validation, and the built-in library.

A configuration names one unit type (optionally from a preset), where each unit sits in the
assembly frame (FRD: x forward, y right, z down) and an optional payload. Every problem is reported
as a `ConfigError` naming the file and the field.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

from flightstack.model.presets import PRESETS

GRAVITY_MPS2 = 9.80665
MIN_THRUST_TO_WEIGHT = 1.3
_TOL_M = 1e-6

# Quad-X quadrant of each motor (1..4): sign of x and of y in FRD.
QUAD_X_SIGNS = ((1, 1), (-1, -1), (1, -1), (-1, 1))
# Spin seen from above: +1 counter-clockwise (motors 1, 2), -1 clockwise (motors 3, 4).
QUAD_X_SPIN = (1, 1, -1, -1)

PAYLOAD_KINDS = ("rigid", "suspended", "dragging", "sloshing")


class ConfigError(ValueError):
    """An invalid configuration; the message names the file, the field and what is wrong."""

    def __init__(self, source: str, field_name: str, problem: str) -> None:
        self.source = source
        self.field = field_name
        self.problem = problem
        super().__init__(f"{source}: {field_name}: {problem}")


def read_toml(path: str | Path) -> dict[str, Any]:
    """A TOML file's tables and fields, or ConfigError naming the file (missing, not TOML)."""
    src = str(path)
    try:
        return tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ConfigError(src, "file", "no such file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(src, "file", f"not valid TOML: {exc}") from exc
    except (UnicodeDecodeError, IsADirectoryError) as exc:
        raise ConfigError(src, "file", f"not readable as text: {exc}") from None


@dataclass(frozen=True)
class UnitSpec:
    """Physical parameters shared by every unit of an assembly (SI units)."""

    mass_kg: float
    inertia_kgm2: tuple[float, float, float]  # principal, about the unit's own centre of mass
    size_m: float  # side of the square footprint, docking interfaces included
    rotors_m: tuple[tuple[float, float], ...]  # 4 x (x, y) in the unit's FRD frame, Quad-X order
    f_min_n: float
    f_max_n: float
    c_z_m: float  # yaw moment per newton of thrust
    motor_tau_s: float  # first-order motor lag (the controller's single time constant)
    # The rotor and its ESC as the realistic plant models them (`sim_bridge.plant`); the
    # controller uses only ``thr_mdl_fac`` (to invert the command curve) and ``motor_tau_s``.
    thr_mdl_fac: float = 0.0  # PX4 THR_MDL_FAC: rel thrust = fac u^2 + (1 - fac) u
    rotor_speed_max_rps: float = 1000.0  # w_max (rad/s); k_f = f_max / w_max^2
    motor_tau_up_s: float = 0.0  # spin-up time constant (0: motor_tau_s)
    motor_tau_down_s: float = 0.0  # spin-down time constant (0: motor_tau_s)
    rotor_radius_m: float = 0.127  # ground effect
    rotor_drag: float = 0.0  # H-force coefficient k_d: N per (rad/s) per (m/s) in-plane airspeed
    body_drag: float = 0.0  # quadratic parasitic drag of one unit, N per (m/s)^2

    @property
    def k_f(self) -> float:
        """Thrust coefficient (N s^2): ``f_max = k_f w_max^2``."""
        return self.f_max_n / self.rotor_speed_max_rps**2

    @property
    def tau_up_s(self) -> float:
        return self.motor_tau_up_s or self.motor_tau_s

    @property
    def tau_down_s(self) -> float:
        return self.motor_tau_down_s or self.motor_tau_s


@dataclass(frozen=True)
class UnitPlacement:
    """Where one unit sits in the assembly frame, and its MAVLink system id."""

    position_m: tuple[float, float]
    system_id: int


@dataclass(frozen=True)
class PayloadSpec:
    """An optional payload: rigid (part of the body), suspended, dragging or sloshing (on a
    cable; sloshing: a container of liquid)."""

    kind: str
    mass_kg: float
    position_m: tuple[float, float, float]  # attachment point in the assembly frame
    inertia_kgm2: tuple[float, float, float] = (0.0, 0.0, 0.0)  # rigid only, about its own CoM
    cable_length_m: float = 0.0  # suspended, dragging and sloshing only
    friction: float = 0.5  # dragging only: Coulomb coefficient against the ground
    # sloshing only: a container of liquid on the cable, its first sloshing mode as a mass on a
    # damped spring inside it (the equivalent mechanical model): that mass's share of the
    # payload, the mode's frequency and damping ratio
    slosh_fraction: float = 0.0
    slosh_frequency_hz: float = 0.0
    slosh_damping: float = 0.0


@dataclass(frozen=True)
class MarsConfig:
    """One validated assembly."""

    name: str
    unit: UnitSpec
    units: tuple[UnitPlacement, ...]
    payload: PayloadSpec | None = None
    description: str = ""
    source: str = "<memory>"
    warnings: tuple[str, ...] = field(default=(), compare=False)

    @property
    def n_units(self) -> int:
        return len(self.units)

    @property
    def total_mass_kg(self) -> float:
        """Everything that must be lifted: units plus payload of any kind."""
        payload = self.payload.mass_kg if self.payload else 0.0
        return self.unit.mass_kg * self.n_units + payload

    @property
    def thrust_to_weight(self) -> float:
        return 4 * self.n_units * self.unit.f_max_n / (self.total_mass_kg * GRAVITY_MPS2)

    def with_unit(self, **overrides: Any) -> MarsConfig:
        """A copy with unit fields replaced (dataclass field names, e.g. ``f_max_n=6.0``)."""
        return replace(self, unit=replace(self.unit, **overrides))

    def with_payload(self, payload: PayloadSpec | None) -> MarsConfig:
        return replace(self, payload=payload)

    def with_preset(self, preset: str) -> MarsConfig:
        """The same layout built from another unit type (``"iris"``, ``"hardware"``).

        Unit positions and the payload's horizontal attachment point scale with the unit's size,
        so docked units stay edge to edge; the result is validated like a loaded file.
        """
        r = _Reader(f"{self.source} with preset {preset!r}")
        unit = _parse_unit(r, {"preset": preset})
        k = unit.size_m / self.unit.size_m
        units = tuple(replace(u, position_m=(u.position_m[0] * k, u.position_m[1] * k))
                      for u in self.units)
        payload = self.payload
        if payload is not None:
            x, y, z = payload.position_m
            payload = replace(payload, position_m=(x * k, y * k, z))
        _check_layout(r, unit.size_m, units)
        cfg = replace(self, unit=unit, units=units, payload=payload, source=r.source,
                      warnings=())
        _check_balance(r, cfg)
        return cfg


# ---------------------------------------------------------------------------------------------
# Parsing helpers: each takes the raw value and its dotted field name and raises ConfigError.


class _Reader:
    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, field_name: str, problem: str) -> ConfigError:
        return ConfigError(self.source, field_name, problem)

    def table(self, value: Any, name: str, allowed: set[str]) -> Mapping[str, Any]:
        if not isinstance(value, Mapping):
            raise self.fail(name, f"must be a table, got {type(value).__name__}")
        unknown = sorted(set(value) - allowed)
        if unknown:
            raise self.fail(
                f"{name}.{unknown[0]}" if name else unknown[0],
                f"unknown field (allowed: {', '.join(sorted(allowed))})",
            )
        return value

    def number(self, value: Any, name: str, *, positive: bool = False, nonneg: bool = False
               ) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail(name, f"must be a number, got {type(value).__name__} {value!r}")
        x = float(value)
        if not math.isfinite(x):
            raise self.fail(name, f"must be finite, got {value!r}")
        if positive and x <= 0.0:
            raise self.fail(name, f"must be positive, got {value!r}")
        if nonneg and x < 0.0:
            raise self.fail(name, f"must not be negative, got {value!r}")
        return x

    def vector(self, value: Any, name: str, length: int, **kw: bool) -> tuple[float, ...]:
        if not isinstance(value, list) or len(value) != length:
            raise self.fail(name, f"must be a list of {length} numbers, got {value!r}")
        return tuple(self.number(v, f"{name}[{k}]", **kw) for k, v in enumerate(value))

    def string(self, value: Any, name: str) -> str:
        if not isinstance(value, str):
            raise self.fail(name, f"must be a string, got {type(value).__name__} {value!r}")
        return value

    def integer(self, value: Any, name: str) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(name, f"must be an integer, got {type(value).__name__} {value!r}")
        return value


_TOP_FIELDS = {"name", "description", "unit", "units", "payload"}
_UNIT_FIELDS = {"preset", "mass", "inertia", "size", "rotor_offset", "rotors", "f_min", "f_max",
                "c_z", "motor_tau", "thr_mdl_fac", "rotor_speed_max", "motor_tau_up",
                "motor_tau_down", "rotor_radius", "rotor_drag", "body_drag"}
_PLACEMENT_FIELDS = {"position", "system_id"}
_SLOSH_FIELDS = ("slosh_fraction", "slosh_frequency_hz", "slosh_damping")
_PAYLOAD_FIELDS = {"kind", "mass", "position", "inertia", "cable_length", "friction",
                   *_SLOSH_FIELDS}


def _parse_unit(r: _Reader, raw: Any) -> UnitSpec:
    raw = r.table(raw, "unit", _UNIT_FIELDS)
    merged: dict[str, Any] = {}
    if "preset" in raw:
        preset = r.string(raw["preset"], "unit.preset")
        if preset not in PRESETS:
            raise r.fail("unit.preset", f"unknown preset {preset!r} (known: {', '.join(PRESETS)})")
        merged.update(PRESETS[preset])
    if "rotors" in raw and "rotor_offset" in raw:
        raise r.fail("unit.rotors", "give either rotors or rotor_offset, not both")
    if "rotors" in raw:
        merged.pop("rotor_offset", None)
    if "rotor_offset" in raw:
        merged.pop("rotors", None)
    merged.update({k: v for k, v in raw.items() if k != "preset"})

    for required in ("mass", "inertia", "size", "f_min", "f_max", "c_z", "motor_tau"):
        if required not in merged:
            raise r.fail(f"unit.{required}", "missing (give it or choose a preset)")
    if "rotors" not in merged and "rotor_offset" not in merged:
        raise r.fail("unit.rotor_offset", "missing (give rotor_offset or rotors, or a preset)")

    mass = r.number(merged["mass"], "unit.mass", positive=True)
    inertia = r.vector(merged["inertia"], "unit.inertia", 3, positive=True)
    ixx, iyy, izz = inertia
    if ixx + iyy < izz - 1e-12 or ixx + izz < iyy - 1e-12 or iyy + izz < ixx - 1e-12:
        raise r.fail("unit.inertia", f"violates the triangle inequality of a rigid body: {inertia}")
    size = r.number(merged["size"], "unit.size", positive=True)
    if "rotors" in merged:
        rows = merged["rotors"]
        if not isinstance(rows, list) or len(rows) != 4:
            raise r.fail("unit.rotors", f"must be 4 [x, y] pairs in Quad-X order, got {rows!r}")
        rotors = tuple(
            tuple(r.vector(row, f"unit.rotors[{k}]", 2)) for k, row in enumerate(rows)
        )
        for k, ((x, y), (sx, sy)) in enumerate(zip(rotors, QUAD_X_SIGNS, strict=True)):
            if x * sx <= 0.0 or y * sy <= 0.0:
                quadrant = ("front" if sx > 0 else "rear") + "-" + ("right" if sy > 0 else "left")
                raise r.fail(
                    f"unit.rotors[{k}]",
                    f"motor {k + 1} must be {quadrant} (Quad-X, FRD: x forward, y right), "
                    f"got [{x}, {y}]",
                )
    else:
        a = r.number(merged["rotor_offset"], "unit.rotor_offset", positive=True)
        rotors = tuple((sx * a, sy * a) for sx, sy in QUAD_X_SIGNS)
    for k, (x, y) in enumerate(rotors):
        if abs(x) > size / 2 + _TOL_M or abs(y) > size / 2 + _TOL_M:
            raise r.fail(f"unit.rotors[{k}]" if "rotors" in merged else "unit.rotor_offset",
                         f"rotor at [{x}, {y}] lies outside the unit footprint of side {size}")
    f_min = r.number(merged["f_min"], "unit.f_min", nonneg=True)
    f_max = r.number(merged["f_max"], "unit.f_max", positive=True)
    if f_min >= f_max:
        raise r.fail("unit.f_min", f"must be below f_max ({f_min} >= {f_max})")
    c_z = r.number(merged["c_z"], "unit.c_z", positive=True)
    motor_tau = r.number(merged["motor_tau"], "unit.motor_tau", nonneg=True)
    fac = r.number(merged.get("thr_mdl_fac", 0.0), "unit.thr_mdl_fac", nonneg=True)
    if fac > 1.0:
        raise r.fail("unit.thr_mdl_fac", f"must be in [0, 1], got {fac}")
    # (toml name, dataclass field, must be positive)
    rotor_fields = (("rotor_speed_max", "rotor_speed_max_rps", True),
                    ("motor_tau_up", "motor_tau_up_s", False),
                    ("motor_tau_down", "motor_tau_down_s", False),
                    ("rotor_radius", "rotor_radius_m", True),
                    ("rotor_drag", "rotor_drag", False), ("body_drag", "body_drag", False))
    extra = {attr: r.number(merged[key], f"unit.{key}", positive=pos, nonneg=not pos)
             for key, attr, pos in rotor_fields if key in merged}
    return UnitSpec(mass, inertia, size, rotors, f_min, f_max, c_z, motor_tau,  # type: ignore[arg-type]
                    thr_mdl_fac=fac, **extra)


def _parse_units(r: _Reader, raw: Any) -> tuple[UnitPlacement, ...]:
    if not isinstance(raw, list) or not raw:
        raise r.fail("units", "must be a non-empty array of tables ([[units]] entries)")
    placements = []
    for i, entry in enumerate(raw):
        name = f"units[{i}]"
        entry = r.table(entry, name, _PLACEMENT_FIELDS)
        if "position" not in entry:
            raise r.fail(f"{name}.position", "missing")
        pos = r.vector(entry["position"], f"{name}.position", 2)
        sid = r.integer(entry.get("system_id", i + 1), f"{name}.system_id")
        if not 1 <= sid <= 255:
            raise r.fail(f"{name}.system_id", f"must be in 1..255 (MAVLink), got {sid}")
        placements.append(UnitPlacement(pos, sid))  # type: ignore[arg-type]
    return tuple(placements)


def _parse_payload(r: _Reader, raw: Any) -> PayloadSpec:
    raw = r.table(raw, "payload", _PAYLOAD_FIELDS)
    for required in ("kind", "mass", "position"):
        if required not in raw:
            raise r.fail(f"payload.{required}", "missing")
    kind = r.string(raw["kind"], "payload.kind")
    if kind not in PAYLOAD_KINDS:
        raise r.fail("payload.kind", f"must be one of {', '.join(PAYLOAD_KINDS)}, got {kind!r}")
    mass = r.number(raw["mass"], "payload.mass", positive=True)
    pos = r.vector(raw["position"], "payload.position", 3)
    if kind != "sloshing":
        for key in _SLOSH_FIELDS:
            if key in raw:
                raise r.fail(f"payload.{key}", "only for sloshing payloads")
    if kind == "rigid":
        for key in ("cable_length", "friction"):
            if key in raw:
                raise r.fail(f"payload.{key}", "only for suspended, dragging or sloshing "
                             "payloads")
        inertia = r.vector(raw.get("inertia", [0.0, 0.0, 0.0]), "payload.inertia", 3, nonneg=True)
        return PayloadSpec(kind, mass, pos, inertia)  # type: ignore[arg-type]
    if "inertia" in raw:
        raise r.fail("payload.inertia", "only for rigid payloads (a cable payload is a point mass)")
    if "cable_length" not in raw:
        raise r.fail("payload.cable_length", f"missing (required for a {kind} payload)")
    cable = r.number(raw["cable_length"], "payload.cable_length", positive=True)
    friction = 0.5
    if "friction" in raw:
        if kind != "dragging":
            raise r.fail("payload.friction", "only for dragging payloads")
        friction = r.number(raw["friction"], "payload.friction", nonneg=True)
    slosh = (0.0, 0.0, 0.0)
    if kind == "sloshing":
        for key in _SLOSH_FIELDS:
            if key not in raw:
                raise r.fail(f"payload.{key}", "missing (required for a sloshing payload)")
        share = r.number(raw["slosh_fraction"], "payload.slosh_fraction", positive=True)
        if not share < 1:
            raise r.fail("payload.slosh_fraction", f"must be below 1 (the container is the rest), "
                         f"got {share:g}")
        slosh = (share, r.number(raw["slosh_frequency_hz"], "payload.slosh_frequency_hz",
                                 positive=True),
                 r.number(raw["slosh_damping"], "payload.slosh_damping", nonneg=True))
    return PayloadSpec(kind, mass, pos, (0.0, 0.0, 0.0), cable, friction,  # type: ignore[arg-type]
                       *slosh)


def _check_layout(r: _Reader, size: float, units: tuple[UnitPlacement, ...]) -> None:
    """Units must not overlap, must form one connected body and have distinct system ids."""
    seen: dict[int, int] = {}
    for i, u in enumerate(units):
        if u.system_id in seen:
            raise r.fail(f"units[{i}].system_id",
                         f"duplicate system id {u.system_id} (also units[{seen[u.system_id]}])")
        seen[u.system_id] = i
    n = len(units)
    touching: list[list[int]] = [[] for _ in range(n)]
    for i in range(n):
        for j in range(i + 1, n):
            dx = abs(units[i].position_m[0] - units[j].position_m[0])
            dy = abs(units[i].position_m[1] - units[j].position_m[1])
            if dx < size - _TOL_M and dy < size - _TOL_M:
                raise r.fail(f"units[{j}].position",
                             f"overlaps units[{i}] (centres {dx:.3f} m, {dy:.3f} m apart in x, y; "
                             f"unit size {size} m)")
            side_x = abs(dx - size) <= _TOL_M and dy < size - _TOL_M
            side_y = abs(dy - size) <= _TOL_M and dx < size - _TOL_M
            if side_x or side_y:
                touching[i].append(j)
                touching[j].append(i)
    reached = {0}
    stack = [0]
    while stack:
        for j in touching[stack.pop()]:
            if j not in reached:
                reached.add(j)
                stack.append(j)
    if len(reached) < n:
        lone = min(set(range(n)) - reached)
        raise r.fail(f"units[{lone}].position",
                     "is not connected to units[0]: docked neighbours must touch along a side "
                     f"(centres exactly one unit size, {size} m, apart)")


def _convex_hull(points: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """The convex hull's corners, counter-clockwise (Andrew's monotone chain). Written out here
    because every process loads a configuration, and scipy.spatial's import alone costs a
    follower a third of a second of CPU at start."""
    pts = sorted(set(points))
    if len(pts) < 3:
        return pts

    def turn(o, a, b) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[tuple[float, float]] = []
    upper: list[tuple[float, float]] = []
    for p in pts:
        while len(lower) >= 2 and turn(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    for p in reversed(pts):
        while len(upper) >= 2 and turn(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return lower[:-1] + upper[:-1]


def _inside_margin_m(hull: list[tuple[float, float]], x: float, y: float) -> float:
    """How far (x, y) lies inside the convex polygon ``hull`` (counter-clockwise): the smallest
    distance to an edge's line, negative outside."""
    margin = math.inf
    for (ax, ay), (bx, by) in zip(hull, hull[1:] + hull[:1], strict=True):
        length = math.hypot(bx - ax, by - ay)
        margin = min(margin, ((bx - ax) * (y - ay) - (by - ay) * (x - ax)) / length)
    return margin


def _check_balance(r: _Reader, cfg: MarsConfig) -> None:
    """The centre of mass must lie inside the rotors' convex hull, or no thrust can balance it."""
    rotors = [(u.position_m[0] + x, u.position_m[1] + y)
              for u in cfg.units for x, y in cfg.unit.rotors_m]
    m_unit = cfg.unit.mass_kg
    mass = m_unit * cfg.n_units
    cx = m_unit * sum(u.position_m[0] for u in cfg.units)
    cy = m_unit * sum(u.position_m[1] for u in cfg.units)
    if cfg.payload is not None and cfg.payload.kind == "rigid":
        mass += cfg.payload.mass_kg
        cx += cfg.payload.mass_kg * cfg.payload.position_m[0]
        cy += cfg.payload.mass_kg * cfg.payload.position_m[1]
    if _inside_margin_m(_convex_hull(rotors), cx / mass, cy / mass) <= _TOL_M:
        raise r.fail("payload.position",
                     f"puts the centre of mass ({cx / mass:.3f}, {cy / mass:.3f}) m outside the "
                     "rotors' footprint: no thrust distribution can balance the assembly")



def parse_config(data: Mapping[str, Any], source: str = "<memory>") -> MarsConfig:
    """Validate a parsed TOML document and build the configuration it describes."""
    r = _Reader(source)
    data = r.table(data, "", _TOP_FIELDS)
    if "name" not in data:
        raise r.fail("name", "missing")
    name = r.string(data["name"], "name")
    description = r.string(data.get("description", ""), "description")
    if "unit" not in data:
        raise r.fail("unit", "missing ([unit] table)")
    if "units" not in data:
        raise r.fail("units", "missing ([[units]] entries)")
    unit = _parse_unit(r, data["unit"])
    units = _parse_units(r, data["units"])
    payload = _parse_payload(r, data["payload"]) if "payload" in data else None
    return assemble_config(name, unit, units, payload, description, source)


def assemble_config(name: str, unit: UnitSpec, units: tuple[UnitPlacement, ...],
                    payload: PayloadSpec | None = None, description: str = "",
                    source: str = "<memory>") -> MarsConfig:
    """Check an assembly built from parsed parts (a file's, or a docking topology's made on the
    fly): layout, hover and balance, as for a file."""
    r = _Reader(source)
    _check_layout(r, unit.size_m, units)
    cfg = MarsConfig(name, unit, units, payload, description, source)

    weight = cfg.total_mass_kg * GRAVITY_MPS2
    thrust = 4 * cfg.n_units * unit.f_max_n
    if thrust <= weight:
        raise r.fail("unit.f_max",
                     f"the assembly cannot hover: total thrust {thrust:.1f} N is below its weight "
                     f"{weight:.1f} N ({cfg.total_mass_kg:.2f} kg with payload)")
    _check_balance(r, cfg)
    warnings: list[str] = []
    if cfg.thrust_to_weight < MIN_THRUST_TO_WEIGHT:
        warnings.append(f"{source}: unit.f_max: thrust-to-weight ratio {cfg.thrust_to_weight:.2f} "
                        f"is below {MIN_THRUST_TO_WEIGHT}: little margin left for control")
    return replace(cfg, warnings=tuple(warnings))


def builtin_names() -> list[str]:
    """Names of the configurations shipped with the package, in a stable order."""
    folder = resources.files("flightstack.model") / "configs"
    names = [p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml")]
    return sorted(names, key=lambda s: (len(s.split("-")), s))


def load_config(name_or_path: str | Path) -> MarsConfig:
    """Load a configuration by built-in name (e.g. ``"2x1"``) or from a TOML file path."""
    text_name = str(name_or_path)
    path = Path(text_name)
    if path.suffix == ".toml" or path.exists():
        source = text_name
        if not path.is_file():
            raise ConfigError(source, "file", "no such file")
        raw = path.read_bytes()
    else:
        ref = resources.files("flightstack.model") / "configs" / f"{text_name}.toml"
        if not ref.is_file():
            raise ConfigError(text_name, "name", "neither a file nor a built-in configuration "
                              f"(built-in: {', '.join(builtin_names())})")
        source = f"builtin:{text_name}"
        raw = ref.read_bytes()
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(source, "file", f"not valid TOML: {exc}") from exc
    return parse_config(data, source)
