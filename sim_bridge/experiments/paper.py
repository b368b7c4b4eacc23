"""The paper's simulation figures (MARS-Dragonfly, section "Simulation Evaluation")."""

from __future__ import annotations

# Equal-arm abstraction: maximum net torque at theta* over theta = 0 across its library.
YAW_GAIN_MAX_PCT = 15.94
YAW_GAIN_MEAN_PCT = 7.63

# Table "Trajectory Tracking Error": circle r = 1.5 m at 1 m/s, ten laps, configurations (a)-(e).
TRACKING_M = {"a": 0.0261, "b": 0.0364, "c": 0.0385, "d": 0.1264, "e": 0.1329}
TRACKING_MEAN_M = 0.0721

# Table "Tracking error (m) under different velocities, payload weights, and configurations":
# ours (APC) per configuration, speed (m/s) and payload (kg); ModQuad crashed in every cell
# ("*": takes off but crashes during tracking). 2x1-dragging at 2 m/s with 1.5 kg crashed too.
PAYLOAD_M = {
    "2x1": {1.0: (0.1349, 0.1599, 0.1327), 2.0: (0.2134, 0.2338, 0.2142)},
    "3x1": {1.0: (0.1960, 0.1111, 0.1436), 2.0: (0.1848, 0.1493, 0.1864)},
    "2x1 attached": {1.0: (0.1702, 0.1932, 0.1420), 2.0: (0.1579, 0.1660, 0.1492)},
    "2x1 dragging": {1.0: (0.1985, 0.2752, 0.4647), 2.0: (0.2837, 0.8447, 1.8791)},
    "3x1 dragging": {1.0: (0.1735, 0.2358, 0.3043), 2.0: (0.2430, 0.2744, 0.3708)},
}
PAYLOAD_CRASHED = {("2x1 dragging", 2.0, 1.5)}
PAYLOAD_AVG_M = {"2x1": 0.1815, "3x1": 0.1619, "2x1 attached": 0.1631, "2x1 dragging": 0.6577,
                 "3x1 dragging": 0.2670}
PAYLOAD_MASSES_KG = (0.5, 1.0, 1.5)

# Table "Tracking Error (m) under Different Ablation Settings" ("*": collisions or crashes).
ABLATION_M = {
    "pid_rule": {"tracking": 0.6661, "payload": 1.9003, "dragging": 1.0624, "average": 1.2096},
    "apc_rule": {"tracking": 0.1764, "payload": 0.7313, "dragging": 1.3434, "average": 0.7504},
    "apc_balanced": {"tracking": 0.0261, "payload": 0.2142, "dragging": 0.4647,
                     "average": 0.2350},
}
ABLATION_CRASHED = {("pid_rule", "payload"), ("pid_rule", "dragging"), ("apc_rule", "payload"),
                    ("apc_rule", "dragging")}

# Table "Comparison of Agile Transport": 4 m/s minimum-snap dash, 40 degree target pitch,
# suspended payloads on a 450 g rope; ModQuad not applicable.
AGILE = {0.5: {"xy_error_m": 0.2982, "max_height_error_m": 0.5294, "stable": True},
         1.0: {"xy_error_m": 0.3788, "max_height_error_m": 2.5023, "stable": False}}
ROPE_KG = 0.45

# The real-world table "Comparison of Agile Transport" (hardware 2x1, 1.2 m x 0.57 m): per task
# and payload (kg) the mean position error (m) and the mean attitude error (deg). Tracking: a
# 1.5 m circle at 2 m/s with a suspended payload; dragging: the same with the payload on the
# ground; sloshing: a 530 g sloshing load on a linear path; agile: the 40 deg dash.
REAL_TRANSPORT = {
    "tracking": {0.1: (0.0512, 2.00), 0.2: (0.0409, 2.23), 0.6: (0.0340, 1.77)},
    "dragging": {0.1: (0.0523, 2.46), 0.2: (0.0492, 2.51), 0.6: (0.1003, 2.54)},
    "sloshing": {0.53: (0.1700, 1.27)},
    "agile": {0.1: (0.0696, 0.85), 0.2: (0.0613, 0.27), 0.6: (0.1061, 1.26)},
}
# the sloshing run's attitude errors (deg): mean and max of |pitch| and |roll| error
REAL_SLOSH_DEG = {"pitch_mean": 1.74, "roll_mean": 0.79, "pitch_max": 4.61, "roll_max": 3.47}

# Allocation time at 50 units (qpOASES on a 2 GHz Jetson Orin).
ALLOCATION_50_UNITS_MS = 0.70
