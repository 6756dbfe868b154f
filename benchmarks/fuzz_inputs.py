"""The input kinds :mod:`fuzz` adds to the file mutations: the flight-log path (header values
and the whole tune), ``compare``, spec files, CLI options and library calls.

Each kind has a catalogue of impossible inputs, every one of which must be refused (a
:class:`~quadtune.model.QuadtuneError`, or the CLI's exit 2 in one line), and random inputs
(mutated files, hypothesis strategies for :class:`~quadtune.TuneSpec` and the verbs' arguments)
that must be accepted or refused, never a traceback or a hang. The work an accepted input would
start (the fits and the tune) is replaced by a stop (:func:`no_work`): these kinds test what
stands before it, fast. The ``log_tune`` kind runs whole tunes of mutated logs and counts a
FLASH verdict on mutated input as a failure.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import math
import random
import shutil
import tomllib
from pathlib import Path

import tomli_w

ROOT = Path(__file__).resolve().parents[1]
BF_LOG = ROOT / "datasets" / "real" / "bf_gecko_flips" / "bf_gecko_flips"
PX4_LOG = ROOT / "datasets" / "real" / "px4_sample_hand_roll" / "px4_sample_hand_roll"
STAND = ROOT / "datasets" / "generated" / "paper_pitch_fig16"
SPEC = ROOT / "datasets" / "tune_spec.toml"
VEHICLE = ROOT / "datasets" / "vehicles" / "paper_x.toml"
KINDS = ("log_header", "compare", "spec", "cli", "library", "log_tune")
"""The kinds of this module (``log_tune`` runs whole tunes: the full run only)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class Case:
    """One input: ``call()`` reads it as a user would; ``impossible`` ones must be refused."""

    kind: str
    name: str
    call: object
    impossible: bool = False


class Started(Exception):
    """The input passed every check and the work (a fit, a tune) would start now."""


def _stop(*args, **kwargs):
    raise Started()


@contextlib.contextmanager
def no_work():
    """Replace the fits and the tune by :class:`Started` (the checks before them run)."""
    import quadtune.app.api as api
    import quadtune.app.pipeline as pipeline
    import quadtune.flightlog.prepare as prepare
    import quadtune.identify.check as check
    import quadtune.identify.fit as fit
    import quadtune.identify.plan as plan
    import quadtune.identify.rate_loop as rate_loop
    import quadtune.stand.simulate as simulate

    patches = [(prepare, "fit_rate_loop"), (rate_loop, "fit_rate_loop"), (pipeline, "tune"),
               (pipeline, "fit"), (fit, "fit"), (api, "_fit_runs"),
               (plan, "candidates"), (check, "run_information"),
               (simulate, "simulate_setpoints"), (simulate, "simulate_manoeuvre")]
    saved = [(m, n, getattr(m, n)) for m, n in patches]
    try:
        for m, n in patches:
            setattr(m, n, _stop)
        yield
    finally:
        for m, n, f in saved:
            setattr(m, n, f)


# -- the flight-log header ------------------------------------------------------------------

def _log_copy(folder: Path, edit=None, base: Path = BF_LOG, name: str = "log") -> Path:
    """A copy of a converted log whose sidecar ``edit(meta)`` changed."""
    meta = tomllib.loads(base.with_suffix(".toml").read_text(encoding="utf-8"))
    if edit is not None:
        edit(meta)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{name}.toml").write_text(tomli_w.dumps(meta), encoding="utf-8")
    shutil.copy(base.with_suffix(".csv"), folder / f"{name}.csv")
    return folder / f"{name}.csv"


def _set(table, key, value):
    def edit(meta):
        where = meta["fc"] if table == "fc" else meta["fc"]["native"]
        where[key] = value
    return edit


_IMPOSSIBLE_BF = [("p_roll", -5), ("p_roll", 255), ("i_pitch", 1e9), ("d_yaw", -1),
                  ("f_roll", 5000), ("p_pitch", math.nan), ("p_roll", "a"), ("i_yaw", True),
                  ("pidsum_limit", 0), ("pidsum_limit_yaw", 5000), ("dterm_lowpass_hz", -20),
                  ("dterm_lowpass2_hz", math.inf)]
_IMPOSSIBLE_PX4 = [("MC_ROLLRATE_K", 0.0), ("MC_ROLLRATE_P", -0.1), ("MC_PITCHRATE_D", -1.0),
                   ("MC_YAWRATE_P", 3.0), ("IMU_DGYRO_CUTOFF", -5.0), ("MC_ROLLRATE_I", "x")]
_RANDOM_VALUES = (0, -1, 1, 1e9, -1e9, math.nan, math.inf, "", "a,b,c", True, 0.5, 250, 200)


def _open(path):
    from quadtune.flightlog.prepare import open_log

    return open_log(path)


def log_header_cases(folder: Path, n: int, rng: random.Random) -> list:
    out = []
    for key, value in _IMPOSSIBLE_BF:
        p = _log_copy(folder / f"bf_{key}_{value!r}", _set("native", key, value))
        out.append(Case(kind="log_header", name=f"betaflight {key} = {value!r}",
                        call=lambda p=p: _open(p), impossible=True))
    for key, value in _IMPOSSIBLE_PX4:
        p = _log_copy(folder / f"px4_{key}_{value!r}", _set("native", key, value), base=PX4_LOG)
        out.append(Case(kind="log_header", name=f"px4 {key} = {value!r}",
                        call=lambda p=p: _open(p), impossible=True))
    for name, edit in (("8 motors", _set("fc", "motor_count", 8)),
                       ("header not numbers", _set("fc", "header_problems",
                                                   ["header rollPID = 'a,b,c'"]))):
        p = _log_copy(folder / name.replace(" ", "_"), edit)
        out.append(Case(kind="log_header", name=name, call=lambda p=p: _open(p), impossible=True))
    for k in range(n):
        base = (BF_LOG, PX4_LOG)[k % 2]
        native = tomllib.loads(base.with_suffix(".toml").read_text())["fc"]["native"]
        key = rng.choice(sorted(native))
        value = rng.choice(_RANDOM_VALUES)
        p = _log_copy(folder / f"random_{k}", _set("native", key, value), base=base)
        out.append(Case(kind="log_header", name=f"random {base.name} {key} = {value!r}",
                        call=lambda p=p: _open(p)))
    return out


# -- compare ---------------------------------------------------------------------------------

def _compare(a, b, out):
    from quadtune.flightlog.pair import compare_flight_logs

    return compare_flight_logs(a, b, out)


def compare_cases(folder: Path, n: int, rng: random.Random) -> list:
    a = _log_copy(folder / "a", name="a")
    other = _set("native", "p_roll", 40)
    out = [Case(kind="compare", name="other gains", call=lambda: _compare(
        a, _log_copy(folder / "b", other, name="b"), folder / "out"))]

    def craft(meta):
        meta["fc"]["native"]["p_roll"] = 40
        meta["fc"]["craft_name"] = "another craft"

    impossible = {
        "the same gains": _log_copy(folder / "same", name="same"),
        "another craft": _log_copy(folder / "craft", craft, name="craft"),
        "an impossible header": _log_copy(folder / "bad", _set("native", "p_roll", -5),
                                          name="bad"),
        "a stand recording": STAND.with_suffix(".csv"),
        "a missing file": folder / "missing.csv",
        "a PX4 log": PX4_LOG.with_suffix(".csv"),
    }
    for name, b in impossible.items():
        out.append(Case(kind="compare", name=name, impossible=True,
                        call=lambda b=b: _compare(a, b, folder / "out")))
    native = tomllib.loads(BF_LOG.with_suffix(".toml").read_text())["fc"]["native"]
    for k in range(n):
        key, value = rng.choice(sorted(native)), rng.choice(_RANDOM_VALUES)
        b = _log_copy(folder / f"r{k}", _set("native", key, value), name=f"r{k}")
        out.append(Case(kind="compare", name=f"random {key} = {value!r}",
                        call=lambda b=b: _compare(a, b, folder / "out")))
    return out


# -- spec files ------------------------------------------------------------------------------

IMPOSSIBLE_SPEC = [
    "payload_range_kg = [0.2, 0.0, -3]", "payload_range_kg = [nan, 0.2, 3]",
    "payload_range_kg = [0, 0.2, 0]", "payload_range_kg = [0, 0.2, 2.5]",
    "payload_range_kg = [0, 0.2, 10000000]", "payload_mass_kg = 1e9", "payload_mass_kg = -1",
    'de_baseline = "no"', 'tie_roll_pitch = "yes"', "multistart = 1000000000000",
    "multistart = -1", "max_iter = 0", "de_maxiter = 0", "seed = -1", "variables = []",
    'variables = ["rate_p", "rate_p"]', 'variables = ["rate_q"]', "overshoot_max = 3",
    "phase_margin_deg = 0.87", "headroom = 0.6", "duration_s = -1", "trust_factor = 0.5",
    'firmware = "betaflight@"', 'firmware = "px4@99"', 'firmware = "betaflight@4.5x"',
    "[axis_weights]\nroll = -1.0", "[axis_weights]\nroll = 0.0\npitch = 0.0\nyaw = 0.0",
    "[disturbance_nm]\nroll = -0.1", "[step_deg]\nroll = 0.0", "unknown_setting = 1",
    "payload_offset_m = [9.0, 0.0, 0.0]", 'reference = "chirp"',
]


def _spec_from(folder: Path, text: bytes):
    from quadtune.tuning.spec import TuneSpec

    path = folder / "spec.toml"
    path.write_bytes(text)
    spec = TuneSpec.from_toml(path)
    spec.all_scenarios()
    assert TuneSpec.from_dict(spec.to_dict()) == spec, "the spec does not read back"
    return spec


def spec_cases(folder: Path, n: int, rng: random.Random) -> list:
    from fuzz import mutants

    folder.mkdir(parents=True, exist_ok=True)
    out = [Case(kind="spec", name=line.replace("\n", "; "), impossible=True,
                call=lambda t=line: _spec_from(folder, t.encode() + b"\n"))
           for line in IMPOSSIBLE_SPEC]
    out.append(Case(kind="spec", name="not UTF-8", impossible=True,
                    call=lambda: _spec_from(folder, b"headroom = 0.1\n# \xff\xfe\n")))
    data = SPEC.read_bytes()
    out += [Case(kind="spec", name=f"mutated ({m})", call=lambda d=d: _spec_from(folder, d))
            for m, d in mutants(data, n, rng)]
    return out


def tunespec_examples(n: int, seed: int) -> list:
    """``n`` keyword sets for TuneSpec drawn by hypothesis (fixed seed): each field missing or
    a value of any JSON-like type, valid ones among them."""
    from hypothesis import HealthCheck, given, seed as hypothesis_seed, settings
    from hypothesis import strategies as st

    from quadtune.tuning.spec import TuneSpec

    anything = st.one_of(
        st.none(), st.booleans(), st.integers(-10 ** 13, 10 ** 13),
        st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=6),
        st.lists(st.floats(-1e3, 1e3) | st.integers(-5, 30), max_size=4),
        st.dictionaries(st.sampled_from(["roll", "pitch", "yaw", "x"]),
                        st.floats(allow_nan=True) | st.integers(-5, 5), max_size=3))
    names = [f.name for f in dataclasses.fields(TuneSpec)] + ["unknown_kw"]
    examples = []

    @hypothesis_seed(seed)
    @settings(max_examples=n, database=None, deadline=None,
              suppress_health_check=list(HealthCheck))
    @given(st.dictionaries(st.sampled_from(names), anything, max_size=4))
    def collect(kwargs):
        examples.append(kwargs)

    collect()
    return examples[:n]


def _tunespec(kwargs):
    from quadtune.tuning.spec import TuneSpec

    spec = TuneSpec(**kwargs)
    spec.all_scenarios()
    assert TuneSpec.from_dict(spec.to_dict()) == spec, "the spec does not read back"
    return spec


# -- CLI options -----------------------------------------------------------------------------

def _cli(argv):
    """``quadtune ARGV`` in this process: its exit status, stderr one line on refusal."""
    from quadtune.app.cli import main

    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        try:
            status = main([str(a) for a in argv])
        except SystemExit as exc:             # argparse's usage errors: exit 2, two lines
            status = exc.code
    text = err.getvalue()
    if "Traceback" in text:
        raise AssertionError(f"a traceback on stderr: {text[-300:]}")
    if status == 2:
        from quadtune.model import InputError

        raise InputError(text.strip().splitlines()[-1] if text.strip() else "exit 2")
    return status


def cli_argvs(out: Path) -> list:
    rec, log, veh = STAND.with_suffix(".csv"), BF_LOG.with_suffix(".csv"), VEHICLE
    bad = []
    for fw in ("betaflight@", "betaflight@3.1", "betaflight@4.5x", "px4@99", "inav@7", "@4.5", ""):
        bad += [["tune", rec, "--firmware", fw, "--out", out], ["tune", log, "--firmware", fw,
                                                                "--out", out]]
    for mass in ("nan", "-1", "inf", "1e9", "x"):
        bad.append(["vehicle", veh, "--payload-mass", mass])
    for offset in ("a,b,c", "1,2", "nan,0,0", "9,0,0", "0,0"):
        bad.append(["vehicle", veh, "--payload-mass", "0.1", "--payload-offset", offset])
    bad += [["vehicle", veh, "--payload-offset", "0,0,0.05"],
            ["batch", out.parent, "--jobs", "0", "--out", out],
            ["batch", out.parent, "--jobs", "-1", "--out", out],
            ["fit", rec, "--validation", "nan", "--out", out],
            ["fit", rec, "--validation", "0.95", "--out", out],
            ["fit", rec, "--fix", "c_m=nan", "--out", out],
            ["fit", rec, "--fix", "c_m", "--out", out],
            ["fit", rec, "--free", "bogus", "--out", out],
            ["fit-rate", log, "--horizon", "0", "--out", out],
            ["fit-rate", log, "--horizon", "nan", "--out", out],
            ["simulate", "--vehicle", veh, "--setpoint", "pitch=nan", "--out", out / "s.csv"],
            ["simulate", "--vehicle", veh, "--setpoint", "roll=1e9", "--out", out / "s.csv"],
            ["simulate", "--vehicle", veh, "--setpoint", "bogus=1", "--out", out / "s.csv"],
            ["simulate", "--vehicle", veh, "--duration", "-1", "--setpoint", "pitch=5",
             "--out", out / "s.csv"],
            ["simulate", "--vehicle", veh, "--duration", "nan", "--setpoint", "pitch=5",
             "--out", out / "s.csv"],
            ["tune", rec, "--reference", "chirp", "--out", out],
            ["tune", rec, "--payload-mass", "-0.1", "--out", out]]
    return bad


def cli_examples(n: int, seed: int, out: Path) -> list:
    """``n`` random command lines (hypothesis, fixed seed): a command and option values drawn
    from numbers, words and the shipped files."""
    from hypothesis import HealthCheck, given, seed as hypothesis_seed, settings
    from hypothesis import strategies as st

    files = [str(STAND.with_suffix(".csv")), str(BF_LOG.with_suffix(".csv")), str(VEHICLE),
             str(SPEC), "missing.csv"]
    value = st.one_of(st.sampled_from(["nan", "inf", "-1", "0", "1e9", "0.1", "px4@1.16",
                                       "betaflight@4.2", "x", ",,", "pitch=5", "a=b"]),
                      st.floats(allow_nan=True).map(repr), st.sampled_from(files))
    options = {"tune": ["--firmware", "--payload-mass", "--payload-offset", "--spec",
                        "--reference", "--free", "--fix"],
               "fit": ["--free", "--fix", "--validation", "--mode", "--vehicle"],
               "vehicle": ["--payload-mass", "--payload-offset"],
               "simulate": ["--setpoint", "--duration", "--manoeuvre", "--payload-mass"],
               "fit-rate": ["--horizon"]}
    examples = []

    @hypothesis_seed(seed)
    @settings(max_examples=n, database=None, deadline=None,
              suppress_health_check=list(HealthCheck))
    @given(st.sampled_from(sorted(options)), st.data())
    def collect(command, data):
        opts = data.draw(st.lists(st.sampled_from(options[command]), max_size=3, unique=True))
        argv = [command]
        if command == "simulate":
            argv += ["--vehicle", str(VEHICLE), "--out", str(out / "s.csv")]
        else:
            argv.append(data.draw(st.sampled_from(files)))
            if command != "vehicle":
                argv += ["--out", str(out)]
        for o in opts:
            argv += [o, data.draw(value)]
        examples.append(argv)

    collect()
    return examples[:n]


# -- library calls ---------------------------------------------------------------------------

def library_catalogue() -> list:
    import quadtune as qt

    rec = str(STAND.with_suffix(".csv"))
    return [
        ("fit(None)", lambda: qt.fit(None)), ("fit(42)", lambda: qt.fit(42)),
        ("fit([rec, 42])", lambda: qt.fit([rec, 42])), ("tune(42)", lambda: qt.tune(42)),
        ("load_recording(42)", lambda: qt.load_recording(42)),
        ("fit(vehicle=3)", lambda: qt.fit(rec, vehicle=3)),
        ("tune(vehicle=3)", lambda: qt.tune(rec, vehicle=3)),
        ("fit(vehicle=missing)", lambda: qt.fit(rec, vehicle="missing.toml")),
        ("tune(do_fit='no')", lambda: qt.tune(rec, do_fit="no")),
        ("tune(spec={})", lambda: qt.tune(rec, spec={})),
        ("tune(payload=0.1)", lambda: qt.tune(rec, payload=0.1)),
        ("fit(bogus=1)", lambda: qt.fit(rec, bogus=1)),
        ("TuneSpec(unknown_kw=1)", lambda: qt.TuneSpec(unknown_kw=1)),
        ("Payload(-1)", lambda: qt.Payload(-1.0)), ("Payload(nan)", lambda: qt.Payload(math.nan)),
        ("Scenario(inertia_scale=0)", lambda: qt.Scenario("x", inertia_scale=0)),
        ("Scenario(mass=1)", lambda: qt.Scenario("x", mass=1)),
        ("propose(vehicle=3)", lambda: qt.propose(3, None, "px4")),
        ("propose(firmware=px4@99)", lambda: qt.propose(str(VEHICLE), None, "px4@99")),
        ("read_params(px4@99)", lambda: qt.read_params(rec, "px4@99")),
        ("load_vehicle(42)", lambda: qt.load_vehicle(42)),
        ("load_recording(allow_gaps='yes')", lambda: qt.load_recording(rec, allow_gaps="yes")),
        ("plan(42, 10)", lambda: qt.plan(42, 10)), ("plan(None, 10)", lambda: qt.plan(None, 10)),
        ("plan(duration_s=-3)", lambda: qt.plan(str(VEHICLE), -3)),
        ("plan(duration_s=nan)", lambda: qt.plan(str(VEHICLE), math.nan)),
        ("plan(cmd_range=(0.9, 0.1))", lambda: qt.plan(str(VEHICLE), 10, cmd_range=(0.9, 0.1))),
        ("plan(free=['nope'])", lambda: qt.plan(str(VEHICLE), 10, free=["nope"])),
        ("plan(bogus=1)", lambda: qt.plan(str(VEHICLE), 10, bogus=1)),
        ("check(42)", lambda: qt.check(42)), ("check(vehicle=3)", lambda: qt.check(rec, vehicle=3)),
        ("check(free=['nope'])", lambda: qt.check(rec, free=["nope"])),
        ("check(fixed=path)", lambda: qt.check(rec, fixed=rec)),
        ("plan(fixed={'ixx': nan})", lambda: qt.plan(str(VEHICLE), 10, fixed={"ixx": math.nan})),
        ("plan(fixed=free)", lambda: qt.plan(str(VEHICLE), 10, fixed={"iyy": 0.01})),
    ]


def library_examples(n: int, seed: int) -> list:
    """``n`` random calls of the verbs (hypothesis, fixed seed): arguments of any type, paths
    that exist or not, keyword arguments valid or not."""
    from hypothesis import HealthCheck, given, seed as hypothesis_seed, settings
    from hypothesis import strategies as st

    import quadtune as qt

    junk = st.one_of(st.none(), st.booleans(), st.integers(), st.floats(allow_nan=True),
                     st.text(max_size=8), st.sampled_from([str(STAND.with_suffix(".csv")),
                                                           str(VEHICLE), "missing.csv"]),
                     st.lists(st.integers(), max_size=2))
    verbs = {"fit": (qt.fit, ["vehicle", "free", "fixed", "mode", "validation_fraction",
                              "nonsense"]),
             "tune": (qt.tune, ["vehicle", "do_fit", "payload", "spec", "nonsense"]),
             "load_recording": (qt.load_recording, ["resample_hz", "allow_gaps", "nonsense"]),
             "load_vehicle": (qt.load_vehicle, []),
             "check": (qt.check, ["vehicle", "free", "fixed", "nonsense"]),
             "plan": (lambda v, **k: qt.plan(v, 10.0, **k),
                      ["free", "fixed", "like", "cmd_range", "angle_range_deg",
                       "validation_fraction", "nonsense"]),
             "read_params": (lambda p, **k: qt.read_params(p, "px4@1.16", **k), [])}
    examples = []

    @hypothesis_seed(seed)
    @settings(max_examples=n, database=None, deadline=None,
              suppress_health_check=list(HealthCheck))
    @given(st.sampled_from(sorted(verbs)), junk, st.data())
    def collect(verb, first, data):
        func, keys = verbs[verb]
        kwargs = data.draw(st.dictionaries(st.sampled_from(keys), junk, max_size=2)) if keys \
            else {}
        examples.append((f"{verb}({first!r:.40}, **{kwargs!r:.80})",
                         lambda f=func, a=first, k=kwargs: f(a, **k)))

    collect()
    return examples[:n]


# -- the whole log path ----------------------------------------------------------------------

def _tune_log(csv: Path, out: Path):
    from quadtune.app.commands import tune_log_to_folder

    result = tune_log_to_folder(csv, out, report=False).result
    if result.verdict == "FLASH":
        raise FlashOnMutant(f"FLASH on a mutated log ({csv.name})")
    return result


class FlashOnMutant(Exception):
    """A mutated input was tuned to FLASH."""


def log_tune_cases(folder: Path, n: int, rng: random.Random) -> list:
    from fuzz import mutants

    out = []
    for part in (".csv", ".toml"):
        data = BF_LOG.with_suffix(part).read_bytes()
        for k, (m, mutant) in enumerate(mutants(data, n, rng)):
            where = folder / f"{part[1:]}_{k}"
            where.mkdir(parents=True)
            shutil.copy(BF_LOG.with_suffix(".toml" if part == ".csv" else ".csv"),
                        where / ("log.toml" if part == ".csv" else "log.csv"))
            (where / f"log{part}").write_bytes(mutant)
            out.append(Case(kind="log_tune", name=f"{part[1:]} {m}",
                            call=lambda w=where: _tune_log(w / "log.csv", w / "out")))
    return out


def input_cases(kind: str, folder: Path, n: int, seed: int) -> list:
    """The catalogue and ``n`` random inputs of ``kind`` (files made in ``folder``)."""
    rng = random.Random(seed)
    folder.mkdir(parents=True, exist_ok=True)
    if kind == "log_header":
        return log_header_cases(folder, n, rng)
    if kind == "compare":
        return compare_cases(folder, n, rng)
    if kind == "spec":
        return spec_cases(folder, n, rng) + [
            Case(kind="spec", name=f"TuneSpec(**{kw!r:.80})", call=lambda kw=kw: _tunespec(kw))
            for kw in tunespec_examples(n, seed)]
    if kind == "cli":
        out = folder / "out"
        return ([Case(kind="cli", name=" ".join(map(str, a[:4])), impossible=True,
                      call=lambda a=a: _cli(a)) for a in cli_argvs(out)]
                + [Case(kind="cli", name=" ".join(a[:6]), call=lambda a=a: _cli(a))
                   for a in cli_examples(n, seed, out)])
    if kind == "library":
        return ([Case(kind="library", name=name, call=call, impossible=True)
                 for name, call in library_catalogue()]
                + [Case(kind="library", name=name, call=call)
                   for name, call in library_examples(n, seed)])
    if kind == "log_tune":
        return log_tune_cases(folder, n, rng)
    raise ValueError(kind)
