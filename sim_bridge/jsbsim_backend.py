"""JSBSim physics backend: the same assembly as a JSBSim model, built at run time.

Mass and inertia come from the geometry; each rotor is an external force along body -z at its
position and an external yaw moment, both driven by properties; the landing gear are JSBSim
ground contacts. JSBSim's structural frame has x aft, y right, z up (inches), its body frame is
FRD like ours, and its products of inertia are positive integrals (``ixy = +int x y dm``), the
opposite sign of our inertia matrix entries. Rotor lag and clamping run here in Python so that
both backends share the rotor model and differ only in the rigid-body and contact integration.

Cable payloads are not modelled by this backend.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import numpy as np

from flightstack.control.failsafe import hover_share_n
from flightstack.model.config import GRAVITY_MPS2, MarsConfig
from flightstack.model.geometry import geometry
from flightstack.model.rotations import quat_from_euler, rotation_matrix
from flightstack.model.thrust_curve import command_to_force, force_to_command
from sim_bridge.physics import PhysicsParams, RotorFault, Wind, points_of_body

M_TO_FT = 1.0 / 0.3048
M_TO_IN = 1.0 / 0.0254
N_TO_LBF = 1.0 / 4.4482216152605
KG_TO_LB = 1.0 / 0.45359237
KGM2_TO_SLUGFT2 = 1.0 / 1.3558179483314004
NM_TO_LBFFT = N_TO_LBF * M_TO_FT


def _xyz(v: np.ndarray) -> str:
    return f"<x>{v[0]:.9f}</x><y>{v[1]:.9f}</y><z>{v[2]:.9f}</z>"


class JSBSimPhysics:
    """Drop-in alternative to `AssemblyPhysics` (same interface used by the server and tests)."""

    def __init__(self, cfg: MarsConfig, params: PhysicsParams | None = None,
                 wind: Wind | None = None, faults: tuple[RotorFault, ...] = ()) -> None:
        import jsbsim

        if cfg.payload is not None and cfg.payload.kind != "rigid":
            raise ValueError("the JSBSim backend does not model cable payloads")
        self.cfg = cfg
        self.params = params or PhysicsParams()
        self.wind = wind or Wind()
        self.faults = tuple(faults)
        geo = geometry(cfg)
        self.geometry = geo
        self.n_rotors = geo.n_rotors
        self.f_min = geo.f_min_n.copy()
        self.f_max = geo.f_max_n.copy()
        # every unit's centre (rotor plane) from the centroid, body frame
        self._unit_offsets_m = np.array([[u.position_m[0], u.position_m[1], 0.0]
                                         for u in cfg.units]) - geo.centroid_m
        self.rotor_body_m = np.column_stack(
            [geo.rotor_xy_m - geo.centroid_m[:2], np.full(self.n_rotors, -geo.centroid_m[2])])
        self._tmp = Path(tempfile.mkdtemp(prefix="mars-jsbsim-"))
        (self._tmp / "aircraft" / "mars").mkdir(parents=True)
        (self._tmp / "aircraft" / "mars" / "mars.xml").write_text(self._model_xml())
        jsbsim.FGJSBBase().debug_lvl = 0  # no banner on stdout
        self.fdm = jsbsim.FGFDMExec(str(self._tmp), None)
        self.fdm.set_debug_level(0)
        if not self.fdm.load_model("mars"):
            raise RuntimeError("JSBSim could not load the generated model")
        self.fdm.set_dt(self.params.dt_s)
        self.commands = np.zeros(self.n_rotors)
        self.forces = self.f_min.copy()
        self.specific_force_body = np.array([0.0, 0.0, -GRAVITY_MPS2])
        self.t_s = 0.0
        self.reset()

    def __del__(self) -> None:
        shutil.rmtree(getattr(self, "_tmp", ""), ignore_errors=True)

    # -- model ----------------------------------------------------------------------------------

    def _struct(self, body_m: np.ndarray) -> np.ndarray:
        """Body FRD metres from the CG to JSBSim structural inches (x aft, y right, z up)."""
        return np.array([-body_m[0], body_m[1], -body_m[2]]) * M_TO_IN

    def _model_xml(self) -> str:
        geo, prm = self.geometry, self.params
        i = geo.inertia_kgm2 * KGM2_TO_SLUGFT2
        rotors = []
        for k, r in enumerate(self.rotor_body_m):
            loc = _xyz(self._struct(r))
            rotors.append(
                f'<force name="rotor{k}" frame="BODY" unit="LBS"><location unit="IN">{loc}'
                f"</location><direction><x>0</x><y>0</y><z>-1</z></direction></force>"
                f'<moment name="yaw{k}" frame="BODY" unit="LBSFT">'
                f"<direction><x>0</x><y>0</y><z>1</z></direction></moment>")
        h = self.cfg.unit.size_m / 2 * prm.gear_inset
        k_c = geo.mass_kg * prm.contact_omega_rps**2 / (4 * self.cfg.n_units)
        c_c = 2 * prm.contact_damping_ratio * geo.mass_kg * prm.contact_omega_rps / (
            4 * self.cfg.n_units)
        contacts = []
        for u in self.cfg.units:
            for sx in (-1, 1):
                for sy in (-1, 1):
                    p = np.array([u.position_m[0] + sx * h, u.position_m[1] + sy * h,
                                  prm.gear_height_m]) - geo.centroid_m
                    contacts.append(
                        f'<contact type="BOGEY" name="gear{len(contacts)}">'
                        f'<location unit="IN">{_xyz(self._struct(p))}</location>'
                        f"<static_friction>{prm.ground_friction}</static_friction>"
                        f"<dynamic_friction>{prm.ground_friction}</dynamic_friction>"
                        f"<rolling_friction>{prm.ground_friction}</rolling_friction>"
                        f'<spring_coeff unit="LBS/FT">{k_c * N_TO_LBF / M_TO_FT:.6f}'
                        f'</spring_coeff><damping_coeff unit="LBS/FT/SEC">'
                        f"{c_c * N_TO_LBF / M_TO_FT:.6f}</damping_coeff>"
                        "<max_steer unit=\"DEG\">0</max_steer><brake_group>NONE</brake_group>"
                        "<retractable>0</retractable></contact>")
        zero = "<x>0</x><y>0</y><z>0</z>"
        return f"""<?xml version="1.0"?>
<fdm_config name="mars" version="2.0" release="ALPHA">
  <fileheader><author>mars flight stack</author><description>{self.cfg.name}</description>
  </fileheader>
  <metrics>
    <wingarea unit="FT2">1</wingarea><wingspan unit="FT">1</wingspan><chord unit="FT">1</chord>
    <htailarea unit="FT2">0</htailarea><htailarm unit="FT">0</htailarm>
    <vtailarea unit="FT2">0</vtailarea><vtailarm unit="FT">0</vtailarm>
    <location name="AERORP" unit="IN">{zero}</location>
    <location name="EYEPOINT" unit="IN">{zero}</location>
    <location name="VRP" unit="IN">{zero}</location>
  </metrics>
  <mass_balance>
    <ixx unit="SLUG*FT2">{i[0, 0]:.9f}</ixx><iyy unit="SLUG*FT2">{i[1, 1]:.9f}</iyy>
    <izz unit="SLUG*FT2">{i[2, 2]:.9f}</izz>
    <ixy unit="SLUG*FT2">{-i[0, 1]:.9f}</ixy><ixz unit="SLUG*FT2">{-i[0, 2]:.9f}</ixz>
    <iyz unit="SLUG*FT2">{-i[1, 2]:.9f}</iyz>
    <emptywt unit="LBS">{geo.mass_kg * KG_TO_LB:.9f}</emptywt>
    <location name="CG" unit="IN">{zero}</location>
  </mass_balance>
  <ground_reactions>{"".join(contacts)}</ground_reactions>
  <external_reactions>{"".join(rotors)}</external_reactions>
  <propulsion/>
  <flight_control name="none"/>
  <aerodynamics>
    <axis name="DRAG"/><axis name="SIDE"/><axis name="LIFT"/>
    <axis name="ROLL"/><axis name="PITCH"/><axis name="YAW"/>
  </aerodynamics>
</fdm_config>
"""

    # -- state ----------------------------------------------------------------------------------

    def reset(self, position_ned_m: tuple[float, float, float] | None = None, yaw_rad: float = 0.0,
              rotor_forces_n: np.ndarray | None = None, t_s: float = 0.0) -> None:
        fdm, prm = self.fdm, self.params
        if position_ned_m is None:
            lowest = self.params.gear_height_m - self.geometry.centroid_m[2]
            position_ned_m = (0.0, 0.0, -lowest)
        fdm["ic/lat-geod-deg"] = 0.0
        fdm["ic/long-gc-deg"] = 0.0
        fdm["ic/terrain-elevation-ft"] = 0.0
        fdm["ic/h-agl-ft"] = -position_ned_m[2] * M_TO_FT
        for name in ("ic/u-fps", "ic/v-fps", "ic/w-fps", "ic/p-rad_sec", "ic/q-rad_sec",
                     "ic/r-rad_sec", "ic/phi-rad", "ic/theta-rad"):
            fdm[name] = 0.0
        fdm["ic/psi-true-rad"] = yaw_rad
        fdm.run_ic()
        # local NED at latitude 0, longitude 0: north = ECEF z, east = ECEF y, down = -ECEF x
        self._ecef0 = self._ecef()
        self._ned0 = np.asarray(position_ned_m, dtype=float)
        forces = self.f_min if rotor_forces_n is None else np.asarray(rotor_forces_n, float)
        self.forces = np.clip(forces, self.f_min, self.f_max)
        self.commands = np.zeros(self.n_rotors)
        self.t_s = t_s
        self._apply_forces()
        del prm

    def set_commands(self, u: np.ndarray) -> None:
        self.commands = np.clip(np.asarray(u, dtype=float), 0.0, 1.0)

    def command_forces(self) -> np.ndarray:
        u = self.commands.copy()
        for f in self.faults:
            if self.t_s >= f.time_s:
                u[4 * f.unit + f.motor - 1] = f.command
        return command_to_force(u, self.f_min, self.f_max, self.cfg.unit.thr_mdl_fac)

    def _apply_forces(self) -> None:
        geo = self.geometry
        for k, f in enumerate(self.forces):
            self.fdm[f"external_reactions/rotor{k}/magnitude"] = f * N_TO_LBF
            # reaction torque about +z (down) of a counter-clockwise rotor is +c_z f
            self.fdm[f"external_reactions/yaw{k}/magnitude-lbsft"] = (
                geo.spin[k] * geo.c_z_m[k] * f * NM_TO_LBFFT)

    def step(self, hold_body: bool = False) -> None:
        if hold_body:
            raise NotImplementedError("the JSBSim backend cannot hold the body fixed")
        tau = self.cfg.unit.motor_tau_s
        target = self.command_forces()
        dt = self.params.dt_s
        # the same first-order lag as the built-in model, integrated exactly over the step,
        # applied at the step's midpoint value
        if tau > 0:
            alpha = np.exp(-dt / tau)
            mid = target + (self.forces - target) * np.exp(-dt / (2 * tau))
            self.forces = target + (self.forces - target) * alpha
        else:
            mid = self.forces = target
        saved = self.forces
        self.forces = mid
        self._apply_forces()
        self.forces = saved
        self.fdm.run()
        self.t_s += dt
        accel_ned = np.array([self.fdm["accelerations/a-pilot-x-ft_sec2"],
                              self.fdm["accelerations/a-pilot-y-ft_sec2"],
                              self.fdm["accelerations/a-pilot-z-ft_sec2"]]) / M_TO_FT
        self.specific_force_body = accel_ned

    def advance(self, duration_s: float) -> None:
        for _ in range(round(duration_s / self.params.dt_s)):
            self.step()

    def _ecef(self) -> np.ndarray:
        f = self.fdm
        return np.array([f["position/ecef-x-ft"], f["position/ecef-y-ft"],
                         f["position/ecef-z-ft"]]) / M_TO_FT

    @property
    def position(self) -> np.ndarray:
        d = self._ecef() - self._ecef0
        return self._ned0 + np.array([d[2], d[1], -d[0]])

    @property
    def quaternion(self) -> np.ndarray:
        f = self.fdm
        return quat_from_euler(f["attitude/phi-rad"], f["attitude/theta-rad"],
                               f["attitude/psi-rad"])

    @property
    def velocity(self) -> np.ndarray:
        f = self.fdm
        return np.array([f["velocities/v-north-fps"], f["velocities/v-east-fps"],
                         f["velocities/v-down-fps"]]) / M_TO_FT

    @property
    def rates(self) -> np.ndarray:
        f = self.fdm
        return np.array([f["velocities/p-rad_sec"], f["velocities/q-rad_sec"],
                         f["velocities/r-rad_sec"]])

    @property
    def rotor_forces(self) -> np.ndarray:
        return self.forces.copy()

    @property
    def state(self) -> np.ndarray:
        return np.concatenate([self.position, self.quaternion, self.velocity, self.rates,
                               self.forces])

    def body_state(self) -> np.ndarray:
        """``[p, q, v, w]`` of the centroid (this backend models the ideal plant only)."""
        return self.state[:13]

    @property
    def unit_states(self) -> np.ndarray:
        """(n_units, 13) ``[p, q, v, w]`` of every unit's centre (rotor plane)."""
        return points_of_body(self.body_state(), self.body_to_world(), self._unit_offsets_m)

    @property
    def gravity_mps2(self) -> float:
        return float(self.fdm["accelerations/gravity-ft_sec2"]) / M_TO_FT

    def hover_commands(self) -> np.ndarray:
        return force_to_command(hover_share_n(self.cfg), self.f_min, self.f_max,
                                self.cfg.unit.thr_mdl_fac)

    def body_to_world(self) -> np.ndarray:
        return rotation_matrix(self.quaternion)
