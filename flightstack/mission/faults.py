"""Fault injection for `mars fly --fault KIND@T[:ARGS]`: what each kind means and which process
carries it out. Times are simulator seconds (in lockstep, 0 is when every unit is armed).

===============  =========================  ================================================
kind             arguments                  carried out by
===============  =========================  ================================================
rotor            UNIT,MOTOR[,FRACTION]      the simulator: motor (1..4) stuck at a command
                                            fraction (default 0: dead)
follower-kill    UNIT                       that follower: it vanishes
leader-kill      (none)                     the primary leader: it vanishes
leader-overload  MS                         the primary leader: every control period from T
                                            also burns MS ms of CPU (too slow a computer)
leader-stall     DURATION_S                 `mars fly`: the primary leader's process stopped
                                            (SIGSTOP) for DURATION_S, then continued (a VM
                                            paused, a machine that hangs); the leader says
                                            when its clock reaches T
mocap-loss       [DURATION_S]               the simulator: no motion capture (default: for
                                            good)
mocap-forge      (none)                     the simulator, from a socket of its own: 1 s of
                                            unsigned and wrongly signed far-future poses
link-burst       DURATION_S[,UNIT]          the followers (or one): every leader packet lost
link-stall       DURATION_S[,UNIT]          the followers' (or one's) link: every leader packet
                                            sent meanwhile waits and arrives when it ends
===============  =========================  ================================================
"""

from __future__ import annotations

from dataclasses import dataclass

FAULT_KINDS = ("rotor", "follower-kill", "leader-kill", "leader-overload", "leader-stall",
               "mocap-loss", "mocap-forge", "link-burst", "link-stall")
_ARITY = {"rotor": (2, 3), "follower-kill": (1, 1), "leader-kill": (0, 0),
          "leader-overload": (1, 1), "leader-stall": (1, 1), "mocap-loss": (0, 1),
          "mocap-forge": (0, 0), "link-burst": (1, 2), "link-stall": (1, 2)}
STALL_MAX_S = 60.0  # a stopped leader's longest stall (the followers land it long before)
FOREVER_S = 86400.0  # a day: longer than any flight, and the longest time a fault may name


@dataclass(frozen=True)
class Fault:
    kind: str
    time_s: float
    args: tuple[float, ...] = ()

    def __str__(self) -> str:
        tail = ":" + ",".join(f"{a:g}" for a in self.args) if self.args else ""
        return f"{self.kind}@{self.time_s:g}{tail}"


def window_left_s(now_s: float, windows: tuple[tuple[float, float], ...]) -> float:
    """How much is left, at ``now_s``, of the fault window (start, duration) that holds it: 0
    outside every window (a link stall holds a packet this long; > 0 means "inside")."""
    return max((a + d - now_s for a, d in windows if a <= now_s < a + d), default=0.0)


def parse_fault(text: str, n_units: int) -> Fault:
    """``KIND@T[:ARGS]``; ValueError says what is wrong."""
    head, _, tail = text.partition(":")
    kind, at, t = head.partition("@")
    if kind not in FAULT_KINDS:
        raise ValueError(f"--fault {text}: unknown kind {kind!r} (one of "
                         f"{', '.join(FAULT_KINDS)})")
    try:
        time_s = float(t) if at else float("nan")
        args = tuple(float(a) for a in tail.split(",")) if tail else ()
    except ValueError:
        raise ValueError(f"--fault {text}: expected KIND@T[:ARGS] with numbers") from None
    if not at or not 0 <= time_s <= FOREVER_S:
        raise ValueError(f"--fault {text}: expected a time in 0..{FOREVER_S:g} s after '@'")
    lo, hi = _ARITY[kind]
    if not lo <= len(args) <= hi:
        raise ValueError(f"--fault {text}: {kind} takes {lo}..{hi} argument(s), got {len(args)}")
    unit_arg = {"rotor": 0, "follower-kill": 0, "link-burst": 1, "link-stall": 1}.get(kind)
    if unit_arg is not None and len(args) > unit_arg:
        unit = args[unit_arg]
        if unit != int(unit) or not 0 <= unit < n_units:
            raise ValueError(f"--fault {text}: unit must be 0..{n_units - 1}, got {unit:g}")
    if kind == "rotor":
        if args[1] not in (1, 2, 3, 4):
            raise ValueError(f"--fault {text}: motor must be 1..4, got {args[1]:g}")
        if len(args) == 3 and not 0 <= args[2] <= 1:
            raise ValueError(f"--fault {text}: fraction must be in [0, 1], got {args[2]:g}")
    if kind in ("mocap-loss", "link-burst", "link-stall") and args and not 0 < args[0] <= FOREVER_S:
        raise ValueError(f"--fault {text}: the duration must be positive, at most "
                         f"{FOREVER_S:g} s")
    if kind == "leader-overload" and not args[0] > 0:
        raise ValueError(f"--fault {text}: the load must be positive (milliseconds)")
    if kind == "leader-stall" and not 0 < args[0] <= STALL_MAX_S:
        raise ValueError(f"--fault {text}: the stall must be positive, at most "
                         f"{STALL_MAX_S:g} s")
    return Fault(kind, time_s, args)


def process_arguments(faults: list[Fault], n_units: int) -> dict[str, list[str]]:
    """Command-line arguments that carry the faults out, per process ("sim", "leader",
    "follower0", ...)."""
    out: dict[str, list[str]] = {"sim": [], "leader": []}
    out |= {f"follower{i}": [] for i in range(n_units)}
    for f in faults:
        t = f"{f.time_s:g}"
        if f.kind == "rotor":
            frac = f.args[2] if len(f.args) == 3 else 0.0
            out["sim"] += ["--fault", f"{int(f.args[0])}:{int(f.args[1])}:{t}:{frac:g}"]
        elif f.kind == "follower-kill":
            out[f"follower{int(f.args[0])}"] += ["--exit-at", t]
        elif f.kind == "leader-kill":
            out["leader"] += ["--exit-at", t]
        elif f.kind == "leader-overload":
            out["leader"] += ["--overload-at", f"{t},{f.args[0]:g}"]
        elif f.kind == "leader-stall":
            out["leader"] += ["--stall-at", t]  # and the launcher's pipe (`mars fly`)
        elif f.kind == "mocap-loss":
            out["sim"] += ["--mocap-loss", f"{t},{f.args[0] if f.args else FOREVER_S:g}"]
        elif f.kind == "mocap-forge":
            out["sim"] += ["--mocap-forge", t]
        elif f.kind in ("link-burst", "link-stall"):
            units = [int(f.args[1])] if len(f.args) == 2 else range(n_units)
            for i in units:
                out[f"follower{i}"] += [f"--{f.kind}", f"{t},{f.args[0]:g}"]
    return out
