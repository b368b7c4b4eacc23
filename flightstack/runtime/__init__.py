"""Plumbing shared by every process: exit codes, configuration, mission and key loading, the
arguments common to leader and followers, the real-time pacer on a handed-in clock and BLAS
thread limits.

May import every part of `flightstack` below it (`model` to `docking`); not `cli`.
"""
