"""Filter stages (quadtune.analysis.filters) against scipy.signal and Betaflight's notch Q."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.signal import freqs

from quadtune.analysis.filters import chain_response, notch_q, phase_delay_s, stage_response


def test_notch_agrees_with_scipy_and_removes_its_centre():
    f = np.array([5.0, 50.0, 120.0, 150.0, 400.0])
    w0, q = 2 * math.pi * 150.0, 3.5
    _, ref = freqs([1.0, 0.0, w0 * w0], [1.0, w0 / q, w0 * w0], worN=2 * math.pi * f)
    got = stage_response("notch", 150.0, f, q)
    assert np.allclose(got, ref, rtol=1e-12)
    assert abs(got[3]) < 1e-12                       # the centre is removed
    assert abs(got[0]) == pytest.approx(1.0, abs=1e-3)


def test_notch_q_follows_betaflight():
    # betaflight/betaflight 4.2 src/main/common/filter.c, filterGetNotchQ: f0 f1 / (f0^2 - f1^2);
    # btfl_002.bbl's header: gyro_notch_hz = [115, 162], gyro_notch_cutoff = [105, 152]
    assert notch_q(115.0, 105.0) == pytest.approx(115 * 105 / (115 ** 2 - 105 ** 2))
    q = notch_q(115.0, 105.0)
    # the -3 dB points of that notch are the cutoff and f0^2 / f1
    for edge in (105.0, 115.0 ** 2 / 105.0):
        assert abs(stage_response("notch", 115.0, [edge], q)[0]) == pytest.approx(
            1 / math.sqrt(2), rel=1e-9)
    with pytest.raises(ValueError, match="cutoff"):
        notch_q(100.0, 120.0)


def test_chain_mixes_two_and_three_element_stages():
    stages = [("pt1", 200.0), ("notch", 150.0, 2.0)]
    f = np.array([10.0, 80.0])
    expected = stage_response("pt1", 200.0, f) * stage_response("notch", 150.0, f, 2.0)
    assert np.allclose(chain_response(stages, f), expected)
    # a PT1's low-frequency delay is 1 / (2 pi fc); a notch below its centre adds a little
    assert phase_delay_s([("pt1", 200.0)], 1.0) == pytest.approx(1 / (2 * math.pi * 200.0),
                                                                 rel=1e-3)
    assert phase_delay_s(stages, 10.0) > phase_delay_s(stages[:1], 10.0)
