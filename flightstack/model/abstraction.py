"""Model abstraction: turn an assembly into one virtual quadrotor (paper, Algorithms 2 and 3).

The virtual frame is the assembly frame yawed by ``theta_z`` about +z (down): a vector ``v_V`` in
virtual coordinates is ``R_z(theta_z) v_V`` in assembly coordinates. Virtual rotors follow Quad-X:
1 front-right, 2 rear-left, 3 front-left, 4 rear-right; 1 and 2 spin counter-clockwise.

* Equal-arm (Algorithm 2): ``theta_z*`` maximises the weighted one-sided torque sum with every rotor
  at the same force. The objective is a sum of ``|a cos(theta) + b sin(theta)|`` terms, hence
  piecewise sinusoidal and concave between the angles where a rotor's lever arm changes sign:
  the exact maximum lies at an interval's stationary point or at a breakpoint, the exact minimum at
  a breakpoint. The virtual rotors form a rectangle that reproduces the four one-sided torque sums
  exactly (eq. ``rotors_position``).
* Unequal-arm (Algorithm 3): the largest virtual rotor layout (yaw fixed at 0) whose whole force
  box is attainable by the physical rotors. Written as one LP over the 16 box vertices, each with
  its own physical rotor force vector, which is exact and polynomial in the number of rotors. The
  paper's vertex (convex-combination) form is kept for small assemblies as a cross-check.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp
from scipy.optimize import linprog

from flightstack.model.config import MarsConfig
from flightstack.model.geometry import Geometry, effectiveness_matrix, geometry

VIRTUAL_SPIN = np.array([1.0, 1.0, -1.0, -1.0])
# Quad-X quadrant of each virtual rotor: sign of x and of y.
_VX = np.array([1.0, -1.0, 1.0, -1.0])
_VY = np.array([1.0, -1.0, -1.0, 1.0])


class AbstractionError(RuntimeError):
    """The abstraction could not be computed (for example an LP solver failure)."""


@dataclass(frozen=True)
class TorqueProfile:
    """One-sided torque sums of a rotor set in a frame yawed by ``theta``, rotor forces given."""

    x_plus: float
    x_minus: float
    y_plus: float
    y_minus: float


@dataclass(frozen=True)
class VirtualQuadrotor:
    """A virtual quadrotor standing for an assembly: what APC controls and allocation serves."""

    config_name: str
    model: str  # "equal" or "unequal"
    mass_kg: float
    centroid_m: np.ndarray  # (3,) assembly frame
    inertia_kgm2: np.ndarray  # (3, 3) about the centroid, assembly frame
    theta_z_rad: float  # yaw of the virtual frame relative to the assembly frame
    rotors_m: np.ndarray  # (4, 2) virtual rotor positions relative to the centroid, virtual frame
    c_vz_m: float
    G_V: np.ndarray  # (4, 4) virtual rotor forces -> [F, Mx, My, Mz] in the virtual frame
    f_rotor_min_n: float  # bounds of each virtual rotor force: f_sum / 4
    f_rotor_max_n: float
    cx: float
    cy: float
    torque_capacity: float  # weighted capacity at theta_z (virtual rotors for "unequal"), N m
    torque_capacity_theta0: float  # physical rotors, theta = 0
    torque_capacity_worst: float  # physical rotors, worst yaw offset
    theta_worst_rad: float
    e_approx: float | None = None  # unequal-arm only: eq. approxi_error
    # rotors pinned at known forces (failed, or a lost unit's; `equal_arm`'s ``fixed``): their
    # wrench [F, Mx, My, Mz] (assembly frame) beyond what the virtual rotors are credited with
    # (the bounds carry their thrust as an equal share of each virtual rotor, which puts that
    # thrust at the virtual rotors' arms, not at the pinned rotors'): zero thrust, the torque
    # the controller's model adds and the wrench it asks for includes
    fixed_wrench: np.ndarray = field(default_factory=lambda: np.zeros(4))

    @property
    def improvement_pct(self) -> float:
        """Torque capacity at the chosen offset over the capacity at theta = 0, in percent."""
        return 100.0 * (self.torque_capacity / self.torque_capacity_theta0 - 1.0)

    @property
    def rotation(self) -> np.ndarray:
        """``R_z(theta_z)``: virtual-frame coordinates to assembly-frame coordinates."""
        return _rot_z(self.theta_z_rad)

    @property
    def inertia_virtual_kgm2(self) -> np.ndarray:
        """Inertia about the centroid in virtual-frame coordinates (what the controller uses)."""
        r = self.rotation
        return r.T @ self.inertia_kgm2 @ r

    def to_dict(self, n_units: int) -> dict[str, object]:
        """JSON-ready summary (degrees for angles, SI otherwise)."""
        return {
            "config": self.config_name,
            "model": self.model,
            "n_units": n_units,
            "mass": self.mass_kg,
            "inertia": self.inertia_kgm2.tolist(),
            "inertia_virtual": self.inertia_virtual_kgm2.tolist(),
            "centroid": self.centroid_m.tolist(),
            "theta_opt_deg": float(np.degrees(self.theta_z_rad)),
            "theta_worst_deg": float(np.degrees(self.theta_worst_rad)),
            "torque_capacity": self.torque_capacity,
            "torque_capacity_theta0": self.torque_capacity_theta0,
            "torque_capacity_worst": self.torque_capacity_worst,
            "improvement_pct": self.improvement_pct,
            "virtual_rotors": self.rotors_m.tolist(),
            "c_vz": self.c_vz_m,
            "G_V": self.G_V.tolist(),
            "f_rotor_min": self.f_rotor_min_n,
            "f_rotor_max": self.f_rotor_max_n,
            "e_approx": self.e_approx,
        }

    def wrench_to_assembly(self, u_v: np.ndarray) -> np.ndarray:
        """``[F, Mx, My, Mz]`` from virtual-frame to assembly-frame coordinates."""
        u = np.asarray(u_v, dtype=float)
        out = u.copy()
        out[1:4] = self.rotation @ u[1:4]
        return out


def _rot_z(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotor_coords(rel_xy: np.ndarray, theta: float) -> np.ndarray:
    """Rotor positions (relative to the centroid) expressed in a frame yawed by ``theta``."""
    c, s = np.cos(theta), np.sin(theta)
    x, y = rel_xy[:, 0], rel_xy[:, 1]
    return np.column_stack([c * x + s * y, -s * x + c * y])


def torque_profile(rel_xy: np.ndarray, forces: np.ndarray, theta: float) -> TorqueProfile:
    """One-sided sums of ``tau_x = -y f`` and ``tau_y = x f`` in a frame yawed by ``theta``."""
    v = rotor_coords(rel_xy, theta)
    tx = -v[:, 1] * forces
    ty = v[:, 0] * forces
    return TorqueProfile(
        float(tx[tx > 0].sum()), float(tx[tx < 0].sum()),
        float(ty[ty > 0].sum()), float(ty[ty < 0].sum()),
    )


def torque_capacity(rel_xy: np.ndarray, forces: np.ndarray, theta: float,
                    cx: float = 1.0, cy: float = 1.0) -> float:
    """``sum_ij cx |tau_ijx(theta)| + cy |tau_ijy(theta)|`` for the given rotor forces."""
    v = rotor_coords(rel_xy, theta)
    return float(np.sum(forces * (cx * np.abs(v[:, 1]) + cy * np.abs(v[:, 0]))))


@dataclass(frozen=True)
class YawSearch:
    theta_opt: float
    theta_worst: float


def _clean_angle(theta: float) -> float:
    """Round angles within 1e-12 rad of zero to exactly zero (no '-0.0' in reports)."""
    return 0.0 if abs(theta) < 1e-12 else theta


def optimal_yaw(rel_xy: np.ndarray, cx: float = 1.0, cy: float = 1.0) -> YawSearch:
    """Exact arg max and arg min of the equal-force torque capacity over ``theta`` (period pi).

    Each term ``w |alpha cos(theta) + beta sin(theta)|`` is concave between its zeros, so the sum is
    concave on every interval between consecutive zeros of any term. Ties go to the smallest
    ``|theta|``, so a symmetric unit keeps ``theta = 0``.
    """
    x, y = rel_xy[:, 0], rel_xy[:, 1]
    # v_y = -sin x + cos y (weight cx), v_x = cos x + sin y (weight cy): alpha cos + beta sin.
    alpha = np.concatenate([y, x])
    beta = np.concatenate([-x, y])
    weight = np.concatenate([np.full(x.size, cx), np.full(x.size, cy)])
    keep = (np.hypot(alpha, beta) > 1e-15) & (weight > 0)
    alpha, beta, weight = alpha[keep], beta[keep], weight[keep]
    half = np.pi / 2
    zeros = np.mod(np.arctan2(beta, alpha) + half + half, np.pi) - half  # in [-pi/2, pi/2)
    breaks = np.unique(np.concatenate([zeros, [-half, half]]))

    def capacity(theta: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(theta)[:, None]
        return np.abs(alpha * np.cos(t) + beta * np.sin(t)) @ weight

    lo, hi = breaks[:-1], breaks[1:]
    mid = 0.5 * (lo + hi)
    signs = np.sign(alpha * np.cos(mid)[:, None] + beta * np.sin(mid)[:, None])
    a = signs @ (weight * alpha)
    b = signs @ (weight * beta)
    # On an interval J = a cos + b sin = R cos(theta - phi): its only maximum is at phi.
    stationary = np.arctan2(b, a)
    inside = (stationary > lo) & (stationary < hi)
    candidates = np.concatenate([breaks, stationary[inside]])
    values = capacity(candidates)
    best = values.max()
    tol = 1e-12 * max(best, 1e-300)
    opt_set = candidates[values >= best - tol]
    theta_opt = _clean_angle(float(opt_set[np.lexsort((-opt_set, np.abs(opt_set)))[0]]))
    bvals = capacity(breaks)
    worst = bvals.min()
    worst_set = breaks[bvals <= worst + tol]
    theta_worst = _clean_angle(float(worst_set[np.lexsort((-worst_set, np.abs(worst_set)))[0]]))
    return YawSearch(theta_opt, theta_worst)


def _g_v(rotors: np.ndarray, c_vz: float) -> np.ndarray:
    return effectiveness_matrix(rotors, VIRTUAL_SPIN * c_vz)


def equal_arm(cfg: MarsConfig, cx: float = 1.0, cy: float = 1.0,
              fixed: Mapping[int, float] | None = None) -> VirtualQuadrotor:
    """Equal-arm virtual quadrotor (Algorithm 2 with the corrections of DESIGN.md section 4).

    ``fixed``: rotors that no longer follow commands (failed, or of a lost unit), each with the
    force it is believed to produce; the virtual quadrotor is derived from the others, and the
    fixed forces shift its force bounds (allocation pins them at their force)."""
    if cx < 0 or cy < 0 or cx + cy <= 0:
        raise ValueError(f"cx, cy must be non-negative and not both zero, got {cx}, {cy}")
    geo = geometry(cfg)
    fixed = dict(fixed or {})
    if any(not 0 <= i < geo.n_rotors for i in fixed):
        raise ValueError(f"fixed rotors {sorted(fixed)}: the assembly has rotors "
                         f"0..{geo.n_rotors - 1}")
    healthy = np.ones(geo.n_rotors, dtype=bool)
    healthy[list(fixed)] = False
    if healthy.sum() < 4:
        raise AbstractionError(f"{int(healthy.sum())} working rotors: at least 4 are needed")
    full = geo
    if fixed:
        geo = replace(geo, rotor_xy_m=geo.rotor_xy_m[healthy], spin=geo.spin[healthy],
                      c_z_m=geo.c_z_m[healthy], f_min_n=geo.f_min_n[healthy] + sum(
                          fixed.values()) / healthy.sum(),
                      f_max_n=geo.f_max_n[healthy] + sum(fixed.values()) / healthy.sum(),
                      G_M=geo.G_M[:, healthy])
    rel = geo.rotor_rel_m
    search = optimal_yaw(rel, cx, cy)
    theta = search.theta_opt
    n_r = geo.n_rotors
    unit_forces = np.ones(n_r)
    prof = torque_profile(rel, unit_forces, theta)
    # Rectangle rotors 1 (xp, yp), 2 (xm, ym), 3 (xp, ym), 4 (xm, yp), each carrying f_sum / 4.
    quarter = n_r / 4.0
    y_m = -prof.x_plus / (2 * quarter)
    y_p = -prof.x_minus / (2 * quarter)
    x_p = prof.y_plus / (2 * quarter)
    x_m = prof.y_minus / (2 * quarter)
    rotors = np.array([[x_p, y_p], [x_m, y_m], [x_p, y_m], [x_m, y_p]])
    c_vz = float(np.sum(np.abs(geo.c_z_m * unit_forces)) / unit_forces.sum())
    vq = _assemble(cfg, geo, "equal", theta, rotors, c_vz, cx, cy, search)
    if not fixed:
        return vq
    pinned = np.array(sorted(fixed))
    forces = np.array([fixed[i] for i in pinned], dtype=float)
    to_assembly = np.eye(4)
    to_assembly[1:4, 1:4] = vq.rotation
    credited = to_assembly @ vq.G_V @ np.full(4, forces.sum() / 4.0)
    return replace(vq, fixed_wrench=full.G_M[:, pinned] @ forces - credited)


def _assemble(cfg: MarsConfig, geo: Geometry, model: str, theta: float, rotors: np.ndarray,
              c_vz: float, cx: float, cy: float, search: YawSearch,
              e_approx: float | None = None) -> VirtualQuadrotor:
    rel = geo.rotor_rel_m
    f_lo = float(geo.f_min_n.sum()) / 4.0
    f_hi = float(geo.f_max_n.sum()) / 4.0
    if model == "equal":
        capacity = torque_capacity(rel, geo.f_max_n, theta, cx, cy)
    else:
        capacity = torque_capacity(rotors, np.full(4, f_hi), 0.0, cx, cy)
    return VirtualQuadrotor(
        config_name=cfg.name,
        model=model,
        mass_kg=geo.mass_kg,
        centroid_m=geo.centroid_m,
        inertia_kgm2=geo.inertia_kgm2,
        theta_z_rad=theta,
        rotors_m=rotors,
        c_vz_m=c_vz,
        G_V=_g_v(rotors, c_vz),
        f_rotor_min_n=f_lo,
        f_rotor_max_n=f_hi,
        cx=cx,
        cy=cy,
        torque_capacity=capacity,
        torque_capacity_theta0=torque_capacity(rel, geo.f_max_n, 0.0, cx, cy),
        torque_capacity_worst=torque_capacity(rel, geo.f_max_n, search.theta_worst, cx, cy),
        theta_worst_rad=search.theta_worst,
        e_approx=e_approx,
    )


# ---------------------------------------------------------------------------------------------
# Unequal-arm: containment of the virtual rotor box in the attainable set.


@dataclass(frozen=True)
class Containment:
    """A containment LP result: virtual rotor layout, yaw coefficient, roll/pitch objective."""

    rotors_m: np.ndarray  # (4, 2) relative to the centroid, assembly frame
    c_vz_m: float | None  # None when the yaw row was not part of the problem
    objective: float  # the paper's c(p_V1..p_V4), N m


def _box_vertices(lo: float, hi: float) -> np.ndarray:
    """(16, 4) virtual rotor force vertices, each rotor at ``lo`` or ``hi``."""
    return np.array(list(itertools.product((lo, hi), repeat=4)))


def _objective_row(hi: float) -> np.ndarray:
    """Coefficients of the paper's cost on ``[x_1..x_4, y_1..y_4]``."""
    return hi * np.concatenate([_VX, _VY])


def _solve(c: np.ndarray, a_eq: sp.spmatrix, b_eq: np.ndarray, bounds: list, what: str,
           a_ub: sp.spmatrix | None = None, b_ub: np.ndarray | None = None) -> np.ndarray:
    res = linprog(c, A_ub=a_ub, b_ub=b_ub, A_eq=a_eq, b_eq=b_eq, bounds=bounds, method="highs")
    if res.status != 0:
        raise AbstractionError(f"{what}: LP failed ({res.message})")
    return res.x


def _containment(g: np.ndarray, lo: np.ndarray, hi: np.ndarray, v_lo: float, v_hi: float,
                 with_yaw: bool, vertex_form: bool, min_c_vz: float = 0.0) -> Containment:
    """Largest virtual layout whose 16 box vertices ``G_V v_s`` lie in ``{G f : lo <= f <= hi}``.

    ``vertex_form`` writes the attainable set as convex combinations of its ``2^m`` vertices (the
    paper's eq. ``flex_op_plbm``); otherwise each virtual vertex gets its own bounded force vector,
    which describes the same set with ``m`` instead of ``2^m`` variables per vertex.
    """
    rows = 4 if with_yaw else 3
    g = g[:rows]
    m = g.shape[1]
    verts = _box_vertices(v_lo, v_hi)
    n_lay = 9 if with_yaw else 8  # x1..x4, y1..y4, (c_vz)
    if vertex_form:
        corners = np.array(list(itertools.product(*zip(lo, hi, strict=True)))).T  # (m, 2^m)
        block = g @ corners  # (rows, 2^m) attainable vertices
        per = block.shape[1]
    else:
        block = g
        per = m
    n_var = n_lay + 16 * per
    eq_rows, eq_cols, eq_vals, b_eq = [], [], [], []
    row = 0
    block_coo = sp.coo_matrix(block)
    for s, v in enumerate(verts):
        off = n_lay + s * per
        # G_V v_s as linear terms in the layout: F const, Mx = -sum y_j v_j, My = sum x_j v_j,
        # Mz = c_vz * sum spin_j v_j. Equation: block @ w_s - G_V v_s = 0 (F: = const).
        eq_rows += list(row + block_coo.row)
        eq_cols += list(off + block_coo.col)
        eq_vals += list(block_coo.data)
        b_eq.append(v.sum())
        eq_rows += [row + 1] * 4
        eq_cols += list(range(4, 8))
        eq_vals += list(v)  # + sum y_j v_j
        b_eq.append(0.0)
        eq_rows += [row + 2] * 4
        eq_cols += list(range(0, 4))
        eq_vals += list(-v)
        b_eq.append(0.0)
        if with_yaw:
            eq_rows.append(row + 3)
            eq_cols.append(8)
            eq_vals.append(-float(VIRTUAL_SPIN @ v))
            b_eq.append(0.0)
        if vertex_form:  # convex weights sum to one
            eq_rows += [row + rows] * per
            eq_cols += list(range(off, off + per))
            eq_vals += [1.0] * per
            b_eq.append(1.0)
        row += rows + (1 if vertex_form else 0)
    a_eq = sp.csr_matrix((eq_vals, (eq_rows, eq_cols)), shape=(row, n_var))
    b = np.asarray(b_eq)
    bounds: list = [(None, None)] * 8 + ([(min_c_vz, None)] if with_yaw else [])
    if vertex_form:
        bounds += [(0.0, None)] * (16 * per)
    else:
        bounds += list(zip(lo, hi, strict=True)) * 16
    obj = np.zeros(n_var)
    obj[:8] = -_objective_row(v_hi)
    x = _solve(obj, a_eq, b, bounds, "unequal-arm containment")
    best = float(-obj @ x)
    c_vz = None
    if with_yaw:
        # Second stage: keep the roll/pitch optimum, then claim the largest yaw coefficient.
        yaw_obj = np.zeros(n_var)
        yaw_obj[8] = -1.0
        a_ub = sp.csr_matrix(obj[None, :])
        b_ub = np.array([-best + 1e-9 * max(abs(best), 1.0)])
        x = _solve(yaw_obj, a_eq, b, bounds, "unequal-arm yaw stage", a_ub, b_ub)
        c_vz = float(x[8])
    rotors = np.column_stack([x[0:4], x[4:8]])
    return Containment(rotors, c_vz, float(_objective_row(v_hi) @ x[:8]))


def _lumped(geo: Geometry, cfg: MarsConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The paper's reduced form: each unit a single rotor at its centre carrying its 4 rotors."""
    centres = np.array([u.position_m for u in cfg.units]) - geo.centroid_m[:2]
    g = effectiveness_matrix(centres, np.zeros(len(centres)))
    lo = geo.f_min_n.reshape(-1, 4).sum(axis=1)
    hi = geo.f_max_n.reshape(-1, 4).sum(axis=1)
    return g, lo, hi


def containment(cfg: MarsConfig, form: str = "lp", yaw_fraction: float = 0.5) -> Containment:
    """Unequal-arm containment in one of its forms.

    The whole virtual box must stay attainable, so roll/pitch reach and yaw authority compete:
    the layout that maximises the paper's roll/pitch cost alone can leave ``c_vz = 0`` (a 2x1 line
    reaches its widest lever arms only with both spin directions of one unit at full thrust).
    ``yaw_fraction`` keeps ``c_vz >= yaw_fraction * mean(c_z)`` (always attainable: the
    counter-clockwise rotors at full thrust have their centre of thrust at the centroid); among the
    layouts of largest roll/pitch cost the largest ``c_vz`` is then taken.

    ``"lp"`` is the polynomial LP on every rotor (the production path); ``"vertex"`` the paper's
    full vertex form (``2^(4n)`` vertices, n <= 2); ``"reduced"`` the paper's reduced vertex form on
    units lumped at their centres without the yaw row (``2^n`` vertices, n <= 12);
    ``"reduced-lp"`` the same lumped problem as a polynomial LP.
    """
    geo = geometry(cfg)
    v_lo = float(geo.f_min_n.sum()) / 4.0
    v_hi = float(geo.f_max_n.sum()) / 4.0
    if not 0.0 <= yaw_fraction <= 1.0:
        raise ValueError(f"yaw_fraction must be in [0, 1], got {yaw_fraction}")
    min_c_vz = yaw_fraction * float(np.mean(geo.c_z_m))
    if form in ("lp", "vertex"):
        if form == "vertex" and cfg.n_units > 2:
            raise ValueError("the full vertex form has 2^(4n) vertices: only n <= 2 is tractable")
        return _containment(geo.G_M, geo.f_min_n, geo.f_max_n, v_lo, v_hi, True,
                            form == "vertex", min_c_vz)
    g, lo, hi = _lumped(geo, cfg)
    if form == "reduced":
        if cfg.n_units > 12:
            raise ValueError("the reduced vertex form has 2^n vertices: only n <= 12 is tractable")
        return _containment(g, lo, hi, v_lo, v_hi, False, True)
    if form == "reduced-lp":
        return _containment(g, lo, hi, v_lo, v_hi, False, False)
    raise ValueError(f"unknown containment form {form!r}")


def approximation_error(rel_xy: np.ndarray, f_max: np.ndarray, rotors: np.ndarray) -> float:
    """``e_approx`` (eq. approxi_error): mean relative gap of the virtual one-sided torques."""
    phys = torque_profile(rel_xy, f_max, 0.0)
    quarter = float(f_max.sum()) / 4.0
    x, y = rotors[:, 0], rotors[:, 1]
    virtual = (
        (-y[1] - y[2]) * quarter, (-y[0] - y[3]) * quarter,
        (x[0] + x[2]) * quarter, (x[1] + x[3]) * quarter,
    )
    physical = (phys.x_plus, phys.x_minus, phys.y_plus, phys.y_minus)
    errs = [(v - p) / p for v, p in zip(virtual, physical, strict=True) if abs(p) > 0.0]
    return float(np.mean(np.abs(errs)))


def unequal_arm(cfg: MarsConfig, cx: float = 1.0, cy: float = 1.0,
                yaw_fraction: float = 0.5) -> VirtualQuadrotor:
    """Unequal-arm virtual quadrotor (Algorithm 3 as the polynomial containment LP).

    ``cx``, ``cy`` only weigh the reported torque capacities; the layout is the paper's.
    """
    geo = geometry(cfg)
    cont = containment(cfg, "lp", yaw_fraction)
    assert cont.c_vz_m is not None
    e = approximation_error(geo.rotor_rel_m, geo.f_max_n, cont.rotors_m)
    search = optimal_yaw(geo.rotor_rel_m, cx, cy)
    return _assemble(cfg, geo, "unequal", 0.0, cont.rotors_m, cont.c_vz_m, cx, cy, search, e)


def virtual_quadrotor(cfg: MarsConfig, model: str = "equal", cx: float = 1.0,
                      cy: float = 1.0) -> VirtualQuadrotor:
    """Dispatch on the model name (``"equal"`` or ``"unequal"``)."""
    if model == "equal":
        return equal_arm(cfg, cx, cy)
    if model == "unequal":
        return unequal_arm(cfg, cx, cy)
    raise ValueError(f"unknown abstraction model {model!r} (equal or unequal)")


def library_rows(configs: list[MarsConfig], cx: float = 1.0, cy: float = 1.0
                 ) -> list[dict[str, object]]:
    """Per configuration: the equal-arm virtual quadrotor (torque capacity at theta = 0, theta*
    and the worst angle, and the gains) and the unequal-arm ``e_approx``."""
    rows = []
    for cfg in configs:
        eq = equal_arm(cfg, cx, cy)
        un = unequal_arm(cfg, cx, cy)
        row = eq.to_dict(cfg.n_units)
        row["gain_over_worst_pct"] = 100.0 * (eq.torque_capacity / eq.torque_capacity_worst - 1)
        row["e_approx"] = un.e_approx
        row["unequal_c_vz"] = un.c_vz_m
        rows.append(row)
    return rows
