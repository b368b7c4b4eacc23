"""The leader's control step as one call into compiled code.

`FlightController.step` runs the state estimate, the disturbance, APC, the allocation, the
actuator model and the estimator's time update part by part; every part is compiled, but each
crossing into it from Python costs a few microseconds here, and the Python between them (views,
copies, small numpy operations) about as much again: some 100 us a period, as much as APC's own
iteration. `CompiledStep` chains the same compiled parts in C (``native/flight_step.c``) on the
same objects' buffers, so that both ways of stepping share one state and give the same numbers
(tested to rounding). It serves the configuration the leader flies by default: compiled APC,
the balanced allocation by Newton's method, the compiled estimator or a state handed in. A
wrench the allocation cannot attain goes back to the allocator's prioritised Python path.
"""

from __future__ import annotations

import ctypes

import numpy as np

from flightstack.control.actuators import ActuatorModel, step_library
from flightstack.control.allocation import AllocationResult, BalancedAllocator
from flightstack.control.apc import APC
from flightstack.control.controllers import APCController
from flightstack.control.estimation import StateEstimator
from flightstack.mission.trajectories import Trajectory
from flightstack.model.config import GRAVITY_MPS2

_P, _D, _I = ctypes.c_void_p, ctypes.c_double, ctypes.c_int


class _FlightWs(ctypes.Structure):
    """``flight_ws`` of ``native/flight_step.c``."""

    _fields_ = [
        ("est", _P), ("est_predict", _P), ("est_initialised", _P),
        ("est_lin", _P), ("est_att", _P), ("est_q", _P),
        ("mass_kg", _D), ("force_cap_n", _D), ("inertia", _D * 9),
        ("apc", _P), ("apc_control", _P), ("apc_force", _P), ("apc_torque", _P), ("rz_t", _P),
        ("apc_fixed_torque", _P),
        ("alloc", _P), ("alloc_solve", _P), ("alloc_u", _P), ("alloc_achieved", _P),
        ("act_output", _P), ("act_pending", _P), ("delay", _I), ("decay", _D),
        ("x", _D * 13), ("wrench", _D * 4), ("u_v", _D * 4), ("seconds", _D * 3),
        ("alloc_result", _I)]


def _function(lib: ctypes.CDLL, name: str) -> int:
    address = ctypes.cast(getattr(lib, name), ctypes.c_void_p).value
    assert address is not None
    return address


def _data(a: np.ndarray) -> int:
    if not a.flags.c_contiguous:
        raise ValueError("the compiled step needs C-contiguous buffers")
    return a.ctypes.data


class CompiledStep:
    """One flight controller's step in one C call (see the module's docstring)."""

    def __init__(self, controller: APCController, allocator: BalancedAllocator,
                 actuators: ActuatorModel, estimator: StateEstimator | None) -> None:
        if not supports(controller, allocator, actuators):
            raise ValueError("the compiled step needs compiled APC, the balanced allocation "
                             "by Newton's method and a four-component actuator model")
        apc: APC = controller.apc  # type: ignore[assignment]
        self.controller, self.allocator = controller, allocator
        self.actuators, self.estimator = actuators, estimator
        self._lib = step_library()
        ws = self._ws = _FlightWs()
        if estimator is not None:
            elib = estimator._lib
            ws.est = estimator._ws.value
            ws.est_predict = _function(elib, "est_predict")
            ws.est_initialised = _function(elib, "est_initialised")
            ws.est_lin, ws.est_att = _data(estimator.lin), _data(estimator.att)
            ws.est_q = _data(estimator.q)
            ws.mass_kg = estimator.mass_kg
            ws.force_cap_n = 0.5 * estimator.mass_kg * GRAVITY_MPS2
            ws.inertia[:] = np.asarray(estimator.inertia, dtype=float).ravel().tolist()
        ws.apc = apc._ws.value
        ws.apc_control = _function(apc._lib, "apc_control")
        ws.apc_force, ws.apc_torque = _data(apc._p_force), _data(apc._p_torque)
        ws.rz_t = _data(controller._rz_t)
        ws.apc_fixed_torque = _data(apc.fixed_torque_nm)
        ws.alloc = allocator._problem
        ws.alloc_solve = _function(allocator._lib, "alloc_solve")
        ws.alloc_u, ws.alloc_achieved = _data(allocator._u), _data(allocator._achieved)
        ws.act_output, ws.act_pending = _data(actuators.output), _data(actuators._buffer)
        ws.delay, ws.decay = actuators.delay_steps, actuators.decay
        self._address = ctypes.addressof(ws)
        self._x_in = np.zeros(13)
        self._x_in_address = ctypes.c_void_p(self._x_in.ctypes.data)
        self._apc = apc
        self._horizon_s = apc.N * apc.s.dt_s + actuators.delay_steps * apc.s.control_period_s
        self._table_address: tuple[object, int] | None = None
        # the outputs, read as numpy views of the C structure
        self.x = np.ctypeslib.as_array(ws.x)
        self.wrench = np.ctypeslib.as_array(ws.wrench)
        self.forces_v = np.ctypeslib.as_array(ws.u_v)
        self.seconds = np.ctypeslib.as_array(ws.seconds)

    def step(self, t: float, traj: Trajectory, x: np.ndarray | None) -> AllocationResult:
        """The period at mission time ``t`` on ``x`` (13; None: the estimate). Returns the
        allocation; the state acted on, the wrench and the parts' times (s: controller,
        allocation, actuators and estimator) are in ``x``, ``wrench`` and ``seconds``."""
        ctl = self.controller
        table = ctl.table_for(traj)
        table.fill_to(t + self._horizon_s)
        if self._table_address is None or self._table_address[0] is not table:
            self._table_address = (table, table.states.ctypes.data)
        if x is not None:
            self._x_in[:] = x
        code = self._lib.flight_step(self._address, t,
                                     None if x is None else self._x_in_address,
                                     self._table_address[1], table.filled, table.dt)
        if code == 3:
            raise RuntimeError("no state: the estimator has had no motion-capture sample")
        self._apc._account()
        ctl.last_forces_v = self.forces_v.copy()
        alloc = self.allocator
        if code == 0:
            return AllocationResult(alloc._f.copy(), True, alloc._achieved.copy(),
                                    self._ws.alloc_result, "newton")
        if code == 2:
            raise ValueError(f"wrench must be 4 finite numbers [F, Mx, My, Mz], got "
                             f"{self.wrench!r}")
        result = alloc.solve(self.wrench.copy())  # not attainable: the prioritised path
        self._lib.flight_finish(self._address, result.achieved.ctypes.data)
        return result


def supports(controller: object, allocator: object, actuators: ActuatorModel) -> bool:
    """Whether `CompiledStep` can run this combination of parts."""
    return (isinstance(controller, APCController) and isinstance(controller.apc, APC)
            and isinstance(allocator, BalancedAllocator) and allocator.method == "newton"
            and actuators.size == 4)
