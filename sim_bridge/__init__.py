"""Simulator standing in for PX4 SITL: rigid-body physics of the docked assembly behind one
MAVLink endpoint per unit.

Unfinished: the physics and endpoints arrive with the sim_bridge issue; today this package only
reserves its place in the layout.
"""
