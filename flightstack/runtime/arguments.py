"""Numeric command-line values checked where they are parsed, so that bad input is refused
(argparse: exit 2, ``argument --flag: ...``) before any process starts or any file is opened.

Every numeric flag of the commands takes its value through one of these: a finite number in a
stated range, a port base whose whole port plan fits, a finite vector. The bounds are what the
physics and the wire can take, not preferences: a negative duration, a NaN delay or a port above
65535 cannot mean anything; an upper bound stops a typo (``--laps 1e9``) from starting a flight
that would run for years.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

from flightstack.wire.ports import MAX_UNITS, PortPlan


def _parse(text: str, integer: bool) -> float:
    try:
        value = int(text, 10) if integer else float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected {'an integer' if integer else 'a number'}, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def number(*, above: float | None = None, at_least: float | None = None,
           at_most: float | None = None, integer: bool = False,
           unit: str = "") -> Callable[[str], float]:
    """An argparse ``type``: a finite number (an integer with ``integer``) with the bounds given
    (``above``: strictly greater; ``at_least`` / ``at_most``: inclusive); ``unit`` for the
    message."""
    parts = []
    if above is not None:
        parts.append(f"> {above:g}")
    if at_least is not None:
        parts.append(f">= {at_least:g}")
    if at_most is not None:
        parts.append(f"<= {at_most:g}")
    wanted = " and ".join(parts)
    suffix = f" {unit}" if unit else ""

    def convert(text: str) -> float:
        value = _parse(text, integer)
        if (above is not None and not value > above) or \
                (at_least is not None and value < at_least) or \
                (at_most is not None and value > at_most):
            raise argparse.ArgumentTypeError(f"expected {wanted}{suffix}, got {text}")
        return value

    convert.__name__ = "integer" if integer else "number"  # argparse names it in errors
    return convert


def base_port(text: str) -> int:
    """An argparse ``type``: a port plan's base (`flightstack.wire.ports.PortPlan`) whose every
    port, for as many units as a flight may have, lies in 1024..65535."""
    value = int(_parse(text, integer=True))
    try:
        PortPlan(value).check(MAX_UNITS)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"{exc} (with up to {MAX_UNITS} units)") from None
    return value


def port(text: str) -> int:
    """An argparse ``type``: one UDP port, 1024..65535 (no privileged ports)."""
    value = int(_parse(text, integer=True))
    if not 1024 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port in 1024..65535, got {text}")
    return value


def vector(n: int, *, at_least: float | None = None, at_most: float | None = None,
           unit: str = "") -> Callable[[str], tuple[float, ...]]:
    """An argparse ``type``: ``n`` finite numbers separated by commas (each at least
    ``at_least`` and of magnitude at most ``at_most`` when given)."""

    def convert(text: str) -> tuple[float, ...]:
        parts = text.split(",")
        if len(parts) != n:
            raise argparse.ArgumentTypeError(f"expected {n} numbers separated by commas, got "
                                             f"{text!r}")
        values = tuple(_parse(p.strip(), integer=False) for p in parts)
        if at_least is not None and any(v < at_least for v in values):
            raise argparse.ArgumentTypeError(
                f"expected each >= {at_least:g}{' ' + unit if unit else ''}, got {text}")
        if at_most is not None and any(abs(v) > at_most for v in values):
            raise argparse.ArgumentTypeError(
                f"expected each within +-{at_most:g}{' ' + unit if unit else ''}, got {text}")
        return values

    convert.__name__ = "vector"
    return convert


# the bounds the commands share, one definition each
LAPS = number(above=0, at_most=1000)
SPEED_MPS = number(above=0, at_most=20, unit="m/s")
RADIUS_M = number(above=0, at_most=100, unit="m")
ALTITUDE_M = number(at_least=0.2, at_most=100, unit="m")
DURATION_S = number(above=0, at_most=86400, unit="s")
TIME_S = number(at_least=0, at_most=86400, unit="s")  # a moment of the flight, from its start
RATE_HZ = number(above=0, at_most=2000, unit="Hz")
DELAY_MS = number(at_least=0, at_most=1000, unit="ms")
PROBABILITY = number(at_least=0, at_most=0.99)
STALLS_PER_MIN = number(at_least=0, at_most=60, unit="per minute")
SEED = number(integer=True, at_least=0, at_most=2**32 - 1)


def no_abbreviations(parser: argparse.ArgumentParser) -> None:
    """Turn off argparse's prefix matching in ``parser`` and every subcommand below it, so that a
    mistyped flag (``--key`` for ``--key-file``) is refused instead of taken for another."""
    parser.allow_abbrev = False
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                no_abbreviations(sub)
