"""A simulated unit's battery: a LiPo pack whose voltage sags with the current its rotors draw.

The rotors' shaft power is torque times speed, the torque the rotor's drag torque (``c_z``
times its thrust); the electrical power is that over the motors' and ESCs' efficiency. The pack
is an open-circuit voltage falling linearly with the charge used, behind an internal
resistance: at power ``P`` the terminal voltage ``V`` solves ``V = E - R P / V``, so the current
is ``P / V`` and grows as the voltage sags. The pack's figures are inputs of this model (a
typical 4S pack for a unit of this size), not measured on the paper's units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class BatteryModel:
    """The pack (inputs, not measurements): cells in series, capacity, resistance, the
    open-circuit voltage per cell full and empty, and the drive's efficiency."""

    cells: int = 4
    capacity_mah: float = 5000.0
    resistance_ohm: float = 0.06  # the pack's, 15 mOhm a cell
    cell_full_v: float = 4.2
    cell_empty_v: float = 3.5
    drive_efficiency: float = 0.8  # motor and ESC: shaft power over electrical power


class Battery:
    """One unit's pack, drawn on by `draw` (the rotors' shaft power over a time step)."""

    def __init__(self, model: BatteryModel | None = None) -> None:
        self.m = model or BatteryModel()
        self.used_mah = 0.0
        self.current_a = 0.0
        self.voltage_v = self.open_circuit_v

    @property
    def remaining(self) -> float:
        """The charge left, a fraction of the capacity."""
        return max(0.0, 1.0 - self.used_mah / self.m.capacity_mah)

    @property
    def open_circuit_v(self) -> float:
        m = self.m
        return m.cells * (m.cell_empty_v + (m.cell_full_v - m.cell_empty_v) * self.remaining)

    def draw(self, shaft_power_w: float, dt_s: float) -> None:
        """The rotors' shaft power for ``dt_s``: the current, the sagged voltage and the charge
        used. More than the pack can give (``E^2 < 4 R P``) is capped at its maximum power."""
        m = self.m
        p = max(0.0, shaft_power_w) / m.drive_efficiency
        e = self.open_circuit_v
        disc = max(0.0, e * e - 4.0 * m.resistance_ohm * p)
        self.voltage_v = 0.5 * (e + math.sqrt(disc))
        self.current_a = p / self.voltage_v if self.voltage_v > 0 else 0.0
        self.used_mah += self.current_a * dt_s / 3.6


def shaft_power_w(forces_n, speeds_rps, c_z_m: float) -> float:
    """The rotors' shaft power: each one's drag torque (``c_z`` times its thrust) times its
    speed."""
    return float(sum(abs(c_z_m * f * w) for f, w in zip(forces_n, speeds_rps, strict=True)))
