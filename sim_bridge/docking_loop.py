"""In-process docking flights: a fleet of free and docked bodies (`sim_bridge.fleet`) and the
leader's pilot (`flightstack.docking.pilot`: one controller per body, the mission's steps, the
detectors) in one loop, measured on the simulator's truth (`flightstack.docking.figures`).

Every period: motion capture of every unit (one rigid body each, with its latency and noise) and
the units' gyros go to the pilot, the pilot's rotor commands cross the link model to the units,
the fleet steps, and the latch's locked / released flags reach the pilot the period after. The
pilot's controller builds run in a worker thread of this loop.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace

import numpy as np

from flightstack.control.chatter import STEADY_AFTER_S, command_chatter
from flightstack.control.estimation import EstimatorSettings
from flightstack.control.flight import ControlSpec
from flightstack.docking.figures import TruthRows, judged
from flightstack.docking.missions import DockingMission, mission_unit
from flightstack.docking.pilot import ApproachErrors, DockingHardware, DockingPilot
from flightstack.mission.crash import CRASH_POSITION_ERROR_M, crash_reason
from flightstack.model.config import UnitSpec
from flightstack.wire.link import InMemoryLink, LinkModel
from sim_bridge.fleet import FleetPhysics, FleetStart
from sim_bridge.interface import InterfaceModel
from sim_bridge.physics import PhysicsParams, Wind
from sim_bridge.plant import Gyros, MotionCapture, PlantProfile, profile


@dataclass(frozen=True)
class DockingRunSpec:
    """Everything one docking flight depends on."""

    mission: DockingMission
    plant: PlantProfile = field(default_factory=lambda: profile("realistic"))
    interface: InterfaceModel = field(default_factory=InterfaceModel)
    physics: PhysicsParams = field(default_factory=PhysicsParams)
    wind: Wind = field(default_factory=Wind)
    link: LinkModel = field(default_factory=LinkModel)
    rate_hz: float = 500.0
    model: str = "equal"
    approach_lateral_m: float = 0.0  # an error put into every final approach (experiments)
    approach_yaw_deg: float = 0.0
    crash_position_error_m: float = CRASH_POSITION_ERROR_M
    max_duration_s: float = 300.0

    @property
    def unit(self) -> UnitSpec:
        return mission_unit(self.mission)

    @property
    def control(self) -> ControlSpec:
        m = self.plant.mocap
        if m is None:
            return ControlSpec("apc", "balanced", self.model, self.rate_hz, self.link.delay_s,
                               state="truth")
        est = EstimatorSettings(latency_s=m.latency_s, position_noise_m=m.position_noise_m,
                                attitude_noise_rad=m.attitude_noise_rad)
        return ControlSpec("apc", "balanced", self.model, self.rate_hz, self.link.delay_s,
                           state="estimate", estimator=est)


def hardware_of(interface: InterfaceModel, magnet_range_m: float) -> DockingHardware:
    """What the leader is told of the interfaces the simulator models."""
    return DockingHardware(interface.repulsion, interface.cone_length_m, magnet_range_m,
                           interface.tolerance)


class DockingFlight:
    """One docking mission flown in process; `run` returns the summary."""

    def __init__(self, spec: DockingRunSpec) -> None:
        spec.mission.check()
        self.spec = spec
        mission = spec.mission
        self.unit = spec.unit
        self.n = mission.n_units
        self.fleet = FleetPhysics(self.unit, mission.ports,
                                  FleetStart(tuple((x, y) for x, y in mission.positions_m)),
                                  spec.physics, spec.plant, spec.wind, spec.interface)
        self.fleet.prepare(mission.steps)
        self.substeps = max(1, round(1.0 / (spec.rate_hz * spec.physics.dt_s)))
        self.period_s = self.substeps * spec.physics.dt_s
        self.worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="reconfigure")
        self.pilot = DockingPilot(
            mission, self.unit, spec.control, hardware_of(spec.interface,
                                                          self.fleet.magnets.range_m),
            [self.fleet.unit_pose(u) for u in range(self.n)], self.worker.submit,
            self.fleet.set_servo, ApproachErrors(spec.approach_lateral_m, spec.approach_yaw_deg))
        self.ground_z = dict(self.pilot.ground_z)
        self.mocap = [MotionCapture(spec.plant.mocap, spec.plant.seed + 31 * u)
                      if spec.plant.mocap is not None else None for u in range(self.n)]
        imu = spec.plant.imu if spec.plant.mocap is not None else None
        self.gyros = Gyros(imu, self.n, spec.plant.seed) if imu is not None else None
        self.links = [InMemoryLink[np.ndarray](replace(spec.link, seed=spec.link.seed + u))
                      for u in range(self.n)]
        self.applied = np.zeros((self.n, 4))
        self.sim_events_seen = 0
        self.sim_events: list[dict[str, object]] = []
        self.t_s = 0.0
        # per period: truth per unit, reference per unit, compute time of the loop
        self.rows_t: list[float] = []
        self.rows_x: list[np.ndarray] = []
        self.rows_ref: list[np.ndarray] = []
        self.rows_loop_ms: list[float] = []
        self.rows_forces: list[np.ndarray] = []  # the pilot's rotor forces (n, 4) per period
        self.rows_bodies: list[tuple[int, ...]] = []  # each unit's body (index) per period

    # -- the loop --------------------------------------------------------------------------------

    def run(self) -> dict[str, object]:
        wall0 = time.perf_counter()
        crashed, reason = False, ""
        steps = round(self.spec.max_duration_s / self.period_s)
        try:
            for _ in range(steps):
                t0 = time.perf_counter()
                self._sense()
                commands = self.pilot.step(self.t_s)
                if self.pilot.done:
                    break
                self._actuate(commands)
                self.rows_loop_ms.append((time.perf_counter() - t0) * 1e3)
                self.rows_forces.append(self.pilot.forces_n.copy())
                crash = self._judge()
                if crash:
                    crashed, reason = True, crash
                    break
                for _ in range(self.substeps):
                    self.fleet.step()
                    if self.spec.plant.mocap is not None:
                        for u in range(self.n):
                            mc = self.mocap[u]
                            assert mc is not None
                            if mc.due(self.fleet.t_s):
                                mc.observe(self.fleet.t_s, *self.fleet.unit_pose(u))
                self.t_s += self.period_s
                self._sim_flags()
            else:
                reason = f"mission did not end within {self.spec.max_duration_s} s"
        finally:
            self.worker.shutdown(wait=True)
            self.pilot.close()
        completed = self.pilot.done and not crashed and not self.pilot.failed
        return self._summary(completed, crashed, reason, time.perf_counter() - wall0)

    def _sense(self) -> None:
        """Motion capture of each unit and the units' gyros to the pilot (the exact states on
        the ideal plant)."""
        t = self.t_s
        if self.gyros is not None:
            rates = np.array([self.fleet.unit_state(u)[10:13] for u in range(self.n)])
            got = self.gyros.sample_units(t, rates, np.zeros((self.n, 3)))
            if got is not None:
                self.pilot.gyro(got[0], self.gyros.noise_rps)
        for u in range(self.n):
            mc = self.mocap[u]
            if mc is None:
                self.pilot.full_state(u, t, self.fleet.unit_state(u))
                continue
            for s in mc.deliver(t):
                self.pilot.pose(u, s.t_s, s.position_m, s.quaternion)

    def _actuate(self, commands: np.ndarray) -> None:
        t = self.t_s
        for u in range(self.n):
            self.links[u].send(t, commands[u])
            for cmd in self.links[u].receive(t):
                self.applied[u] = cmd
            self.fleet.set_unit_commands(u, self.applied[u])
        self.rows_t.append(t)
        self.rows_x.append(np.array([self.fleet.unit_state(u) for u in range(self.n)]))
        self.rows_ref.append(self.pilot.unit_references())
        self.rows_bodies.append(self.pilot.body_index())

    def _judge(self) -> str:
        return crash_reason(self.t_s, self.rows_x[-1], self.rows_ref[-1],
                            self.spec.crash_position_error_m)

    def _sim_flags(self) -> None:
        new = self.fleet.events[self.sim_events_seen:]
        self.sim_events_seen = len(self.fleet.events)
        for e in new:
            units = tuple(e.get("units", ()))
            if len(units) == 2:
                self.pilot.sim_flag(str(e["kind"]), units)  # type: ignore[arg-type]
            self.sim_events.append({"source": "sim", **e})

    # -- summary ---------------------------------------------------------------------------------

    def truth_rows(self) -> TruthRows:
        return TruthRows(np.asarray(self.rows_t), np.asarray(self.rows_x),
                         np.asarray(self.rows_ref), self.period_s)

    def _summary(self, completed: bool, crashed: bool, reason: str, wall_s: float
                 ) -> dict[str, object]:
        x = np.asarray(self.rows_x)
        ref = np.asarray(self.rows_ref)
        err = np.linalg.norm(x[:, :, 0:3] - ref, axis=2) if len(x) else np.zeros((0, self.n))
        loop = np.asarray(self.rows_loop_ms)
        period_ms = self.period_s * 1e3
        pilot = self.pilot
        docks, separations = judged(self.truth_rows(), pilot.docks, pilot.separations,
                                    list(self.fleet.events))
        return {
            "mission": self.spec.mission.name,
            "profile": self.spec.plant.name,
            "seed": self.spec.plant.seed,
            "repulsion": self.spec.interface.repulsion,
            "completed": completed,
            "crashed": crashed,
            "crash_reason": reason,
            "sim_s": round(self.t_s, 3),
            "wall_s": round(wall_s, 2),
            "docks": docks,
            "separations": separations,
            "switches": [s.__dict__ | {"bodies": [list(b) for b in s.bodies]}
                         for s in pilot.switches],
            "mean_position_error_m": float(err.mean()) if err.size else 0.0,
            # the commands' change per period, all of the mission after its first seconds
            # (docks and separations included: their jumps are the figure's largest)
            **command_chatter(np.reshape(self.rows_forces, (-1, 4 * self.n)),
                              np.asarray(self.rows_t) >= STEADY_AFTER_S).as_dict(),
            "loop_ms_median": float(np.median(loop)) if len(loop) else 0.0,
            "loop_over_period": int((loop > period_ms).sum()),
            "topology_at_end": pilot.topology.describe(),
            "events": sorted(pilot.log_events + self.sim_events, key=lambda e: e["t_s"]),
        }


def fly_docking(spec: DockingRunSpec) -> dict[str, object]:
    """Fly a docking mission in process and return its summary."""
    return DockingFlight(spec).run()
