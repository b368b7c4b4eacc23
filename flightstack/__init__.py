"""MARS flight stack core: configurations, geometry, virtual-quadrotor abstraction and control.

Everything in this package is pure: no sockets, no processes, no global state.
"""

__version__ = "0.1.0"
