"""Well-kept QP solvers on the APC step's QP, to hold the compiled step's own solver against.

- DAQP (a dual active-set method for dense QPs) on the condensed problem, warm-started from the
  same active set the compiled step started from; its time is DAQP's own account (setup, i.e. the
  factorisation, and solve), the condensing excluded.
- HPIPM (an interior-point method on the stage structure) through CasADi's `conic` plugin, on
  the stage-wise form; its time is the call's wall time, the plugin's overhead included (that is
  how a CasADi user meets it). HPIPM built on its own is not used: its sources and BLASFEO are not
  reachable from the package registries this project installs from.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import daqp
import numpy as np

from flightstack.control.step_qp import NZ, CondensedQP, OcpQP, ocp_masks

DAQP_OPTIMAL = (1, 2)  # DAQP's exit flags for an optimal solution (2: a soft one, unused here)
ACTIVE, LOWER = 1, 2   # DAQP's sense bits: active in the warm start, at the lower bound


@dataclass
class PeerSolve:
    """One solve by a peer: the inputs' step (n, 4), the time it took (s) and whether it
    reported success."""

    du: np.ndarray
    seconds: float
    ok: bool


def solve_daqp(qp: CondensedQP, active0: np.ndarray) -> PeerSolve:
    """DAQP on the condensed QP (simple bounds only), from the active set ``active0`` (n, 4)."""
    m = qp.f.size
    act = np.asarray(active0, dtype=np.int8).ravel()
    sense = np.zeros(m, dtype=np.int32)
    sense[act > 0] = ACTIVE
    sense[act < 0] = ACTIVE | LOWER
    x, _fval, flag, info = daqp.solve(np.ascontiguousarray(qp.h), qp.f, np.zeros((0, m)),
                                      qp.hi.copy(), qp.lo.copy(), sense)
    return PeerSolve(np.asarray(x).reshape(-1, 4), float(info["setup_time"])
                     + float(info["solve_time"]), flag in DAQP_OPTIMAL)


class HpipmOcp:
    """CasADi's HPIPM plugin for the stage-wise QP of an ``n``-node horizon, built once."""

    def __init__(self, n: int) -> None:
        hm, am = ocp_masks(n)
        self._h_sp = ca.Sparsity.triplet(*hm.shape, *map(list, np.nonzero(hm)))
        self._a_sp = ca.Sparsity.triplet(*am.shape, *map(list, np.nonzero(am)))
        self._h_nz = self._h_sp.get_triplet()
        self._a_nz = self._a_sp.get_triplet()
        self.n = n
        # nu: one entry per node, the last node without inputs; "speed_abs": absolute
        # tolerances (on these periods HPIPM's other modes hit 100 iterations on about one in five)
        self.solver = ca.conic("apc_qp", "hpipm", {"h": self._h_sp, "a": self._a_sp},
                               {"N": n, "nx": [NZ] * (n + 1), "nu": [4] * n + [0],
                                "ng": [0] * (n + 1), "error_on_fail": False,
                                "hpipm": {"iter_max": 100, "mode": "speed_abs"}})

    def solve(self, qp: OcpQP) -> PeerSolve:
        h = ca.DM(self._h_sp, qp.h[self._h_nz[0], self._h_nz[1]])
        a = ca.DM(self._a_sp, qp.a[self._a_nz[0], self._a_nz[1]])
        t0 = time.perf_counter()
        out = self.solver(h=h, g=qp.g, a=a, lba=qp.lba, uba=qp.uba, lbx=qp.lbx, ubx=qp.ubx)
        seconds = time.perf_counter() - t0
        ok = bool(self.solver.stats().get("success", False))
        return PeerSolve(qp.du(np.asarray(out["x"]).ravel(), self.n), seconds, ok)
