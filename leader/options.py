"""The leader's options (what `mars leader` and `mars fly` set) and the flight's mode as the
controller-state stream carries it to a standby."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from flightstack.control.failsafe import FAILSAFE_THRUST_FRACTION, LANDING_LOAD_LIMIT
from flightstack.control.flight import ControlSpec
from flightstack.mission.missions import MissionSpec
from flightstack.runtime.pacing import LoopBudget
from flightstack.wire.ports import PortPlan

if TYPE_CHECKING:
    from flightstack.planning.planner import Plan

MODE_MISSION, MODE_DESCENT, MODE_DONE = 0, 1, 2


@dataclass(frozen=True)
class LeaderOptions:
    ports: PortPlan = field(default_factory=PortPlan)
    key: bytes = b"\0" * 32
    lockstep: bool = False
    mission: MissionSpec = field(default_factory=MissionSpec)
    # the plan of each ``plan:MAP`` segment of the mission (`flightstack.planning.plan_mission`)
    plans: dict[str, Plan] = field(default_factory=dict)
    control: ControlSpec = field(default_factory=ControlSpec)
    heartbeat_timeout_s: float = 0.3
    connect_timeout_s: float = 60.0
    log_path: Path | None = None
    recording_id: str = "mars"
    log_rate_hz: float | None = None  # recording rate; None: every control step
    failsafe_thrust_fraction: float = FAILSAFE_THRUST_FRACTION  # what a lost unit does
    cpu: int | None = None  # pin the control loop to this CPU (its logger to the others)
    standby: bool = False  # a hot standby (system id 251) instead of the primary (250)
    takeover_s: float = 0.05  # standby: primary silent this long -> take over
    standby_feed: bool = True  # primary: stream the controller state to a standby
    state_loss_s: float = 0.2  # no motion capture this long -> descend and land
    descent_mps: float = 0.5
    time_gate_s: float = 0.5  # ticks and samples further than this from expected are refused
    landing_margin: float = LANDING_LOAD_LIMIT  # after a rotor failure (see failsafe.py)
    exit_at_s: float | None = None  # fault injection: vanish at this simulator time
    # fault injection: from this simulator time every control period also spends this much CPU
    # (a computer too slow for its loop): (time s, milliseconds)
    overload_at: tuple[float, float] | None = None
    # fault injection: at this simulator time, write a byte to this descriptor (the launcher
    # then stops the process): (time s, descriptor)
    stall_at: tuple[float, int] | None = None
    loop_budget: LoopBudget = field(default_factory=LoopBudget)  # real time: what it may miss
