"""Where to fly: obstacle maps, the assembly's footprint against them, collision-free plans
(OMPL's search, FCL's distances, minimum snap in position and yaw).

May import `model`, `wire`, `mission` and `magnets`.
"""
