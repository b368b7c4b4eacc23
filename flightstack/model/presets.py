"""Unit presets: default physical parameters of the quadrotor units a MARS is built from.

Rotor positions are in the unit's FRD frame, PX4 Quad-X order: motor 1 front-right, 2 rear-left,
3 front-left, 4 rear-right.
"""

from __future__ import annotations

import math

# Paper's hardware unit: 1.55 kg, 380 mm motor-to-motor diagonal (wheelbase), so each rotor sits at
# 0.38 / (2 sqrt 2) = 0.1344 m along x and y. The two-unit MARS measures 1.2 m x 0.57 m, i.e. a
# unit footprint of about 0.6 m with its docking interfaces. Inertia: a 1.5 kg class quadrotor with
# this wheelbase (same order as PX4's Iris, scaled by mass). f_max gives a unit thrust-to-weight
# ratio of 2.1 (typical 10-inch props on 2300 KV-class motors); c_z = 0.016 m is the usual
# drag-to-thrust ratio of such props.
# Rotor and ESC (realistic plant): 10-inch props on ~900 KV motors at 4S reach about 10,000 rpm
# under load, w_max = 1050 rad/s (k_f = 8 / 1050^2 = 7.3e-6 N s^2); spin-up 20 ms and spin-down
# 40 ms (their mean is motor_tau); PX4's THR_MDL_FAC documentation puts such ESCs near 0.5. Rotor
# drag coefficient and rotor radius as PX4's Gazebo Iris (same prop size); parasitic drag of one
# unit 0.5 rho C_d A with C_d = 1, A = 0.04 m^2.
HARDWARE: dict[str, object] = {
    "mass": 1.55,
    "inertia": [0.029, 0.029, 0.055],
    "size": 0.6,
    "rotor_offset": round(0.38 / (2.0 * math.sqrt(2.0)), 4),
    "f_min": 0.0,
    "f_max": 8.0,
    "c_z": 0.016,
    "motor_tau": 0.03,
    "thr_mdl_fac": 0.5,
    "rotor_speed_max": 1050.0,
    "motor_tau_up": 0.02,
    "motor_tau_down": 0.04,
    "rotor_radius": 0.127,
    "rotor_drag": 8.06428e-05,
    "body_drag": 0.024,
}

# PX4's Gazebo Iris (the unit of the paper's simulations): mass 1.5 kg and inertia
# (0.029125, 0.029125, 0.055225) kg m^2 from its model file; rotors at x = +-0.13 m with
# y = +-0.22 m in front and +-0.20 m behind; maximum thrust per rotor
# motorConstant * maxRotVelocity^2 = 5.84e-6 * 1100^2 = 7.07 N; momentConstant 0.06 m; motor time
# constants 0.0125 s (up) and 0.025 s (down), taken by the controller as one lag of 0.02 s;
# maxRotVelocity 1100 rad/s; rotorDragCoefficient 8.06428e-05; 10-inch props (radius 0.127 m).
# Gazebo sets the rotor speed in proportion to the command, so thrust ~ u^2: THR_MDL_FAC = 1.
# Parasitic drag as the hardware unit (the Gazebo model has none). The paper gives the unit's side
# as 0.65 m.
IRIS: dict[str, object] = {
    "mass": 1.5,
    "inertia": [0.029125, 0.029125, 0.055225],
    "size": 0.65,
    "rotors": [[0.13, 0.22], [-0.13, -0.20], [0.13, -0.22], [-0.13, 0.20]],
    "f_min": 0.0,
    "f_max": 7.07,
    "c_z": 0.06,
    "motor_tau": 0.02,
    "thr_mdl_fac": 1.0,
    "rotor_speed_max": 1100.0,
    "motor_tau_up": 0.0125,
    "motor_tau_down": 0.025,
    "rotor_radius": 0.127,
    "rotor_drag": 8.06428e-05,
    "body_drag": 0.024,
}

PRESETS: dict[str, dict[str, object]] = {"hardware": HARDWARE, "iris": IRIS}
