"""Control allocation: wrench ``u = [F, Mx, My, Mz]`` to the force of every physical rotor.

Strategies share one interface (``solve(u) -> AllocationResult``) so experiments can swap them;
the effectiveness ``G_M`` is given, not computed here (as PX4 separates effectiveness from
allocation).

* `BalancedAllocator` (the paper's balanced dynamic allocation): minimise the variance of the rotor
  forces subject to ``G_M f = u`` and per-rotor bounds. The thrust row fixes ``sum f``, so the
  variance is ``|f|^2 / N - (F / N)^2`` and the problem is the least-norm point of a box on four
  equality rows. Its dual has four unknowns: ``f(lambda) = clip(G^T lambda, lo, hi)`` and a
  semismooth Newton method on ``G f(lambda) = u`` converges in a few ``O(N)`` steps
  (``method="newton"``, default; compiled, `flightstack/control/native/allocation.c`).
  ``method="proxsuite"`` solves the same QP with proxsuite (the reference). When ``u`` is not
  attainable, the closest attainable wrench is taken with thrust and roll/pitch before yaw (as
  PX4's allocator prioritises), then balanced, and ``feasible`` is False.
* `RuleAllocator` (ModQuad-style baseline): equal thrust shares plus torque shares by the sign of
  each rotor's lever arm; if any rotor would leave its bounds the yaw share is dropped, then the
  forces are clipped.
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass

import numpy as np
import proxsuite

from flightstack.control import native


@dataclass(frozen=True)
class AllocationResult:
    f: np.ndarray  # rotor forces, N
    feasible: bool  # u was attainable and is met exactly
    achieved: np.ndarray  # G_M f
    iterations: int = 0
    method: str = ""


def _proxsuite_qp(n: int, n_eq: int, eps: float) -> proxsuite.proxqp.dense.QP:
    qp = proxsuite.proxqp.dense.QP(n, n_eq, 0, True)
    qp.settings.eps_abs = eps
    qp.settings.eps_rel = 0.0
    qp.settings.max_iter = 10_000
    qp.settings.verbose = False
    return qp


class _UnitOverrides:
    """``override_unit`` on top of an allocator's ``override_rotor``."""

    def override_rotor(self, index: int, f_min: float, f_max: float) -> None:
        raise NotImplementedError

    def override_unit(self, unit: int, f_min: float = 0.0, f_max: float = 0.0) -> None:
        """All four rotors of a unit (a lost unit: zero force)."""
        for k in range(4 * unit, 4 * unit + 4):
            self.override_rotor(k, f_min, f_max)


class BalancedAllocator(_UnitOverrides):
    """Variance-minimising allocation with exact equality when attainable."""

    def __init__(self, G_M: np.ndarray, f_min: np.ndarray | float, f_max: np.ndarray | float,
                 method: str = "newton", tol: float = 1e-10, max_iter: int = 50) -> None:
        if method not in ("newton", "proxsuite"):
            raise ValueError(f"unknown allocation method {method!r} (newton or proxsuite)")
        self.G = np.ascontiguousarray(G_M, dtype=float)
        self.N = self.G.shape[1]
        self._lo0 = np.broadcast_to(np.asarray(f_min, dtype=float), (self.N,)).copy()
        self._hi0 = np.broadcast_to(np.asarray(f_max, dtype=float), (self.N,)).copy()
        if np.any(self._lo0 > self._hi0):
            raise ValueError("f_min must not exceed f_max for any rotor")
        self.lo = self._lo0.copy()
        self.hi = self._hi0.copy()
        self.method = method
        self.tol = tol
        self.max_iter = max_iter
        self._qp: proxsuite.proxqp.dense.QP | None = None
        self._reg = 1e-12 * (1.0 + float(np.abs(self.G).sum()))
        # the compiled solve's buffers (lo, hi are the overrides' arrays, changed in place)
        self._lam = np.zeros(4)
        self._u = np.zeros(4)
        self._f = np.zeros(self.N)
        self._achieved = np.zeros(4)
        self._work = np.zeros(3 * self.N)
        self._lib = _library()
        self._args = _AllocProblem(*(a.ctypes.data for a in (
            self.G, self.lo, self.hi, self._u, self._lam, self._f, self._achieved, self._work)),
            self.N, max_iter, tol, self._reg)
        self._problem = ctypes.addressof(self._args)

    # -- bounds ---------------------------------------------------------------------------------

    def override_rotor(self, index: int, f_min: float, f_max: float) -> None:
        """Per-rotor bounds (a failed rotor: ``f_min = f_max = stuck force``)."""
        if f_min > f_max:
            raise ValueError(f"rotor {index}: f_min {f_min} > f_max {f_max}")
        self.lo[index] = f_min
        self.hi[index] = f_max
        self._qp = None

    def clear_overrides(self) -> None:
        self.lo[:] = self._lo0
        self.hi[:] = self._hi0
        self._qp = None

    # -- solving --------------------------------------------------------------------------------

    def solve(self, u: np.ndarray) -> AllocationResult:
        if self.method == "newton":
            self._u[:] = u  # raises unless u has four components
            it = self._lib.alloc_solve(self._problem)
            if it >= 0:
                return AllocationResult(self._f.copy(), True, self._achieved.copy(), it,
                                        "newton")
            if it == -2:
                raise ValueError(f"wrench must be 4 finite numbers [F, Mx, My, Mz], got {u!r}")
            return self._prioritised(self._u.copy())
        u = np.asarray(u, dtype=float)
        if u.shape != (4,) or not np.all(np.isfinite(u)):
            raise ValueError(f"wrench must be 4 finite numbers [F, Mx, My, Mz], got {u!r}")
        f, ok = self._solve_proxsuite(u)
        if ok:
            return AllocationResult(f, True, self.G @ f, 0, "proxsuite")
        return self._prioritised(u)

    def _solve_newton(self, u: np.ndarray) -> tuple[np.ndarray, bool, int]:
        """Semismooth Newton on the dual, compiled (`flightstack/control/native/allocation.c`),
        warm-started with the previous solution's multipliers."""
        self._u[:] = u
        it = self._lib.alloc_solve(self._problem)
        return self._f.copy(), it >= 0, max(it, 0)

    def _solve_proxsuite(self, u: np.ndarray, G: np.ndarray | None = None
                         ) -> tuple[np.ndarray, bool]:
        """min |f|^2 s.t. G f = u, box (variance QP); proxsuite, warm-started."""
        g = self.G if G is None else G
        n_eq = g.shape[0]
        if self._qp is None or G is not None:
            qp = _proxsuite_qp(self.N, n_eq, 1e-10)
            qp.init(np.eye(self.N), np.zeros(self.N), g, u, None, None, None, self.lo, self.hi)
            if G is None:
                self._qp = qp
        else:
            qp = self._qp
            qp.update(b=u)
            qp.settings.initial_guess = \
                proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
        qp.solve()
        f = np.clip(qp.results.x, self.lo, self.hi)
        ok = (qp.results.info.status == proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED
              and np.abs(g @ f - u).max() <= 1e-6 * (1.0 + np.abs(u).max()))
        return f, ok

    def _closest(self, rows: np.ndarray, target: np.ndarray, weights: np.ndarray,
                 eq: np.ndarray | None = None, eq_rhs: np.ndarray | None = None) -> np.ndarray:
        """min |W (rows f - target)|^2 + eps |f|^2 subject to an optional equality, box."""
        w = rows * weights[:, None]
        # a tiny regulariser (relative to the weights) keeps the Hessian definite without
        # biasing the residual beyond 1e-9 of the rotor forces
        h = w.T @ w + 1e-10 * float((weights**2).min()) * np.eye(self.N)
        grad = -w.T @ (target * weights)
        n_eq = 0 if eq is None else eq.shape[0]
        qp = _proxsuite_qp(self.N, n_eq, 1e-10)
        qp.init(h, grad, eq, eq_rhs, None, None, None, self.lo, self.hi)
        qp.solve()
        return np.clip(qp.results.x, self.lo, self.hi)

    def _prioritised(self, u: np.ndarray) -> AllocationResult:
        g = self.G
        # weigh thrust and the torques on comparable scales: per unit of their largest value
        span = np.maximum(np.abs(g) @ (self.hi - np.minimum(self.lo, 0)), 1e-9)
        w = 1.0 / span
        f1 = self._closest(g[:3], u[:3], w[:3])
        a3 = g[:3] @ f1
        f2 = self._closest(g[3:4], u[3:4], w[3:4], g[:3], a3)
        achieved = g @ f2
        f, ok, it = self._solve_newton(achieved) if self.method == "newton" else (
            *self._solve_proxsuite(achieved), 0)
        if not ok:
            f = f2
        return AllocationResult(f, False, g @ f, it, "prioritised")


_LIB: ctypes.CDLL | None = None


class _AllocProblem(ctypes.Structure):
    """`allocation.c`'s ``alloc_problem``: the buffers of one allocator, handed over once."""

    _fields_ = [(name, ctypes.c_void_p) for name in
                ("g", "lo", "hi", "u", "lam", "f", "achieved", "work")] + [
        ("n", ctypes.c_int), ("max_iter", ctypes.c_int), ("tol", ctypes.c_double),
        ("reg", ctypes.c_double)]


def _library() -> ctypes.CDLL:
    global _LIB
    if _LIB is None:
        lib = native.load("allocation")
        lib.alloc_solve.argtypes = [ctypes.c_void_p]
        _LIB = lib
    return _LIB


class RuleAllocator(_UnitOverrides):
    """ModQuad-style rule-based allocation (baseline). Rotors pinned by an override (failed, or
    of a lost unit) keep their force; the rule spreads the rest over the others."""

    def __init__(self, G_M: np.ndarray, f_min: np.ndarray | float, f_max: np.ndarray | float
                 ) -> None:
        self.G = np.asarray(G_M, dtype=float)
        self.N = self.G.shape[1]
        self._lo0 = np.broadcast_to(np.asarray(f_min, dtype=float), (self.N,)).copy()
        self._hi0 = np.broadcast_to(np.asarray(f_max, dtype=float), (self.N,)).copy()
        self.lo = self._lo0.copy()
        self.hi = self._hi0.copy()
        self._rules()

    def _rules(self) -> None:
        free = self.lo < self.hi
        g = self.G * free
        self._free = free
        self._n_free = max(int(free.sum()), 1)
        def rule(row: np.ndarray) -> np.ndarray:
            # sign over the lever sum, less its mean over the free rotors: moves force between
            # them and leaves the collective alone (with a rotor pinned the signs do not cancel)
            c = np.sign(row) / max(np.abs(row).sum(), 1e-12)
            return (c - c[free].mean()) * free if free.any() else c

        self._roll, self._pitch, self._yaw = rule(g[1]), rule(g[2]), rule(g[3])

    def override_rotor(self, index: int, f_min: float, f_max: float) -> None:
        if f_min > f_max:
            raise ValueError(f"rotor {index}: f_min {f_min} > f_max {f_max}")
        self.lo[index] = f_min
        self.hi[index] = f_max
        self._rules()

    def clear_overrides(self) -> None:
        self.lo[:] = self._lo0
        self.hi[:] = self._hi0
        self._rules()

    def solve(self, u: np.ndarray) -> AllocationResult:
        u = np.asarray(u, dtype=float)
        if u.shape != (4,) or not np.all(np.isfinite(u)):
            raise ValueError(f"wrench must be 4 finite numbers [F, Mx, My, Mz], got {u!r}")
        pinned = np.where(self._free, 0.0, self.lo)
        rest = u - self.G @ pinned
        base = pinned + self._free * (rest[0] / self._n_free) + rest[1] * self._roll \
            + rest[2] * self._pitch
        f = base + rest[3] * self._yaw
        if np.any(f < self.lo) or np.any(f > self.hi):
            f = base  # saturation rule: give up yaw first
        f = f.clip(self.lo, self.hi)
        achieved = self.G @ f
        feasible = bool(np.abs(achieved - u).max() <= 1e-9 * (1.0 + np.abs(u).max()))
        return AllocationResult(f, feasible, achieved, 0, "rule")
