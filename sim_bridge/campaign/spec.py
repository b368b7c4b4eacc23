"""A campaign file: fixed flight options, distributions to sample per run, and the sampling.

```toml
name = "robustness-2x1"
runs = 200            # default for --runs
first_seed = 0        # run k has seed first_seed + k

[flight]              # fixed `mars run` options (RunOptions fields)
config = "2x1"

[sample]              # per run: a constant, or {uniform = [lo, hi]}, {normal = [mean, sd],
mismatch = { uniform = [0.0, 2.0] }    # min = .., max = ..}, {choice = [...]},
wind_speed = { uniform = [0.0, 2.0] }  # {integers = [lo, hi]} (both ends included)
```

Besides the RunOptions fields, ``[sample]`` takes ``wind_speed`` / ``wind_dir_deg`` (a horizontal
mean wind; direction uniform when only the speed is given) and ``fault`` (``none``, ``rotor``,
``link-burst``, ``mocap-loss``) with ``fault_time``, ``fault_unit``, ``fault_motor``,
``fault_fraction`` and ``fault_duration``. Every dimension draws from its own generator, seeded
by the run's seed and the dimension's name, so adding a dimension leaves the others' draws as
they were. Sampled floats are rounded to 4 decimals, so the printed command line is the run.
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
import zlib
from dataclasses import dataclass, fields
from importlib import resources
from pathlib import Path

import numpy as np

from sim_bridge.run_options import RunOptions

BUILTIN = ("robustness-2x1", "faults-2x2", "payload-unmodelled")
FAULT_CHOICES = ("none", "rotor", "link-burst", "mocap-loss")
DERIVED = ("wind_speed", "wind_dir_deg", "fault_time", "fault_unit", "fault_motor",
           "fault_fraction", "fault_duration")
_OPTION_FIELDS = {f.name: f for f in fields(RunOptions)}
_TOP = {"name", "description", "runs", "first_seed", "flight", "sample"}
DECIMALS = 4


class CampaignError(ValueError):
    """An invalid campaign file; the message names the field."""


@dataclass(frozen=True)
class Distribution:
    """One sampled dimension: ``kind`` in constant | uniform | normal | choice | integers."""

    kind: str
    args: tuple[object, ...]
    low: float = -math.inf  # normal only: clipped to [low, high]
    high: float = math.inf

    def draw(self, rng: np.random.Generator) -> object:
        if self.kind == "constant":
            return self.args[0]
        if self.kind == "choice":
            return self.args[int(rng.integers(len(self.args)))]
        if self.kind == "integers":
            lo, hi = self.args
            return int(rng.integers(int(lo), int(hi) + 1))  # type: ignore[call-overload]
        if self.kind == "uniform":
            value = rng.uniform(float(self.args[0]), float(self.args[1]))  # type: ignore[arg-type]
        else:
            value = float(np.clip(rng.normal(float(self.args[0]), float(self.args[1])),  # type: ignore[arg-type]
                                  self.low, self.high))
        return round(float(value), DECIMALS)

    def plain(self) -> object:
        """A JSON value for the campaign's digest."""
        return {"kind": self.kind, "args": list(self.args), "low": self.low, "high": self.high}


@dataclass(frozen=True)
class CampaignSpec:
    name: str
    description: str
    runs: int
    first_seed: int
    flight: dict[str, object]
    sample: dict[str, Distribution]
    source: str = "<memory>"

    @property
    def dimensions(self) -> list[str]:
        """The sampled dimensions (not constants), in a fixed order."""
        return sorted(k for k, d in self.sample.items() if d.kind != "constant")

    @property
    def digest(self) -> str:
        """What the results depend on (not the name, description or run count)."""
        text = json.dumps({"flight": self.flight, "first_seed": self.first_seed,
                           "sample": {k: d.plain() for k, d in sorted(self.sample.items())}},
                          sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def seeds(self, runs: int | None = None) -> list[int]:
        return list(range(self.first_seed, self.first_seed + (self.runs if runs is None
                                                                else runs)))

    def draw(self, seed: int) -> dict[str, object]:
        """The sampled values of run ``seed`` (constants included)."""
        out = {}
        for name, dist in sorted(self.sample.items()):
            rng = np.random.default_rng([seed, zlib.crc32(name.encode())])
            out[name] = dist.draw(rng)
        return out

    def options(self, seed: int) -> RunOptions:
        """The `mars run` options of run ``seed``."""
        return options_from(self.flight, self.draw(seed), seed)


def options_from(flight: dict[str, object], drawn: dict[str, object], seed: int) -> RunOptions:
    values: dict[str, object] = {**flight, **{k: v for k, v in drawn.items()
                                              if k in _OPTION_FIELDS and k != "fault"}}
    if "wind_speed" in drawn:
        speed = float(drawn["wind_speed"])  # type: ignore[arg-type]
        heading = math.radians(float(drawn.get("wind_dir_deg", 0.0)))  # type: ignore[arg-type]
        values["wind"] = (round(speed * math.cos(heading), DECIMALS),
                          round(speed * math.sin(heading), DECIMALS), 0.0)
    kind = drawn.get("fault", "none")
    if kind != "none":
        t = drawn.get("fault_time", 5.0)
        if kind == "rotor":
            text = (f"rotor@{t!r}:{drawn.get('fault_unit', 0)!r},{drawn.get('fault_motor', 1)!r},"
                    f"{drawn.get('fault_fraction', 0.0)!r}")
        else:
            text = f"{kind}@{t!r}:{drawn.get('fault_duration', 0.1)!r}"
        values["fault"] = (*tuple(values.get("fault", ()) or ()), text)  # type: ignore[arg-type]
    if "wind" in values and isinstance(values["wind"], list):
        values["wind"] = tuple(float(v) for v in values["wind"])
    if "fault" in values and isinstance(values["fault"], list):
        values["fault"] = tuple(values["fault"])
    values["seed"] = seed
    return RunOptions(**values)  # type: ignore[arg-type]


def load_campaign(name_or_path: str) -> CampaignSpec:
    """A built-in campaign by name, or a TOML file; CampaignError names what is wrong."""
    if name_or_path in BUILTIN:
        res = resources.files("sim_bridge.campaign") / "builtin" / f"{name_or_path}.toml"
        text, source = res.read_text(), f"<built-in {name_or_path}>"
    else:
        path = Path(name_or_path)
        if not path.is_file():
            raise CampaignError(f"{name_or_path}: no such file and not a built-in campaign "
                                f"({', '.join(BUILTIN)})")
        text, source = path.read_text(), str(path)
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise CampaignError(f"{source}: not valid TOML: {exc}") from None
    return parse_campaign(raw, source)


def parse_campaign(raw: dict[str, object], source: str = "<memory>") -> CampaignSpec:
    def fail(where: str, what: str) -> CampaignError:
        return CampaignError(f"{source}: {where}: {what}")

    for key in raw:
        if key not in _TOP:
            raise fail(key, f"unknown field (known: {', '.join(sorted(_TOP))})")
    name = raw.get("name")
    if not isinstance(name, str) or not name:
        raise fail("name", "missing or not a string")
    runs, first = raw.get("runs", 100), raw.get("first_seed", 0)
    if not isinstance(runs, int) or runs < 1:
        raise fail("runs", f"expected a whole number >= 1, got {runs!r}")
    if not isinstance(first, int) or first < 0:
        raise fail("first_seed", f"expected a whole number >= 0, got {first!r}")
    flight = raw.get("flight", {})
    sample_raw = raw.get("sample", {})
    if not isinstance(flight, dict) or not isinstance(sample_raw, dict):
        raise fail("flight/sample", "expected tables")
    for key in flight:
        if key not in _OPTION_FIELDS or key == "seed":
            raise fail(f"flight.{key}", "not a `mars run` option (the seed is the run's own)")
    if "config" not in flight and "config" not in sample_raw:
        raise fail("flight.config", "missing")
    sample: dict[str, Distribution] = {}
    for key, value in sample_raw.items():
        if (key not in _OPTION_FIELDS and key not in DERIVED and key != "fault") or key in (
                "seed", "wind"):
            raise fail(f"sample.{key}", "not a sampled dimension (RunOptions fields, "
                       f"{', '.join(DERIVED)}, fault)")
        if key in flight:
            raise fail(f"sample.{key}", "also fixed in [flight]")
        sample[key] = _distribution(value, f"sample.{key}", fail)
    fault = sample.get("fault")
    if fault is not None:
        kinds = fault.args if fault.kind in ("choice", "constant") else ()
        bad = [k for k in kinds if k not in FAULT_CHOICES]
        if fault.kind not in ("choice", "constant") or bad:
            raise fail("sample.fault", f"expected a choice among {', '.join(FAULT_CHOICES)}")
    desc = raw.get("description", "")
    spec = CampaignSpec(name, str(desc), runs, first, dict(flight), sample, source)
    try:
        spec.options(first)
    except (TypeError, ValueError) as exc:
        raise fail("flight/sample", f"not valid `mars run` options: {exc}") from None
    return spec


def _distribution(value: object, where: str, fail) -> Distribution:
    if not isinstance(value, dict):
        return Distribution("constant", (value,))
    kinds = [k for k in value if k in ("uniform", "normal", "choice", "integers")]
    extra = [k for k in value if k not in ("uniform", "normal", "choice", "integers", "min",
                                           "max")]
    if len(kinds) != 1 or extra:
        raise fail(where, "expected one of {uniform = [lo, hi]}, {normal = [mean, sd]}, "
                   "{choice = [...]}, {integers = [lo, hi]}")
    kind = kinds[0]
    args = value[kind]
    if not isinstance(args, list) or not args:
        raise fail(f"{where}.{kind}", "expected a non-empty list")
    if kind == "choice":
        return Distribution(kind, tuple(args))
    if len(args) != 2 or not all(isinstance(a, int | float) and not isinstance(a, bool)
                                 for a in args):
        raise fail(f"{where}.{kind}", "expected two numbers")
    a, b = args
    if kind in ("uniform", "integers") and not a <= b:
        raise fail(f"{where}.{kind}", f"expected lo <= hi, got [{a}, {b}]")
    if kind == "integers" and not (float(a).is_integer() and float(b).is_integer()):
        raise fail(f"{where}.{kind}", "expected whole numbers")
    if kind == "normal":
        if not b >= 0:
            raise fail(f"{where}.normal", f"expected a standard deviation >= 0, got {b}")
        low, high = float(value.get("min", -math.inf)), float(value.get("max", math.inf))
        if not low <= high:
            raise fail(f"{where}.min", "above max")
        return Distribution(kind, (float(a), float(b)), low, high)
    if "min" in value or "max" in value:
        raise fail(f"{where}.min", "only for normal distributions")
    return Distribution(kind, (a, b))
