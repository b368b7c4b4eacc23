"""Virtual-quadrotor rigid-body dynamics (NED world, FRD body): the controller's model.

State ``x = [p (3), q (4, w x y z), v (3), w (3)]``; input the four virtual rotor forces ``f_V``
with ``[F, M] = G_V f_V``. ``v_dot = R(q) [0, 0, -F/m] + [0, 0, g]``,
``q_dot = q * [0, w] / 2``, ``w_dot = I^-1 (M - w x I w)``. The same equations in numpy (tests,
prediction) and CasADi (APC), checked against each other in the tests.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from flightstack.config import GRAVITY_MPS2
from flightstack.rotations import (
    quat_multiply,
    quat_multiply_sx,
    rotation_matrix,
    rotation_matrix_sx,
)

NX = 13
NU = 4


@dataclass(frozen=True)
class ModelParams:
    """Run-time parameters of the controller's model (never baked into a solver)."""

    mass_kg: float
    inertia_kgm2: np.ndarray  # (3, 3) in the virtual body frame
    G_V: np.ndarray  # (4, 4)
    f_min_n: float  # per virtual rotor
    f_max_n: float
    gravity_mps2: float = GRAVITY_MPS2

    def vector(self) -> np.ndarray:
        """Flat parameter vector: mass, inertia (9), inverse inertia (9), G_V (16), g."""
        return np.concatenate([[self.mass_kg], self.inertia_kgm2.ravel(),
                               np.linalg.inv(self.inertia_kgm2).ravel(),
                               self.G_V.ravel(), [self.gravity_mps2]])

    @staticmethod
    def size() -> int:
        return 1 + 9 + 9 + 16 + 1


def _unpack(p):
    mass = p[0]
    inertia = ca.reshape(p[1:10], 3, 3).T
    inertia_inv = ca.reshape(p[10:19], 3, 3).T
    g_v = ca.reshape(p[19:35], 4, 4).T
    return mass, inertia, inertia_inv, g_v, p[35]


def casadi_rhs(x, u, p):
    """Continuous-time dynamics as a CasADi expression (SX or MX)."""
    mass, inertia, inertia_inv, g_v, g = _unpack(p)
    q = x[3:7]
    v = x[7:10]
    w = x[10:13]
    wrench = ca.mtimes(g_v, u)
    thrust = wrench[0]
    moment = wrench[1:4]
    # body z (down) in the world, times -F/m, plus gravity
    acc = -rotation_matrix_sx(q)[:, 2] * thrust / mass + ca.vertcat(0, 0, g)
    q_dot = 0.5 * quat_multiply_sx(q, ca.vertcat(0, w))
    w_dot = ca.mtimes(inertia_inv, moment - ca.cross(w, ca.mtimes(inertia, w)))
    return ca.vertcat(v, q_dot, acc, w_dot)


def casadi_rk4(x, u, p, dt: float, substeps: int = 1):
    h = dt / substeps
    for _ in range(substeps):
        k1 = casadi_rhs(x, u, p)
        k2 = casadi_rhs(x + h / 2 * k1, u, p)
        k3 = casadi_rhs(x + h / 2 * k2, u, p)
        k4 = casadi_rhs(x + h * k3, u, p)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def numpy_rhs(x: np.ndarray, u: np.ndarray, params: ModelParams) -> np.ndarray:
    """The same dynamics in numpy (tests, prediction)."""
    q = x[3:7]
    v = x[7:10]
    w = x[10:13]
    wrench = params.G_V @ u
    rot = rotation_matrix(q)
    acc = rot @ np.array([0.0, 0.0, -wrench[0] / params.mass_kg]) + np.array(
        [0.0, 0.0, params.gravity_mps2])
    q_dot = 0.5 * quat_multiply(q, np.concatenate([[0.0], w]))
    inertia = params.inertia_kgm2
    w_dot = np.linalg.solve(inertia, wrench[1:4] - np.cross(w, inertia @ w))
    return np.concatenate([v, q_dot, acc, w_dot])


def numpy_rk4(x: np.ndarray, u: np.ndarray, params: ModelParams, dt: float) -> np.ndarray:
    k1 = numpy_rhs(x, u, params)
    k2 = numpy_rhs(x + dt / 2 * k1, u, params)
    k3 = numpy_rhs(x + dt / 2 * k2, u, params)
    k4 = numpy_rhs(x + dt * k3, u, params)
    out = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    out[3:7] /= np.linalg.norm(out[3:7])
    return out


class DiscreteModel:
    """``x_next = RK4(x, u, dt)`` as a CasADi function called through its buffer (microseconds),
    for forward prediction in the control loop."""

    def __init__(self, dt_s: float, substeps: int = 1) -> None:
        x = ca.SX.sym("x", NX)
        u = ca.SX.sym("u", NU)
        p = ca.SX.sym("p", ModelParams.size())
        xn = casadi_rk4(x, u, p, dt_s, substeps)
        xn = ca.vertcat(xn[0:3], xn[3:7] / ca.norm_2(xn[3:7]), xn[7:])
        self._fn = ca.Function("discrete_model", [x, u, p], [xn])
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
