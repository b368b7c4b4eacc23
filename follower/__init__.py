"""Follower process, one per unit: forwards the leader's motor commands to its vehicle.

Unfinished: the process arrives with the leader/follower issue; today this package only reserves
its place in the layout.
"""
