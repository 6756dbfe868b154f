"""Before/after pair of flight logs (quadtune.flightlog.pair): ranking, cross-prediction, bad input.

No shipped or shared Betaflight log pair flew different gains (the 44 sessions of
shared/data/betaflight_blackbox/btfl_all.bbl all log rollPID 35,75,35, pitchPID 39,80,40,
yawPID 40,60,0, feedforward 140,170,90), so the pair here is synthetic: one simulated craft
flown twice, with soft and with stiff gains. The simulation is independent of the model's
discrete closed loop: a 500 Hz Betaflight-like PID in PID-sum units (P and I on the error, D on
the measurement through a PT1, pidsum and I-term limits), a motor lag behind a delay integrated
on a 4x finer grid (trapezoidal rate), coloured torque disturbances, gyro noise and the
betaflight_quad_x mixer moving the motors by pidSum / 1000.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import pandas as pd
import pytest
from scipy.signal import lfilter

from quadtune.model import InputError

TRUTH = {"roll": (20000.0, 0.02, 0.004), "pitch": (18000.0, 0.022, 0.004),
         "yaw": (6000.0, 0.03, 0.004)}          # b [deg/s^2 per command], tau [s], d [s]
_FILTERS = {"dterm_lowpass_hz": 100, "dterm_lowpass2_hz": 0, "dterm_filter_type": 0,
            "dterm_lowpass_dyn_min_hz": 0, "pidsum_limit": 500, "pidsum_limit_yaw": 400}
SOFT = dict(_FILTERS, p_roll=18, i_roll=35, d_roll=12, f_roll=0, p_pitch=20, i_pitch=38,
            d_pitch=14, f_pitch=0, p_yaw=30, i_yaw=8, d_yaw=0, f_yaw=0)
STIFF = dict(_FILTERS, p_roll=50, i_roll=85, d_roll=34, f_roll=0, p_pitch=52, i_pitch=88,
             d_pitch=36, f_pitch=0, p_yaw=90, i_yaw=25, d_yaw=0, f_yaw=0)
RATE, SECONDS, SUB = 500.0, 60.0, 4


def simulate(native: dict, *, seed: int, seconds: float = SECONDS, rate: float = RATE,
             noise: float = 2.0, torque_sd: float = 300.0) -> pd.DataFrame:
    """One flight of the simulated craft with the gains ``native`` (Betaflight units)."""
    from quadtune.firmware.betaflight import BF_SCALES, YAW_I_FACTOR
    from quadtune.model.geometry import allocation_matrix, get_layout, rotor_positions

    rng = np.random.default_rng(seed)
    n, dt = int(seconds * rate), 1.0 / rate
    h = dt / SUB
    t = np.arange(n) * dt
    lay = get_layout("betaflight_quad_x")
    alloc = allocation_matrix(rotor_positions(lay, 1.0), lay.spins, 1.0)
    throttle = 0.5 + 0.05 * np.sin(2 * np.pi * 0.2 * t)
    cmd = np.tile(throttle[:, None], (1, 4))
    data = {"t": t}
    alpha = dt / (dt + 1 / (2 * np.pi * native["dterm_lowpass_hz"]))
    for row, (axis, gyro) in enumerate((("roll", "p"), ("pitch", "q"), ("yaw", "r")), start=1):
        b, tau, d = TRUTH[axis]
        kp = native[f"p_{axis}"] * BF_SCALES["p"]
        ki = native[f"i_{axis}"] * BF_SCALES["i"] * (YAW_I_FACTOR if axis == "yaw" else 1.0)
        kd = native[f"d_{axis}"] * BF_SCALES["d"]
        sp = np.zeros(n)
        i = 0
        while i < n:                              # stick snaps: a new rate every 0.2-0.5 s
            hold = int(rng.uniform(0.2, 0.5) * rate)
            sp[i:i + hold] = rng.uniform(-1, 1) * (80.0 if axis == "yaw" else 150.0)
            i += hold
        sp = lfilter([1 - math.exp(-dt / 0.02)], [1, -math.exp(-dt / 0.02)], sp)
        torque = np.convolve(rng.normal(0, torque_sd, n), np.ones(40) / 40, mode="same")
        queue = deque([0.0] * int(round(d / h)))
        w = m = integ = dfilt = prev_g = 0.0
        e_m = math.exp(-h / tau)
        g_log, terms, out = np.zeros(n), np.zeros((n, 4)), np.zeros(n)
        noise_s = rng.normal(0, noise, n)
        for k in range(n):
            g = w + noise_s[k]
            e = sp[k] - g
            integ = min(max(integ + ki * e * dt, -500.0), 500.0)
            dfilt += alpha * ((g - prev_g) / dt - dfilt)
            p_t, d_t = kp * e, -kd * dfilt
            s = min(max(p_t + integ + d_t, -500.0), 500.0)
            prev_g = g
            for _ in range(SUB):
                queue.append(s / 1000.0)
                m_new = e_m * m + (1 - e_m) * queue.popleft()
                w += h * (b * 0.5 * (m + m_new) + torque[k])
                m = m_new
            g_log[k], terms[k], out[k] = g, (p_t, integ, d_t, 0.0), s
        data[gyro], data[f"{gyro}_sp"] = g_log, sp
        for j, x in enumerate("pidf"):
            data[f"term_{x}_{axis}"] = terms[:, j]
        cmd = cmd + np.outer(out / 1000.0, np.sign(alloc[row]))
    for i in range(4):
        data[f"cmd_{i + 1}"] = np.clip(cmd[:, i], 0, 1)
    data["rc_throttle"] = throttle
    return pd.DataFrame(data)


def write_log(folder, name: str, native: dict, *, craft: str = "Synth", seed: int = 0,
              firmware: str = "betaflight", **kw):
    """The flight as a recording (CSV + sidecar with the PID header)."""
    folder.mkdir(parents=True, exist_ok=True)
    csv = folder / f"{name}.csv"
    simulate(native, seed=seed, **kw).to_csv(csv, index=False, float_format="%.7g")
    header = "\n".join(f"{k} = {v}" for k, v in native.items())
    (folder / f"{name}.toml").write_text(
        f'[recording]\nsource = "betaflight_blackbox"\norigin = "tests/test_log_pair.py, '
        f"craft '{craft}'\"\nlog_rate_hz = {kw.get('rate', RATE)}\n\n[vehicle]\n"
        f'layout = "betaflight_quad_x"\n\n[fc]\nfirmware = "{firmware}"\nloop_rate_hz = 8000.0\n'
        f'firmware_version = "Betaflight 4.3.0 (abcdef012) STM32F7X2"\n\n[fc.native]\n{header}\n',
        encoding="utf-8")
    return csv


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    from quadtune.app.commands import compare_logs_to_folder

    root = tmp_path_factory.mktemp("pair")
    a = write_log(root / "logs", "soft", SOFT, seed=1)
    b = write_log(root / "logs", "stiff", STIFF, seed=2)
    saved = compare_logs_to_folder(a, b, root / "out")
    return saved, root / "out"


def _horizon(curve, horizon):
    t = np.asarray(curve["t_s"])
    return t <= horizon + 1e-12


# --------------------------------------------------------------------------------------------
# The score and the craft (fast)
# --------------------------------------------------------------------------------------------

def test_score_of_a_first_order_step_is_the_analytic_itae():
    from quadtune.flightlog.pair import step_score

    tc, horizon = 0.03, 0.3
    t = np.linspace(0, 0.5, 5001)
    y = 2.0 * (1 - np.exp(-t / tc))                     # final value 2: normalised away
    exact = tc ** 2 * (1 - math.exp(-horizon / tc) * (1 + horizon / tc))
    assert step_score(t, y, 2.0, horizon) == pytest.approx(exact, rel=1e-3)
    faster = 2.0 * (1 - np.exp(-t / (tc / 2)))
    assert step_score(t, faster, 2.0, horizon) < step_score(t, y, 2.0, horizon)
    assert math.isnan(step_score(t, y, 0.0, horizon))   # no final value, no score


def test_craft_from_the_importer_origin_and_a_written_sidecar():
    from quadtune.flightlog.pair import craft_of

    imported = craft_of({"recording": {"origin": "btfl_002.bbl, session 1 of 44, craft 'Gecko'"},
                         "fc": {"firmware_version": "Betaflight 4.2.8 (101738d8e) STM32F7X2"},
                         "vehicle": {"layout": "betaflight_quad_x"}})
    assert (imported.name, imported.board) == ("Gecko", "STM32F7X2")
    written = craft_of({"recording": {"origin": "LOG00037.BFL (Betaflight 4.2.0, craft AR8)"}})
    assert written.name == "AR8" and written.board is None


# --------------------------------------------------------------------------------------------
# Bad input (fast: refused before any fit)
# --------------------------------------------------------------------------------------------

def test_logs_of_different_crafts_are_refused(tmp_path):
    from quadtune.flightlog.pair import compare_flight_logs

    gecko = "datasets/real/bf_gecko_flips/bf_gecko_flips.csv"
    ar8 = "datasets/real/bf_ar8_acro/bf_ar8_acro.csv"
    with pytest.raises(InputError) as err:
        compare_flight_logs(gecko, ar8, tmp_path)
    assert err.value.field == "craft" and "different crafts" in err.value.message
    assert "Gecko" in err.value.message and "AR8" in err.value.message
    assert not (tmp_path / "pair.json").exists()


def test_same_gains_are_refused(tmp_path):
    from quadtune.flightlog.pair import compare_flight_logs

    gecko = "datasets/real/bf_gecko_flips/bf_gecko_flips.csv"
    with pytest.raises(InputError) as err:
        compare_flight_logs(gecko, gecko, tmp_path)
    assert err.value.field == "fc.native" and "same gains" in err.value.message


def test_a_px4_log_is_refused_by_name(tmp_path):
    from quadtune.flightlog.pair import compare_flight_logs

    px4 = "datasets/real/px4_sitl_hover/px4_sitl_hover.csv"
    with pytest.raises(InputError) as err:
        compare_flight_logs(px4, "datasets/real/bf_gecko_flips/bf_gecko_flips.csv", tmp_path)
    assert err.value.field == "fc.native" and "Betaflight" in err.value.message
    assert "px4" in err.value.message and "px4_sitl_hover.csv" in str(err.value)


def test_cli_refuses_a_pair_with_exit_2_and_one_line(tmp_path, capsys):
    from quadtune.app.cli import main

    status = main(["compare", "datasets/real/bf_gecko_flips/bf_gecko_flips.csv",
                   "datasets/real/bf_ar8_acro/bf_ar8_acro.csv", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert status == 2
    assert err.startswith("quadtune compare: error:") and "different crafts" in err
    assert "Traceback" not in err and err.count("\n") == 1


# --------------------------------------------------------------------------------------------
# The synthetic pair (slow: two 60 s logs simulated and fitted)
# --------------------------------------------------------------------------------------------

@pytest.mark.slow
def test_the_fits_recover_the_one_craft_from_both_logs(pair):
    result = pair[0].result
    for axis in ("roll", "pitch"):
        for log in ("A", "B"):
            plant = result.axes[axis].plants[log]
            assert plant.b == pytest.approx(TRUTH[axis][0], rel=0.25)
            assert plant.tau + plant.d == pytest.approx(sum(TRUTH[axis][1:]), rel=0.25)


@pytest.mark.slow
def test_model_ranks_the_gains_as_the_measurement(pair):
    result = pair[0].result
    decided = {axis: a for axis, a in result.axes.items() if a.agree is not None}
    assert {"roll", "pitch"} <= set(decided)
    for axis, a in decided.items():
        measured = a.rankings[0]
        assert measured.by == "measured" and measured.beyond_spread
        # physics: the stiffer gains track the setpoint better on this craft
        assert measured.better == "B"
        assert a.agree is True, a.reason
        assert all(r.better == "B" for r in a.rankings[1:])
    assert result.agree is True


@pytest.mark.slow
def test_cross_prediction_matches_the_other_log_within_its_spread(pair):
    import json

    _, folder = pair
    doc = json.loads((folder / "pair.json").read_text())
    horizon = doc["score"]["horizon_s"]
    for axis in ("roll", "pitch"):
        a = doc["axes"][axis]
        cross = {g["prediction"]: g for g in a["agreements"]}
        assert cross["B_by_A"]["within_spread"] and cross["A_by_B"]["within_spread"]
        measured_gap = abs(a["rankings"][0]["difference_s2"])
        for key in ("B_by_A", "A_by_B"):    # its score: far nearer its log's than the other's
            assert abs(cross[key]["score_error_s2"]) < measured_gap / 3
        # and it tells the two gain sets apart: far closer to B's response than A's is
        ma, mb = a["measured"]["A"], a["measured"]["B"]
        keep = _horizon(mb, horizon)
        gap = np.sqrt(np.mean((np.asarray(ma["mean"])[keep] - np.asarray(mb["mean"])[keep]) ** 2))
        assert cross["B_by_A"]["rms_error"] < 0.25 * gap
        assert cross["A_by_B"]["rms_error"] < 0.25 * gap


@pytest.mark.slow
def test_pair_files_and_a_report_rendered_from_pair_json_alone(pair, tmp_path):
    import json
    import shutil

    from quadtune.report.log_report import write_pair_report

    saved, folder = pair
    assert {"pair_json", "pair_md", "pair_html"} <= set(saved.paths)
    for axis in ("roll", "pitch", "yaw"):
        assert (folder / f"pair_{axis}.png").stat().st_size > 1000
    doc = json.loads((folder / "pair.json").read_text())
    assert set(doc["axes"]["roll"]["predicted"]) == {"A_by_A", "B_by_B", "B_by_A", "A_by_B"}
    shutil.copy(folder / "pair.json", tmp_path / "pair.json")
    written = write_pair_report(tmp_path)
    html = written["pair_html"].read_text()
    assert html.count("<img") == 3 and "cross" in html
    md = written["pair_md"].read_text()
    assert "model_fit_A" in md and "B_by_A" in md
    with pytest.raises(InputError):
        write_pair_report(tmp_path / "nothing")


@pytest.mark.slow
def test_batch_pairs_consecutive_logs_of_one_craft_with_different_gains(pair, tmp_path):
    import json
    import shutil

    from quadtune.app.pair_batch import compare_craft_pairs

    _, folder = pair
    logs = tmp_path / "in"
    logs.mkdir()
    for stem, new in (("soft", "a_soft"), ("soft", "b_soft_again"), ("stiff", "c_stiff")):
        for suffix in (".csv", ".toml"):
            shutil.copy(folder.parent / "logs" / f"{stem}{suffix}", logs / f"{new}{suffix}")
    for name in ("bf_gecko_flips", "bf_ar8_acro"):          # other crafts, one log each
        for suffix in (".csv", ".toml"):
            shutil.copy(f"datasets/real/{name}/{name}{suffix}", logs / f"{name}{suffix}")
    tables = sorted(logs.glob("*.csv"))
    out = tmp_path / "out"
    first = compare_craft_pairs(tables, out)
    assert [(p.name, p.status) for p in first] == [("b_soft_again__c_stiff", "compared")]
    assert first[0].agree is True
    listed = json.loads((out / "pairs" / "pairs.json").read_text())["pairs"]
    assert [p["name"] for p in listed] == ["b_soft_again__c_stiff"]
    assert (out / "pairs" / "b_soft_again__c_stiff" / "pair.html").is_file()
    again = compare_craft_pairs(tables, out)                 # unchanged inputs: kept
    assert [(p.status, p.agree) for p in again] == [("kept", True)]
    assert compare_craft_pairs(tables[:2], tmp_path / "none") == []   # same gains: no pair
    assert not (tmp_path / "none").exists()


def test_the_batch_index_and_summary_list_the_pairs(tmp_path):
    from quadtune.app.index_page import index_html
    from quadtune.app.pair_batch import PairOutcome
    from quadtune.app.summary import BatchSummary

    pair = PairOutcome(name="a__b", logs=("a.csv", "b.csv"), status="compared", agree=True,
                       reason="roll: B better, the model agrees")
    summary = BatchSummary(groups=[], ignored=[], in_dir=tmp_path, out_dir=tmp_path, pairs=[pair])
    page = index_html(summary)
    assert 'href="pairs/a__b/pair.html"' in page and "roll: B better" in page
    assert summary.to_dict()["pairs"][0]["agree"] is True
    assert "pair a__b: compared" in summary.table()
    assert "Before/after pairs" not in index_html(BatchSummary(groups=[], ignored=[],
                                                               in_dir=tmp_path, out_dir=tmp_path))
