"""What a unit's motors do when its commands stop: one definition of the failsafe thrust.

The simulated vehicle (PX4's offboard loss), the follower's watchdog and the leader's model of a
lost unit all use it, so the leader's allocation assumes what the unit really does.
"""

from __future__ import annotations

from flightstack.model.config import GRAVITY_MPS2, MarsConfig
from flightstack.model.thrust_curve import force_to_command

# what a unit's PX4 flies once its offboard signal is lost (COM_OBL_RC_ACT's values a lab flying
# without a radio uses): flown by the simulated vehicle, `sim_bridge.px4_autopilot`
OFFBOARD_LOSS_ACTIONS = ("land", "hold", "terminate")
FAILSAFE_THRUST_FRACTION = 0.9  # of the hover share, per motor: an open-loop descent
# after a rotor failure: land at once if hovering needs a rotor above this fraction of its top
# force (else the mission goes on)
LANDING_LOAD_LIMIT = 0.7


def hover_share_n(cfg: MarsConfig) -> float:
    """Rotor force (N) at which equal rotors carry everything lifted (payload included)."""
    return cfg.total_mass_kg * GRAVITY_MPS2 / (4 * cfg.n_units)


def failsafe_force_n(cfg: MarsConfig, fraction: float = FAILSAFE_THRUST_FRACTION) -> float:
    """Rotor force (N) every motor of a unit in failsafe produces."""
    return fraction * hover_share_n(cfg)


def pinned_rotors(cfg: MarsConfig, failed_n: dict[int, float], silent_units: list[int],
                  fraction: float = FAILSAFE_THRUST_FRACTION) -> dict[int, float]:
    """The rotors the allocation must take as fixed, and their forces (N): each failed rotor at
    the force its follower reports, every rotor of a silent unit at the failsafe thrust."""
    fixed = dict(failed_n)
    fs = failsafe_force_n(cfg, fraction)
    for unit in silent_units:
        fixed.update({4 * unit + k: fs for k in range(4)})
    return fixed


def failsafe_command(cfg: MarsConfig, fraction: float = FAILSAFE_THRUST_FRACTION) -> float:
    """The normalised motor command of the failsafe thrust, through the unit's thrust curve."""
    return float(force_to_command(failsafe_force_n(cfg, fraction), cfg.unit.f_min_n,
                                  cfg.unit.f_max_n, cfg.unit.thr_mdl_fac))
