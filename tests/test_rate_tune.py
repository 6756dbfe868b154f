"""Rate-loop tuning from a log keeps the stand path's trust region."""

import numpy as np
import pytest

from quadtune.tuning.defaults import RATE_I_MIN_FRACTION, TRUST_FACTOR
from quadtune.tuning.rate_tune import PidGains, RateAxisPlant, tune_rate_axis


def _tune(flown_native, high=None):
    plants = [RateAxisPlant(b=20000.0, tau=tau, d=0.004, k=1.0) for tau in (0.015, 0.025)]
    scales = {"p": 0.01, "i": 0.05, "d": 0.0005}
    flown = PidGains(kp=flown_native["p"] * scales["p"], ki=flown_native["i"] * scales["i"],
                     kd=flown_native["d"] * scales["d"], d_filter=(("pt1", 100.0),))
    f = np.linspace(1.0, 500.0, 500)
    return tune_rate_axis("roll", plants, flown, scales=scales,
                          high=high or {"p": 250.0, "i": 250.0, "d": 250.0},
                          d_filter=(("pt1", 100.0),), pid_sum_limit=1000.0, f_hz=f,
                          gyro_psd=np.full(f.size, 1e-2))


def test_gains_stay_within_the_trust_region_of_the_flown_ones():
    flown = {"p": 8.0, "i": 200.0, "d": 4.0}   # far from what this plant wants
    res = _tune(flown)
    for name, value in res.native.items():
        assert flown[name] / TRUST_FACTOR - 1 <= value <= flown[name] * TRUST_FACTOR + 1, name
    assert res.native["i"] >= RATE_I_MIN_FRACTION * flown["i"] - 1


def test_in_range_is_judged_on_the_firmware_range():
    res = _tune({"p": 40.0, "i": 60.0, "d": 30.0}, high={"p": 250.0, "i": 250.0, "d": 20.0})
    assert res.native["d"] <= 20.0 and res.checks["in_range"]


def test_spin_up_torque_matches_a_zero_order_hold_of_the_continuous_plant():
    """k (b + b_spin tau s) / (s (tau s + 1)) under P control, against scipy's ZOH."""
    from scipy.signal import cont2discrete, lfilter

    from quadtune.tuning.rate_tune import closed_loop_step

    b, b_spin, tau, k, kp, fs = 5000.0, 25000.0, 0.03, 0.8, 2.0, 2000.0
    num_c = [k * b_spin * tau / 1000.0, k * b / 1000.0]
    den_c = [tau, 1.0, 0.0]
    num_d, den_d, _ = cont2discrete((num_c, den_c), 1.0 / fs, method="zoh")
    num_d = np.trim_zeros(np.ravel(num_d), "f") if np.ravel(num_d)[0] == 0 else np.ravel(num_d)
    g_num = np.r_[np.zeros(len(den_d) - len(num_d)), num_d]       # in z^-1, same length as den
    t_num, t_den = kp * g_num, np.polyadd(den_d, kp * g_num)
    n = 600
    ref = lfilter(t_num, t_den, np.ones(n))
    plant = RateAxisPlant(b=b, tau=tau, d=0.0, k=k, b_spin=b_spin)
    _, y, _ = closed_loop_step(plant, PidGains(kp=kp, ki=0.0, kd=0.0), duration_s=n / fs,
                               rate_hz=fs)
    assert np.max(np.abs(y - ref)) < 1e-9
    # the spin-up share makes the early response faster than the lag-only plant's
    _, y0, _ = closed_loop_step(RateAxisPlant(b=b, tau=tau, d=0.0, k=k), PidGains(kp=kp, ki=0.0, kd=0.0),
                                duration_s=n / fs, rate_hz=fs)
    assert y[20] > y0[20]


# ---- the D-term cutoff as a variable (issue 23 item 3): phase against noise ----

_PLANTS = [RateAxisPlant(b=100000.0, tau=tau, d=0.004, k=1.0) for tau in (0.015, 0.025)]
_SCALES = {"p": 0.01, "i": 0.05, "d": 0.0005}
_FLOWN = PidGains(kp=60 * 0.01, ki=150 * 0.05, kd=40 * 0.0005, d_filter=(("pt1", 30.0),))
_F = np.linspace(1.0, 500.0, 500)


def _tune_cutoff(psd, cutoff_range, growth=0.2):
    return tune_rate_axis("roll", _PLANTS, _FLOWN, scales=_SCALES,
                          high={"p": 250.0, "i": 250.0, "d": 250.0}, d_filter=(("pt1", 30.0),),
                          pid_sum_limit=1000.0, f_hz=_F, gyro_psd=psd,
                          max_d_noise_growth=growth, d_cutoff_hz=cutoff_range)


def test_the_cutoff_follows_the_noise_spectrum():
    """A D term flown at 30 Hz costs the loop phase. Gyro noise below 60 Hz only: the cutoff
    rises for phase (the D noise hardly changes); the same noise plus a strong band above
    60 Hz: it rises only as far as the D-noise limit (+20 %) allows."""
    quiet = np.where(_F < 60.0, 1e-2, 1e-6)
    loud = np.where(_F < 60.0, 1e-2, 3.0)
    fixed = _tune_cutoff(quiet, (30.0, 30.0))
    free_quiet = _tune_cutoff(quiet, (15.0, 400.0))
    free_loud = _tune_cutoff(loud, (15.0, 400.0))
    cut = {name: r.pid.d_filter[0][1] for name, r in
           (("fixed", fixed), ("quiet", free_quiet), ("loud", free_loud))}
    assert cut["fixed"] == 30.0
    assert 30.0 < cut["loud"] < cut["quiet"] <= 400.0
    # at twice the loud choice, the D noise of its gains would break the limit
    from quadtune.tuning.rate_tune import d_noise

    over = d_noise(free_loud.pid.kd, (("pt1", 2 * cut["loud"]),), _F, loud)
    assert over > 1.2 * free_loud.d_noise_flown
    for r in (fixed, free_quiet, free_loud):
        assert r.d_noise <= 1.2 * r.d_noise_flown * (1 + 1e-6) and r.checks["d_noise"]
        assert float(r.pid.d_filter[0][1]).is_integer()       # whole hertz, as the files hold
    # the free cutoff is a larger search space: never a worse tune than the fixed one
    assert free_quiet.itae_worst < 0.9 * fixed.itae_worst
    assert free_loud.itae_worst < fixed.itae_worst
    assert free_quiet.phase_margin_deg >= 45.0 - 1e-6 and free_quiet.ok


def test_no_noise_growth_allowed_keeps_the_d_noise_of_the_flown_gains():
    loud = np.where(_F < 60.0, 1e-2, 3.0)
    r = _tune_cutoff(loud, (15.0, 400.0), growth=0.0)
    assert r.checks["d_noise"] and r.d_noise <= r.d_noise_flown * (1 + 1e-6)


# ---- the gyro low-pass as a variable: the ratio of the proposed to the flown stage ----

def test_an_unchanged_gyro_stage_leaves_the_loop_as_it_is_and_a_higher_one_adds_phase():
    from quadtune.tuning.rate_tune import closed_loop_step, rate_loop_margins

    pid = PidGains(kp=0.6, ki=7.5, kd=0.02, d_filter=(("pt1", 100.0),))
    same = PidGains(kp=0.6, ki=7.5, kd=0.02, d_filter=(("pt1", 100.0),),
                    gyro_change=(("pt1", 80.0, "pt1", 80.0),))
    plant = _PLANTS[1]
    assert np.allclose(closed_loop_step(plant, pid)[1], closed_loop_step(plant, same)[1],
                       atol=1e-9)
    pm = {c: rate_loop_margins(plant, PidGains(kp=0.6, ki=7.5, kd=0.02,
                                               d_filter=(("pt1", 100.0),),
                                               gyro_change=(("pt1", 80.0, "pt1", c),))).phase_margin_deg
          for c in (40.0, 80.0, 160.0)}
    base = rate_loop_margins(plant, pid)
    assert pm[80.0] == pytest.approx(base.phase_margin_deg, abs=1e-6)
    assert pm[40.0] < pm[80.0] < pm[160.0]
    # the change is the phase of the two PT1s at the crossover (the gain moves it little)
    f = base.crossover_hz
    lead = np.degrees(np.arctan(f / 80.0) - np.arctan(f / 160.0))
    assert pm[160.0] - pm[80.0] == pytest.approx(lead, rel=0.25)


def test_the_gyro_cutoff_follows_the_noise_spectrum():
    """Flown gyro low-pass at 60 Hz: with quiet high frequencies the tuner raises it (phase);
    with a loud band above 60 Hz the D noise it would let through holds it lower."""
    quiet = np.where(_F < 60.0, 1e-2, 1e-6)
    loud = np.where(_F < 60.0, 1e-2, 3.0)

    def tune(psd):
        return tune_rate_axis("roll", _PLANTS, _FLOWN, scales=_SCALES,
                              high={"p": 250.0, "i": 250.0, "d": 250.0},
                              d_filter=(("pt1", 30.0),), pid_sum_limit=1000.0, f_hz=_F,
                              gyro_psd=psd, gyro_filter=("pt1", 60.0, "pt1"),
                              gyro_cutoff_hz=(30.0, 240.0))

    q, l = tune(quiet), tune(loud)
    gq, gl = q.pid.gyro_change[0][3], l.pid.gyro_change[0][3]
    assert q.pid.gyro_change[0][:3] == ("pt1", 60.0, "pt1")
    assert gq > 60.0 and gl < gq
    assert q.checks["d_noise"] and l.checks["d_noise"]
    assert q.to_dict()["gyro_change"] == [["pt1", 60.0, "pt1", gq]]
