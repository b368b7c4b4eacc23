"""Flight controllers behind one interface: ``update(t, x, trajectory) -> wrench`` (assembly frame).

``x`` is the assembly state ``[p, q, v, w]`` (NED, FRD body rates); the wrench is
``[F, Mx, My, Mz]`` about the centroid in assembly axes, ready for allocation.

* `APCController`: the paper's APC on the virtual quadrotor. The virtual frame is yawed by
  ``theta_z*``; states and references go in through `VirtualQuadrotor`'s rotation and the wrench
  comes back through it (one place for the transformation).
* `PIDController`: the ModQuad-style baseline: a simplified near-hover model with cascaded PID
  (position -> attitude -> rate), small-angle tilt commands and the assembly inertia.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flightstack.control.actuators import ActuatorModel
from flightstack.control.apc import APC, IMPLEMENTATIONS, APCSettings, virtual_to_assembly
from flightstack.control.apc_reference import ReferenceAPC
from flightstack.mission.trajectories import ReferenceTable, Trajectory
from flightstack.model.abstraction import VirtualQuadrotor
from flightstack.model.config import GRAVITY_MPS2
from flightstack.model.dynamics import NX, NXB, ModelParams
from flightstack.model.rotations import euler_from_quat, quat_from_yaw, quat_multiply


def model_params(vq: VirtualQuadrotor, motor_tau_s: float = 0.0,
                 gravity: float = GRAVITY_MPS2) -> ModelParams:
    return ModelParams(vq.mass_kg, vq.inertia_virtual_kgm2, vq.G_V, vq.f_rotor_min_n,
                       vq.f_rotor_max_n, gravity, motor_tau_s)


@dataclass(frozen=True)
class Disturbance:
    """Estimated external force (world, N) and torque (assembly body, N m)."""

    force_n: np.ndarray
    torque_nm: np.ndarray


class APCController:
    """APC on the virtual quadrotor of an assembly: the assembly's state, reference and wrench
    go through the virtual frame inside the solver's `control` step (one place for the frame
    change)."""

    name = "apc"

    def __init__(self, vq: VirtualQuadrotor, settings: APCSettings | None = None,
                 motor_tau_s: float = 0.0) -> None:
        self.vq = vq
        self.settings = settings or APCSettings()
        self.motor_tau_s = motor_tau_s
        self.params = model_params(vq, motor_tau_s)
        self.apc = make_apc(self.params, self.settings)
        self.apc.set_frame(vq.theta_z_rad)
        self.apc.set_fixed_wrench(vq.fixed_wrench)
        self._rz = vq.rotation
        self._rz_t = np.ascontiguousarray(vq.rotation.T)
        self._table: ReferenceTable | None = None
        self._no_pending = np.zeros((0, 4))
        self.last_forces_v = np.full(4, vq.mass_kg * GRAVITY_MPS2 / 4)

    def set_virtual_quadrotor(self, vq: VirtualQuadrotor) -> None:
        """A new abstraction (docking, payload, failure) without rebuilding the solver. The
        solver's iterate (its virtual rotor forces and inputs) and the last command, which the
        input-change costs start from, are carried over as the same wrenches in the new virtual
        rotors: a rotor failure can turn the virtual frame by tens of degrees and change `G_V`,
        and the old forces read in the new rotors would be another wrench (a roll demand
        turned into a pitch one) for the horizon's first steps. Pinned rotors' wrenches
        (`VirtualQuadrotor.fixed_wrench`) are part of the wrench carried over: the old forces'
        wrench with the old pinned part is the new forces' with the new."""
        before = virtual_to_assembly(self.params.G_V, self.vq.theta_z_rad)
        fixed_before = self.vq.fixed_wrench
        self.vq = vq
        self.params = model_params(vq, self.motor_tau_s)
        self.apc.set_params(self.params)
        self.apc.set_frame(vq.theta_z_rad)
        self.apc.set_fixed_wrench(vq.fixed_wrench)
        self._rz = vq.rotation
        self._rz_t[:] = vq.rotation.T  # in place: the compiled step reads it there
        after = virtual_to_assembly(self.params.G_V, vq.theta_z_rad)
        remap = np.linalg.solve(after, before)
        shift = np.linalg.solve(after, fixed_before - vq.fixed_wrench)

        def carried(f_v: np.ndarray) -> np.ndarray:
            return remap @ f_v + (shift[:, None] if f_v.ndim == 2 else shift)

        xs = self.apc.xs.copy()
        xs[NXB:NX] = carried(xs[NXB:NX])
        self.apc.set_warm_start(xs, carried(self.apc.us), carried(self.apc.last_forces))
        self.last_forces_v = carried(self.last_forces_v)

    def take_over(self, wrench: np.ndarray) -> None:
        """The controller takes over from a wrench flown without it (the take-off ramp on the
        gear): its last command and its iterate's rotor forces become that wrench's virtual
        rotor forces, so that the input-change costs start from what the rotors do, not from
        the idle the solver was warmed up on."""
        f_v = np.linalg.solve(virtual_to_assembly(self.params.G_V, self.vq.theta_z_rad),
                              np.asarray(wrench, dtype=float) - self.vq.fixed_wrench)
        xs = self.apc.xs.copy()
        xs[NXB:NX] = f_v[:, None]
        self.apc.set_warm_start(xs, np.repeat(f_v[:, None], self.apc.us.shape[1], axis=1), f_v)
        self.last_forces_v = f_v

    def prepare(self, traj: Trajectory, table: ReferenceTable | None = None) -> None:
        """Sample the trajectory's reference before the loop starts (it takes a while)."""
        self._table = table if table is not None and table.traj is traj else ReferenceTable(
            traj, self.vq.mass_kg)

    def table_for(self, traj: Trajectory) -> ReferenceTable:
        """The reference table the controller samples for ``traj`` (built if it is not the one
        prepared)."""
        if self._table is None or self._table.traj is not traj:
            self.prepare(traj)
        assert self._table is not None
        return self._table

    def reference_at(self, traj: Trajectory, t_s: float) -> np.ndarray:
        """The reference state (13, assembly frame) of ``traj`` at ``t_s``, from the table the
        controller samples."""
        return self.table_for(traj).at_time(t_s)

    def to_virtual(self, x: np.ndarray) -> np.ndarray:
        """Assembly state to virtual-frame state (same point, body axes yawed by theta*)."""
        out = np.array(x, dtype=float)
        out[3:7] = quat_multiply(out[3:7], quat_from_yaw(self.vq.theta_z_rad))
        out[10:13] = self._rz_t @ out[10:13]
        return out

    def update(self, t: float, x: np.ndarray, traj: Trajectory,
               actuators: ActuatorModel | None = None,
               disturbance: Disturbance | None = None) -> np.ndarray:
        """The wrench (assembly frame) for state ``x`` at mission time ``t``: predicted over
        the commands still on their way (``actuators``; without it the rotors are taken to be
        at the last command and nothing pending), against the estimated ``disturbance``."""
        if disturbance is not None:
            self.apc.set_disturbance(disturbance.force_n, self._rz_t @ disturbance.torque_nm)
        table = self.table_for(traj)
        if actuators is None:
            wrench, f_v = self.apc.control(t, x, None, self._no_pending, table)
        else:
            wrench, f_v = self.apc.control(t, x, actuators.output, actuators.pending, table)
        self.last_forces_v = f_v
        return wrench


def make_apc(params: ModelParams, settings: APCSettings | None = None) -> APC | ReferenceAPC:
    """APC in the implementation ``settings.implementation`` names."""
    s = settings or APCSettings()
    if s.implementation == "compiled":
        return APC(params, s)
    if s.implementation == "reference":
        return ReferenceAPC(params, s)
    raise ValueError(f"unknown APC implementation {s.implementation!r} "
                     f"({' or '.join(IMPLEMENTATIONS)})")


@dataclass(frozen=True)
class PIDGains:
    """Cascaded PID gains (assembly frame), scaled to the assembly by mass and inertia.

    Tuned on the 1 and 2x1 assemblies for the 1 m/s circle (docs/control.md, Baselines): position
    loop bandwidth about 1.2 rad/s with damping 0.9, attitude 6 rad/s, rate 25 rad/s.
    """

    kp_pos: tuple[float, float, float] = (1.6, 1.6, 3.0)
    ki_pos: tuple[float, float, float] = (0.3, 0.3, 0.8)
    kd_pos: tuple[float, float, float] = (2.2, 2.2, 3.0)
    kp_att: tuple[float, float, float] = (6.0, 6.0, 3.0)
    kp_rate: tuple[float, float, float] = (25.0, 25.0, 10.0)
    ki_rate: tuple[float, float, float] = (5.0, 5.0, 2.0)
    max_tilt_rad: float = math.radians(35.0)
    integral_limit: float = 2.0


class PIDController:
    """ModQuad-style baseline: near-hover model, cascaded PID, no virtual yaw offset."""

    name = "pid"

    def __init__(self, vq: VirtualQuadrotor, gains: PIDGains | None = None,
                 dt_s: float = 0.002) -> None:
        self.vq = vq
        self.g = gains or PIDGains()
        self.dt = dt_s
        self.mass = vq.mass_kg
        self.inertia = np.diag(np.diag(vq.inertia_kgm2))  # near-hover model: principal only
        self._i_pos = np.zeros(3)
        self._i_rate = np.zeros(3)

    def take_over(self, wrench: np.ndarray) -> None:
        """From a wrench flown without it (the take-off ramp): the integrators start empty
        (what they held was learnt on the gear)."""
        del wrench
        self._i_pos[:] = 0.0
        self._i_rate[:] = 0.0

    def prepare(self, traj: Trajectory, table: ReferenceTable | None = None) -> None:
        """Nothing to precompute: the PID reads the flat outputs directly."""

    def update(self, t: float, x: np.ndarray, traj: Trajectory,
               actuators: ActuatorModel | None = None,
               disturbance: Disturbance | None = None) -> np.ndarray:
        """The integrators take care of offsets: the disturbance estimate is not used."""
        del actuators, disturbance
        g = self.g
        flat = traj.flat(t)
        p, q, v, w = x[0:3], x[3:7], x[7:10], x[10:13]
        e_p = flat.p - p
        e_v = flat.v - v
        self._i_pos = np.clip(self._i_pos + e_p * self.dt, -g.integral_limit, g.integral_limit)
        acc = flat.a + np.asarray(g.kp_pos) * e_p + np.asarray(g.kd_pos) * e_v \
            + np.asarray(g.ki_pos) * self._i_pos
        # near hover: thrust along -z, small-angle tilt from horizontal acceleration
        yaw_ref = flat.yaw
        cy, sy = math.cos(yaw_ref), math.sin(yaw_ref)
        ax_h = cy * acc[0] + sy * acc[1]
        ay_h = -sy * acc[0] + cy * acc[1]
        pitch_ref = float(np.clip(-ax_h / GRAVITY_MPS2, -g.max_tilt_rad, g.max_tilt_rad))
        roll_ref = float(np.clip(ay_h / GRAVITY_MPS2, -g.max_tilt_rad, g.max_tilt_rad))
        thrust = self.mass * (GRAVITY_MPS2 - acc[2])
        roll, pitch, yaw = euler_from_quat(q)
        yaw_err = math.atan2(math.sin(yaw_ref - yaw), math.cos(yaw_ref - yaw))
        e_att = np.array([roll_ref - roll, pitch_ref - pitch, yaw_err])
        rate_ref = np.asarray(g.kp_att) * e_att
        e_rate = rate_ref - w
        self._i_rate = np.clip(self._i_rate + e_rate * self.dt, -g.integral_limit,
                               g.integral_limit)
        torque = self.inertia @ (np.asarray(g.kp_rate) * e_rate
                                 + np.asarray(g.ki_rate) * self._i_rate)
        return np.array([max(0.0, thrust), *torque])
