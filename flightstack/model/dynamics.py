"""Virtual-quadrotor dynamics (NED world, FRD body): the controller's model.

Body state ``[p (3), q (4, w x y z), v (3), w (3)]`` driven by the four virtual rotor forces
``f_V`` with ``[F, M] = G_V f_V``: ``v_dot = R(q) [0, 0, -F/m] + [0, 0, g] + d_F / m``,
``q_dot = q * [0, w] / 2``, ``w_dot = I^-1 (M + d_M - w x I w)``, where ``d_F`` (world) and
``d_M`` (body) are the estimated external force and torque (offset-free control).

The full state appends the rotor forces actually produced, ``f`` (4), which follow the command
``u`` through a first-order lag of time constant ``tau``. The discrete step integrates the lag
exactly (``f(t) = u + (f0 - u) e^{-t / tau}``, also at RK4's stage times) and the body with RK4,
so any ``tau`` >= 0 is stable at any step. The same equations in numpy (tests, prediction) and
CasADi (APC), checked against each other in the tests.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from flightstack.model.config import GRAVITY_MPS2
from flightstack.model.rotations import (
    quat_multiply,
    quat_multiply_sx,
    rotation_matrix,
    rotation_matrix_sx,
)

NXB = 13  # body state
NX = NXB + 4  # body state and the four lagged virtual rotor forces
NU = 4
_TAU_FLOOR_S = 1e-6


@dataclass(frozen=True)
class ModelParams:
    """Run-time parameters of the controller's model (never baked into a solver)."""

    mass_kg: float
    inertia_kgm2: np.ndarray  # (3, 3) in the virtual body frame
    G_V: np.ndarray  # (4, 4)
    f_min_n: float  # per virtual rotor
    f_max_n: float
    gravity_mps2: float = GRAVITY_MPS2
    motor_tau_s: float = 0.0  # first-order lag of the rotor forces (0: none)
    disturbance_force_n: np.ndarray = field(default_factory=lambda: np.zeros(3))  # world
    disturbance_torque_nm: np.ndarray = field(default_factory=lambda: np.zeros(3))  # body

    def vector(self) -> np.ndarray:
        """Flat parameters: mass, inertia (9), inverse (9), G_V (16), g, tau, d_F (3), d_M (3)."""
        return np.concatenate([[self.mass_kg], self.inertia_kgm2.ravel(),
                               np.linalg.inv(self.inertia_kgm2).ravel(),
                               self.G_V.ravel(), [self.gravity_mps2, self.motor_tau_s],
                               self.disturbance_force_n, self.disturbance_torque_nm])

    @staticmethod
    def size() -> int:
        return 1 + 9 + 9 + 16 + 1 + 1 + 3 + 3

    @staticmethod
    def disturbance_slice() -> slice:
        """Where ``d_F`` and ``d_M`` sit in `vector` (updated every control period)."""
        return slice(37, 43)


def _unpack(p):
    mass = p[0]
    inertia = ca.reshape(p[1:10], 3, 3).T
    inertia_inv = ca.reshape(p[10:19], 3, 3).T
    g_v = ca.reshape(p[19:35], 4, 4).T
    return mass, inertia, inertia_inv, g_v, p[35], p[36], p[37:40], p[40:43]


def casadi_rhs(x, f, p):
    """Body dynamics (13 states) under rotor forces ``f`` as a CasADi expression (SX or MX)."""
    mass, inertia, inertia_inv, g_v, g, _, d_f, d_m = _unpack(p)
    q = x[3:7]
    v = x[7:10]
    w = x[10:13]
    wrench = ca.mtimes(g_v, f)
    # body z (down) in the world, times -F/m, plus gravity and the external force
    acc = -rotation_matrix_sx(q)[:, 2] * wrench[0] / mass + ca.vertcat(0, 0, g) + d_f / mass
    q_dot = 0.5 * quat_multiply_sx(q, ca.vertcat(0, w))
    w_dot = ca.mtimes(inertia_inv, wrench[1:4] + d_m - ca.cross(w, ca.mtimes(inertia, w)))
    return ca.vertcat(v, q_dot, acc, w_dot)


def casadi_rk4(x, u, p, dt: float, substeps: int = 1):
    """One step of the full state (17) under the command ``u``: exact lag, RK4 body."""
    tau = ca.fmax(p[36], _TAU_FLOOR_S)
    h = dt / substeps
    half, full = ca.exp(-h / 2 / tau), ca.exp(-h / tau)
    xb, f = x[0:NXB], x[NXB:NX]
    for _ in range(substeps):
        f_half = u + (f - u) * half
        f_end = u + (f - u) * full
        k1 = casadi_rhs(xb, f, p)
        k2 = casadi_rhs(xb + h / 2 * k1, f_half, p)
        k3 = casadi_rhs(xb + h / 2 * k2, f_half, p)
        k4 = casadi_rhs(xb + h * k3, f_end, p)
        xb = xb + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        f = f_end
    return ca.vertcat(xb, f)


def casadi_step(x, u, p, dt: float, substeps: int = 1):
    """`casadi_rk4` with the quaternion renormalised: a step to propagate a state with (forward
    prediction, initial guesses), not to linearise."""
    xn = casadi_rk4(x, u, p, dt, substeps)
    return ca.vertcat(xn[0:3], xn[3:7] / ca.norm_2(xn[3:7]), xn[7:])


def numpy_rhs(x: np.ndarray, f: np.ndarray, params: ModelParams) -> np.ndarray:
    """The body dynamics in numpy (tests, prediction)."""
    q = x[3:7]
    v = x[7:10]
    w = x[10:13]
    wrench = params.G_V @ f
    rot = rotation_matrix(q)
    acc = rot @ np.array([0.0, 0.0, -wrench[0] / params.mass_kg]) + np.array(
        [0.0, 0.0, params.gravity_mps2]) + params.disturbance_force_n / params.mass_kg
    q_dot = 0.5 * quat_multiply(q, np.concatenate([[0.0], w]))
    inertia = params.inertia_kgm2
    w_dot = np.linalg.solve(inertia, wrench[1:4] + params.disturbance_torque_nm
                            - np.cross(w, inertia @ w))
    return np.concatenate([v, q_dot, acc, w_dot])


def numpy_rk4(x: np.ndarray, u: np.ndarray, params: ModelParams, dt: float) -> np.ndarray:
    """One step of the full state (17), as `casadi_rk4`, with the quaternion renormalised."""
    tau = max(params.motor_tau_s, _TAU_FLOOR_S)
    xb, f = x[0:NXB], x[NXB:NX]
    f_half = u + (f - u) * np.exp(-dt / 2 / tau)
    f_end = u + (f - u) * np.exp(-dt / tau)
    k1 = numpy_rhs(xb, f, params)
    k2 = numpy_rhs(xb + dt / 2 * k1, f_half, params)
    k3 = numpy_rhs(xb + dt / 2 * k2, f_half, params)
    k4 = numpy_rhs(xb + dt * k3, f_end, params)
    out = xb + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    out[3:7] /= np.linalg.norm(out[3:7])
    return np.concatenate([out, f_end])


class DiscreteModel:
    """``x_next = step(x, u, dt)`` of the full state as a CasADi function called through its
    buffer (microseconds), for forward prediction in the control loop."""

    def __init__(self, dt_s: float, substeps: int = 1) -> None:
        x = ca.SX.sym("x", NX)
        u = ca.SX.sym("u", NU)
        p = ca.SX.sym("p", ModelParams.size())
        self._fn = ca.Function("discrete_model", [x, u, p], [casadi_step(x, u, p, dt_s, substeps)])
        self._x = np.zeros(NX)
        self._u = np.zeros(NU)
        self._p = np.zeros(ModelParams.size())
        self._out = np.zeros(NX)
        self._buf, self._eval = self._fn.buffer()
        for k, arr in enumerate((self._x, self._u, self._p)):
            self._buf.set_arg(k, memoryview(arr))
        self._buf.set_res(0, memoryview(self._out))

    def __call__(self, x: np.ndarray, u: np.ndarray, params_vector: np.ndarray) -> np.ndarray:
        self._x[:] = x
        self._u[:] = u
        self._p[:] = params_vector
        self._eval()
        return self._out.copy()
