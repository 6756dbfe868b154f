"""Rate-loop tuning from a log keeps the stand path's trust region."""

import numpy as np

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
