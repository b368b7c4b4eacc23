"""The compiled control step against the same step part by part in Python.

`CompiledStep` chains the compiled parts (estimate, disturbance, APC, allocation, actuator
model, the estimator's time update) in one C call; `FlightController` without it runs them one by
one. Same inputs, same arithmetic: two closed-loop flights of the realistic plant, one each way,
must agree to rounding (1e-6 N on every rotor force at every period, the figure the compiled APC
is held to against its reference), also through a rotor failure, where allocation leaves the
compiled path for its prioritised one.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from flightstack.control.flight import make_flight_controller
from flightstack.mission.trajectories import named
from flightstack.model.abstraction import virtual_quadrotor
from flightstack.model.config import load_config
from sim_bridge.closed_loop import RunSpec, run
from sim_bridge.experiments import agile
from sim_bridge.physics import RotorFault

pytestmark = pytest.mark.concurrent  # judges nothing on the wall clock


def _both_ways(spec: RunSpec):
    vq = virtual_quadrotor(spec.believed, spec.model)
    compiled = make_flight_controller(spec.believed, spec.control, vq)
    assert compiled.compiled is not None  # the default parts: the compiled step runs them
    parts = make_flight_controller(spec.believed, spec.control, vq)
    parts.compiled = None
    return run(spec, compiled), run(spec, parts), compiled


def test_the_compiled_step_flies_as_the_parts_do() -> None:
    spec = RunSpec(load_config("2x1"), named("circle", [0.0, 0.0, -1.5]), duration_s=6.0)
    a, b, fc = _both_ways(spec)
    assert not a.crashed and not b.crashed and len(a.t) == len(b.t) == 3001
    assert np.max(np.abs(a.forces - b.forces)) < 1e-6
    assert np.max(np.abs(a.states - b.states)) < 1e-9
    assert fc.estimator is not None and fc.estimator.initialised  # the estimate path was flown
    assert np.array_equal(a.feasible, b.feasible)


def test_saturated_the_compiled_step_hands_over_to_the_prioritised_allocation_as_the_parts_do(
        ) -> None:
    """The agile dash with 1 kg on the rope (the ablation's saturating task): about half of the
    first 3 s asks for wrenches beyond the rotors (791 of 1501 periods measured); the compiled
    step hands each to the prioritised allocation, as the parts do."""
    spec = replace(agile.case(1.0).spec(), duration_s=3.0)
    a, b, _ = _both_ways(spec)
    assert not a.crashed and not b.crashed
    assert np.array_equal(a.feasible, b.feasible) and np.count_nonzero(~a.feasible) > 300
    assert np.max(np.abs(a.forces - b.forces)) < 1e-6


def test_through_a_rotor_failure_the_compiled_step_flies_the_pinned_rotor_as_the_parts_do() -> None:
    # motor 3 of unit 1 stops at 1.5 s; the rotor monitor finds it and the allocation pins it,
    # the controller gets the others' virtual quadrotor (a new frame, updated in place)
    fault = RotorFault(unit=1, motor=3, time_s=1.5, command=0.0)
    spec = RunSpec(load_config("2x1"), named("hover", [0.0, 0.0, -1.5], duration_s=4.0),
                   faults=(fault,))
    a, b, fc = _both_ways(spec)
    assert [f["rotor"] for f in a.rotor_failures] == [6] and fc.fixed_rotors
    assert a.rotor_failures[0]["time_s"] == b.rotor_failures[0]["time_s"]
    # (at take-off a wrench can sit on the bounds' edge to within 1e-9: there the two ways may
    # call it attainable or not by rounding, with forces 2e-8 N apart; the forces are compared)
    assert np.max(np.abs(a.forces - b.forces)) < 1e-6
