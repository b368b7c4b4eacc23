"""Abstracted predictive control (APC): nonlinear MPC on the virtual quadrotor, real-time iteration.

Each control period runs one Gauss-Newton SQP step (real-time iteration) on a multiple-shooting
problem warm-started from the shifted previous solution: the RK4-discretised dynamics and the cost
residuals are linearised at every node (mass, inertia, ``G_V``, bounds and the disturbance are
run-time parameters: no rebuild for a new configuration, a docking or a rotor failure), and the
quadratic program of the step is solved with the four virtual rotor forces of every node in their
box ``[f_sum_min/4, f_sum_max/4]`` (the polytope of DESIGN.md section 4).

Two implementations of the same problem and scheme, picked by ``APCSettings.implementation``:

* ``compiled`` (`APC`, the default): the whole controller step in one C call
  (`flightstack/control/native/apc_rti.c`): the frame change, the forward prediction over the
  commands still on their way, the reference at the nodes, the linearisation (CasADi-generated
  C of the formulas below) and the QP solved on its stage structure (Riccati recursion inside a
  primal-dual active-set iteration on the input bounds);
* ``reference`` (`flightstack.control.apc_reference.ReferenceAPC`): numpy and proxsuite, the
  states eliminated (condensing) and the dense 80-variable QP solved by proxsuite. Slower by an
  order of magnitude; the compiled one is tested against it and against IPOPT (`FullNLP`).

The attitude residual is ``2 sign(w_e) v_e`` of ``q_e = q_ref^-1 q``: the rotation vector for
small errors, identical for ``q`` and ``-q``.
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from flightstack.control import native
from flightstack.control.step_qp import StepQP
from flightstack.mission.trajectories import ReferenceTable
from flightstack.model.dynamics import NU, NX, NXB, ModelParams, casadi_rk4, casadi_step
from flightstack.model.rotations import quat_conjugate_sx, quat_multiply_sx

NR = 12  # residual size per node: position, attitude, velocity, rates
IMPLEMENTATIONS = ("compiled", "reference")


@dataclass(frozen=True)
class APCSettings:
    """Horizon and weights. Residuals are in m, rad, m/s, rad/s and fraction of hover force."""

    horizon: int = 20
    dt_s: float = 0.025  # node spacing: 20 nodes cover 0.5 s
    q_position: tuple[float, float, float] = (300.0, 300.0, 500.0)
    q_attitude: tuple[float, float, float] = (30.0, 30.0, 200.0)
    q_velocity: tuple[float, float, float] = (20.0, 20.0, 30.0)
    q_rates: tuple[float, float, float] = (1.0, 1.0, 10.0)
    r_force: float = 1.0
    r_rate: float = 0.0  # change of each input from one node to the next (dt_s apart)
    # change of the first input from the last command sent (one period): the commands' chatter
    # (30: 0.36 -> 0.03 N RMS per period on 2x1, the tracking unchanged; above 60 the loop
    # turns sluggish against the link's delay and starts to swing)
    r_step: float = 30.0
    terminal_scale: float = 5.0
    prediction_s: float = 0.0  # forward-predict the measured state (known delays)
    control_period_s: float = 0.002  # how far the warm start is shifted at each call
    implementation: str = "compiled"  # compiled | reference
    reference_qp_eps: float = 1e-6  # the reference's QP tolerance (proxsuite eps_abs)

    def weights(self) -> tuple[np.ndarray, np.ndarray]:
        q = np.concatenate([self.q_position, self.q_attitude, self.q_velocity, self.q_rates])
        return q, q * self.terminal_scale


@dataclass
class APCStats:
    iterations: int = 0
    qp_failures: int = 0
    last_qp_iterations: int = 0
    last_solve_s: float = 0.0
    restarts: int = 0  # solves whose iterate went non-finite and were restarted from hover
    solve_times_s: list[float] = field(default_factory=list)  # filled when ``record`` is set
    samples: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)


def _residual(x, ref):
    """12 cost residuals of a state (17) against a reference body state (13)."""
    q, qr = x[3:7], ref[3:7]
    q_e = quat_multiply_sx(quat_conjugate_sx(qr), q)
    we, ve = q_e[0], q_e[1:4]
    sign = ca.if_else(we >= 0, 1.0, -1.0)
    return ca.vertcat(x[0:3] - ref[0:3], 2 * sign * ve, x[7:10] - ref[7:10], x[10:13] - ref[10:13])


def node_function(dt_s: float) -> ca.Function:
    """One node: the state after ``dt_s`` from ``(x, u)``, its Jacobians, and the node's cost
    residuals against its reference with their Jacobian (dense)."""
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    ref = ca.SX.sym("ref", NXB)
    p = ca.SX.sym("p", ModelParams.size())
    xn = casadi_rk4(x, u, p, dt_s)
    r = _residual(x, ref)
    outputs = [xn, ca.jacobian(xn, x), ca.jacobian(xn, u), r, ca.jacobian(r, x)]
    return ca.Function("apc_node", [x, u, ref, p], [ca.densify(o) for o in outputs],
                       ["x", "u", "ref", "p"], ["xn", "A", "B", "r", "C"])


def terminal_function() -> ca.Function:
    """The last node's cost residuals and their Jacobian."""
    x = ca.SX.sym("x", NX)
    ref = ca.SX.sym("ref", NXB)
    r = _residual(x, ref)
    return ca.Function("apc_terminal", [x, ref], [ca.densify(r), ca.densify(ca.jacobian(r, x))],
                       ["x", "ref"], ["r", "C"])


def build_linearisation(horizon: int, dt_s: float) -> ca.Function:
    """The reference's one function for the whole horizon: `node_function` at every node, and
    the terminal residuals."""
    mapped = node_function(dt_s).map(horizon, "serial")
    xs = ca.SX.sym("xs", NX, horizon)
    us = ca.SX.sym("us", NU, horizon)
    refs = ca.SX.sym("refs", NXB, horizon)
    p = ca.SX.sym("p", ModelParams.size())
    xn_all, a_all, b_all, r_all, c_all = mapped(xs, us, refs, ca.repmat(p, 1, horizon))
    x_term = ca.SX.sym("x_term", NX)
    ref_term = ca.SX.sym("ref_term", NXB)
    r_term, c_term = terminal_function()(x_term, ref_term)
    outputs = [ca.densify(o) for o in (xn_all, a_all, b_all, r_all, c_all, r_term, c_term)]
    return ca.Function(
        "apc_linearisation", [xs, us, refs, x_term, ref_term, p], outputs,
        ["xs", "us", "refs", "x_term", "ref_term", "p"],
        ["xn", "A", "B", "r", "C", "r_term", "C_term"])


def compiled_linearisation(horizon: int, dt_s: float) -> ca.Function:
    """The reference's linearisation compiled to C once per machine and cached (`native.build`);
    the CasADi VM when there is no compiler."""
    fn = build_linearisation(horizon, dt_s)
    code, header = native.generate([fn], "apc_linearisation")
    try:
        lib = native.build("apc_lin", {"apc_linearisation.c": code,
                                       "apc_linearisation.h": header})
    except native.BuildError:
        return fn
    return ca.external("apc_linearisation", str(lib))


def to_virtual_function() -> ca.Function:
    """A body state (13) from the assembly frame to the virtual frame: the same point, body axes
    yawed by ``theta_z*`` (``frame`` = ``q_theta`` (4) and ``R_z`` (9, column-major))."""
    x = ca.SX.sym("x", NXB)
    frame = ca.SX.sym("frame", 13)
    rz = ca.reshape(frame[4:13], 3, 3)
    out = ca.vertcat(x[0:3], quat_multiply_sx(x[3:7], frame[0:4]), x[7:10],
                     ca.mtimes(rz.T, x[10:13]))
    return ca.Function("apc_to_virtual", [x, frame], [out], ["x", "frame"], ["x_virtual"])


def _gauss_newton(r, c, w2):
    """``C' W C`` and ``C' W r`` of residuals ``r`` with Jacobian ``c`` and weights ``w2``."""
    wc = ca.diag(w2) @ c
    return ca.densify(ca.mtimes(c.T, wc)), ca.densify(ca.mtimes(wc.T, r))


PADDED_ROWS = 24  # the compiled step's column length (whole SIMD vectors; apc_rti.c's LD)


def _padded(m):
    """A dense matrix of ``NX`` rows with zero rows below, to ``PADDED_ROWS``."""
    return ca.densify(ca.vertcat(m, ca.DM.zeros(PADDED_ROWS - m.shape[0], m.shape[1])))


def model_functions(settings: APCSettings) -> list[ca.Function]:
    """What the compiled step calls: per node the step's dynamics, their Jacobians and the
    Gauss-Newton terms of its cost (`node_function`, `terminal_function` with weights as
    inputs), the forward prediction's step over one control period and the initial guess's over
    one node (both with the quaternion renormalised), and `to_virtual_function`."""
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    ref = ca.SX.sym("ref", NXB)
    p = ca.SX.sym("p", ModelParams.size())
    w2 = ca.SX.sym("w2", NR)
    xn, a, b, r, c = node_function(settings.dt_s)(x, u, ref, p)
    node = ca.Function("apc_node", [x, u, ref, p, w2],
                       [_padded(m) for m in (xn, a, b, *_gauss_newton(r, c, w2))],
                       ["x", "u", "ref", "p", "w2"], ["xn", "A", "B", "Q", "q"])
    r, c = terminal_function()(x, ref)
    term = ca.Function("apc_terminal", [x, ref, w2],
                       [_padded(m) for m in _gauss_newton(r, c, w2)],
                       ["x", "ref", "w2"], ["Q", "q"])
    step = ca.Function("apc_step", [x, u, p], [casadi_step(x, u, p, settings.control_period_s)])
    guess = ca.Function("apc_guess", [x, u, p], [casadi_step(x, u, p, settings.dt_s)])
    return [node, term, step, guess, to_virtual_function()]


def steady_forces(params: ModelParams, disturbance: np.ndarray) -> np.ndarray:
    """Virtual rotor forces that hold a level hover against a disturbance ``[d_F (world),
    d_M (body)]``: the input cost's target, so that cancelling a steady disturbance costs
    nothing (offset-free control needs the steady-state input, not the nominal hover)."""
    d = np.asarray(disturbance, dtype=float)
    wrench = np.array([params.mass_kg * params.gravity_mps2 + d[2], -d[3], -d[4], -d[5]])
    return np.clip(np.linalg.solve(params.G_V, wrench), params.f_min_n, params.f_max_n)


_LIBRARIES: dict[tuple[float, float], ctypes.CDLL] = {}
_P = ctypes.c_void_p


def _library(settings: APCSettings) -> ctypes.CDLL:
    """The compiled step for the node spacing and control period of ``settings`` (both are baked
    into the generated model), built once per machine (`native.load`) and once per process."""
    key = (settings.dt_s, settings.control_period_s)
    lib = _LIBRARIES.get(key)
    if lib is None:
        lib = native.load("apc_rti", model_functions(settings), "apc_model")
        lib.apc_create.restype = _P
        lib.apc_create.argtypes = [ctypes.c_int]
        lib.apc_destroy.argtypes = [_P]
        d = ctypes.c_double
        lib.apc_configure.argtypes = [_P, d, d, _P, _P, d, d, d, d, d]
        lib.apc_set_frames.argtypes = [_P, _P, _P, _P, _P]
        for name in ("apc_params", "apc_xs", "apc_us", "apc_refs", "apc_last_forces",
                     "apc_fixed_wrench", "apc_fixed_torque"):
            getattr(lib, name).restype = ctypes.POINTER(ctypes.c_double)
            getattr(lib, name).argtypes = [_P]
        for name in ("apc_reset", "apc_set_warm"):
            getattr(lib, name).argtypes = [_P]
        lib.apc_last_stats.restype = ctypes.POINTER(_LastStats)
        lib.apc_last_stats.argtypes = [_P]
        lib.apc_solve.argtypes = [_P, _P, _P]
        lib.apc_control.argtypes = [_P, d, _P, _P, _P, ctypes.c_int, _P, ctypes.c_int, d, _P,
                                    _P]
        lib.apc_active.restype = ctypes.POINTER(ctypes.c_int8)
        lib.apc_active.argtypes = [_P]
        lib.apc_qp_export.argtypes = [_P] * 11
        lib.apc_qp_replay.argtypes = [_P] * 14
        _LIBRARIES[key] = lib
    return lib


class _LastStats(ctypes.Structure):
    """The C step's account of its last call (``apc_stats``), read in place."""

    _fields_ = [("solve_s", ctypes.c_double), ("qp_iterations", ctypes.c_int),
                ("qp_failed", ctypes.c_int), ("restarted", ctypes.c_int)]


def _view(pointer: ctypes.POINTER, shape: tuple[int, ...]) -> np.ndarray:
    return np.ctypeslib.as_array(pointer, shape=shape)


def _address(a: np.ndarray) -> ctypes.c_void_p:
    return ctypes.c_void_p(a.ctypes.data)


class APC:
    """APC, compiled: one instance per virtual quadrotor; `control` (or `solve`) once per period.

    The solver's state (warm start, parameters, reference nodes) lives in C; ``xs`` (17, N+1),
    ``us`` (4, N) and the parameters are numpy views of it.
    """

    def __init__(self, params: ModelParams, settings: APCSettings | None = None) -> None:
        self.s = settings or APCSettings()
        n = self.N = self.s.horizon
        self._lib = _library(self.s)
        self._ws = ctypes.c_void_p(self._lib.apc_create(n))
        if not self._ws.value:
            raise ValueError(f"APC horizon {n} out of range (1..64 nodes)")
        lib = self._lib
        self._p = _view(lib.apc_params(self._ws), (ModelParams.size(),))
        sl = ModelParams.disturbance_slice()
        self._p_force = self._p[sl.start:sl.start + 3]  # views: the disturbance's place
        self._p_torque = self._p[sl.start + 3:sl.stop]
        # the pinned rotors' wrench (assembly frame) and its torque in the virtual frame
        self._fixed_w = _view(lib.apc_fixed_wrench(self._ws), (4,))
        self.fixed_torque_nm = _view(lib.apc_fixed_torque(self._ws), (3,))
        self.xs = _view(lib.apc_xs(self._ws), (n + 1, NX)).T
        self.us = _view(lib.apc_us(self._ws), (n, NU)).T
        self._refs = _view(lib.apc_refs(self._ws), (n + 1, NXB))
        self._last = _view(lib.apc_last_forces(self._ws), (NU,))
        self._last_stats = lib.apc_last_stats(self._ws).contents
        self._w2_node, self._w2_term = self.s.weights()
        # per-call buffers, their addresses taken once
        self._x0 = np.zeros(NX)
        self._x = np.zeros(NXB)
        self._w_now = np.zeros(4)
        self._pending = np.zeros((64, 4))
        self._wrench = np.zeros(4)
        self._u = np.zeros(NU)
        self._addr = {k: _address(getattr(self, k)) for k in
                      ("_x0", "_x", "_w_now", "_pending", "_wrench", "_u")}
        self._table: ReferenceTable | None = None
        self.stats = APCStats()
        self.record_every = 0  # > 0: keep every solve time and every k-th (x0, refs)
        self._theta = 0.0
        self.set_params(params)
        self._last[:] = params.mass_kg * params.gravity_mps2 / 4.0

    def __del__(self) -> None:
        ws = getattr(self, "_ws", None)
        if ws is not None and ws.value:
            self._lib.apc_destroy(ws)
            self._ws = None

    # -- parameters -----------------------------------------------------------------------

    def set_params(self, params: ModelParams) -> None:
        """New mass, inertia, ``G_V`` or bounds (docking, payload, failure): no rebuild."""
        self.params = params
        self._p[:] = params.vector()
        self._fixed_w[:] = 0.0  # a new model: its pinned rotors come with it (set_fixed_wrench)
        self.fixed_torque_nm[:] = 0.0
        s = self.s
        self._lib.apc_configure(self._ws, s.dt_s, s.control_period_s,
                                _address(self._w2_node), _address(self._w2_term),
                                *self._input_weights(), params.f_min_n, params.f_max_n)
        self._set_frames()

    def set_frame(self, theta_z_rad: float) -> None:
        """The virtual frame's yaw from the assembly's (``theta_z*``)."""
        self._theta = float(theta_z_rad)
        self._set_frames()

    def _set_frames(self) -> None:
        c, s = np.cos(self._theta), np.sin(self._theta)
        rz = self._rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        g_v = self.params.G_V
        ginv = np.linalg.inv(g_v)
        to_virtual = ginv @ _block(rz.T)
        to_assembly = virtual_to_assembly(g_v, self._theta)
        frame = np.concatenate([[np.cos(self._theta / 2), 0.0, 0.0, np.sin(self._theta / 2)],
                                rz.ravel(order="F")])
        keep = [np.asfortranarray(m).ravel(order="F") for m in (ginv, to_virtual, to_assembly)]
        keep.append(frame)
        self._lib.apc_set_frames(self._ws, *(_address(a) for a in keep))

    def set_disturbance(self, force_world_n: np.ndarray, torque_body_nm: np.ndarray) -> None:
        """The estimated external force (world) and torque (virtual body frame) for the next
        solves: the offset-free part, a run-time parameter like the rest. The pinned rotors'
        torque (`set_fixed_wrench`) comes on top."""
        self._p_force[:] = force_world_n
        self._p_torque[:] = torque_body_nm
        self._p_torque += self.fixed_torque_nm

    def set_fixed_wrench(self, wrench: np.ndarray) -> None:
        """Rotors pinned at known forces (`VirtualQuadrotor.fixed_wrench`, assembly frame; after
        `set_params` and `set_frame`): the model adds their torque to the disturbance's, every
        wrench read (the rotors' now and on their way) is taken without it, and the wrench
        returned includes it, so that the allocation, which pins those rotors, meets it."""
        w = np.asarray(wrench, dtype=float)
        torque_v = self._rz.T @ w[1:4]
        self._p_torque += torque_v - self.fixed_torque_nm
        self.fixed_torque_nm[:] = torque_v
        self._fixed_w[:] = w

    @property
    def params_vector(self) -> np.ndarray:
        """The model's parameters as the solver sees them now (disturbance included)."""
        return self._p.copy()

    def reset(self) -> None:
        """Forget the warm start: the next solve starts from a hover guess."""
        self._lib.apc_reset(self._ws)

    def set_warm_start(self, xs: np.ndarray, us: np.ndarray, last_forces: np.ndarray) -> None:
        """Continue from the iterate ``xs`` (17, N+1), ``us`` (4, N), after a first command of
        ``last_forces`` (replaying a recorded period)."""
        self.xs[:] = xs
        self.us[:] = us
        self._last[:] = last_forces
        self._lib.apc_set_warm(self._ws)

    @property
    def last_forces(self) -> np.ndarray:
        """The last solve's first virtual rotor forces."""
        return self._last.copy()

    # -- the step's QP, to hold it against other solvers (`mars bench apc`) ----------------

    @property
    def active_set(self) -> np.ndarray:
        """(N, 4) the active set the next step starts from (-1 lower bound, +1 upper); a copy."""
        return _view(self._lib.apc_active(self._ws), (self.N, NU)).copy()

    def export_qp(self, active0: np.ndarray) -> StepQP:
        """The QP the last step solved, and its solution; ``active0`` is the active set it
        started from (`active_set` before the step)."""
        n = self.N
        arrays = [np.zeros(shape) for shape in
                  ((n, NX, NX), (n, NX, NU), (n, NX), (n + 1, NX, NX), (n + 1, NX),
                   (n, NU), (n, NU), (n, NU), (n, NU), (n, NU))]
        self._lib.apc_qp_export(self._ws, *(_address(x) for x in arrays))
        a, b, c, qm, qv, rg, rate, lo, hi, du = arrays
        r_w, r_rate, r_step = self._input_weights()
        return StepQP(a, b, c, qm, qv, rg, rate, lo, hi, r_w, r_rate, r_step, du,
                      np.array(active0, dtype=np.int8))

    def replay_qp(self, qp: StepQP) -> tuple[np.ndarray, float, int, bool]:
        """Solve ``qp`` (exported from an APC of the same horizon and weights) as the step does,
        from its starting active set: the solution (N, 4), the solve's wall time (s, timed in C),
        its active-set iterations and whether it ended optimal. Leaves this APC's warm start
        alone but not its active set: replay on an instance that does not fly."""
        if qp.n != self.N or not np.allclose(self._input_weights(),
                                             (qp.r_w, qp.r_rate, qp.r_step)):
            raise ValueError("replay_qp: the QP is from an APC of another horizon or weights")
        du = np.zeros((self.N, NU))
        seconds, iterations = ctypes.c_double(), ctypes.c_int()
        act = np.ascontiguousarray(qp.active0, dtype=np.int8)
        data = [np.ascontiguousarray(x, dtype=float) for x in
                (qp.a, qp.b, qp.c, qp.qm, qp.qv, qp.rg, qp.rate, qp.lo, qp.hi)]
        ok = self._lib.apc_qp_replay(self._ws, *(_address(x) for x in data), _address(act),
                                     _address(du), ctypes.byref(seconds),
                                     ctypes.byref(iterations))
        return du, seconds.value, iterations.value, bool(ok)

    def _input_weights(self) -> tuple[float, float, float]:
        """r_w, r_rate, r_step as the compiled step holds them (over the squared hover force)."""
        hover = self.params.mass_kg * self.params.gravity_mps2 / 4.0
        s = self.s
        return s.r_force / hover**2, s.r_rate / hover**2, s.r_step / hover**2

    # -- solving --------------------------------------------------------------------------

    def _account(self) -> None:
        last, st = self._last_stats, self.stats
        st.iterations += 1
        st.qp_failures += last.qp_failed
        st.restarts += last.restarted
        st.last_qp_iterations = last.qp_iterations
        st.last_solve_s = last.solve_s
        if self.record_every:
            st.solve_times_s.append(st.last_solve_s)
            if st.iterations % self.record_every == 1:
                st.samples.append((self.xs[:, 0].copy(), self._refs.T.copy()))

    def solve(self, x0: np.ndarray, refs: np.ndarray) -> np.ndarray:
        """One RTI step from ``x0`` (17: body state and rotor forces, virtual frame); ``refs`` is
        (13, N+1) node references (virtual frame); returns the first node's virtual rotor force
        commands. A non-finite iterate is redone once from a fresh hover guess; should that
        fail too, the forces that hold a level hover are returned (``stats.restarts``)."""
        self._x0[:] = x0
        self._refs[:] = np.asarray(refs, dtype=float).T
        self._lib.apc_solve(self._ws, self._addr["_x0"], self._addr["_u"])
        self._account()
        return self._u.copy()

    def control(self, t: float, x: np.ndarray, w_now: np.ndarray | None, pending: np.ndarray,
                table: ReferenceTable) -> tuple[np.ndarray, np.ndarray]:
        """The controller step at mission time ``t`` (one C call): the assembly state ``x``
        (13) to the virtual frame, the rotors believed at ``w_now`` (the assembly wrench they
        produce now; None: the last solve's forces), forward-predicted over ``pending``
        (assembly wrenches still on their way, oldest first), the reference at the nodes, one
        RTI step. Returns the first node's wrench (assembly frame) and virtual rotor forces."""
        self._x[:] = x
        if table is not self._table:
            self._table = table
            self._table_addr = _address(table.states)  # C-contiguous, filled as time goes on
        k = len(pending)
        s = self.s
        table.fill_to(t + k * s.control_period_s + self.N * s.dt_s)
        if k:
            self._pending[:k] = pending
        if w_now is not None:
            self._w_now[:] = w_now
        a = self._addr
        self._lib.apc_control(self._ws, t, a["_x"], None if w_now is None else a["_w_now"],
                              a["_pending"], k, self._table_addr, table.filled, table.dt,
                              a["_wrench"], a["_u"])
        self._account()
        return self._wrench.copy(), self._u.copy()


def virtual_to_assembly(g_v: np.ndarray, theta_z_rad: float) -> np.ndarray:
    """(4, 4) virtual rotor forces to the wrench in the assembly frame: ``G_V``, then the torque
    turned from the virtual frame by ``theta_z``."""
    c, s = np.cos(theta_z_rad), np.sin(theta_z_rad)
    return _block(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])) @ g_v


def _block(rot: np.ndarray) -> np.ndarray:
    """``blockdiag(1, rot)``: a wrench map that turns the torque and keeps the thrust."""
    out = np.eye(4)
    out[1:4, 1:4] = rot
    return out


class FullNLP:
    """The same optimal control problem solved to convergence with IPOPT (the reference).

    Multiple shooting with the same RK4 model, residuals, weights and boxes as `APC`; used by the
    benchmark (speed ratio) and the tests (RTI iterated at a fixed state must reach this optimum).
    """

    def __init__(self, params: ModelParams, settings: APCSettings | None = None) -> None:
        self.s = settings or APCSettings()
        n = self.s.horizon
        self.params = params
        x = ca.SX.sym("x", NX, n + 1)
        u = ca.SX.sym("u", NU, n)
        x0 = ca.SX.sym("x0", NX)
        refs = ca.SX.sym("refs", NXB, n + 1)
        p = ca.SX.sym("p", ModelParams.size())
        target = ca.SX.sym("target", NU)  # the input cost's target
        scale = ca.SX.sym("scale")  # and its scale (nominal hover force), as in `APC`
        last = ca.SX.sym("last", NU)  # the last command: the input change's start
        q, qn = self.s.weights()
        cost = 0
        for k in range(1, n + 1):
            r = _residual(x[:, k], refs[:, k])
            w = qn if k == n else q
            cost += ca.sum1(ca.DM(w) * r**2)
        cost += self.s.r_force / scale**2 * ca.sumsqr(u - ca.repmat(target, 1, n))
        if self.s.r_step:
            cost += self.s.r_step / scale**2 * ca.sumsqr(u[:, 0] - last)
        if self.s.r_rate:
            cost += self.s.r_rate / scale**2 * ca.sumsqr(u[:, 1:] - u[:, :-1])
        g = [x[:, 0] - x0]
        for k in range(n):
            g.append(casadi_rk4(x[:, k], u[:, k], p, self.s.dt_s) - x[:, k + 1])
        nlp = {"x": ca.vertcat(ca.vec(x), ca.vec(u)), "f": cost, "g": ca.vertcat(*g),
               "p": ca.vertcat(x0, ca.vec(refs), p, target, scale, last)}
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                "ipopt.tol": 1e-9, "ipopt.max_iter": 500}
        self.solver = ca.nlpsol("apc_ipopt", "ipopt", nlp, opts)
        self.n_g = NX * (n + 1)

    def solve(self, x0: np.ndarray, refs: np.ndarray, last_forces: np.ndarray | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
        """Optimal (states, inputs) from ``x0`` (17) after the command ``last_forces`` (default:
        the rotors' state in ``x0``); starts from hover along the reference."""
        n, prm = self.s.horizon, self.params
        target = steady_forces(prm, np.concatenate([prm.disturbance_force_n,
                                                     prm.disturbance_torque_nm]))
        guess_x = np.vstack([np.array(refs, dtype=float), np.tile(target[:, None], n + 1)])
        guess_x[:, 0] = x0
        guess = np.concatenate([guess_x.ravel(order="F"), np.tile(target, n)])
        lbx = np.concatenate([np.full(NX * (n + 1), -np.inf), np.full(NU * n, prm.f_min_n)])
        ubx = np.concatenate([np.full(NX * (n + 1), np.inf), np.full(NU * n, prm.f_max_n)])
        scale = prm.mass_kg * prm.gravity_mps2 / 4.0
        last = np.asarray(x0[NXB:NX] if last_forces is None else last_forces, dtype=float)
        pv = np.concatenate([x0, np.asarray(refs).ravel(order="F"), prm.vector(), target,
                             [scale], last])
        sol = self.solver(x0=guess, lbx=lbx, ubx=ubx, lbg=0, ubg=0, p=pv)
        z = np.asarray(sol["x"]).ravel()
        xs = z[:NX * (n + 1)].reshape(NX, n + 1, order="F")
        us = z[NX * (n + 1):].reshape(NU, n, order="F")
        return xs, us
