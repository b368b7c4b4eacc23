"""APC's reference implementation: the real-time iteration in numpy, the QP condensed and solved
by proxsuite.

The same optimal control problem and scheme as the compiled `flightstack.control.apc.APC`, written
for reading and for checking the compiled step against (`--apc reference`):

1. one CasADi call linearises the RK4-discretised dynamics and the cost residuals at every node
   (`flightstack.control.apc.build_linearisation`, compiled once per machine);
2. the states are eliminated (condensing) so the QP has only the ``4 N`` virtual rotor forces,
   each in its box ``[f_sum_min/4, f_sum_max/4]``;
3. proxsuite solves the box-constrained dense QP, warm-started.

An order of magnitude slower than the compiled step: lockstep flights and tests, not 500 Hz.
"""

from __future__ import annotations

import time
from dataclasses import replace

import casadi as ca
import numpy as np
import proxsuite

from flightstack.control.apc import (
    NR,
    APCSettings,
    APCStats,
    compiled_linearisation,
    steady_forces,
)
from flightstack.mission.trajectories import ReferenceTable
from flightstack.model.dynamics import NU, NX, NXB, DiscreteModel, ModelParams, numpy_rk4
from flightstack.model.rotations import quat_from_yaw, quat_multiply


class ReferenceAPC:
    """APC in numpy and proxsuite (the reference): one instance per virtual quadrotor; the same
    interface as `flightstack.control.apc.APC`."""

    def __init__(self, params: ModelParams, settings: APCSettings | None = None,
                 linearisation: ca.Function | None = None) -> None:
        self._theta = 0.0
        self.s = settings or APCSettings()
        n = self.s.horizon
        self.N = n
        self.lin = linearisation or compiled_linearisation(n, self.s.dt_s)
        self.set_params(params)
        q, qn = self.s.weights()
        self._sqrt_q = np.sqrt(q)
        self._sqrt_qn = np.sqrt(qn)
        self.stats = APCStats()
        self.record_every = 0  # > 0: keep every solve time and every k-th (x0, refs)
        self.qp = proxsuite.proxqp.dense.QP(NU * n, 0, 0, True)
        self.qp.settings.eps_abs = self.s.reference_qp_eps
        self.qp.settings.max_iter = 200
        self.qp.settings.initial_guess = \
            proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
        self._qp_initialised = False
        # the inputs' change, (D du)_k = du_k - du_(k-1) (du_(-1) = 0): D'
        d = np.eye(NU * n) - np.eye(NU * n, k=-NU)
        self._diff = d.T.copy()
        self.xs = np.zeros((NX, n + 1))
        self.us = np.zeros((NU, n))
        self._warm = False
        self._g_all = np.zeros((n + 1, NX, NU * n))
        self._g_blocks = self._g_all[1:].reshape(n, NX, n, NU)  # a view: (node, state, block, u)
        self._nodes = np.arange(n)
        self._xi_all = np.zeros((n + 1, NX))
        self._c_nodes = np.zeros((n, NR, NX))
        self._r_nodes = np.zeros((n, NR))
        self._w_nodes = np.vstack([np.tile(self._sqrt_q, (n - 1, 1)), self._sqrt_qn])
        self._bufs = {
            "xs": np.zeros((n, NX)), "us": np.zeros((n, NU)), "refs": np.zeros((n, NXB)),
            "x_term": np.zeros(NX), "ref_term": np.zeros(NXB), "p": self._p.copy(),
            "xn": np.zeros((n, NX)), "A": np.zeros((NX * n, NX)), "B": np.zeros((NU * n, NX)),
            "r": np.zeros((n, NR)), "C": np.zeros((NX * n, NR)), "r_term": np.zeros(NR),
            "C_term": np.zeros((NX, NR)),
        }
        buf, self._eval = self.lin.buffer()
        for k, name in enumerate(("xs", "us", "refs", "x_term", "ref_term", "p")):
            buf.set_arg(k, memoryview(self._bufs[name]))
        for k, name in enumerate(("xn", "A", "B", "r", "C", "r_term", "C_term")):
            buf.set_res(k, memoryview(self._bufs[name]))
        self._buf = buf

    def set_params(self, params: ModelParams) -> None:
        """New mass, inertia, ``G_V`` or bounds (docking, payload, failure): no rebuild."""
        self.params = params
        self._p = params.vector()
        self._fixed_w = np.zeros(4)  # a new model: its pinned rotors come with it
        self.fixed_torque_nm = np.zeros(3)
        if hasattr(self, "_bufs"):
            self._bufs["p"][:] = self._p
        self._hover = params.mass_kg * params.gravity_mps2 / 4.0
        self._force_scale = self._hover  # the input cost's scale (fixed by the model)
        # the input cost's target
        self._u_steady = steady_forces(self.params, self._p[ModelParams.disturbance_slice()])
        self._lo = np.full(NU * self.N, params.f_min_n)
        self._hi = np.full(NU * self.N, params.f_max_n)
        self._set_frames()

    def set_disturbance(self, force_world_n: np.ndarray, torque_body_nm: np.ndarray) -> None:
        """The estimated external force (world) and torque (virtual body frame) for the next
        solves: the offset-free part, a run-time parameter like the rest."""
        sl = ModelParams.disturbance_slice()
        self._p[sl] = np.concatenate([force_world_n,
                                      np.asarray(torque_body_nm) + self.fixed_torque_nm])
        self._bufs["p"][sl] = self._p[sl]
        self._u_steady = steady_forces(self.params, self._p[ModelParams.disturbance_slice()])

    def set_fixed_wrench(self, wrench: np.ndarray) -> None:
        """As `flightstack.control.apc.APC.set_fixed_wrench`."""
        w = np.asarray(wrench, dtype=float)
        torque_v = self._rz.T @ w[1:4]
        sl = ModelParams.disturbance_slice()
        force, torque = self._p[sl][:3].copy(), self._p[sl][3:] - self.fixed_torque_nm
        self.fixed_torque_nm = torque_v
        self._fixed_w = w.copy()
        self.set_disturbance(force, torque)

    @property
    def params_vector(self) -> np.ndarray:
        """The model's parameters as the solver sees them now (disturbance included)."""
        return self._p.copy()

    def reset(self) -> None:
        """Forget the warm start: the next solve starts from a hover guess."""
        self._warm = False

    def set_warm_start(self, xs: np.ndarray, us: np.ndarray, last_forces: np.ndarray) -> None:
        """As `flightstack.control.apc.APC.set_warm_start`."""
        self.xs[:] = xs
        self.us[:] = us
        self._last = np.array(last_forces, dtype=float)
        self._warm = True

    @property
    def last_forces(self) -> np.ndarray:
        return self._last.copy()

    def _initial_guess(self, x0: np.ndarray, refs: np.ndarray) -> None:
        n = self.N
        hover = np.clip(self._hover, self.params.f_min_n, self.params.f_max_n)
        self.us[:] = hover
        self.xs[:, 0] = x0
        sl = ModelParams.disturbance_slice()
        params = replace(self.params, disturbance_force_n=self._p[sl][:3],
                         disturbance_torque_nm=self._p[sl][3:])  # as the solver sees it now
        for k in range(n):
            self.xs[:, k + 1] = numpy_rk4(self.xs[:, k], self.us[:, k], params, self.s.dt_s)
        del refs

    def solve(self, x0: np.ndarray, refs: np.ndarray) -> np.ndarray:
        """One RTI step from ``x0`` (17: body state and rotor forces); ``refs`` is (13, N+1) node
        references; returns the virtual rotor force commands of the first node.

        An iterate that goes non-finite (a linearisation far from where the body is) is thrown
        away and the step redone from a fresh hover guess; should that fail too, the forces that
        hold a level hover are returned. Either way the count is in ``stats.restarts``."""
        u = self._solve_finite(x0, refs)
        self._last = u.copy()
        return u

    def _solve_finite(self, x0: np.ndarray, refs: np.ndarray) -> np.ndarray:
        u = self._solve(x0, refs)
        if np.all(np.isfinite(u)) and np.all(np.isfinite(self.xs)):
            return u
        self.stats.restarts += 1
        self._warm = False
        self._qp_initialised = False
        u = self._solve(x0, refs)
        if np.all(np.isfinite(u)) and np.all(np.isfinite(self.xs)):
            return u
        self._warm = False
        return self._u_steady.copy()

    def _solve(self, x0: np.ndarray, refs: np.ndarray) -> np.ndarray:
        t_start = time.perf_counter()
        n, s = self.N, self.s
        x0 = np.asarray(x0, dtype=float)
        if self.record_every and self.stats.iterations % self.record_every == 0:
            self.stats.samples.append((x0.copy(), np.array(refs, dtype=float)))
        if not self._warm:
            self._initial_guess(x0, refs)
            self._warm = True
        else:
            # shift the previous solution by one control period (a fraction of a node)
            frac = min(1.0, s.control_period_s / s.dt_s)
            self.xs[:, :-1] += frac * (self.xs[:, 1:] - self.xs[:, :-1])
            self.us[:, :-1] += frac * (self.us[:, 1:] - self.us[:, :-1])
        if np.dot(self.xs[3:7, 0], x0[3:7]) < 0:  # keep the guess on x0's quaternion hemisphere
            self.xs[3:7, :] *= -1
        self.xs[:, 0] = x0
        b = self._bufs
        b["xs"][:] = self.xs[:, :n].T
        b["us"][:] = self.us.T
        b["refs"][:] = refs[:, :n].T
        b["x_term"][:] = self.xs[:, n]
        b["ref_term"][:] = refs[:, n]
        self._eval()
        gaps = b["xn"].T - self.xs[:, 1:]
        a_t, b_t, c_t_all = b["A"], b["B"], b["C"]
        r_all = b["r"]
        # condensing: dx_k = G_k du + xi_k (only the first 4k columns of G_k are non-zero)
        g_all, xi_all = self._g_all, self._xi_all
        a_all = a_t.reshape(n, NX, NX).transpose(0, 2, 1)  # A_k, views
        # every node's own input block at once: G_{k+1}[:, 4k:4k+4] = B_k
        self._g_blocks[self._nodes, :, self._nodes, :] = \
            b_t.reshape(n, NU, NX).transpose(0, 2, 1)
        for k in range(n):
            a_k = a_all[k]
            cols = NU * k
            if cols:
                np.matmul(a_k, g_all[k, :, :cols], out=g_all[k + 1, :, :cols])
            np.matmul(a_k, xi_all[k], out=xi_all[k + 1])
            xi_all[k + 1] += gaps[:, k]
        # residual rows of nodes 1..N (node 0 is fixed by the measurement)
        c_nodes = self._c_nodes
        c_nodes[:n - 1] = c_t_all[NX:].reshape(n - 1, NX, NR).transpose(0, 2, 1)
        c_nodes[n - 1] = b["C_term"].T
        r_nodes = self._r_nodes
        r_nodes[:n - 1] = r_all[1:]
        r_nodes[n - 1] = b["r_term"]
        m = (np.matmul(c_nodes, g_all[1:]) * self._w_nodes[:, :, None]).reshape(NR * n, NU * n)
        e = ((r_nodes + np.matmul(c_nodes, xi_all[1:, :, None])[:, :, 0])
             * self._w_nodes).ravel()
        nu_tot = NU * n
        r_w = s.r_force / self._force_scale**2
        u_flat = self.us.ravel(order="F")
        u_target = np.tile(self._u_steady, n)
        h = m.T @ m
        h.flat[::nu_tot + 1] += r_w  # + r_w I
        grad = m.T @ e + r_w * (u_flat - u_target)
        if s.r_rate or s.r_step:  # the first input's change from the last command, the
            # others' from node to node: D' W D and D' W (D u)
            w_d = np.full(nu_tot, s.r_rate / self._force_scale**2)
            w_d[:NU] = s.r_step / self._force_scale**2
            change = np.diff(self.us, axis=1, prepend=self._last[:, None]).ravel(order="F")
            h += (self._diff * w_d) @ self._diff.T
            grad += self._diff @ (w_d * change)
        lo = self._lo - u_flat
        hi = self._hi - u_flat
        if not self._qp_initialised:
            self.qp.init(h, grad, None, None, None, None, None, lo, hi)
            self._qp_initialised = True
        else:
            self.qp.update(H=h, g=grad, l_box=lo, u_box=hi, update_preconditioner=False)
        self.qp.solve()
        status = self.qp.results.info.status
        if status != proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED:
            self.stats.qp_failures += 1
        du = np.clip(self.qp.results.x, lo, hi)
        self.stats.iterations += 1
        self.stats.last_qp_iterations = int(self.qp.results.info.iter)
        # new guess: inputs plus the linear state update, quaternions renormalised
        self.us += du.reshape(NU, n, order="F")
        self.xs[:, 1:] += (np.matmul(g_all[1:], du) + xi_all[1:]).T
        self.xs[3:7] /= np.linalg.norm(self.xs[3:7], axis=0)
        self.stats.last_solve_s = time.perf_counter() - t_start
        if self.record_every:
            self.stats.solve_times_s.append(self.stats.last_solve_s)
        return self.us[:, 0].copy()

    # -- the controller step (as `flightstack.control.apc.APC.control`, in numpy) ----------

    def set_frame(self, theta_z_rad: float) -> None:
        """The virtual frame's yaw from the assembly's (``theta_z*``)."""
        self._theta = float(theta_z_rad)
        self._set_frames()

    def _set_frames(self) -> None:
        c, s = np.cos(self._theta), np.sin(self._theta)
        self._rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        self._q_theta = quat_from_yaw(self._theta)
        self._g_v_inv = np.linalg.inv(self.params.G_V)
        if not hasattr(self, "_predict"):
            self._last = np.full(NU, self.params.mass_kg * self.params.gravity_mps2 / 4.0)
            self._predict = DiscreteModel(self.s.control_period_s)
            self._node_times = np.arange(self.N + 1) * self.s.dt_s

    def _virtual_forces(self, wrench: np.ndarray) -> np.ndarray:
        w = np.asarray(wrench, dtype=float)
        return self._g_v_inv @ np.concatenate([w[:1], self._rz.T @ w[1:4]])

    def to_virtual(self, x: np.ndarray) -> np.ndarray:
        """Assembly state to virtual-frame state (same point, body axes yawed by theta*)."""
        out = np.array(x[:NXB], dtype=float)
        out[3:7] = quat_multiply(out[3:7], self._q_theta)
        out[10:13] = self._rz.T @ out[10:13]
        return out

    def control(self, t: float, x: np.ndarray, w_now: np.ndarray | None, pending: np.ndarray,
                table: ReferenceTable) -> tuple[np.ndarray, np.ndarray]:
        """As `flightstack.control.apc.APC.control`."""
        xb = self.to_virtual(x)
        f_now = self._last if w_now is None else self._virtual_forces(w_now - self._fixed_w)
        x0 = np.concatenate([xb, f_now])
        p = self._p
        for cmd in pending:
            x0 = self._predict(x0, self._virtual_forces(cmd - self._fixed_w), p)
            t = t + self.s.control_period_s
        refs = table.at(t + self._node_times)
        refs[:, 3:7] = quat_multiply(refs[:, 3:7], self._q_theta)
        refs[:, 10:13] = refs[:, 10:13] @ self._rz
        f_v = self.solve(x0, refs.T)
        w = self.params.G_V @ f_v
        return np.concatenate([w[:1], self._rz @ w[1:4]]) + self._fixed_w, f_v
