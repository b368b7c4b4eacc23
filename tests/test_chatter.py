"""The commands' chatter against closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightstack.control.chatter import chatter_text, command_chatter

pytestmark = pytest.mark.concurrent  # judges nothing on the wall clock


def test_a_sampled_sine_changes_by_its_slope_times_the_period() -> None:
    """f = A sin(w t) sampled every dt: a change is A w dt cos(w t) (to first order in w dt),
    so its RMS over whole cycles is A w dt / sqrt 2 and its largest is A w dt."""
    a, w, dt = 2.0, 2 * math.pi * 0.5, 0.002
    t = np.arange(0, 4.0 + dt / 2, dt)  # two whole cycles
    f = np.column_stack([a * np.sin(w * t), np.full_like(t, 3.0)])  # the second rotor: still
    c = command_chatter(f)
    slope = a * w * dt
    # both rotors in the RMS: half the changes are the still rotor's zeros
    assert c.rms_n == pytest.approx(slope / 2, rel=1e-4)
    assert c.jump_max_n == pytest.approx(slope, rel=1e-4)
    assert c.periods == len(t) - 1


def test_only_changes_inside_the_steady_part_count() -> None:
    f = np.array([[0.0], [5.0], [5.1], [5.3], [9.0]])
    steady = np.array([False, True, True, True, False])
    c = command_chatter(f, steady)
    # changes 5.0 -> 5.1 and 5.1 -> 5.3 only
    assert c.periods == 2
    assert c.jump_max_n == pytest.approx(0.2)
    assert c.rms_n == pytest.approx(math.sqrt((0.1**2 + 0.2**2) / 2))
    assert "0.200 N" in chatter_text(c.as_dict())


def test_no_change_to_count_is_said_so() -> None:
    c = command_chatter(np.zeros((1, 4)))
    assert c.periods == 0 and c.as_dict() == {"command_chatter_rms_n": None,
                                              "command_jump_max_n": None}
    assert chatter_text(c.as_dict()) == "no steady part to judge"
    with pytest.raises(ValueError, match="periods, rotors"):
        command_chatter(np.zeros(5))
