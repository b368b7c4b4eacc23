"""Online reconfiguration: one flight controller per connected body, rebuilt when bodies dock or
separate, without stalling the control loop.

A `BodyFlight` is one body's controller (estimator, APC on its virtual quadrotor, allocation) with
the plan it flies. When the topology changes, `Reconfigurator.build` derives each new body's
configuration (`flightstack.model.topology.body_config`: an assembly no file describes works too)
and its controller, reusing an APC solver from a pool (the solver does not depend on the assembly:
`make_flight_controller(..., reuse=...)`); the loop's owner runs it in a worker thread. The switch
itself (`activate`) runs in the loop and is bumpless: the new estimator starts from the parts'
estimates (pose, velocity, rates, external force, gyro bias) and the new actuator model from the
wrench the parts' rotors were producing, expressed about the new body's reference point.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from flightstack.control.controllers import APCController
from flightstack.control.flight import ControlSpec, FlightController, make_flight_controller
from flightstack.control.ground import GearWatch
from flightstack.mission.trajectories import Hover, Trajectory
from flightstack.model.abstraction import virtual_quadrotor
from flightstack.model.config import UnitSpec
from flightstack.model.geometry import geometry
from flightstack.model.rotations import rotation_matrix
from flightstack.model.topology import Topology, body_config


@dataclass
class BodyFlight:
    """One connected body in flight: its controller and the trajectory it follows from ``t0_s``."""

    units: tuple[int, ...]
    fc: FlightController
    reference_m: np.ndarray  # the believed centroid (assembly frame): the point flown
    offsets_m: dict[int, np.ndarray]  # each unit's centre (assembly frame)
    mass_kg: float
    traj: Trajectory
    t0_s: float = 0.0
    build_ms: float = 0.0
    arms_m: dict[int, tuple[float, float, float]] = field(init=False)  # unit centre - reference
    gear: GearWatch | None = None  # standing on its gear or landing on it (None: flying)

    def __post_init__(self) -> None:
        self.arms_m = {u: tuple((np.asarray(o) - self.reference_m).tolist())
                       for u, o in self.offsets_m.items()}

    def unit_to_reference(self, unit: int, p_unit: np.ndarray, q: np.ndarray) -> np.ndarray:
        """The reference point's world position from one unit's centre and the attitude."""
        return np.asarray(p_unit) + rotation_matrix(q) @ (self.reference_m - self.offsets_m[unit])

    def reference_to_unit(self, unit: int, p_ref: np.ndarray, q: np.ndarray) -> np.ndarray:
        return np.asarray(p_ref) + rotation_matrix(q) @ (self.offsets_m[unit] - self.reference_m)

    def plan(self, traj: Trajectory, t0_s: float) -> None:
        self.traj, self.t0_s = traj, t0_s

    def estimate(self) -> np.ndarray:
        est = self.fc.estimator
        if est is None or not est.initialised:
            raise RuntimeError(f"body {self.units}: no estimate yet")
        return est.state()


def merged_wrench(parts: list[BodyFlight], positions_m: list[np.ndarray],
                  whole_reference_world: np.ndarray, q: np.ndarray) -> np.ndarray:
    """``[F, Mx, My, Mz]`` about a new reference point of what the parts' rotors produce now
    (parts' reference points at ``positions_m``, all with the attitude ``q``; thrust along
    body -z)."""
    rot = rotation_matrix(q)
    total = np.zeros(4)
    for part, p_ref in zip(parts, positions_m, strict=True):
        w = part.fc.actuators.output
        r = rot.T @ (p_ref - whole_reference_world)  # the part's point in body axes
        total[0] += w[0]
        total[1:4] += w[1:4] + np.cross(r, [0.0, 0.0, -w[0]])
    return total


class Reconfigurator:
    """Builds body controllers from a pool of APC solvers (one solver per body in flight; a
    build takes one, a body that stops flying gives its own back)."""

    def __init__(self, unit: UnitSpec, spec: ControlSpec, pool_size: int) -> None:
        self.unit = unit
        self.spec = spec
        self.pool: list[APCController] = []
        seed_cfg = body_config(unit, Topology(1), (0,))
        for _ in range(pool_size if spec.controller == "apc" else 0):
            fc = make_flight_controller(seed_cfg, spec)
            assert isinstance(fc.controller, APCController)
            self.pool.append(fc.controller)

    def build(self, topology: Topology, body: tuple[int, ...], traj: Trajectory | None = None
              ) -> BodyFlight:
        """A body's controller now (in whichever thread calls it)."""
        t0 = time.perf_counter()
        cfg = body_config(self.unit, topology, body)
        vq = virtual_quadrotor(cfg, self.spec.model)
        reuse = self.pool.pop() if self.pool else None
        fc = make_flight_controller(cfg, self.spec, vq, reuse=reuse)
        geo = geometry(cfg)
        offsets = {u: np.array([*pl.position_m, 0.0]) for u, pl in zip(body, cfg.units,
                                                                         strict=True)}
        flight = BodyFlight(body, fc, geo.centroid_m.copy(), offsets, geo.mass_kg,
                            traj or Hover(np.zeros(3), 0.0))
        flight.build_ms = (time.perf_counter() - t0) * 1e3
        return flight

    def build_all(self, topology: Topology, bodies: list[tuple[int, ...]]) -> list[BodyFlight]:
        return [self.build(topology, b) for b in bodies]

    def release(self, flight: BodyFlight) -> None:
        """A body that no longer flies gives its APC solver back."""
        if isinstance(flight.fc.controller, APCController):
            self.pool.append(flight.fc.controller)

    @staticmethod
    def activate(new: BodyFlight, parts: list[BodyFlight], states: list[np.ndarray],
                 t_s: float) -> None:
        """Warm start ``new`` from the bodies it replaces (merge: several parts; split: the
        whole) and their states ``[p, q, v, w]`` (what their controllers acted on), in the loop
        thread at the switch."""
        est = new.fc.estimator
        k_anchor = next(k for k, p in enumerate(parts) if new.units[0] in p.units)
        xa = states[k_anchor]
        q = xa[3:7]
        rot = rotation_matrix(q)
        if len(parts) == 1:  # a part of a separated whole: rigid motion of the whole
            whole = parts[0]
            r = rot @ (new.reference_m + whole.offsets_m[new.units[0]]
                       - new.offsets_m[new.units[0]] - whole.reference_m)
            p = xa[0:3] + r
            v = xa[7:10] + rot @ np.cross(xa[10:13], rot.T @ r)
            w = xa[10:13]
            share = new.mass_kg / whole.mass_kg
            force = share * (whole.fc.estimator.disturbance_force_n
                             if whole.fc.estimator is not None else np.zeros(3))
            wrench = share * whole.fc.actuators.output
            wrench[1:4] = 0.0
            bias = whole.fc.estimator.gyro_bias_rps if whole.fc.estimator is not None else None
        else:  # a merge: the parts' mass-weighted centre and momentum
            mass = sum(part.mass_kg for part in parts)
            xs = states
            p = sum(part.mass_kg * x[0:3] for part, x in zip(parts, xs, strict=True)) / mass
            v = sum(part.mass_kg * x[7:10] for part, x in zip(parts, xs, strict=True)) / mass
            w = xa[10:13]
            force = sum((part.fc.estimator.disturbance_force_n for part in parts
                         if part.fc.estimator is not None), start=np.zeros(3))
            wrench = merged_wrench(parts, [x[0:3] for x in xs], p, q)
            biases = [(part.mass_kg, part.fc.estimator.gyro_bias_rps) for part in parts
                      if part.fc.estimator is not None]
            bias = sum(m * b for m, b in biases) / sum(m for m, _ in biases) if biases else None
        if est is not None:
            est.initialise(t_s, p, q, v, w, force, bias)
        new.fc.actuators.reset(wrench)
