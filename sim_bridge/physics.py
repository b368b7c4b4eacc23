"""Rigid-body physics of a docked assembly: what PX4 SITL's simulator would integrate.

The assembly is one rigid body (NED world, FRD body, quaternion ``[w, x, y, z]``) whose origin is
its *true* centre of mass (`sim_bridge.plant.TruePlant`). Each rotor pushes along body -z at its
position and, by its spin, reacts with a yaw torque. Two rotor models, chosen by the profile:

* ideal: rotor forces follow the commanded forces through one first-order lag (the controller's
  own model), clamped to their bounds;
* realistic: each rotor's state is its speed ``w`` (rad/s), first order towards the speed the ESC
  sets for the command (spin-up and spin-down time constants, ``w <= w_max``); thrust ``k_f w^2``
  (times the ground effect), reaction moment ``k_m w^2``, rotor drag ``-k_d w v_inplane`` from
  the rotor's own airspeed, and quadratic body drag.

Gravity, linear and quadratic drag against the wind and an optional cable payload (a point mass
on a tension-only stiff cable) complete the model. A sloshing payload is a container on the
cable with its liquid's first sloshing mode inside: a second point mass on a damped spring from
the container's centre (the equivalent mechanical model: sideways at the mode's frequency and
damping, stiff and well damped up and down, the liquid going up and down with its container).
The pose reported to the outside (`position`, `quaternion`, ...) is that of the *believed*
centroid, the point motion capture tracks, which differs from the true centre of mass when the
plant is mismatched.

The wrench of each rotor is built from first principles here (cross products and spin axes), not
from `flightstack.model.geometry.G_M`, so that tests can check one against the other. Clear of
the ground the whole RK4 step is one CasADi function of the state and the plant's parameters,
compiled to C once per structure and evaluated through its buffer interface: a few microseconds
per step. Within reach of the ground (``ContactSettings.clearance_m``) MuJoCo steps the body
(`sim_bridge.world`): a second compiled function gives what acts besides gravity and contact
(rotors, drag, the cable, other bodies' interfaces) at mid-step and the rotors' state after the
step, held over it; gravity and contact (the landing gear, the frames and the payloads on the
ground at world ``z = 0``) are MuJoCo's.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from flightstack.control import native
from flightstack.control.failsafe import hover_share_n
from flightstack.model.config import GRAVITY_MPS2, MarsConfig
from flightstack.model.geometry import geometry
from flightstack.model.rotations import (
    cross3,
    quat_multiply_sx,
    rotation_matrix,
    rotation_matrix_sx,
)
from flightstack.model.thrust_curve import command_to_force, force_to_command
from sim_bridge.plant import DrydenWind, PlantProfile, TruePlant, draw_plant, profile
from sim_bridge.world import ContactSettings, RigidBody, RigidWorld, Shape

# State layout: p(3) q(4) v(3) w(3) rotor forces or speeds (nr) [payload p(3) v(3)]
#   [slosh mass p(3) v(3)]
P, Q, V, W = slice(0, 3), slice(3, 7), slice(7, 10), slice(10, 13)


@dataclass(frozen=True)
class PhysicsParams:
    """Simulator settings that are not part of the assembly's configuration."""

    dt_s: float = 1e-3
    gravity_mps2: float = GRAVITY_MPS2
    drag_linear_nspm: float = 0.0  # N per (m/s) of air-relative velocity
    drag_quadratic_ns2pm2: float = 0.0  # N per (m/s)^2
    gear_height_m: float = 0.10  # landing gear below the rotor plane
    gear_inset: float = 0.8  # landing gear corners at +-inset * size / 2 of each unit
    ground_friction: float = 0.8  # Coulomb coefficient of the landing gear
    foot_radius_m: float = 0.01  # the gear's feet (spheres; their lowest points at the gear)
    frame_thickness_m: float = 0.03  # each unit's frame, a box in its rotor plane
    frame_inset_m: float = 0.035  # ... inside the unit's sides: the docking interfaces stand
    # proud of it (two units 15 deg apart in yaw meet at their interfaces, not their corners)
    frame_friction: float = 0.5
    payload_radius_m: float = 0.02  # a payload's shape (a sphere)
    contact: ContactSettings = field(default_factory=ContactSettings)  # MuJoCo's contacts
    # JSBSim's landing gear (its own ground reactions, `sim_bridge.jsbsim_backend`)
    contact_omega_rps: float = 120.0  # natural frequency of the ground spring (whole body)
    contact_damping_ratio: float = 0.8
    cable_omega_rps: float = 250.0  # axial natural frequency of the cable with its payload
    cable_damping_ratio: float = 0.1
    # a sloshing payload's liquid going up and down with its container: stiff, well damped
    slosh_vertical_omega_rps: float = 250.0
    slosh_vertical_damping: float = 0.7


@dataclass(frozen=True)
class RotorFault:
    """From ``time_s`` on, motor ``motor`` (1..4) of unit ``unit`` (0-based) is stuck at ``command``
    (normalised, 0 = stopped)."""

    unit: int
    motor: int
    time_s: float
    command: float


@dataclass(frozen=True)
class Wind:
    """Constant wind plus Dryden turbulence of RMS ``gust_mps`` per horizontal axis, seeded."""

    mean_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_mps: float = 0.0
    seed: int = 0

    def model(self, dt_s: float) -> DrydenWind:
        return DrydenWind(self.mean_ned_mps, self.gust_mps, self.seed, dt_s)


class _Params:
    """Numbers of the plant that are run-time parameters of the compiled step (not baked into
    its code): one symbol per name, and its value."""

    def __init__(self) -> None:
        self._syms: list[ca.SX] = []
        self._values: list[np.ndarray] = []

    def add(self, name: str, value: float | np.ndarray) -> ca.SX:
        v = np.asarray(value, dtype=float)
        shape = v.shape if v.ndim == 2 else (v.size, 1)
        sym = ca.SX.sym(name, *shape)
        self._syms.append(sym)
        self._values.append(v.reshape(shape).ravel(order="F"))
        return sym

    def vector(self) -> ca.SX:
        return ca.vertcat(*(ca.vec(s) for s in self._syms))

    def values(self) -> np.ndarray:
        return np.concatenate(self._values)


_COMPILED: dict[str, tuple[ca.Function, ...]] = {}


def _compiled(functions: list[ca.Function]) -> tuple[ca.Function, ...]:
    """``functions`` compiled to C in one library (`flightstack.control.native.build`, cached per
    machine and per process); the CasADi VM without a compiler."""
    code, header = native.generate(functions, "physics_step")
    key = hashlib.sha256(code.encode()).hexdigest()
    if key not in _COMPILED:
        try:
            lib = native.build("physics", {"physics_step.c": code, "physics_step.h": header})
            _COMPILED[key] = tuple(ca.external(f.name(), str(lib)) for f in functions)
        except native.BuildError:
            _COMPILED[key] = tuple(functions)
    return _COMPILED[key]


def points_of_body(x: np.ndarray, rot: np.ndarray, offsets_m: np.ndarray) -> np.ndarray:
    """(k, 13) ``[p, q, v, w]`` of the body points ``offsets_m`` (body frame, from the point
    whose state ``x`` is, rotated by ``rot``): a rigid body's kinematics."""
    return np.array([np.concatenate([x[P] + rot @ r, x[Q], x[V] + rot @ cross3(x[W], r), x[W]])
                     for r in offsets_m])


class AssemblyPhysics:
    """One assembly stepped at a fixed step (its forces here, its integration and contacts by
    MuJoCo); commands are normalised motor outputs."""

    def __init__(self, cfg: MarsConfig, params: PhysicsParams | None = None,
                 wind: Wind | None = None, faults: tuple[RotorFault, ...] = (),
                 plant_profile: PlantProfile | None = None, truth: TruePlant | None = None
                 ) -> None:
        self.cfg = cfg
        self.params = params or PhysicsParams()
        self.wind = wind or Wind()
        self._wind = self.wind.model(self.params.dt_s)
        self._gusty = self.wind.gust_mps > 0
        self.profile = plant_profile or profile("ideal")
        self.faults = tuple(faults)
        for f in self.faults:
            if not (0 <= f.unit < cfg.n_units and 1 <= f.motor <= 4 and 0 <= f.command <= 1):
                raise ValueError(f"fault {f}: unit must be in 0..{cfg.n_units - 1}, motor in 1..4 "
                                 "and command in [0, 1]")
        geo = geometry(cfg)
        self.geometry = geo
        # the true plant: drawn for this assembly, or handed in (a fleet's units keep theirs)
        self.truth: TruePlant = truth if truth is not None else draw_plant(
            cfg, self.profile.mismatch, self.profile.seed)
        tp = self.truth
        self.realistic_rotors = self.profile.rotor_dynamics
        self.n_rotors = geo.n_rotors
        self.cable = cfg.payload is not None and cfg.payload.kind != "rigid"
        self.slosh = cfg.payload is not None and cfg.payload.kind == "sloshing"
        self.nx = 13 + self.n_rotors + (6 if self.cable else 0) + (6 if self.slosh else 0)
        self.f_min = geo.f_min_n.copy()  # the command curve's bounds (what the ESC was set for)
        self.f_max = geo.f_max_n.copy()
        self.thr_mdl_fac = cfg.unit.thr_mdl_fac
        # reference point (believed centroid) relative to the true centre of mass, body axes
        self.reference_offset_m = tp.reference_m - tp.centroid_m
        self._offset = bool(np.any(self.reference_offset_m))
        self.rotor_body_m = np.column_stack(
            [tp.rotor_xy_m - tp.centroid_m[:2], np.full(self.n_rotors, -tp.centroid_m[2])])
        self.wrench_matrix = self._rotor_wrenches()
        self._build()
        self.t_s = 0.0
        self.state = np.zeros(self.nx)
        self.reset()

    @property
    def state(self) -> np.ndarray:
        """The integrator's state (read-only: a new state is assigned whole, so that what is
        derived from it is recomputed)."""
        return self._state

    @state.setter
    def state(self, value: np.ndarray) -> None:
        self._own_state(np.array(value, dtype=float))

    def _own_state(self, s: np.ndarray) -> None:
        """``s`` (this body's own array from now on) as the state."""
        s.flags.writeable = False
        self._state = s
        self._body: np.ndarray | None = None
        self._rotation: np.ndarray | None = None
        self._units: np.ndarray | None = None

    @property
    def rotation(self) -> np.ndarray:
        """Body-to-world rotation of the state (computed once per state; read-only)."""
        if self._rotation is None:
            self._rotation = rotation_matrix(self._state[Q])
            self._rotation.flags.writeable = False
        return self._rotation

    def set_state(self, part: slice | int, value: np.ndarray | float) -> None:
        """``state[part] = value`` (a placement, a test's push)."""
        s = self._state.copy()
        s[part] = value
        self.state = s

    # -- model ----------------------------------------------------------------------------------

    def _rotor_wrenches(self) -> np.ndarray:
        """(6, nr) body force and torque per newton of each rotor, from first principles.

        Thrust is along body -z. A rotor spinning counter-clockwise seen from above has its spin
        axis along -z (up); the air's drag torque on it is ``-c_z f`` about that axis and the motor
        cancels it, so the body receives the reaction ``-c_z f * axis``.
        """
        tp = self.truth
        thrust_dir = np.array([0.0, 0.0, -1.0])
        cols = []
        for k in range(self.n_rotors):
            spin_axis = np.array([0.0, 0.0, -1.0]) * tp.spin[k]
            torque = np.cross(self.rotor_body_m[k], thrust_dir) - tp.c_z_m[k] * spin_axis
            cols.append(np.concatenate([thrust_dir, torque]))
        return np.column_stack(cols)

    def _unit_offsets(self) -> np.ndarray:
        """(n_units, 3) every unit's centre (rotor plane) from the true centre of mass."""
        return np.array([[u.position_m[0], u.position_m[1], 0.0] for u in self.cfg.units]) \
            - self.truth.centroid_m

    def rigid_bodies(self, name: str = "assembly") -> tuple[RigidBody, ...]:
        """The assembly (and a cable payload) as MuJoCo sees them: a sphere for each
        landing-gear foot (its lowest point at the gear's height below the rotor plane), a box
        for each unit's frame, a sphere for a payload; from the true centre of mass."""
        cfg, prm, tp = self.cfg, self.params, self.truth
        h, r_f = cfg.unit.size_m / 2 * prm.gear_inset, prm.foot_radius_m
        side = cfg.unit.size_m / 2 - prm.frame_inset_m
        half = (side, side, prm.frame_thickness_m / 2)
        com = tp.centroid_m

        def at(x: float, y: float, z: float) -> tuple[float, float, float]:
            return (float(x - com[0]), float(y - com[1]), float(z - com[2]))

        shapes = [Shape("sphere", (r_f,), at(u.position_m[0] + sx * h, u.position_m[1] + sy * h,
                                              prm.gear_height_m - r_f), prm.ground_friction)
                  for u in cfg.units for sx in (-1, 1) for sy in (-1, 1)]
        shapes += [Shape("box", half, at(u.position_m[0], u.position_m[1], 0.0),
                         prm.frame_friction) for u in cfg.units]
        pl, r_p = cfg.payload, prm.payload_radius_m
        if pl is not None and pl.kind == "rigid":
            px, py, pz = pl.position_m
            shapes.append(Shape("sphere", (r_p,), at(px, py, pz - r_p), prm.ground_friction))
        bodies = [RigidBody(name, tp.mass_kg, tp.inertia_kgm2, tuple(shapes))]
        if self.cable:
            assert pl is not None
            # a sloshing payload's container (its liquid's mode is a mass of its own, not
            # MuJoCo's: its spring's force reaches the container as a load)
            bodies.append(RigidBody(f"{name}-payload", pl.mass_kg * (1.0 - pl.slosh_fraction),
                                    np.zeros((3, 3)),
                                    (Shape("sphere", (r_p,), (0.0, 0.0, 0.0), pl.friction),),
                                    rotates=False))
        return tuple(bodies)

    def _rotor_outputs(self, s: ca.SX, p: ca.SX, rot: ca.SX, w: ca.SX, v_rel: ca.SX,
                       f_cmd: ca.SX, k: _Params) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX]:
        """Realistic rotors: (thrust per rotor, body force, body moment, speed derivatives)."""
        tp, prof, u = self.truth, self.profile, self.cfg.unit
        nr = self.n_rotors
        speed = s[13:13 + nr]
        target = ca.fmin(ca.sqrt(ca.fmax(f_cmd, 0) / k.add("k_f_believed", tp.k_f_believed)),
                         k.add("w_max", tp.w_max_rps))
        tau = ca.if_else(target > speed, k.add("tau_up", tp.tau_up_s),
                         k.add("tau_down", tp.tau_down_s))
        speed_dot = (target - speed) / tau
        thrust = k.add("k_f", tp.k_f) * speed**2
        reaction = thrust  # the reaction moment scales with k_f w^2 (c_z in the wrench matrix)
        rotor_body = k.add("rotor_body", self.rotor_body_m.T)  # (3, nr)
        if prof.ground_effect:
            radius = k.add("rotor_radius", u.rotor_radius_m)
            cap = k.add("ground_effect_cap", prof.ground_effect_cap)
            h_cap = radius / (4 * ca.sqrt(1 - 1 / cap))
            heights = -(p[2] + ca.mtimes(rot[2, :], rotor_body).T)
            h = ca.fmax(heights, h_cap)
            ratio = ca.if_else(heights < 4 * radius, 1 / (1 - (radius / (4 * h))**2), 1)
            thrust = thrust * ratio
        lever = k.add("lever", np.cross(self.rotor_body_m, [0.0, 0.0, -1.0]).T)  # moment per N
        yaw = k.add("yaw_per_n", tp.c_z_m * tp.spin)  # reaction about body z per N of k_f w^2
        force = ca.vertcat(0, 0, -ca.sum1(thrust))
        moment = ca.mtimes(lever, thrust) + ca.vertcat(0, 0, ca.dot(yaw, reaction))
        if prof.aerodynamics and u.rotor_drag > 0:
            drag_k = k.add("rotor_drag", u.rotor_drag)
            v_body = ca.mtimes(rot.T, v_rel)
            for j in range(nr):
                r_k = rotor_body[:, j]
                v_k = v_body + ca.cross(w, r_k)
                drag = -drag_k * speed[j] * ca.vertcat(v_k[0], v_k[1], 0)
                force += drag
                moment += ca.cross(r_k, drag)
        return thrust, force, moment, speed_dot

    def _build(self) -> None:
        """Two CasADi functions of the state, the commanded forces, the wind, an external wrench
        and the plant's parameters (mass, inertia, rotors, drag, cable: a vector filled from this
        draw), compiled to C once per structure (rotor count, payload, rotor model) and shared by
        every draw of it: the RK4 step of a body clear of everything, and the forces of a step in
        MuJoCo's world (what acts besides gravity and contact, at mid-step, and the rotors'
        state after the step); and that world."""
        cfg, prm, tp = self.cfg, self.params, self.truth
        prof = self.profile
        k = _Params()
        g = k.add("gravity", prm.gravity_mps2)
        m = k.add("mass", tp.mass_kg)
        inertia = k.add("inertia", tp.inertia_kgm2)
        inertia_inv = k.add("inertia_inv", np.linalg.inv(tp.inertia_kgm2))
        nr = self.n_rotors
        dt = prm.dt_s
        x = ca.SX.sym("x", self.nx)
        f_cmd = ca.SX.sym("f_cmd", nr)
        wind = ca.SX.sym("wind", 3)
        hold = ca.SX.sym("hold")  # 1: body held fixed (tests), 0: free
        ext = ca.SX.sym("ext", 6)  # external world force at the CoM and world torque about it
        tau = cfg.unit.motor_tau_s
        lagged = tau > 0 or self.realistic_rotors
        e_z = ca.DM([0.0, 0.0, 1.0])
        f_target = ca.fmin(ca.fmax(f_cmd, k.add("f_min", self.f_min)), k.add("f_max", self.f_max))
        body_drag = cfg.unit.body_drag * cfg.n_units if prof.aerodynamics else 0.0
        drag_lin = k.add("drag_linear", prm.drag_linear_nspm)
        drag_quad = k.add("drag_quadratic", prm.drag_quadratic_ns2pm2 + body_drag)
        reference = k.add("reference_offset", self.reference_offset_m)
        # every unit's centre from the true centre of mass (assembly frame, rotor plane)
        unit_offsets = k.add("unit_offsets", self._unit_offsets().T)  # (3, n_units)
        if not self.realistic_rotors:
            wm = k.add("wrench_matrix", self.wrench_matrix)
            tau_s = k.add("motor_tau", max(tau, 1e-9))
        if self.cable:
            pl = cfg.payload
            assert pl is not None
            # the container's own mass: a sloshing payload's moving liquid is the slosh mass
            ml = k.add("payload_mass", pl.mass_kg * (1.0 - pl.slosh_fraction))
            r_a = k.add("payload_attachment", np.asarray(pl.position_m) - tp.centroid_m)
            cable_length = k.add("cable_length", pl.cable_length_m)
            k_l = k.add("cable_k", pl.mass_kg * prm.cable_omega_rps**2)
            c_l = k.add("cable_c", 2 * prm.cable_damping_ratio * pl.mass_kg * prm.cable_omega_rps)
        if self.slosh:
            pl = cfg.payload
            assert pl is not None
            m_s = pl.mass_kg * pl.slosh_fraction
            w_s = 2 * math.pi * pl.slosh_frequency_hz
            ms = k.add("slosh_mass", m_s)
            w_v = prm.slosh_vertical_omega_rps
            k_s = k.add("slosh_k", m_s * np.array([w_s**2, w_s**2, w_v**2]))
            c_s = k.add("slosh_c", 2 * m_s * np.array([pl.slosh_damping * w_s] * 2 + [
                prm.slosh_vertical_damping * prm.slosh_vertical_omega_rps]))

        def loads(s: ca.SX, rot: ca.SX) -> tuple[ca.SX, ...]:
            """(world force at the CoM, body moment, rotor thrusts, rotor state derivative,
            cable force on the payload): everything but gravity and contact, the body's axes
            ``rot``."""
            p, v, w = s[P], s[V], s[W]
            v_rel = v - wind
            if self.realistic_rotors:
                thrust, force_b, moment, rotor_dot = self._rotor_outputs(
                    s, p, rot, w, v_rel, f_target, k)
                f_world = ca.mtimes(rot, force_b)
            else:
                forces = s[13:13 + nr] if tau > 0 else f_target
                thrust = forces
                wrench = ca.mtimes(wm, forces)
                f_world = ca.mtimes(rot, wrench[0:3])
                moment = wrench[3:6]
                rotor_dot = (f_target - forces) / tau_s if tau > 0 else ca.SX.zeros(nr)
            f_world += ext[0:3]
            moment += ca.mtimes(rot.T, ext[3:6])
            f_world += -drag_lin * v_rel
            f_world += -drag_quad * ca.norm_2(v_rel + 1e-12) * v_rel
            on_payload = ca.SX.zeros(3)
            if self.cable:
                xl, vl = s[13 + nr:16 + nr], s[16 + nr:19 + nr]
                a = p + ca.mtimes(rot, r_a)
                a_dot = v + ca.mtimes(rot, ca.cross(w, r_a))
                d = xl - a
                dist = ca.sqrt(ca.dot(d, d) + 1e-12)
                d_hat = d / dist
                stretch = dist - cable_length
                tension = ca.if_else(
                    stretch > 0, ca.fmax(0, k_l * stretch + c_l * ca.dot(d_hat, vl - a_dot)), 0)
                f_world += tension * d_hat
                moment += ca.cross(r_a, ca.mtimes(rot.T, tension * d_hat))
                on_payload = -tension * d_hat
            on_slosh = ca.SX.zeros(3)
            if self.slosh:  # the liquid's mode on its spring from the container's centre
                xs, vs = s[19 + nr:22 + nr], s[22 + nr:25 + nr]
                on_slosh = -k_s * (xs - xl) - c_s * (vs - vl)
                on_payload -= on_slosh
            return f_world, moment, thrust, rotor_dot, on_payload, on_slosh

        def deriv(s: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
            q, v, w = s[Q], s[V], s[W]
            f_world, moment, thrust, rotor_dot, on_payload, on_slosh = loads(
                s, rotation_matrix_sx(q))
            extra = [s[16 + nr:19 + nr], g * e_z + on_payload / ml] if self.cable else []
            if self.slosh:
                extra += [s[22 + nr:25 + nr], g * e_z + on_slosh / ms]
            free = 1 - hold
            v_dot = (f_world / m + g * e_z) * free
            w_dot = ca.mtimes(inertia_inv, moment - ca.cross(w, ca.mtimes(inertia, w))) * free
            q_dot = 0.5 * quat_multiply_sx(q, ca.vertcat(0, w)) * free
            ds = ca.vertcat(v * free, q_dot, v_dot, w_dot, rotor_dot, *extra)
            specific_force_body = ca.mtimes(rotation_matrix_sx(q).T, v_dot - g * e_z * free)
            return ds, specific_force_body, thrust

        # clear of everything: RK4 of the whole state
        k1, accel, thrust0 = deriv(x)
        k2, _, _ = deriv(x + dt / 2 * k1)
        k3, _, _ = deriv(x + dt / 2 * k2)
        k4, _, _ = deriv(x + dt * k3)
        xn = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        qn = xn[Q] / ca.norm_2(xn[Q])
        xn = ca.vertcat(xn[0:3], qn, xn[7:])
        if not lagged:
            xn = ca.vertcat(xn[0:13], f_target, xn[13 + nr:])
        # the reference point (the believed centroid) after the step: what motion capture sees
        rot_n = rotation_matrix_sx(xn[Q])

        def point(r: ca.SX) -> ca.SX:  # [p, q, v, w] of a body point r (from the centre of mass)
            return ca.vertcat(xn[P] + ca.mtimes(rot_n, r), xn[Q],
                              xn[V] + ca.mtimes(rot_n, ca.cross(xn[W], r)), xn[W])

        body = point(reference)
        units = ca.horzcat(*(point(unit_offsets[:, j]) for j in range(cfg.n_units)))
        rk4 = ca.Function("physics_rk4", [x, f_cmd, wind, hold, ext, k.vector()],
                          [xn, accel, thrust0, body, units])
        # in MuJoCo's world: the forces at mid-step (the state advanced half a step by its
        # rates; held over the step, they are then second-order accurate), the rotors' state
        # after the step by the same midpoint rule
        mid = x + dt / 2 * ca.substitute(k1, hold, ca.SX(0.0))
        q_mid = mid[Q] / ca.norm_2(mid[Q])
        rot_mid = rotation_matrix_sx(q_mid)
        f_mid, moment_mid, thrust_mid, rotor_dot_mid, on_payload, on_slosh = loads(
            ca.vertcat(mid[0:3], q_mid, mid[7:]), rot_mid)
        carried_next = f_target if not lagged else x[13:13 + nr] + dt * rotor_dot_mid
        if self.slosh:  # the slosh mass is not MuJoCo's: semi-implicit Euler at mid-step
            vs_next = x[22 + nr:25 + nr] + dt * (g * e_z + on_slosh / ms)
            carried_next = ca.vertcat(carried_next, x[19 + nr:22 + nr] + dt * vs_next, vs_next)
        load = ca.vertcat(f_mid, ca.mtimes(rot_mid, moment_mid), on_payload)
        forces = ca.Function("physics_forces", [x, f_cmd, wind, ext, k.vector()],
                             [load, carried_next, thrust_mid])
        self._rk4_fn, self._forces_fn = _compiled([rk4, forces])
        self._params = k.values()
        self._x_in = np.zeros(self.nx)
        self._f_in = np.zeros(nr)
        self._wind_in = np.array(self._wind.at(0.0), dtype=float)  # constant unless gusty
        self._hold_in = np.zeros(1)
        self.external_wrench = np.zeros(6)  # held until changed (docking interfaces set it)
        self._x_out = np.zeros(self.nx)
        self._accel_out = np.zeros(3)
        self._thrust_out = np.zeros(nr)
        self._body_out = np.zeros(13)
        self._units_out = np.zeros((cfg.n_units, 13))  # column-major (13, n) as CasADi writes
        self.load = np.zeros(9)  # world force and torque on the body, force on a payload
        # what the step carries besides MuJoCo's bodies: the rotors' state, a slosh mass's
        self._carried_out = np.zeros(nr + (6 if self.slosh else 0))
        self._buf, self._eval_rk4 = self._rk4_fn.buffer()
        for j, arr in enumerate((self._x_in, self._f_in, self._wind_in, self._hold_in,
                                 self.external_wrench, self._params)):
            self._buf.set_arg(j, memoryview(arr))
        for j, arr in enumerate((self._x_out, self._accel_out, self._thrust_out,
                                 self._body_out, self._units_out)):
            self._buf.set_res(j, memoryview(arr))
        self._fbuf, self._eval_forces = self._forces_fn.buffer()
        for j, arr in enumerate((self._x_in, self._f_in, self._wind_in, self.external_wrench,
                                 self._params)):
            self._fbuf.set_arg(j, memoryview(arr))
        for j, arr in enumerate((self.load, self._carried_out, self._thrust_out)):
            self._fbuf.set_res(j, memoryview(arr))
        bodies = self.rigid_bodies()
        self.world = RigidWorld(bodies, prm.contact, dt, prm.gravity_mps2)
        self._world_states = np.zeros((len(bodies), 13))
        self._world_states[:, 3] = 1.0  # a point mass's attitude is never read
        self._world_load = np.zeros((len(bodies), 6))
        self._held = [False] * len(bodies)
        # the shapes' extreme points (sphere centres with their radii, box corners): the body's
        # lowest point at any attitude is the lowest of them
        pts, radii = [], []
        for sh in bodies[0].shapes:
            if sh.kind == "box":
                pts += [np.asarray(sh.position_m) + np.multiply(sh.size_m, (a, b, c))
                        for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)]
                radii += [0.0] * 8
            else:
                pts.append(np.asarray(sh.position_m))
                radii.append(sh.size_m[0])
        self._extremes = np.array(pts).T  # (3, k) from the centre of mass, body axes
        self._extreme_radii = np.array(radii)
        self.reach_m = float(np.max(np.linalg.norm(self._extremes, axis=0) + self._extreme_radii))
        self._fault_idx = np.array([4 * f.unit + f.motor - 1 for f in self.faults], dtype=int)
        self.commands = np.zeros(nr)
        self._command_forces: np.ndarray | None = None

    # -- state ----------------------------------------------------------------------------------

    def reset(self, position_ned_m: tuple[float, float, float] | None = None, yaw_rad: float = 0.0,
              rotor_forces_n: np.ndarray | None = None, t_s: float = 0.0) -> None:
        """Place the body at rest. Default: standing on its landing gear at the origin.

        A cable payload starts at rest below its attachment point: hanging at its cable length
        if there is room, otherwise resting on the ground with a slack cable.
        """
        prm, tp = self.params, self.truth
        s = np.zeros(self.nx)
        s[Q] = [np.cos(yaw_rad / 2), 0.0, 0.0, np.sin(yaw_rad / 2)]
        rot = rotation_matrix(s[Q])
        if position_ned_m is None:
            # touching the ground (the soft contacts sink it by microns in the first steps)
            lowest = max(sh.position_m[2] + (sh.size_m[0] if sh.kind == "sphere" else sh.size_m[2])
                         for sh in self.rigid_bodies()[0].shapes)
            s[P] = (0.0, 0.0, -lowest)
        else:  # given for the reference point
            s[P] = np.asarray(position_ned_m, dtype=float) - rot @ self.reference_offset_m
        forces = self.f_min if rotor_forces_n is None else np.asarray(rotor_forces_n, float)
        forces = np.clip(forces, self.f_min, self.f_max)
        if self.realistic_rotors:  # the speeds the ESC settles at for these commanded forces
            s[13:13 + self.n_rotors] = np.minimum(np.sqrt(forces / tp.k_f_believed),
                                                  tp.w_max_rps)
        else:
            s[13:13 + self.n_rotors] = forces
        if self.cable:
            pl = self.cfg.payload
            assert pl is not None
            att = s[P] + rot @ (np.asarray(pl.position_m) - tp.centroid_m)
            k_l = pl.mass_kg * prm.cable_omega_rps**2
            hang = att[2] + pl.cable_length_m + pl.mass_kg * prm.gravity_mps2 / k_l
            rest = -prm.payload_radius_m + prm.contact.rest_penetration_m(prm.gravity_mps2)  # a
            # single contact's rest (`ContactSettings.rest_penetration_m`)
            s[13 + self.n_rotors:16 + self.n_rotors] = [att[0], att[1], min(hang, rest)]
            if self.slosh:  # at rest in its container, sunk by its weight on the stiff spring
                nr = self.n_rotors
                sag = prm.gravity_mps2 / prm.slosh_vertical_omega_rps**2
                s[19 + nr:22 + nr] = s[13 + nr:16 + nr] + np.array([0.0, 0.0, sag])
        self.state = s
        self.t_s = t_s
        self.commands = np.zeros(self.n_rotors)
        self._command_forces = None
        self.specific_force_body = np.array([0.0, 0.0, -GRAVITY_MPS2])
        self.rotor_thrusts_n = self.rotor_forces

    def set_commands(self, u: np.ndarray) -> None:
        """Normalised motor commands in [0, 1] (held until changed), unit by unit, motors 1..4."""
        u = np.array(u, dtype=float)  # its own copy: held until changed
        if not math.isfinite(float(u.sum())):
            raise ValueError(f"motor commands must be finite, got {u}")
        self.commands = np.clip(u, 0.0, 1.0, out=u)
        self._command_forces = None

    def set_external_wrench(self, force_world_n: np.ndarray, torque_world_nm: np.ndarray) -> None:
        """A force at the true centre of mass and a torque about it (world axes), held over the
        following steps: what other bodies (docking interfaces) exert."""
        self.external_wrench[0:3] = force_world_n
        self.external_wrench[3:6] = torque_world_nm

    def momentum(self) -> tuple[np.ndarray, np.ndarray]:
        """Linear momentum (kg m/s) and angular momentum about the world origin (kg m^2/s),
        world axes, of the rigid body (a cable payload not included)."""
        x, tp = self.state, self.truth
        rot = rotation_matrix(x[Q])
        linear = tp.mass_kg * x[V]
        angular = rot @ (tp.inertia_kgm2 @ x[W]) + cross3(x[P], linear)
        return linear, angular

    def body_point_world(self, point_assembly_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World position and velocity of a point given in the assembly frame."""
        x, rot = self._state, self.rotation
        r = np.asarray(point_assembly_m, dtype=float) - self.truth.centroid_m
        return x[P] + rot @ r, x[V] + rot @ cross3(x[W], r)

    def command_forces(self) -> np.ndarray:
        """Forces the rotors are driven towards now: the thrust curve, with faults applied."""
        u = self.commands
        if self.faults:
            u = u.copy()
            for idx, fault in zip(self._fault_idx, self.faults, strict=True):
                if self.t_s >= fault.time_s:
                    u[idx] = fault.command
        return command_to_force(u, self.f_min, self.f_max, self.thr_mdl_fac)

    def _inputs(self) -> None:
        """The step's inputs: the state, the commanded forces (faults applied), the wind."""
        np.copyto(self._x_in, self._state)
        if self.faults or self._command_forces is None:  # commands are held between changes
            self._command_forces = self.command_forces()
            np.copyto(self._f_in, self._command_forces)
        if self._gusty:
            np.copyto(self._wind_in, self._wind.at(self.t_s))

    def clear_of_ground(self) -> bool:
        """Nothing of the body (nor a cable payload) can touch the ground within the step: the
        compiled RK4 step is enough. Within ``clearance_m`` of it (and what the body covers in
        two steps) MuJoCo steps it."""
        x, nr, dt = self._state, self.n_rotors, self.params.dt_s
        wx, wy, wz = float(x[10]), float(x[11]), float(x[12])
        margin = self.params.contact.clearance_m + 2 * dt * (
            abs(float(x[9])) + self.reach_m * math.sqrt(wx * wx + wy * wy + wz * wz))
        z = float(x[2])
        if z + self.reach_m + margin > 0:  # near: its lowest point at this attitude decides
            lowest = z + float(np.max(self.rotation[2] @ self._extremes + self._extreme_radii))
            if lowest > -margin:
                return False
        if self.cable:
            return float(x[15 + nr]) < -(self.params.payload_radius_m + margin
                                         + 2 * dt * abs(float(x[18 + nr])))
        return True

    def forces(self) -> None:
        """Evaluate, for a step in MuJoCo's world, what acts on the body (and a cable payload)
        besides gravity and contact (``load``) and the rotors' state after the step."""
        self._inputs()
        self._eval_forces()

    def put(self, states: np.ndarray, loads: np.ndarray, held: list[bool], row: int,
            hold_body: bool) -> None:
        """This body's rows of a world's step from ``row`` on (the assembly; a cable payload):
        their states and the forces `forces` found."""
        nr = self.n_rotors
        states[row] = self._state[0:13]
        loads[row] = self.load[0:6]
        held[row] = hold_body
        if self.cable:
            states[row + 1, 0:6] = self._state[13 + nr:19 + nr]
            loads[row + 1, 0:3] = self.load[6:9]
            held[row + 1] = False

    def take(self, world: RigidWorld, states: np.ndarray, row: int) -> None:
        """The state after ``world``'s step from this body's rows of it (see `put`)."""
        nr = self.n_rotors
        s = np.empty(self.nx)
        s[0:13] = states[row]
        s[13:13 + nr] = self._carried_out[0:nr]
        if self.cable:
            s[13 + nr:19 + nr] = states[row + 1, 0:6]
        if self.slosh:
            s[19 + nr:25 + nr] = self._carried_out[nr:]
        self._own_state(s)
        self.specific_force_body = world.specific_force[row].copy()
        self.rotor_thrusts_n = self._thrust_out.copy()  # during the step, ground effect included
        self.t_s += self.params.dt_s

    def step(self, hold_body: bool = False) -> None:
        """Advance one fixed step ``dt_s``: the compiled RK4 step when clear of the ground,
        else MuJoCo's (this body's own world)."""
        if not self.clear_of_ground():
            self.forces()
            st = self._world_states
            self.put(st, self._world_load, self._held, 0, hold_body)
            self.world.step(st, self._world_load, self._held)
            self.take(self.world, st, 0)
            return
        self._inputs()
        self._hold_in[0] = 1.0 if hold_body else 0.0
        self._eval_rk4()
        self.state = self._x_out
        self._body = self._body_out.copy()
        self._units = self._units_out.copy()
        self._units.flags.writeable = False
        self.specific_force_body = self._accel_out.copy()
        self.rotor_thrusts_n = self._thrust_out.copy()  # during the step, ground effect included
        self.t_s += self.params.dt_s

    def advance(self, duration_s: float, hold_body: bool = False) -> None:
        """Step for ``duration_s`` (rounded to whole steps)."""
        for _ in range(round(duration_s / self.params.dt_s)):
            self.step(hold_body)

    def _reference_point(self) -> np.ndarray:
        """The reference point's ``[p, q, v, w]`` (computed once per state)."""
        if self._body is None:
            x = self._state[:13].copy()
            r = self.reference_offset_m
            if self._offset:
                rot = rotation_matrix(x[Q])
                x[V] = x[V] + rot @ cross3(x[W], r)
                x[P] = x[P] + rot @ r
            self._body = x
        return self._body

    @property
    def unit_states(self) -> np.ndarray:
        """(n_units, 13) ``[p, q, v, w]`` of every unit's centre (world; body rates), in the
        configuration's order (read-only; computed with the step, once per state)."""
        if self._units is None:
            self._units = points_of_body(self._state[:13], self.rotation, self._unit_offsets())
            self._units.flags.writeable = False
        return self._units

    def body_state(self) -> np.ndarray:
        """``[p, q, v, w]`` of the reference point (the believed centroid): what motion capture
        tracks and what a flight is judged on."""
        return self._reference_point().copy()

    @property
    def position(self) -> np.ndarray:
        return self._reference_point()[P].copy()

    @property
    def quaternion(self) -> np.ndarray:
        return self.state[Q].copy()

    @property
    def velocity(self) -> np.ndarray:
        return self._reference_point()[V].copy()

    @property
    def rates(self) -> np.ndarray:
        return self.state[W].copy()

    @property
    def rotor_speeds_rps(self) -> np.ndarray | None:
        """Rotor speeds (realistic rotors only)."""
        return self.state[13:13 + self.n_rotors].copy() if self.realistic_rotors else None

    @property
    def rotor_forces(self) -> np.ndarray:
        """Thrust of each rotor now (out of ground effect)."""
        x = self.state[13:13 + self.n_rotors]
        return self.truth.k_f * x**2 if self.realistic_rotors else x.copy()

    @property
    def payload_position(self) -> np.ndarray | None:
        nr = self.n_rotors
        return self.state[13 + nr:16 + nr].copy() if self.cable else None

    @property
    def payload_velocity(self) -> np.ndarray | None:
        nr = self.n_rotors
        return self.state[16 + nr:19 + nr].copy() if self.cable else None

    @property
    def slosh_offset_m(self) -> np.ndarray | None:
        """A sloshing payload's liquid mode from its container's centre (world axes)."""
        nr = self.n_rotors
        return (self.state[19 + nr:22 + nr] - self.state[13 + nr:16 + nr]) if self.slosh \
            else None

    def hover_commands(self) -> np.ndarray:
        """Equal normalised commands that balance the weight of everything lifted."""
        return force_to_command(hover_share_n(self.cfg), self.f_min, self.f_max,
                                self.thr_mdl_fac)
