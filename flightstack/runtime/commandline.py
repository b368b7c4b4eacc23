"""Plumbing shared by every process's command line: exit codes, loading a configuration,
the signing key and the arguments common to leader and followers.

Exit status: 0 success, 2 invalid input (configuration, arguments, key), 1 any other failure.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from flightstack.mission.missions import PLAN_PREFIX
from flightstack.model.config import MarsConfig, load_config
from flightstack.runtime.arguments import (
    ALTITUDE_M,
    DELAY_MS,
    LAPS,
    PROBABILITY,
    RADIUS_M,
    SPEED_MPS,
    STALLS_PER_MIN,
    base_port,
    number,
)
from flightstack.wire.link import LINK_PROFILES, LinkModel

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_BAD_INPUT = 2
KEY_ENV = "MARS_SIGNING_KEY"
# help texts of flags that several commands share
CONFIG_HELP = "the assembly: a built-in configuration or a TOML file (default 2x1)"
TRAJECTORY_HELP = ("the reference: circle (default), figure8, hover, minsnap (a minimum-snap "
                   "loop through waypoints) or agile (the paper's 40 deg dash)")
PLANNED_HELP = TRAJECTORY_HELP[:-1] + (", or plan:MAP (a collision-free plan through an obstacle "
                                       "map: a built-in name, `mars plan --list`, or a TOML "
                                       "file))")
def trajectory_name(text: str) -> str:
    """argparse type of ``--trajectory`` where plans are flown: a named trajectory or
    ``plan:MAP`` with a map that loads (its error names the file and the field)."""
    from flightstack.mission.trajectories import TRAJECTORIES
    from flightstack.model.config import ConfigError
    from flightstack.planning.maps import resolve_map

    if text in TRAJECTORIES:
        return text
    if text.startswith(PLAN_PREFIX):
        try:
            resolve_map(text.removeprefix(PLAN_PREFIX))
        except ConfigError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
        return text
    raise argparse.ArgumentTypeError(f"expected one of {', '.join(TRAJECTORIES)} or "
                                     f"plan:MAP, got {text!r}")
CONTROLLER_HELP = "apc (default: the paper's adaptive predictive controller) or pid (cascaded)"
ALLOCATION_HELP = ("balanced (default: the paper's balanced allocation, a small QP) or rule "
                   "(the pseudo-inverse, clipped)")
LOCKSTEP_HELP = ("advance the simulator only on every armed unit's command (deterministic, not "
                 "real time); default: real time")
LINK_PROFILE_HELP = ("wifi (default): one Wi-Fi hop, first in first out, a slowly varying delay, "
                     "loss in bursts, stalls; independent: each packet's delay and loss drawn on "
                     "its own (packets overtake each other)")
STALLS_HELP = ("wifi: mean number of link stalls (20-300 ms, everything sent meanwhile waits) "
               "per minute, 0..60 (default {:g})")
HOST_HELP = "address every process of the flight talks on (default 127.0.0.1)"


def refuse_unavailable(where: str, flags: Sequence[tuple[str, bool]], what: str) -> bool:
    """Name on stderr, in one error, every flag of ``flags`` that is given (its flag True) but
    not available for ``what``; True when there was one (the caller exits with EXIT_BAD_INPUT)."""
    given = [flag for flag, used in flags if used]
    if given:
        print(f"error: {where}: {', '.join(given)} not available for {what}", file=sys.stderr)
    return bool(given)


def load_or_exit(name: str) -> MarsConfig:
    """Load a configuration; print its warnings. Raises ConfigError (exit 2 in `mars`)."""
    cfg = load_config(name)
    for w in cfg.warnings:
        print(f"warning: {w}", file=sys.stderr)
    return cfg


def flight_config(args: argparse.Namespace) -> MarsConfig | None:
    """The configuration a flight's process numbers its units by: ``--docking``'s fleet
    (`flightstack.docking.missions.fleet_config`) or the assembly; None after printing why not
    (a bad configuration raises ConfigError, exit 2 in `mars`)."""
    if getattr(args, "docking", None) is None:
        return load_or_exit(args.config)
    from flightstack.docking.missions import fleet_config, load_docking_mission

    try:
        return fleet_config(load_docking_mission(args.docking))
    except ValueError as exc:
        print(f"error: --docking: {exc}", file=sys.stderr)
        return None


def read_key(args: argparse.Namespace) -> bytes | None:
    """The shared signing key: --key-file, else $MARS_SIGNING_KEY (64 hex digits); None after
    printing what is wrong."""
    text = None
    if getattr(args, "key_file", None):
        try:
            text = Path(args.key_file).read_text().strip()
        except OSError as exc:
            print(f"error: --key-file: {exc}", file=sys.stderr)
            return None
    else:
        text = os.environ.get(KEY_ENV)
    if not text:
        print(f"error: no signing key: give --key-file or set {KEY_ENV} (64 hex digits)",
              file=sys.stderr)
        return None
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != 32:
        print("error: signing key: expected 64 hex digits (32 bytes)", file=sys.stderr)
        return None
    return key


def add_flight_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments every process of one flight shares: configuration, ports, key, clock."""
    p.add_argument("config", nargs="?", default="2x1", help=CONFIG_HELP)
    p.add_argument("--docking", metavar="MISSION", help="fly a docking mission's fleet (a "
                   "built-in name or a TOML file): units numbered as its fleet, CONFIG unused")
    p.add_argument("--base-port", type=base_port, default=14540,
                   help="port plan base (see docs/processes-and-ports.md)")
    p.add_argument("--host", default="127.0.0.1", help=HOST_HELP)
    p.add_argument("--key-file", help=f"file with the hex signing key (default: ${KEY_ENV})")
    p.add_argument("--lockstep", action="store_true", help=LOCKSTEP_HELP)


def add_path_arguments(p: argparse.ArgumentParser, laps: float | None, laps_help: str,
                       altitude: bool = True) -> None:
    """The reference's shape: laps, speed, circle radius and (``altitude``) flight height."""
    p.add_argument("--laps", type=LAPS, default=laps, help=laps_help)
    p.add_argument("--speed", type=SPEED_MPS, default=1.0,
                   help="speed along the trajectory, m/s (default 1)")
    p.add_argument("--radius", type=RADIUS_M, default=1.5, help="circle radius, m (default 1.5)")
    if altitude:
        p.add_argument("--altitude", type=ALTITUDE_M, default=1.5,
                       help="flight height above the ground, m (default 1.5)")


def add_link_arguments(p: argparse.ArgumentParser, jitter_ms: float, loss: float,
                       stalls_per_min: float) -> None:
    """The leader-to-follower link's model (`flightstack.wire.link`): its profile, delay, the
    delay's spread, packet loss and stalls."""
    p.add_argument("--link-profile", choices=LINK_PROFILES, default=LINK_PROFILES[0],
                   help=LINK_PROFILE_HELP)
    p.add_argument("--link-delay-ms", type=DELAY_MS, default=10.0,
                   help="mean one-way delay of the leader-to-follower link, ms (default 10)")
    p.add_argument("--link-jitter-ms", type=DELAY_MS, default=jitter_ms,
                   help=f"that link's delay spread (standard deviation), ms (default "
                   f"{jitter_ms:g})")
    p.add_argument("--link-loss", type=PROBABILITY, default=loss,
                   help=f"share of the command packets lost on that link: wifi 0..0.45 (in "
                   f"bursts), independent 0..0.99 (default {loss:g})")
    p.add_argument("--link-stalls-per-min", type=STALLS_PER_MIN, default=stalls_per_min,
                   help=STALLS_HELP.format(stalls_per_min))


def link_model(args: argparse.Namespace, seed: int) -> LinkModel:
    """The `LinkModel` of the ``--link-*`` flags; ValueError names what is wrong."""
    return LinkModel(args.link_delay_ms * 1e-3, args.link_jitter_ms * 1e-3, args.link_loss,
                     seed, args.link_profile, args.link_stalls_per_min)


def link_argv(args: argparse.Namespace) -> list[str]:
    """The ``--link-*`` flags of ``args`` for a child process (a follower)."""
    return ["--link-profile", args.link_profile, "--link-delay-ms", str(args.link_delay_ms),
            "--link-jitter-ms", str(args.link_jitter_ms), "--link-loss", str(args.link_loss),
            "--link-stalls-per-min", str(args.link_stalls_per_min)]


def add_plant_arguments(p: argparse.ArgumentParser) -> None:
    """The plant's profile and the spread of its true parameters (``--seed`` draws them)."""
    p.add_argument("--profile", choices=("realistic", "ideal"), default="realistic",
                   help="realistic (default): rotor-speed dynamics, drag, ground effect, a "
                   "mismatched plant, delayed noisy motion capture, IMUs; ideal: the "
                   "controller's own model with the exact state")
    p.add_argument("--mismatch", type=number(at_least=0, at_most=10), default=None, metavar="SCALE",
                   help="spread of the true plant around the configuration (realistic only; "
                   "default 1 = mass 5 %%, CoM 1 cm, inertia 10 %%, k_f 5 %%, k_m 10 %%, "
                   "motor lag 20 %%; 0 = the configuration's values)")


def plant_arguments_problem(args: argparse.Namespace) -> str | None:
    """What is wrong with ``--profile`` / ``--mismatch``, naming the flag (None: nothing)."""
    if args.mismatch is not None:
        if not args.mismatch >= 0:
            return f"--mismatch: expected a scale >= 0, got {args.mismatch:g}"
        if args.profile == "ideal":
            return "--mismatch: the ideal plant is the configuration itself; use --profile " \
                "realistic"
    return None


def run_command(args: argparse.Namespace) -> int:
    """Run the parsed subcommand ``args.run``: a configuration error exits 2, Ctrl-C 130."""
    from flightstack.model.config import ConfigError

    try:
        return int(args.run(args))
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        return 130
