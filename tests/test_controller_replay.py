"""The flown controller replayed against logged terms (quadtune.flightlog.replay): exact on a
controller computed independently, the effective factor of a scaled term recovered, rounding
named, and Betaflight's own logged P reproduced on a shipped log."""

import math

import numpy as np
import pytest
from scipy.signal import lfilter

from quadtune.analysis.filters import chain_response, filter_chain
from quadtune.flightlog.replay import I_WINDOW_S, QUANTISATION_RMS, replay_controller
from quadtune.tuning.rate_tune import PidGains

from conftest import betaflight_pt1

RATE = 1000.0


def _signals(seed=0, seconds=20.0):
    rng = np.random.default_rng(seed)
    n = int(seconds * RATE)
    sp = np.repeat(rng.uniform(-300, 300, n // 200 + 1), 200)[:n]
    sp = lfilter([0.05], [1, -0.95], sp)
    gyro = lfilter([0.1], [1, -0.9], sp) + rng.normal(0, 2.0, n)
    return gyro, sp


def test_filter_chain_is_betaflights_pt1_and_has_the_chains_response():
    x = np.random.default_rng(1).normal(size=4000)
    assert np.allclose(filter_chain((("pt1", 80.0),), x, RATE), betaflight_pt1(x, 80.0, 1 / RATE),
                       atol=1e-12)
    # a sine well below Nyquist passes with the continuous chain's gain (biquad and PT2)
    t = np.arange(20000) / 8000.0
    for stages in ((("biquad", 100.0),), (("pt2", 90.0),)):
        y = filter_chain(stages, np.sin(2 * math.pi * 40 * t), 8000.0)[4000:]
        gain = np.sqrt(2 * np.mean(y ** 2))
        assert gain == pytest.approx(abs(chain_response(stages, [40.0])[0]), rel=0.01)
    with pytest.raises(ValueError, match="low-pass"):
        filter_chain((("notch", 100.0, 2.0),), x, RATE)


def _logged(flown, gyro, sp, d_scale=1.0):
    """The terms as an independent implementation of the firmware computes them."""
    dt = 1 / RATE
    e = sp - gyro
    p = flown.kp * e
    i = np.cumsum(flown.ki * e * dt)
    gf = betaflight_pt1(gyro, flown.d_filter[0][1], dt)
    d = -d_scale * flown.kd * np.r_[0.0, np.diff(gf)] / dt
    f = flown.kf * np.r_[0.0, np.diff(sp)] / dt
    return {"p": p, "i": i, "d": d, "f": f}


FLOWN = PidGains(kp=1.2, ki=18.0, kd=0.018, kf=0.02, d_filter=(("pt1", 100.0),))


def test_an_exact_controller_is_replayed_exactly():
    gyro, sp = _signals()
    r = replay_controller("roll", gyro=gyro, setpoint=sp, terms=_logged(FLOWN, gyro, sp),
                          flown=FLOWN, native={}, rate_hz=RATE)
    assert set(r.terms) == {"p", "i", "d", "f"} and r.replayed and not r.reasons
    for t in r.terms.values():
        assert t.error_pct < 1e-6 and t.factor == pytest.approx(1.0, abs=1e-9)


def test_a_dynamic_d_is_found_as_its_factor_and_named():
    gyro, sp = _signals(seed=2)
    logged = _logged(FLOWN, gyro, sp, d_scale=0.7)            # D flying at 70 % of d
    r = replay_controller("pitch", gyro=gyro, setpoint=sp, terms=logged, flown=FLOWN,
                          native={"d_min_pitch": 28, "d_pitch": 40}, rate_hz=RATE,
                          loop_hz=RATE)
    d = r.terms["d"]
    assert d.factor == pytest.approx(0.7, abs=1e-6) and d.effective_error_pct < 1e-6
    assert d.error_pct == pytest.approx(100 * 0.3 / 0.7, rel=1e-6)    # (1 - 0.7) / 0.7
    assert not r.replayed and r.terms["p"].replayed
    assert any("dynamic D" in x and "d_min 28" in x for x in r.reasons)


def test_integer_logging_costs_its_rounding_and_says_so():
    gyro, sp = _signals(seed=3)
    small = PidGains(kp=0.4, ki=5.0, kd=0.0, kf=0.0, d_filter=(("pt1", 100.0),))
    logged = {k: np.round(v) for k, v in _logged(small, gyro, sp).items() if k in ("p", "i")}
    r = replay_controller("yaw", gyro=gyro, setpoint=sp, terms=logged, flown=small, native={},
                          rate_hz=RATE)
    p = r.terms["p"]
    # the rounding error of a term spread over many units is its rms 1/sqrt(12)
    assert p.error_pct == pytest.approx(100 * QUANTISATION_RMS / p.logged_rms, rel=0.1)
    assert p.quantisation_pct > 3 and any("rounding" in x for x in r.reasons)
    assert r.terms["i"].logged_rms > 0 and I_WINDOW_S * RATE >= 10


def test_betaflights_logged_p_is_the_flown_p_on_a_shipped_log():
    """bf_gecko_flips (Betaflight 4.2.8): P = p_roll x PTERM_SCALE x (setpoint - gyro), as
    logged, up to the integer rounding and TPA above its breakpoint."""
    from quadtune.flightlog.prepare import prepare_log

    prep = prepare_log("datasets/real/bf_gecko_flips/bf_gecko_flips.csv")
    p = prep.axes["roll"].replay.terms["p"]
    assert p.factor == pytest.approx(1.0, abs=0.03)
    assert p.error_pct < 5.0 and p.quantisation_pct < p.error_pct
