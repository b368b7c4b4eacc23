"""The docking interface's magnets: array geometry and the dipole field objective, the
multi-island genetic algorithm that arranges them, the exact magpylib check and the force map
the simulator flies, and one design run end to end.

May import `model`.
"""
