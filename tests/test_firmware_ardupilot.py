"""ArduPilot: the written .param against a small re-implementation of AC_PID::update_all and
AP_MotorsMatrix::normalise_rpy_factors (written here from the firmware's equations), both file
separators, and ranges for two vehicle classes under every firmware."""

import math

import numpy as np
import pytest

from conftest import ROOT
from quadtune.model import AXES, Gains, InputError, load_vehicle
from quadtune.firmware.base import known_firmwares, parse_firmware
from quadtune.firmware.propose import physical_bounds, physical_gains_of, propose

VEHICLES = ("paper_x", "racer_5in")


def _vehicle(name):
    return load_vehicle(ROOT / "datasets" / "vehicles" / f"{name}.toml")


class _ACPID:
    """AC_PID::update_all: target (FLTT), error (FLTE), derivative of the error (FLTD)."""

    def __init__(self, p, i, d, ff, imax, fltt, flte, fltd, dt):
        self.k = dict(p=p, i=i, d=d, ff=ff, imax=imax)
        self.a = {n: (1.0 if f <= 0 else dt / (dt + 1 / (2 * math.pi * f)))
                  for n, f in (("t", fltt), ("e", flte), ("d", fltd))}
        self.dt, self.target, self.error, self.deriv, self.integ = dt, None, 0.0, 0.0, 0.0

    def update(self, target, measurement):
        if self.target is None:   # reset: filters start at the first input
            self.target, self.error = target, target - measurement
            last = self.error
        else:
            self.target += self.a["t"] * (target - self.target)
            last = self.error
            self.error += self.a["e"] * ((self.target - measurement) - self.error)
            self.deriv += self.a["d"] * ((self.error - last) / self.dt - self.deriv)
        self.integ = float(np.clip(self.integ + self.k["i"] * self.error * self.dt,
                                   -self.k["imax"], self.k["imax"]))
        p, d = self.k["p"] * self.error, self.k["d"] * self.deriv
        return p, self.integ, d, self.k["ff"] * self.target


def _factors(vehicle):
    """add_motor(angle, yaw): roll cos(angle + 90), pitch cos(angle), yaw +-1; normalised 0.5."""
    p = vehicle.physical_params()
    ang = np.arctan2(p.rotor_xy[:, 1], p.rotor_xy[:, 0])
    f = np.column_stack([np.cos(ang + math.pi / 2), np.cos(ang), p.spins])
    return 0.5 * f / abs(f).max(axis=0)


def _read_mp(text):
    return {n: float(v) for n, v in (l.split(",") for l in text.splitlines()
                                     if l and not l.startswith("#"))}


@pytest.mark.parametrize("name", VEHICLES)
def test_file_torque_per_error_matches_the_gains_within_1_percent(name):
    v = _vehicle(name)
    g = Gains.from_dict(v.fc["gains"])
    if name == "paper_x":
        g = g.replace_axis("yaw", rate_i=0.2)   # keep ATC_RAT_YAW_I <= 1
    f = propose(v, g, "ardupilot@4.5")
    assert f.problems == ()
    prm = _read_mp(f.text)
    p = v.physical_params()
    lever = np.vstack([-p.rotor_xy[:, 1], p.rotor_xy[:, 0], p.c_m * p.spins])
    span = v.motor.thrust_max - v.motor.thrust_min
    tau = np.diag(lever @ _factors(v)) * span     # N m per unit axis command
    dt = 1 / 400
    for k, axis in enumerate(AXES):
        c = {"roll": "RLL", "pitch": "PIT", "yaw": "YAW"}[axis]
        gains = [prm[f"ATC_RAT_{c}_{t}"] for t in ("P", "I", "D", "FF", "IMAX", "FLTT", "FLTE",
                                                   "FLTD")]
        ga = getattr(g, axis)
        pid = _ACPID(*gains, dt)
        e = 0.01                                    # small: the integrator stays below IMAX
        out = [pid.update(e, 0.0) for _ in range(200)]
        assert out[0][0] * tau[k] / e == pytest.approx(ga.rate_p, rel=0.01)
        assert out[-1][1] * tau[k] / (e * 200 * dt) == pytest.approx(ga.rate_i, rel=0.01)
        if ga.rate_d > 0:   # D on the error: a measured ramp gives -D x slope once filtered
            pid, slope = _ACPID(*gains, dt), 2.0
            for n in range(400):
                _, _, d, _ = pid.update(0.0, slope * n * dt)
            assert -d * tau[k] / slope == pytest.approx(ga.rate_d, rel=0.01)


def test_normalised_factors_are_half(paper_vehicle):
    f = propose(paper_vehicle, Gains.from_dict(paper_vehicle.fc["gains"]), "ardupilot@4.5")
    assert np.allclose(abs(f.normalisation.motor_mix), 0.5)
    assert np.allclose(f.normalisation.motor_mix, _factors(paper_vehicle))
    assert f.structure.d_on == "error"


def test_reader_accepts_mission_planner_mavproxy_and_qgc(tmp_path):
    from quadtune.firmware.ardupilot import ADAPTER

    for text in ("ATC_RAT_RLL_P,0.135\n# c\n", "ATC_RAT_RLL_P     0.135\n",
                 "ATC_RAT_RLL_P\t0.135\n", "1\t1\tATC_RAT_RLL_P\t0.135\t9\n"):
        path = tmp_path / "x.param"
        path.write_text(text)
        assert ADAPTER.read(path) == {"ATC_RAT_RLL_P": 0.135}
    path.write_text("ATC_RAT_RLL_P = oops\n")
    with pytest.raises(InputError, match="x.param"):
        ADAPTER.read(path)


def test_unknown_firmware_lists_the_known_ones():
    with pytest.raises(InputError, match="betaflight@4.5"):
        parse_firmware("inav@7")
    with pytest.raises(InputError, match="px4@1.15"):
        parse_firmware("px4@0.9")
    assert parse_firmware("betaflight@4.5.1")[1] == "4.5"
    assert parse_firmware("Betaflight@2025.12.0")[1] == "2025.12"
    assert {"px4@1.15", "betaflight@4.3", "ardupilot@4.5"} <= set(known_firmwares())


def _representable(vehicle, firmware):
    """The vehicle's gains moved inside the firmware's physical bounds (what the NLP will do)."""
    b = physical_bounds(vehicle, firmware)
    g = Gains.from_dict(vehicle.fc["gains"])
    for axis in AXES:
        changes = {}
        for term, r in b.axis(axis).items():
            value = getattr(getattr(g, axis), term)
            if term == "rate_ff" or value == 0:
                continue
            lo, hi = r.low * 1.05, min(r.high, 1e9) * 0.95
            changes[term] = min(max(value, lo), hi)
        g = g.replace_axis(axis, **changes)
    return g


@pytest.mark.parametrize("name", VEHICLES)
@pytest.mark.parametrize("firmware", ["px4@1.13", "px4@1.16", "betaflight@4.3", "betaflight@4.5",
                                      "betaflight@2025.12", "ardupilot@4.3", "ardupilot@4.5"])
def test_every_value_in_range_and_torque_within_2_percent(name, firmware):
    """Inside the physical bounds nothing is out of range; P per rate error of the written file
    (rounded values, real normalisation) is the proposal's within 2 %."""
    v = _vehicle(name)
    g = _representable(v, firmware)
    f = propose(v, g, firmware)
    assert f.problems == (), f.problems
    for r in f.parameters:
        if not isinstance(r.written, str):
            assert (r.minimum is None or r.written >= r.minimum or r.written == 0) \
                and (r.maximum is None or r.written <= r.maximum), r
    flown = physical_gains_of(f)
    for axis in AXES:
        assert getattr(flown, axis).rate_p == pytest.approx(getattr(g, axis).rate_p, rel=0.02)
