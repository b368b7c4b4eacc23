"""The command line refuses bad input where it is parsed: exit 2, the flag named, no traceback,
nothing started or written; and `mars fly` ends every child when it is told to stop, and its
exit tells the truth about a crash."""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from flightstack.cli.main import build_parser
from tests.conftest import REPO, free_udp_base, run_mars

# what must come before a flag for each command to parse
PREFIX = {"run": ["run", "2x1"], "fly": ["fly"], "sim": ["sim", "2x1"], "dock": ["dock"],
          "leader": ["leader"], "follower": ["follower", "--unit", "0"]}
# the flags where a negative number means something: an approach error to either side, a wind
# from any direction; every other numeric flag is a count, a rate, a time, a length, a scale or
# a probability, none of which is negative (stated here, apart from the parsers' bounds)
SIGNED = {"--approach-lateral-mm", "--approach-yaw-deg", "--wind"}
# the flags where zero means "none" (no delay, loss, wind, noise, drag, spread, payload, approach
# error) or is the first of a count (seed, unit, CPU, a time from the start); zero is refused
# for every other (rates, durations, laps, speeds, lengths, timeouts, ports, the ring's turn)
ZERO_MEANS_NONE = {
    "--seed", "--unit", "--cpu", "--exit-at", "--stall-at", "--mocap-forge", "--mocap-loss",
    "--link-burst", "--link-stall", "--link-stalls-per-min", "--stalls-per-min",
    "--approach-lateral-mm", "--approach-yaw-deg", "--link-delay-ms", "--link-jitter-ms",
    "--link-loss", "--delay-ms", "--jitter-ms", "--loss", "--mismatch", "--wind", "--gust",
    "--sensor-noise", "--noise", "--payload-kg", "--drag"}


def _subcommands() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


def _numeric_flags(command: str) -> list[argparse.Action]:
    return [a for a in _subcommands()[command]._actions
            if a.option_strings and a.type is not None and a.type.__name__ in (
                "number", "integer", "vector", "base_port", "port")]


def _parse(argv: list[str]) -> tuple[int | None, str]:
    """(exit status, stderr) of parsing ``argv`` with the whole `mars` parser: None when it
    parsed."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        try:
            build_parser().parse_args(argv)
        except SystemExit as exc:
            return int(exc.code or 0), err.getvalue()
    return None, err.getvalue()


def _value(action: argparse.Action, text: str) -> str:
    n = str(action.metavar).count(",") + 1 if action.type.__name__ == "vector" else 1
    return ",".join([text] * n)


@pytest.mark.concurrent  # refused before anything starts: no clock
def test_every_numeric_flag_of_every_command_is_checked_where_it_is_parsed() -> None:
    """No flag anywhere takes a bare float or int (which pass NaN, inf and negatives on)."""
    bare = []
    for name, command in _subcommands().items():
        stack = [(name, command)]
        while stack:
            where, p = stack.pop()
            for a in p._actions:
                if isinstance(a, argparse._SubParsersAction):
                    stack += [(f"{where} {k}", v) for k, v in a.choices.items()]
                elif a.type in (float, int):
                    bare.append(f"{where} {a.option_strings or a.dest}")
    assert bare == []


@pytest.mark.concurrent  # refused before anything starts: no clock
@pytest.mark.parametrize("command", sorted(PREFIX))
def test_fuzz_numeric_flags_nan_inf_huge_negative_zero(command: str) -> None:
    flags = _numeric_flags(command)
    assert flags, command
    for action in flags:
        flag = action.option_strings[0]
        for text in ("nan", "inf", "-inf", "1e300", "-1e300", "x"):
            code, err = _parse([*PREFIX[command], f"{flag}={_value(action, text)}"])
            assert code == 2 and f"argument {flag}" in err, (command, flag, text, err)
        code, err = _parse([*PREFIX[command], f"{flag}={_value(action, '-1')}"])
        if flag in SIGNED:
            assert code is None, (command, flag, err)
        else:
            assert code == 2 and f"argument {flag}" in err, (command, flag, "-1", err)
        code, err = _parse([*PREFIX[command], f"{flag}={_value(action, '0')}"])
        if flag in ZERO_MEANS_NONE:
            assert code is None, (command, flag, err)
        else:
            assert code == 2 and f"argument {flag}" in err, (command, flag, "0", err)


@pytest.mark.concurrent  # refused before anything starts: no clock
@pytest.mark.parametrize("flag", ["--laps", "--duration", "--speed", "--radius"])
def test_zero_is_refused_where_a_flight_needs_a_positive_number(flag: str) -> None:
    for command in ("run", "fly"):
        code, err = _parse([*PREFIX[command], flag, "0"])
        assert code == 2 and f"argument {flag}" in err, (command, err)


@pytest.mark.concurrent  # refused before anything starts: no clock
def test_every_flag_of_fly_and_leader_says_what_it_is_and_every_command_has_a_line() -> None:
    commands = _subcommands()
    for name in ("fly", "leader"):
        silent = [a.option_strings or a.dest for a in commands[name]._actions if not a.help]
        assert silent == [], name
    assert [n for n, p in commands.items() if not p.description] == []


@pytest.mark.concurrent  # refused before anything starts: no clock
@pytest.mark.parametrize(("argv", "flag"), [
    (["fly", "--laps", "-1"], "--laps"),
    (["fly", "--duration", "-5"], "--duration"),
    (["fly", "--base-port", "70000"], "--base-port"),
    (["run", "2x1", "--altitude", "-1", "--duration", "0.5"], "--altitude"),
    (["run", "2x1", "--duration", "-5"], "--duration"),
    (["run", "2x1", "--duration", "0"], "--duration"),
    (["run", "2x1", "--delay-ms", "nan"], "--delay-ms"),
    (["run", "2x1", "--wind", "nan,0,0"], "--wind"),
    (["run", "2x1", "--wind", "inf,0,0"], "--wind"),
    (["sim", "2x1", "--base-port", "70000"], "--base-port"),
    (["leader", "--key", "zz"], "--key"),
])
def test_the_bad_inputs_a_new_user_tried_are_refused_before_anything_starts(
        argv: list[str], flag: str, tmp_path) -> None:
    """Exit 2 within 5 s (the interpreter's start and imports included), the flag named, no
    traceback; the flight's recording never created."""
    log = tmp_path / "never.rrd"
    extra = ["--log", str(log)] if argv[0] in ("fly", "sim") else []
    t0 = time.monotonic()
    r = run_mars(*argv, *extra, timeout_s=30)
    took_s = time.monotonic() - t0
    assert r.returncode == 2 and flag in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and not r.stdout
    assert took_s < 5.0
    assert list(tmp_path.iterdir()) == []


@pytest.mark.concurrent  # refused before anything starts: no clock
@pytest.mark.parametrize("command", ["export", "view"])
def test_a_file_that_is_not_a_recording_is_named_and_refused(command: str, tmp_path) -> None:
    other = tmp_path / "notes.rrd"
    other.write_text("not a recording\n")
    r = run_mars(command, str(other))
    assert r.returncode == 2 and str(other) in r.stderr and "not a Rerun recording" in r.stderr
    assert "Traceback" not in r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.rrd"]  # nothing exported


def _flight_processes(base: int) -> list[str]:
    """"PID ARGS" of every child of the flight on port plan ``base`` (not `mars fly` itself),
    from /proc (``ps`` cuts its lines at 80 columns when its output is not a terminal)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            args = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:  # ended meanwhile
            continue
        if f"--base-port {base} " in f"{args} " and "flightstack.cli fly" not in args:
            found.append(f"{entry.name} {args.strip()}")
    return found


def test_sigterm_to_mars_fly_ends_every_child_within_2_s(tmp_path) -> None:
    base = free_udp_base(170, lo=21000, hi=60000) + 20
    proc = subprocess.Popen(
        [sys.executable, "-m", "flightstack.cli", "fly", "--base-port", str(base), "--log",
         str(tmp_path / "f.rrd")], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while len(_flight_processes(base)) < 4 and time.monotonic() < deadline:
            time.sleep(0.2)  # the simulator, two followers and the leader
        assert len(_flight_processes(base)) == 4, _flight_processes(base)
        time.sleep(2.0)  # flying
        proc.send_signal(signal.SIGTERM)
        t0 = time.monotonic()
        _, err = proc.communicate(timeout=10)
        took_s = time.monotonic() - t0
        gone_by_s = time.monotonic() - t0
        while _flight_processes(base) and gone_by_s < 5.0:
            time.sleep(0.05)
            gone_by_s = time.monotonic() - t0
        assert _flight_processes(base) == [] and gone_by_s < 2.0, (gone_by_s, err)
        assert took_s < 2.0
        assert proc.returncode == 130 and "interrupted" in err, err
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
        for line in _flight_processes(base):  # never leave one behind, even on a failure
            with contextlib.suppress(ProcessLookupError, ValueError):
                os.kill(int(line.split()[0]), signal.SIGKILL)


def _fly_losing_a_follower(tmp_path, config: str, unit: int) -> tuple[int, dict]:
    base = free_udp_base(170, lo=21000, hi=60000) + 20
    r = run_mars("fly", config, "--lockstep", "--duration", "14", "--fault",
                 f"follower-kill@8:{unit}", "--base-port", str(base), "--log",
                 str(tmp_path / "f.rrd"), "--json", timeout_s=240)
    assert r.stdout.strip(), r.stderr[-2000:]
    return r.returncode, json.loads(r.stdout)


@pytest.mark.concurrent  # lockstep or in process: no wall-clock judgement
def test_a_flight_that_flips_is_a_crash_and_exits_1(tmp_path) -> None:
    """A single unit, lockstep, both front motors dead at 8 s: no rotor left can lift its nose,
    and it flips (measured at 8.58 s). The simulator's truth says so; the leader's own tracking
    window (before the fault) would call it a good flight."""
    base = free_udp_base(170, lo=21000, hi=60000) + 20
    r = run_mars("fly", "1", "--lockstep", "--duration", "12", "--fault", "rotor@8:0,1,0",
                 "--fault", "rotor@8:0,3,0", "--base-port", str(base), "--log",
                 str(tmp_path / "f.rrd"), "--json", timeout_s=240)
    assert r.stdout.strip(), r.stderr[-2000:]
    s = json.loads(r.stdout)
    assert r.returncode == 1, s
    assert s["crashed"] and s["crash_reason"].startswith("flipped over at t = ")
    assert s["outcome"] == f"crashed: {s['crash_reason']}"
    crash_t = float(s["crash_reason"].split("t = ")[1].split()[0])
    assert 8.0 < crash_t < 12.0  # after the fault, before the end
    assert s["sim"]["outcome"]["max_tilt_deg"] > 90.0
    # the leader's failure detector (60 deg for 0.3 s) ended the flight and disarmed the unit
    assert [v["armed"] for v in s["vehicles"]] == [False]


@pytest.mark.concurrent  # lockstep or in process: no wall-clock judgement
def test_a_3x1_losing_an_end_units_follower_lands_level(tmp_path) -> None:
    """3x1, lockstep, the follower of end unit 0 killed at 8 s: the leader pins that unit's
    rotors at its failsafe thrust, with their moment about the centre of mass in the
    controller's model, and lands the assembly over the spot the lost unit's own PX4 lands on
    (measured 9.6 deg of tilt at most, 0.08 m/s at touchdown; before the moment was in the
    model it flipped at 8.88 s). Exit 1: the mission did not fly to its end."""
    code, s = _fly_losing_a_follower(tmp_path, "3x1", 0)
    out = s["sim"]["outcome"]
    assert code == 1 and s["outcome"] == "landed early" and not s["crashed"], s["outcome"]
    assert out["max_tilt_deg"] <= 20.0 and out["touchdown_speed_mps"] <= 0.5, out
    assert out["on_ground"] and out["upright"], out
    # the verdict at the moment of loss (`tests/test_feasibility.py` has its figures): the
    # other two units can hover level with roll and pitch to spare
    (loss,) = s["unit_losses"]
    assert loss["unit"] == 0 and loss["flyable"] and 7.9 <= loss["sim_time_s"] <= 8.5
    assert loss["roll_pitch_margin_nm"] == pytest.approx(3.88, abs=0.01)
    assert loss["verdict"].startswith("can hover and hold attitude")
