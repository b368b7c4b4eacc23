"""What the system is: configurations and unit presets, the assembly's geometry and effectiveness
``G_M``, the virtual-quadrotor abstraction, the controller's rigid-body dynamics, docking
topology, the thrust curve and the one home of quaternion algebra.

Bottom layer: imports no other part of `flightstack`.
"""
