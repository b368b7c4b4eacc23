"""Abstracted predictive control (APC): nonlinear MPC on the virtual quadrotor, real-time iteration.

Each control period runs one Gauss-Newton SQP step (real-time iteration) on a multiple-shooting
problem warm-started from the shifted previous solution:

1. one CasADi call linearises the RK4-discretised dynamics and the cost residuals at every node
   (mass, inertia, ``G_V`` and bounds are run-time parameters: no rebuild for a new
   configuration, a docking or a rotor failure);
2. the states are eliminated (condensing) so the QP has only the ``4 N`` virtual rotor forces,
   each in its box ``[f_sum_min/4, f_sum_max/4]`` (the polytope of DESIGN.md section 4);
3. proxsuite solves the box-constrained QP, warm-started.

The attitude residual is ``2 sign(w_e) v_e`` of ``q_e = q_ref^-1 q``: the rotation vector for
small errors, identical for ``q`` and ``-q``.
"""

from __future__ import annotations

import hashlib
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np
import proxsuite

from flightstack.dynamics import NU, NX, NXB, ModelParams, casadi_rk4, numpy_rk4
from flightstack.rotations import quat_conjugate_sx, quat_multiply_sx

NR = 12  # residual size per node: position, attitude, velocity, rates


@dataclass(frozen=True)
class APCSettings:
    """Horizon and weights. Residuals are in m, rad, m/s, rad/s and fraction of hover force."""

    horizon: int = 20
    dt_s: float = 0.025  # node spacing: 20 nodes cover 0.5 s
    q_position: tuple[float, float, float] = (300.0, 300.0, 500.0)
    q_attitude: tuple[float, float, float] = (30.0, 30.0, 20.0)
    q_velocity: tuple[float, float, float] = (20.0, 20.0, 30.0)
    q_rates: tuple[float, float, float] = (1.0, 1.0, 1.0)
    r_force: float = 1.0
    terminal_scale: float = 5.0
    prediction_s: float = 0.0  # forward-predict the measured state (known delays)
    control_period_s: float = 0.002  # how far the warm start is shifted at each call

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


def _cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "mars-flightstack"


def _residual(x, ref):
    """12 cost residuals of a state (17) against a reference body state (13)."""
    q, qr = x[3:7], ref[3:7]
    q_e = quat_multiply_sx(quat_conjugate_sx(qr), q)
    we, ve = q_e[0], q_e[1:4]
    sign = ca.if_else(we >= 0, 1.0, -1.0)
    return ca.vertcat(x[0:3] - ref[0:3], 2 * sign * ve, x[7:10] - ref[7:10], x[10:13] - ref[10:13])


def build_linearisation(horizon: int, dt_s: float) -> ca.Function:
    """One function for the whole horizon: dynamics and residual Jacobians at every node."""
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    ref = ca.SX.sym("ref", NXB)
    p = ca.SX.sym("p", ModelParams.size())
    xn = casadi_rk4(x, u, p, dt_s)
    a = ca.jacobian(xn, x)
    b = ca.jacobian(xn, u)
    r = _residual(x, ref)
    c = ca.jacobian(r, x)
    node = ca.Function("node", [x, u, ref, p], [xn, a, b, r, c])
    mapped = node.map(horizon, "serial")
    xs = ca.SX.sym("xs", NX, horizon)
    us = ca.SX.sym("us", NU, horizon)
    refs = ca.SX.sym("refs", NXB, horizon)
    xn_all, a_all, b_all, r_all, c_all = mapped(xs, us, refs, ca.repmat(p, 1, horizon))
    x_term = ca.SX.sym("x_term", NX)
    ref_term = ca.SX.sym("ref_term", NXB)
    r_term = _residual(x_term, ref_term)
    c_term = ca.jacobian(r_term, x_term)
    outputs = [ca.densify(o) for o in (xn_all, a_all, b_all, r_all, c_all, r_term, c_term)]
    return ca.Function(
        "apc_linearisation", [xs, us, refs, x_term, ref_term, p], outputs,
        ["xs", "us", "refs", "x_term", "ref_term", "p"],
        ["xn", "A", "B", "r", "C", "r_term", "C_term"])


def compiled_linearisation(horizon: int, dt_s: float) -> ca.Function:
    """The linearisation compiled to C once per machine and cached; the CasADi VM otherwise."""
    fn = build_linearisation(horizon, dt_s)
    key = hashlib.sha256((fn.serialize() + ca.__version__).encode()).hexdigest()[:16]
    folder = _cache_dir()
    lib = folder / f"apc_lin_{key}.so"
    if not lib.exists():
        try:
            folder.mkdir(parents=True, exist_ok=True)
            src = folder / f"apc_lin_{key}.c"
            fn.generate(str(src.name), {"with_header": False})
            generated = Path(src.name)
            tmp = folder / f"apc_lin_{key}.{os.getpid()}.so"
            status = os.system(f"cc -O2 -fPIC -shared -o {tmp} {generated} 2>/dev/null")
            generated.unlink(missing_ok=True)
            if status != 0:
                return fn
            tmp.replace(lib)  # atomic: concurrent processes never load a half-written file
        except OSError:
            return fn
    return ca.external("apc_linearisation", str(lib))


def steady_forces(params: ModelParams, disturbance: np.ndarray) -> np.ndarray:
    """Virtual rotor forces that hold a level hover against a disturbance ``[d_F (world),
    d_M (body)]``: the input cost's target, so that cancelling a steady disturbance costs
    nothing (offset-free control needs the steady-state input, not the nominal hover)."""
    d = np.asarray(disturbance, dtype=float)
    wrench = np.array([params.mass_kg * params.gravity_mps2 + d[2], -d[3], -d[4], -d[5]])
    return np.clip(np.linalg.solve(params.G_V, wrench), params.f_min_n, params.f_max_n)


class APC:
    """One APC instance per virtual quadrotor; ``update`` once per control period."""

    def __init__(self, params: ModelParams, settings: APCSettings | None = None,
                 linearisation: ca.Function | None = None) -> None:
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
        self.qp.settings.eps_abs = 1e-6
        self.qp.settings.max_iter = 200
        self.qp.settings.initial_guess = \
            proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
        self._qp_initialised = False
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
        if hasattr(self, "_bufs"):
            self._bufs["p"][:] = self._p
        self._hover = params.mass_kg * params.gravity_mps2 / 4.0
        self._force_scale = self._hover  # the input cost's scale (fixed by the model)
        # the input cost's target
        self._u_steady = steady_forces(self.params, self._p[ModelParams.disturbance_slice()])
        self._lo = np.full(NU * self.N, params.f_min_n)
        self._hi = np.full(NU * self.N, params.f_max_n)

    def set_disturbance(self, force_world_n: np.ndarray, torque_body_nm: np.ndarray) -> None:
        """The estimated external force (world) and torque (virtual body frame) for the next
        solves: the offset-free part, a run-time parameter like the rest."""
        sl = ModelParams.disturbance_slice()
        self._p[sl] = np.concatenate([force_world_n, torque_body_nm])
        self._bufs["p"][sl] = self._p[sl]
        self._u_steady = steady_forces(self.params, self._p[ModelParams.disturbance_slice()])

    @property
    def params_vector(self) -> np.ndarray:
        """The model's parameters as the solver sees them now (disturbance included)."""
        return self._p.copy()

    def reset(self) -> None:
        self._warm = False

    def _initial_guess(self, x0: np.ndarray, refs: np.ndarray) -> None:
        n = self.N
        hover = np.clip(self._hover, self.params.f_min_n, self.params.f_max_n)
        self.us[:] = hover
        self.xs[:, 0] = x0
        for k in range(n):
            self.xs[:, k + 1] = numpy_rk4(self.xs[:, k], self.us[:, k], self.params, self.s.dt_s)
        del refs

    def solve(self, x0: np.ndarray, refs: np.ndarray, u_ref: np.ndarray | None = None
              ) -> np.ndarray:
        """One RTI step from ``x0`` (17: body state and rotor forces); ``refs`` is (13, N+1) node
        references; returns the virtual rotor force commands of the first node.

        An iterate that goes non-finite (a linearisation far from where the body is) is thrown
        away and the step redone from a fresh hover guess; should that fail too, the forces that
        hold a level hover are returned. Either way the count is in ``stats.restarts``."""
        u = self._solve(x0, refs, u_ref)
        if np.all(np.isfinite(u)) and np.all(np.isfinite(self.xs)):
            return u
        self.stats.restarts += 1
        self._warm = False
        self._qp_initialised = False
        u = self._solve(x0, refs, u_ref)
        if np.all(np.isfinite(u)) and np.all(np.isfinite(self.xs)):
            return u
        self._warm = False
        return self._u_steady.copy()

    def _solve(self, x0: np.ndarray, refs: np.ndarray, u_ref: np.ndarray | None) -> np.ndarray:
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
        u_target = np.tile(self._u_steady, n) if u_ref is None else u_ref.ravel(order="F")
        h = m.T @ m
        h.flat[::nu_tot + 1] += r_w  # + r_w I
        grad = m.T @ e + r_w * (u_flat - u_target)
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
        q, qn = self.s.weights()
        cost = 0
        for k in range(1, n + 1):
            r = _residual(x[:, k], refs[:, k])
            w = qn if k == n else q
            cost += ca.sum1(ca.DM(w) * r**2)
        cost += self.s.r_force / scale**2 * ca.sumsqr(u - ca.repmat(target, 1, n))
        g = [x[:, 0] - x0]
        for k in range(n):
            g.append(casadi_rk4(x[:, k], u[:, k], p, self.s.dt_s) - x[:, k + 1])
        nlp = {"x": ca.vertcat(ca.vec(x), ca.vec(u)), "f": cost, "g": ca.vertcat(*g),
               "p": ca.vertcat(x0, ca.vec(refs), p, target, scale)}
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                "ipopt.tol": 1e-9, "ipopt.max_iter": 500}
        self.solver = ca.nlpsol("apc_ipopt", "ipopt", nlp, opts)
        self.n_g = NX * (n + 1)

    def solve(self, x0: np.ndarray, refs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Optimal (states, inputs) from ``x0`` (17); starts from hover along the reference."""
        n, prm = self.s.horizon, self.params
        target = steady_forces(prm, np.concatenate([prm.disturbance_force_n,
                                                     prm.disturbance_torque_nm]))
        guess_x = np.vstack([np.array(refs, dtype=float), np.tile(target[:, None], n + 1)])
        guess_x[:, 0] = x0
        guess = np.concatenate([guess_x.ravel(order="F"), np.tile(target, n)])
        lbx = np.concatenate([np.full(NX * (n + 1), -np.inf), np.full(NU * n, prm.f_min_n)])
        ubx = np.concatenate([np.full(NX * (n + 1), np.inf), np.full(NU * n, prm.f_max_n)])
        scale = prm.mass_kg * prm.gravity_mps2 / 4.0
        pv = np.concatenate([x0, np.asarray(refs).ravel(order="F"), prm.vector(), target,
                             [scale]])
        sol = self.solver(x0=guess, lbx=lbx, ubx=ubx, lbg=0, ubg=0, p=pv)
        z = np.asarray(sol["x"]).ravel()
        xs = z[:NX * (n + 1)].reshape(NX, n + 1, order="F")
        us = z[NX * (n + 1):].reshape(NU, n, order="F")
        return xs, us
