"""How to fly: the state estimator, APC and the PID baseline, balanced and rule allocation, what
the rotors are believed to produce, the whole control step and its factory, a unit's own
descent and failsafe thrust, rotor-failure detection and in-flight reconfiguration.

May import `model`, `wire`, `mission` and `magnets`.
"""
