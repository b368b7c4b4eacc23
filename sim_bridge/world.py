"""The simulator's rigid bodies and their contacts, integrated by MuJoCo.

What acts on a body besides gravity and contact (rotors, drag, a cable, docking interfaces) is the
simulator's own (`sim_bridge.physics`, one compiled function of the state, evaluated at mid-step);
MuJoCo integrates the bodies under those forces, held over each step, and under gravity and
contact: its collision detection finds what touches what (spheres for the
landing-gear feet and payloads, a box for each unit's frame, the ground plane) and its constraint
solver gives the contact forces (soft constraints, elliptic friction cones), inside its
semi-implicit Euler step. The bodies' states stay the simulator's: each step writes
them into MuJoCo and reads them back, so one world can stand in for another between steps (a fleet
whose units dock or separate) and a body can be held in place (tests).

Contacts are soft with a constant impedance ``d`` (MuJoCo's ``solimp`` with ``dmin = dmax``) so
that each behaves as MuJoCo documents it, a mass-spring-damper in the constraint's own
acceleration, ``a = -d (b v + k x) + (1 - d) a0`` for the contact's distance ``x`` (negative in
penetration) and the acceleration ``a0`` without it, with ``k = 1 / (d tau^2 zeta^2)`` and
``b = 2 / (d tau)`` from ``solref = (tau, zeta)``, and a force that pushes, never pulls. Its closed
forms for a body on one contact (what the tests check): at rest it sinks ``(1 - d) g tau^2
zeta^2`` into the ground; it rings at ``1 / (tau zeta)`` with damping ratio ``zeta``. (On several
contacts each sinks by its share: microns for an assembly on its gear.) Friction stays within
``|f_t| <= mu f_n``.

Frames: the world is NED (the ground is the plane ``z = 0``, solid below it, ``+z``); a free
body's origin is its centre of mass and its angular velocity is in its own axes, as in the
simulator's state.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np


@dataclass(frozen=True)
class ContactSettings:
    """MuJoCo's soft-contact parameters for every contact."""

    timeconst_s: float = 0.01  # solref[0]: the contact's time constant (>= 2 steps)
    damping_ratio: float = 1.0  # solref[1]
    impedance: float = 0.95  # solimp's d, constant over the penetration
    clearance_m: float = 0.05  # farther from everything, a body is stepped without MuJoCo

    def __post_init__(self) -> None:
        if not 0 < self.impedance < 1:
            raise ValueError(f"impedance must be in (0, 1), got {self.impedance}")
        if not self.damping_ratio > 0:
            raise ValueError(f"damping_ratio must be > 0, got {self.damping_ratio}")

    @property
    def stiffness_per_kg(self) -> float:
        """``k``: the reference acceleration per metre of penetration (1/s^2)."""
        return 1.0 / (self.impedance * self.timeconst_s**2 * self.damping_ratio**2)

    @property
    def damping_per_kg(self) -> float:
        """``b``: the reference acceleration per m/s of approach (1/s)."""
        return 2.0 / (self.impedance * self.timeconst_s)

    def rest_penetration_m(self, normal_accel_mps2: float) -> float:
        """How far one contact sinks at rest under an acceleration ``normal_accel_mps2`` into the
        ground: ``(1 - d) a0 / (d k)``."""
        d = self.impedance
        return (1 - d) * normal_accel_mps2 / (d * self.stiffness_per_kg)


BODY, PORT = 1, 2  # collision groups: frames, feet and payloads; docking interfaces


@dataclass(frozen=True)
class Shape:
    """One collision shape of a body: a sphere (``size_m = (radius,)``), a box (half sizes,
    axis-aligned with the body) or a capsule (``size_m = (radius,)`` from ``position_m`` to
    ``to_m``); positions from the body's centre of mass, body axes. ``group``: `BODY` shapes
    touch the ground and every other body's shapes; `PORT` shapes (a docking interface's cone and
    faces) touch those too, and can be switched off by ``name`` while their funnel holds them."""

    kind: str
    size_m: tuple[float, ...]
    position_m: tuple[float, float, float]
    friction: float
    to_m: tuple[float, float, float] | None = None
    group: int = BODY
    name: str = ""

    def __post_init__(self) -> None:
        if self.kind not in ("sphere", "box", "capsule"):
            raise ValueError(f"shape kind must be sphere, box or capsule, got {self.kind!r}")
        if len(self.size_m) != (3 if self.kind == "box" else 1):
            raise ValueError(f"{self.kind} size {self.size_m}: wrong number of sizes")
        if (self.kind == "capsule") != (self.to_m is not None):
            raise ValueError("a capsule, and only a capsule, has an end (to_m)")


@dataclass(frozen=True)
class RigidBody:
    """A body as MuJoCo sees it. ``rotates``: a rigid body (free joint, state ``[p, q, v, w]``);
    otherwise a point mass (three slides: a cable payload, whose attitude nobody tracks)."""

    name: str
    mass_kg: float
    inertia_kgm2: np.ndarray  # (3, 3) about the centre of mass, body axes
    shapes: tuple[Shape, ...]
    rotates: bool = True


def _inertia_attr(inertia: np.ndarray) -> str:
    """MuJoCo's ``fullinertia``. A flat body's principal moments meet the triangle inequality
    with equality (``A + B = C``), which rounding can break and MuJoCo refuses: its moments are
    raised by a part in 10^9 of the largest, far below what any test resolves."""
    i = np.asarray(inertia, dtype=float)
    i = i + np.eye(3) * 1e-9 * float(np.abs(i).max())
    return " ".join(f"{v:.12g}" for v in (i[0, 0], i[1, 1], i[2, 2], i[0, 1], i[0, 2], i[1, 2]))


def _model_xml(bodies: Sequence[RigidBody], s: ContactSettings, dt_s: float,
               gravity_mps2: float, between_bodies: bool) -> str:
    d = s.impedance
    solref = f'solref="{s.timeconst_s:.9g} {s.damping_ratio:.9g}"'
    solimp = f'solimp="{d:.9g} {d:.9g} 0.001 0.5 2"'
    parts = [f'<mujoco model="contacts"><option timestep="{dt_s:.9g}" '
             f'gravity="0 0 {gravity_mps2:.9g}" cone="elliptic" integrator="Euler"/>',
             '<worldbody>',
             # the ground: a plane whose normal points up (-z, NED), friction left to the bodies
             # (MuJoCo takes the larger of the two coefficients)
             f'<geom name="ground" type="plane" size="0 0 1" quat="0 1 0 0" friction="0 0 0" '
             f'{solref} {solimp}/>']
    for b in bodies:
        parts.append(f'<body name="{b.name}">')
        if b.rotates:
            parts.append('<freejoint/>')
            parts.append(f'<inertial pos="0 0 0" mass="{b.mass_kg:.12g}" '
                         f'fullinertia="{_inertia_attr(b.inertia_kgm2)}"/>')
        else:
            for axis in ("1 0 0", "0 1 0", "0 0 1"):
                parts.append(f'<joint type="slide" axis="{axis}"/>')
            tiny = 1e-6 * b.mass_kg
            parts.append(f'<inertial pos="0 0 0" mass="{b.mass_kg:.12g}" '
                         f'diaginertia="{tiny:.6g} {tiny:.6g} {tiny:.6g}"/>')
        for shape in b.shapes:
            size = " ".join(f"{v:.9g}" for v in shape.size_m)
            if shape.to_m is None:
                where = 'pos="' + " ".join(f"{v:.12g}" for v in shape.position_m) + '"'
            else:
                where = 'fromto="' + " ".join(f"{v:.12g}" for v in (*shape.position_m,
                                                                      *shape.to_m)) + '"'
            name = f'name="{shape.name}" ' if shape.name else ""
            # BODY: contype 1, conaffinity 1; PORT: contype 2, conaffinity 3 (touches both)
            mask = 'contype="1" conaffinity="1"' if shape.group == BODY else \
                'contype="2" conaffinity="3"'
            parts.append(f'<geom {name}type="{shape.kind}" size="{size}" {where} {mask} '
                         f'friction="{shape.friction:.9g} 0 0" condim="3" mass="0" '
                         f'{solref} {solimp}/>')
        parts.append('</body>')
    parts.append('</worldbody>')
    if not between_bodies and len(bodies) > 1:
        parts.append('<contact>')
        parts += [f'<exclude body1="{a.name}" body2="{b.name}"/>'
                  for i, a in enumerate(bodies) for b in bodies[i + 1:]]
        parts.append('</contact>')
    parts.append('</mujoco>')
    return "\n".join(parts)


class RigidWorld:
    """A set of bodies stepped together by MuJoCo.

    ``step(states, applied, held)`` takes every body's state (a rigid body's ``[p, q, v, w]``, 13
    numbers, ``w`` in body axes; a point mass's ``[p, v]`` in the first 6), the world force at its
    centre of mass and world torque about it that act besides contact and gravity (held over the
    step) and whether it is held in place; it writes the states one step later into ``states``.
    ``between_bodies``: the bodies touch each other too (else only the ground: an assembly and
    its own payload).
    """

    def __init__(self, bodies: Sequence[RigidBody], settings: ContactSettings, dt_s: float,
                 gravity_mps2: float, between_bodies: bool = False) -> None:
        if not bodies:
            raise ValueError("a world needs at least one body")
        if not settings.timeconst_s >= 2 * dt_s:  # MuJoCo would raise it silently
            raise ValueError(f"contact timeconst_s {settings.timeconst_s} must be at least two "
                             f"steps ({2 * dt_s} s)")
        self.bodies = tuple(bodies)
        self.settings = settings
        self.model = mujoco.MjModel.from_xml_string(
            _model_xml(self.bodies, settings, dt_s, gravity_mps2, between_bodies))
        self.between_bodies = between_bodies
        self.data = mujoco.MjData(self.model)
        n = len(self.bodies)
        # where each body's state goes in MuJoCo's and comes from in ours (a (n, 13) array,
        # flattened): a free joint's [p, q] and [v, w], or three slides' p and v
        pos_dst, pos_src, vel_dst, vel_src, lin = [], [], [], [], []
        for j, body in enumerate(self.bodies):
            jnt = self.model.body_jntadr[j + 1]
            qa, va = int(self.model.jnt_qposadr[jnt]), int(self.model.jnt_dofadr[jnt])
            npos, nvel = (7, 6) if body.rotates else (3, 3)
            pos_dst += range(qa, qa + npos)
            pos_src += range(13 * j, 13 * j + npos)
            vel_dst += range(va, va + nvel)
            vel_src += range(13 * j + npos, 13 * j + npos + nvel)
            lin += range(va, va + 3)
        self._pos = (np.array(pos_dst), np.array(pos_src))
        self._vel = (np.array(vel_dst), np.array(vel_src))
        self._lin = np.array(lin)
        self._points = [j for j, b in enumerate(self.bodies) if not b.rotates]
        self._gravity = np.array([0.0, 0.0, gravity_mps2])
        self.specific_force = np.zeros((n, 3))
        # MuJoCo's arrays, fetched once (each fetch through the bindings costs a microsecond)
        d = self.data
        self._arrays = (d.qpos, d.qvel, d.qacc, d.xfrc_applied[1:], d.xmat[1:].reshape(n, 3, 3))
        self.touching = False  # whether the last step found a contact

    def step(self, states: np.ndarray, applied: np.ndarray, held: Sequence[bool]) -> None:
        """One step; ``specific_force`` is then every body's acceleration less gravity at the
        step's start (contact included): in its own axes for a rigid body (what an IMU reads),
        world axes for a point mass; zero for a held body."""
        d = self.data
        qpos, qvel, qacc, xfrc, xmat = self._arrays
        flat = states.reshape(-1)  # a view: states is (n, 13) and contiguous
        (pos_dst, pos_src), (vel_dst, vel_src) = self._pos, self._vel
        held_before = [states[j].copy() for j, h in enumerate(held) if h] if any(held) else None
        qpos[pos_dst] = flat[pos_src]
        qvel[vel_dst] = flat[vel_src]
        xfrc[:] = applied
        mujoco.mj_step(self.model, d)
        self.touching = d.ncon > 0
        flat[pos_src] = qpos[pos_dst]
        flat[vel_src] = qvel[vel_dst]
        accel = qacc[self._lin].reshape(-1, 3) - self._gravity
        # a rigid body's in its own axes: MuJoCo's frames are still the step's start's (it
        # integrates the positions only)
        np.einsum("nji,nj->ni", xmat, accel, out=self.specific_force)
        if self._points:
            self.specific_force[self._points] = accel[self._points]
        if held_before is not None:
            for j in (j for j, h in enumerate(held) if h):
                states[j] = held_before.pop(0)
                self.specific_force[j] = 0.0

    def geom(self, name: str) -> int:
        """A named shape's index in MuJoCo's model."""
        gid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, name)
        if gid < 0:
            raise KeyError(f"no shape named {name!r}")
        return int(gid)

    def switch(self, geoms: Sequence[int], on: bool) -> None:
        """Let shapes touch (``on``) or pass through everything (their funnel holds them)."""
        for g in geoms:
            self.model.geom_contype[g] = 2 if on else 0
            self.model.geom_conaffinity[g] = 3 if on else 0

    def normal_force_n(self, geoms: Sequence[int]) -> float:
        """The normal force of the last step's contacts that involve any of ``geoms`` (N)."""
        d, total, wrench = self.data, 0.0, np.zeros(6)
        for i in range(d.ncon):
            c = d.contact[i]
            if c.geom1 in geoms or c.geom2 in geoms:
                mujoco.mj_contactForce(self.model, d, i, wrench)
                total += float(wrench[0])
        return total
