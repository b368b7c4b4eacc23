"""The quadratic program of one APC step, as data, in the two forms other solvers take.

Each real-time iteration of the APC (`flightstack.control.apc`) solves one QP in the step
``du`` of the virtual rotor forces over the horizon: the dynamics linearised along the shifted
previous solution, the Gauss-Newton cost at every node, a cost on the inputs and on their change,
the rotor bounds. The compiled step solves it on its stages (a Riccati recursion inside an
active-set iteration); this module writes the same problem down for solvers that want it whole,
so that `mars bench apc` can hold ours against them on the very periods a flight produced:

- `condensed`: the states eliminated, a dense QP in ``du`` alone with box bounds (what DAQP
  solves);
- `ocp_form`: the sparse stage-wise problem in states and inputs, in the variable and
  constraint order CasADi's HPIPM plugin detects (states carry the previous input's step, as in
  the compiled recursion, so that the input-change cost is a stage cost).

Both are exact rewritings: their solution is the compiled step's, to the solvers' tolerances.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class StepQP:
    """One step's QP (n nodes, 17 states, 4 inputs); ``du`` and ``active0`` are what the
    compiled step found and started from.

    minimise  sum_k=1..n 0.5 dx_k' Qm_k dx_k + qv_k' dx_k
              + sum_k 0.5 r_w |du_k|^2 + rg_k' du_k + 0.5 r_step |du_0|^2
              + sum_k=1..n-1 0.5 r_rate |du_k - du_k-1|^2 - rate_k' du_k-1
    s.t.      dx_0 = 0, dx_k+1 = A_k dx_k + B_k du_k + c_k, lo_k <= du_k <= hi_k
    (``rg`` already holds the +rate_k of the change cost's linear part).
    """

    a: np.ndarray      # (n, 17, 17)
    b: np.ndarray      # (n, 17, 4)
    c: np.ndarray      # (n, 17)
    qm: np.ndarray     # (n + 1, 17, 17), node 0 unused
    qv: np.ndarray     # (n + 1, 17)
    rg: np.ndarray     # (n, 4)
    rate: np.ndarray   # (n, 4)
    lo: np.ndarray     # (n, 4)
    hi: np.ndarray     # (n, 4)
    r_w: float
    r_rate: float
    r_step: float
    du: np.ndarray     # (n, 4): the compiled step's solution
    active0: np.ndarray  # (n, 4) int8: the active set it started from (-1 lower, +1 upper)

    @property
    def n(self) -> int:
        return self.a.shape[0]

    @property
    def saturated(self) -> bool:
        """Whether any input of the solution sits on a bound."""
        tol = 1e-9 * (1.0 + self.hi - self.lo)
        return bool(np.any((self.du <= self.lo + tol) | (self.du >= self.hi - tol)))

    def input_hessian(self) -> np.ndarray:
        """The (4n, 4n) Hessian of the input and input-change costs."""
        m = 4 * self.n
        diag = np.full(m, self.r_w)
        diag[:4] += self.r_step
        diag[4:] += self.r_rate
        diag[:m - 4] += self.r_rate
        h = np.diag(diag)
        idx = np.arange(m - 4)
        h[idx, idx + 4] = h[idx + 4, idx] = -self.r_rate
        return h

    def input_gradient(self) -> np.ndarray:
        """(4n,) the input costs' linear part."""
        g = self.rg.ravel().copy()
        g[:-4] -= self.rate[1:].ravel()
        return g


@dataclass
class CondensedQP:
    """min 0.5 v' H v + f' v  s.t.  lo <= v <= hi, v = du flattened (node-major)."""

    h: np.ndarray
    f: np.ndarray
    lo: np.ndarray
    hi: np.ndarray

    def objective(self, v: np.ndarray) -> float:
        return float(0.5 * v @ self.h @ v + self.f @ v)


def condensed(qp: StepQP) -> CondensedQP:
    """The states eliminated: dx = Gamma v + d over nodes 1..n, then the cost in v alone."""
    n, nx, nu = qp.n, 17, 4
    gam = np.zeros((nx, nu * n))  # d dx_k / d v, for the current k
    d = np.zeros(nx)
    h = qp.input_hessian()
    f = qp.input_gradient()
    for k in range(n):
        gam = qp.a[k] @ gam
        gam[:, nu * k:nu * (k + 1)] = qp.b[k]
        d = qp.a[k] @ d + qp.c[k]
        qg = qp.qm[k + 1] @ gam
        h += gam.T @ qg
        f += gam.T @ (qp.qm[k + 1] @ d + qp.qv[k + 1])
    h = 0.5 * (h + h.T)
    return CondensedQP(h, f, qp.lo.ravel().copy(), qp.hi.ravel().copy())


NZ = 21  # a stage's state in the OCP form: dx (17) and the previous input's step (4)


@dataclass
class OcpQP:
    """The sparse stage-wise QP in w = [z_0, u_0, z_1, u_1, ..., z_n] (z: 21, u: 4):
    min 0.5 w' H w + g' w  s.t.  lba <= A w <= uba (the dynamics, as equalities),
    lbx <= w <= ubx. ``h`` and ``a`` are dense; their sparsity is `ocp_sparsity`'s."""

    h: np.ndarray
    g: np.ndarray
    a: np.ndarray
    lba: np.ndarray
    uba: np.ndarray
    lbx: np.ndarray
    ubx: np.ndarray

    def du(self, w: np.ndarray, n: int) -> np.ndarray:
        """The inputs (n, 4) of a solution ``w``."""
        return np.stack([w[(NZ + 4) * k + NZ:(NZ + 4) * (k + 1)] for k in range(n)])


def _offsets(n: int) -> tuple[list[int], list[int]]:
    z = [(NZ + 4) * k for k in range(n + 1)]
    return z, [zk + NZ for zk in z[:n]]


def ocp_masks(n: int) -> tuple[np.ndarray, np.ndarray]:
    """The structural non-zeros (boolean) of H and A in the OCP form: dense stage blocks, the
    next state's identity."""
    z, _ = _offsets(n)
    size = (NZ + 4) * n + NZ
    hm = np.zeros((size, size), dtype=bool)
    am = np.zeros((NZ * n, size), dtype=bool)
    for k in range(n + 1):
        hm[z[k]:z[k] + NZ, z[k]:z[k] + NZ] = True
        if k < n:
            blk = slice(z[k], z[k] + NZ + 4)
            hm[blk, blk] = True
            am[NZ * k:NZ * (k + 1), blk] = True
            am[NZ * k:NZ * (k + 1), z[k + 1]:z[k + 1] + NZ] = np.eye(NZ, dtype=bool)
    return hm, am


def ocp_form(qp: StepQP) -> OcpQP:
    """The stage-wise form: z_k = [dx_k; du_k-1],
    z_k+1 = [A_k 0; 0 0] z_k + [B_k; I] u_k + [c_k; 0], the change cost as a stage cost in
    (z_k, u_k), z_0 fixed at zero by its bounds."""
    n = qp.n
    z, u = _offsets(n)
    size = (NZ + 4) * n + NZ
    h = np.zeros((size, size))
    g = np.zeros(size)
    a = np.zeros((NZ * n, size))
    lbx, ubx = np.full(size, -np.inf), np.full(size, np.inf)
    lbx[:NZ] = ubx[:NZ] = 0.0
    eye4 = np.eye(4)
    for k in range(n + 1):
        zk = z[k]
        if k >= 1:
            h[zk:zk + 17, zk:zk + 17] = qp.qm[k]
            g[zk:zk + 17] = qp.qv[k]
        if 1 <= k < n:  # the change du_k - du_k-1: du_k-1 lives in z_k
            h[zk + 17:zk + NZ, zk + 17:zk + NZ] = qp.r_rate * eye4
            g[zk + 17:zk + NZ] = -qp.rate[k]
            uk = u[k]
            h[uk:uk + 4, zk + 17:zk + NZ] = h[zk + 17:zk + NZ, uk:uk + 4] = -qp.r_rate * eye4
        if k < n:
            uk = u[k]
            h[uk:uk + 4, uk:uk + 4] = (qp.r_w + (qp.r_rate if k else qp.r_step)) * eye4
            g[uk:uk + 4] = qp.rg[k]
            lbx[uk:uk + 4], ubx[uk:uk + 4] = qp.lo[k], qp.hi[k]
            r = NZ * k
            a[r:r + 17, zk:zk + 17] = qp.a[k]
            a[r:r + 17, uk:uk + 4] = qp.b[k]
            a[r + 17:r + NZ, uk:uk + 4] = eye4
            a[r:r + NZ, z[k + 1]:z[k + 1] + NZ] = -np.eye(NZ)
    cvec = np.concatenate([np.concatenate([qp.c[k], np.zeros(4)]) for k in range(n)])
    return OcpQP(h, g, a, -cvec, -cvec.copy(), lbx, ubx)
