"""Simulator standing in for PX4 SITL: rigid-body physics of the assembly (built-in or JSBSim),
one PX4-like MAVLink endpoint per unit, a motion-capture feed, real-time and lockstep clocks,
and the in-process closed loop that `mars run` and `mars experiment` fly.
"""
