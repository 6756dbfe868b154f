"""Excitation counted as the rate loop sees it: stick snaps per axis and direction, and advice
that asks only for what the log lacks."""

import numpy as np

from quadtune.identify.rate_defaults import SNAPS_WANTED
from quadtune.identify.rate_inputs import stick_snaps
from quadtune.identify.rate_validate import snap_advice

RATE = 500.0


def _setpoint(events):
    """A setpoint from (start [s], value [deg/s], ramp [s], hold [s]) events back to 0."""
    t = np.arange(0, 30.0, 1 / RATE)
    sp = np.zeros_like(t)
    for t0, value, ramp, hold in events:
        up = (t >= t0) & (t < t0 + ramp)
        sp[up] = value * (t[up] - t0) / ramp
        sp[(t >= t0 + ramp) & (t < t0 + ramp + hold)] = value
    return sp


def test_snaps_are_fast_held_moves_from_centre_per_direction():
    sp = _setpoint([(1, 350, 0.04, 0.4), (3, 300, 0.06, 0.3), (5, 450, 0.02, 0.5),   # 3 right
                    (7, -300, 0.05, 0.4), (9, -250, 0.08, 0.3),                       # 2 left
                    (11, 300, 2.0, 1.0),      # a slow ramp beyond 200: not a snap
                    (15, -400, 0.03, 0.02)])  # a flick that does not hold: not a snap
    s = stick_snaps(sp, RATE)
    assert (s.positive, s.negative) == (3, 2)
    assert s.samples_beyond > 0 and not s.enough()
    assert stick_snaps(sp, RATE, threshold_deg_s=400).positive == 1


def test_advice_asks_for_what_is_missing_only():
    few = stick_snaps(_setpoint([(1, 350, 0.04, 0.4)]), RATE)
    text = snap_advice("pitch", few)
    assert "fly stick snaps" in text and "1 nose up and 0 nose down" in text
    many = stick_snaps(_setpoint([(1 + 2 * k, (-1) ** k * 320, 0.04, 0.4)
                                  for k in range(2 * SNAPS_WANTED)]), RATE)
    assert many.enough()
    text = snap_advice("roll", many)
    assert "already holds" in text and "fly stick snaps" not in text
    assert f"{SNAPS_WANTED} right and {SNAPS_WANTED} left" in text
    assert "no rate setpoint" in snap_advice("yaw", None)
