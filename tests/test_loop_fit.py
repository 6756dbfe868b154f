"""The plant that flies like the log (quadtune.flightlog.loop_fit), against a loop simulated
here sample by sample, and the flight-log tune that closes its loop on it."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
AR8 = ROOT / "datasets" / "real" / "bf_ar8_acro" / "bf_ar8_acro.csv"


def _flight(b=80000.0, tau=0.018, delay=0.003, damping=2.0, kp=0.9, ki=8.0, kd=0.012,
            kf=0.004, seconds=40.0, pid_hz=8000.0, log_every=8, seed=3):
    """A rate loop flown sample by sample at ``pid_hz`` (Euler; PID sum units, the mixer's
    ``pidSum / 1000``): P on the error, I, D on the gyro through a 100 Hz PT1, a feed-forward
    ``kf`` on the setpoint's derivative through a 40 Hz PT1 (logged as the firmware logs F),
    prop-wash torque steps and gyro noise; stick snaps of +-150..400 deg/s held 0.2-0.5 s.
    Logged every ``log_every``-th sample: (gyro, setpoint, F, rate_hz)."""
    rng = np.random.default_rng(seed)
    dt = 1.0 / pid_hz
    n = int(seconds * pid_hz)
    target = np.zeros(n)
    k = 0
    while k < n:
        hold = int(rng.uniform(0.2, 0.5) * pid_hz)
        target[k:k + hold] = rng.choice([-1, 1]) * rng.uniform(150, 400) if rng.random() < 0.6 \
            else 0.0
        k += hold
    push = np.repeat(rng.normal(0, 20, n // 800 + 1), 800)[:n]      # prop wash [PID sum]
    a_rc, a_d, a_f = (dt / (dt + 1 / (2 * math.pi * fc)) for fc in (30.0, 100.0, 40.0))
    nd = int(round(delay / dt))
    buf = np.zeros(nd + 1)
    sp = m = w = i_term = d_state = f_state = 0.0
    prev_meas = prev_sp = 0.0
    out_g, out_sp, out_f = np.empty(n), np.empty(n), np.empty(n)
    for j in range(n):
        sp += a_rc * (target[j] - sp)
        meas = w + rng.normal(0, 0.5)                         # gyro noise [deg/s]
        err = sp - meas
        i_term += ki * err * dt
        d_state += a_d * (meas - d_state)
        d_term = -kd * (d_state - prev_meas) / dt
        prev_meas = d_state
        f_state += a_f * ((sp - prev_sp) / dt - f_state)
        prev_sp = sp
        f_term = kf * f_state
        u = kp * err + i_term + d_term + f_term
        buf = np.roll(buf, 1)
        buf[0] = (u + push[j]) / 1000.0
        m += dt / tau * (buf[nd] - m)
        w += dt * (b * m - damping * w)
        out_g[j], out_sp[j], out_f[j] = meas, sp, f_term
    s = slice(0, n, log_every)
    return out_g[s], out_sp[s], out_f[s], pid_hz / log_every


def test_the_loop_fit_recovers_a_known_plant_flown_in_closed_loop():
    from quadtune.flightlog.loop_fit import fit_flown_loop
    from quadtune.tuning.rate_tune import PidGains

    g, sp, f, rate = _flight()
    controller = PidGains(kp=0.9, ki=8.0, kd=0.012, d_filter=(("pt1", 100.0),))
    fit = fit_flown_loop(g, sp, np.ones(g.size, bool), controller=controller, k=1.0,
                         rate_hz=rate, b_start=30000.0, feedforward=f)
    p = fit.plant
    assert p.b == pytest.approx(80000.0, rel=0.12)
    assert p.tau + p.d == pytest.approx(0.021, rel=0.2)               # the lag
    assert 0.5 < p.damping < 4.0
    assert fit.fit_pct > 90.0
    # the flight it simulates has the log's step response, measured the same way
    assert fit.agreement is not None and fit.agreement.agrees, fit.agreement
    # two halves of one flight: one plant
    assert len(fit.halves) == 2 and fit.one_plant.holds, fit.to_dict()["halves"]
    # a plant 3x too strong flies another step: the credential can fail
    from dataclasses import replace

    wrong = replace(fit, plant=replace(p, b=3 * p.b, tau=3 * p.tau))
    from quadtune.analysis.step_response import step_times
    from quadtune.flightlog.loop_fit import LoopAgreement, _agrees

    s = wrong.fly(controller)
    times = step_times(s.t, s.mean)
    assert not _agrees(fit.agreement.measured, times)
    assert LoopAgreement(measured=fit.agreement.measured, simulated=times, agrees=False).misses()


def test_the_damped_plant_is_held_exactly_and_becomes_the_integrator():
    from scipy.linalg import expm
    from scipy.signal import ss2tf

    from quadtune.tuning.rate_tune import PidGains, RateAxisPlant, _damped_plant, _polys

    def by_expm(pl, ts):                     # the zero-order hold through the matrix exponential
        kk = pl.k / 1000.0
        a = np.array([[-1.0 / pl.tau, 0.0], [kk * (pl.b - pl.b_spin), -pl.damping]])
        bb = np.array([[1.0 / pl.tau], [kk * pl.b_spin]])
        e = expm(np.block([[a, bb], [np.zeros((1, 3))]]) * ts)
        num, den = ss2tf(e[:2, :2], e[:2, 2:], np.array([[0.0, 1.0]]), np.zeros((1, 1)))
        return np.ravel(num), np.ravel(den)

    for pl in (RateAxisPlant(b=1e5, tau=0.02, d=0.0, k=0.8, damping=3.0),
               RateAxisPlant(b=3e4, tau=0.015, d=0.0, k=-1.2, damping=0.5, b_spin=1.2e5),
               RateAxisPlant(b=3e4, tau=0.05, d=0.0, k=1.0, damping=19.0, b_spin=1e4)):
        for ts in (5e-4, 2e-3):
            num, den = _damped_plant(pl, ts)
            ref_num, ref_den = by_expm(pl, ts)
            assert np.allclose(num, ref_num, rtol=1e-9, atol=1e-12 * np.abs(ref_num).max())
            assert np.allclose(den, ref_den, rtol=1e-12)
    pid = PidGains(kp=0.5, ki=5.0, kd=0.005)
    for spin in (0.0, 4e4):
        undamped = RateAxisPlant(b=1e5, tau=0.02, d=0.002, k=1.0, b_spin=spin)
        barely = RateAxisPlant(b=1e5, tau=0.02, d=0.002, k=1.0, b_spin=spin, damping=1e-3)
        a, b = _polys(undamped, pid, 5e-4)[:2], _polys(barely, pid, 5e-4)[:2]
        assert np.allclose(a[0], b[0], rtol=1e-5) and np.allclose(a[1], b[1], atol=1e-6)
    # damping lowers the gain below its corner and not above
    pl = RateAxisPlant(b=1e5, tau=0.02, d=0.0, k=1.0, damping=5.0)
    free = RateAxisPlant(b=1e5, tau=0.02, d=0.0, k=1.0)
    low, high = np.abs(pl.response([0.1, 50.0]) / free.response([0.1, 50.0]))
    assert low < 0.2 and high == pytest.approx(1.0, abs=0.01)


@pytest.mark.slow
def test_a_real_log_ends_in_gains_where_its_model_flies_like_it(tmp_path):
    """bf_ar8_acro: roll and pitch fly like the log and their proposals pass, yaw never moved
    (kept as flown, with what to fly); the file is active and keeps what the controller
    replay measured: the feed-forward as flown, dynamic D at the flown share of D."""
    from quadtune.firmware.propose import read_params
    from quadtune.flightlog.tune import tune_flight_log

    r = tune_flight_log(AR8, tmp_path / "a")
    data = json.loads((tmp_path / "a" / "report.json").read_text())
    assert r.verdict == "FLASH" and not r.reasons
    assert r.kept_as_flown == ("yaw",) and "yaw kept as flown" in r.notes[0]
    assert "fly stick snaps" in r.notes[0]
    text = r.files["fc_file"].read_text()
    assert "DO NOT FLASH" not in text and text.rstrip().endswith("save")
    values = read_params(r.files["fc_file"], r.firmware)
    native = r.prepared.native
    for axis in ("roll", "pitch"):
        a = data["axes"][axis]
        assert a["step_agreement"]["method"] == "flown loop" and a["step_agreement"]["agrees"]
        assert a["tune"]["ok"]
        assert values[f"p_{axis}"] == a["tune"]["native"]["p"]
        assert values[f"d_min_{axis}"] == round(native[f"d_min_{axis}"] * values[f"d_{axis}"]
                                                / native[f"d_{axis}"])
    for axis in ("roll", "pitch", "yaw"):
        assert values[f"f_{axis}"] == native[f"f_{axis}"]
    assert [values[f"{k}_yaw"] for k in "pid"] == [native[f"{k}_yaw"] for k in "pid"]
    # roll could not be kept beside tuned axes: the file's one static PT1 D filter is not its
    # flown chain (PT1 84 Hz + PT1 180 Hz); yaw flies no D
    from quadtune.flightlog.tune import _kept_d_chain_problem

    assert _kept_d_chain_problem(r.prepared, ("yaw",)) is None
    assert "roll cannot be kept as flown" in _kept_d_chain_problem(r.prepared, ("roll", "yaw"))
    # a file version that cannot carry the flown dynamic D is refused, saying why
    r2 = tune_flight_log(AR8, tmp_path / "b", firmware="betaflight@2025.12")
    assert r2.verdict == "DO NOT FLASH"
    assert any("dynamic D" in x and "d_max" in x for x in r2.reasons)
