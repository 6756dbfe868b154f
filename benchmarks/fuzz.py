"""Fuzzing of every input: no traceback, no hang, bad input refused, nothing impossible taken.

Files: mutation fuzzing of every importer and loader.

Each shipped real log (``datasets/real``, and the raw logs in ``../shared/data`` when present),
each generated recording and each vehicle file is mutated N times (truncation, byte flips,
zeroed block, duplicated block, garbage appended) and read back through the public readers
(:func:`quadtune.data.importers.read_ulog`, ``read_blackbox``, ``read_rcbench``,
:func:`quadtune.data.recording.load_recording`, :func:`quadtune.model.load_vehicle`). A recording
that loads is also interpreted against its vehicle (:func:`quadtune.stand.run.stand_run`, the
plausibility checks before any tune): ``refused`` there ends a run before a proposal,
``warned`` blocks FLASH. A case passes when it loads, warns or raises a
:class:`~quadtune.model.QuadtuneError`; any other exception is a traceback, a case over the time
limit a hang.

Inputs (:mod:`fuzz_inputs`): the flight-log path (header values; whole tunes of mutated logs,
where FLASH is a failure), ``compare``, spec files and ``TuneSpec`` (hypothesis), CLI options and
library calls (hypothesis), each with a catalogue of impossible inputs that must all be refused
(an accepted one is "silent"). Their work (fits, tunes) is replaced by a stop: they test the
checks before it.

    python benchmarks/fuzz.py [--mutants 30] [--timeout 20] [--seed 0] [--quick]
                              [--kind KIND ...] [--log-tunes 4]

Prints JSON with the counts per kind, the peak memory and the first failures; exits 1 on any
traceback, hang, silent acceptance or FLASH on mutated input.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import random
import shutil
import signal
import sys
import tempfile
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))   # fuzz_inputs beside it

SHARED = ROOT.parent / "shared" / "data"


# -- mutations ------------------------------------------------------------------------------

def truncate(data: bytes, rng: random.Random) -> bytes:
    """Cut the file at a random point (a download or a log write that stopped)."""
    return data[: rng.randrange(0, max(len(data), 1))]


def flip_bytes(data: bytes, rng: random.Random) -> bytes:
    """Flip 1-16 random bits (storage or transmission errors)."""
    if not data:
        return data
    out = bytearray(data)
    for _ in range(rng.randint(1, 16)):
        k = rng.randrange(len(out))
        out[k] ^= 1 << rng.randrange(8)
    return bytes(out)


def zero_block(data: bytes, rng: random.Random) -> bytes:
    """Zero a block of up to 4 kB (a lost flash page)."""
    if not data:
        return data
    k = rng.randrange(len(data))
    n = rng.randint(1, 4096)
    return data[:k] + bytes(min(n, len(data) - k)) + data[k + n:]


def duplicate_block(data: bytes, rng: random.Random) -> bytes:
    """Repeat a block of up to 4 kB in place (a logger that wrote a buffer twice)."""
    if not data:
        return data
    k = rng.randrange(len(data))
    n = rng.randint(1, 4096)
    return data[:k + n] + data[k:k + n] + data[k + n:]


def append_garbage(data: bytes, rng: random.Random) -> bytes:
    """Random bytes after the end (a file concatenated with something else)."""
    return data + bytes(rng.randrange(256) for _ in range(rng.randint(1, 2048)))


MUTATORS = (truncate, flip_bytes, zero_block, duplicate_block, append_garbage)


def mutants(data: bytes, n: int, rng: random.Random):
    """``n`` mutated copies of ``data``: (mutator name, bytes), cycling through the mutators."""
    for k in range(n):
        m = MUTATORS[k % len(MUTATORS)]
        yield m.__name__, m(data, rng)


# -- targets --------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True, kw_only=True)
class Target:
    """One file to mutate and the reader it goes through.

    ``companion`` is copied unchanged beside the mutant (a recording's sidecar, or the CSV of a
    mutated sidecar) under its own name.
    """

    kind: str            # ulog | blackbox | rcbench | recording | sidecar | vehicle
    path: Path
    companion: Path | None = None


def targets(quick: bool = False) -> list[Target]:
    """The shipped real logs and recordings, the generated recordings and the vehicle files."""
    out = []
    real = sorted((ROOT / "datasets" / "real").glob("*/*.csv"))
    generated = sorted((ROOT / "datasets" / "generated").glob("*.csv"))
    if quick:
        generated = generated[:1]
    for csv in real + generated:
        toml = csv.with_suffix(".toml")
        out.append(Target(kind="recording", path=csv, companion=toml))
        out.append(Target(kind="sidecar", path=toml, companion=csv))
    out += [Target(kind="vehicle", path=p) for p in sorted((ROOT / "datasets" / "vehicles").glob("*.toml"))]
    if SHARED.is_dir():
        ulogs = sorted((SHARED / "px4_ulog").glob("*.ulg"))
        bbls = sorted(p for p in (SHARED / "betaflight_blackbox").glob("*")
                      if p.suffix.lower() in (".bbl", ".bfl") and p.name != "btfl_all.bbl")
        stands = sorted((SHARED / "thrust_stand_single_motor").glob("*.csv"))[:2]
        if quick:
            ulogs, bbls, stands = ulogs[:1], bbls[:1], stands[:1]
        out += [Target(kind="ulog", path=p) for p in ulogs]
        out += [Target(kind="blackbox", path=p) for p in bbls]
        out += [Target(kind="rcbench", path=p) for p in stands]
    return out


def read(kind: str, path: Path):
    """Read ``path`` with the public reader of ``kind``."""
    if kind == "ulog":
        from quadtune.data.importers import read_ulog
        return read_ulog(path)
    if kind == "blackbox":
        from quadtune.data.importers import read_blackbox
        return read_blackbox(path)
    if kind == "rcbench":
        from quadtune.data.importers import read_rcbench
        return read_rcbench(path)
    if kind in ("recording", "sidecar"):
        from quadtune.data.recording import load_recording
        from quadtune.stand.run import stand_run
        csv = path if path.suffix == ".csv" else path.with_suffix(".csv")
        rec = load_recording(csv)
        if rec.vehicle_path() is None:
            return rec
        # the plausibility checks that stand between a recording and a tune: an InputError
        # here ends the run before any proposal, a warning blocks FLASH (FitQuality)
        run = stand_run(rec)
        if run.warnings:
            raise _Warned("; ".join(run.warnings))
        return run
    if kind == "vehicle":
        from quadtune.model import load_vehicle
        return load_vehicle(path)
    raise ValueError(kind)


# -- running --------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True, kw_only=True)
class Outcome:
    """What one mutant did: ``loaded``, ``refused`` (a QuadtuneError), ``traceback`` or ``hang``."""

    kind: str
    file: str
    mutation: str
    status: str
    message: str = ""
    seconds: float = 0.0


class _Timeout(Exception):
    pass


class _Warned(Exception):
    """Loaded, but a plausibility warning blocks FLASH."""


def _alarm(_signum, _frame):
    raise _Timeout()


@contextlib.contextmanager
def _deadline(timeout_s: float):
    """Raise :class:`_Timeout` in the block after ``timeout_s`` seconds [s] of wall time."""
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.setitimer(signal.ITIMER_REAL, timeout_s)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def _failure(exc: BaseException, timeout_s: float) -> tuple:
    """(status, message) of an exception that is not a refusal: a hang or a traceback."""
    if isinstance(exc, _Timeout):
        return "hang", f"no answer within {timeout_s:g} s"
    return "traceback", "".join(traceback.format_exception_only(type(exc), exc)).strip()[:500]


def run_case(target: Target, mutation: str, data: bytes, folder: Path, timeout_s: float) -> Outcome:
    """Write the mutant (and its companion) into ``folder`` and read it back."""
    from quadtune.model import QuadtuneError

    try:   # keep the layout under datasets/, so that a sidecar's relative vehicle path resolves
        rel = target.path.parent.relative_to(ROOT / "datasets")
        vehicles = folder / "datasets" / "vehicles"
        if not vehicles.exists():
            shutil.copytree(ROOT / "datasets" / "vehicles", vehicles)
        where = folder / "datasets" / rel
    except ValueError:
        where = folder
    where.mkdir(parents=True, exist_ok=True)
    path = where / target.path.name
    path.write_bytes(data)
    if target.companion is not None:
        shutil.copyfile(target.companion, where / target.companion.name)
    t0 = time.perf_counter()
    try:
        with _deadline(timeout_s), open(os.devnull, "w") as quiet, \
                contextlib.redirect_stdout(quiet):   # pyulog prints
            read(target.kind, path)
        status, msg = "loaded", ""
    except QuadtuneError as exc:
        status, msg = "refused", str(exc).splitlines()[0][:300]
    except _Warned as exc:
        status, msg = "warned", str(exc)[:300]
    except Exception as exc:   # noqa: BLE001 - what the fuzzer looks for
        status, msg = _failure(exc, timeout_s)
    return Outcome(kind=target.kind, file=target.path.name, mutation=mutation, status=status,
                   message=msg, seconds=time.perf_counter() - t0)


def run_input(case, timeout_s: float) -> Outcome:
    """Read one input of :mod:`fuzz_inputs` (its work replaced by a stop, but for
    ``log_tune``): ``accepted``, ``refused``, ``traceback``, ``hang``, ``silent`` (an impossible
    input accepted) or ``flash`` (a mutated input tuned to FLASH)."""
    from quadtune.model import QuadtuneError

    from fuzz_inputs import FlashOnMutant, Started, no_work

    t0 = time.perf_counter()
    try:
        with _deadline(timeout_s), open(os.devnull, "w") as quiet, \
                contextlib.redirect_stdout(quiet), \
                (contextlib.nullcontext() if case.kind == "log_tune" else no_work()):
            case.call()
        status, msg = "accepted", ""
    except Started:
        status, msg = "accepted", "the checks pass: the work would start"
    except QuadtuneError as exc:
        status, msg = "refused", str(exc).splitlines()[0][:300]
    except FlashOnMutant as exc:
        status, msg = "flash", str(exc)
    except Exception as exc:   # noqa: BLE001 - what the fuzzer looks for
        status, msg = _failure(exc, timeout_s)
    if case.impossible and status == "accepted":
        status, msg = "silent", f"an impossible input was accepted: {case.name}"
    return Outcome(kind=case.kind, file=case.name[:120], mutation="catalogue" if case.impossible
                   else "random", status=status, message=msg,
                   seconds=time.perf_counter() - t0)


def fuzz(n_mutants: int = 30, seed: int = 0, timeout_s: float = 20.0, quick: bool = False,
         only: tuple = (), log_tunes: int = 4) -> list[Outcome]:
    """Run ``n_mutants`` mutants of every file target and ``n_mutants`` random inputs (plus
    the catalogue) of every input kind (``log_tunes`` whole tunes per part of a log); returns
    every outcome."""
    import warnings

    from fuzz_inputs import KINDS, input_cases

    rng = random.Random(seed)
    out = []
    with tempfile.TemporaryDirectory(prefix="quadtune_fuzz_") as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for target in targets(quick):
            if only and target.kind not in only:
                continue
            data = target.path.read_bytes()
            for k, (mutation, mutant) in enumerate(mutants(data, n_mutants, rng)):
                folder = Path(tmp) / f"{target.kind}_{target.path.stem}_{k}"
                folder.mkdir()
                out.append(run_case(target, mutation, mutant, folder, timeout_s))
                shutil.rmtree(folder, ignore_errors=True)
        for kind in KINDS:
            if (only and kind not in only) or (kind == "log_tune" and not log_tunes):
                continue
            n = log_tunes if kind == "log_tune" else n_mutants
            limit = max(timeout_s, 120.0) if kind == "log_tune" else timeout_s
            for case in input_cases(kind, Path(tmp) / kind, n, seed):
                out.append(run_input(case, limit))
    return out


def summarise(outcomes: list[Outcome]) -> dict:
    """Counts per kind and status, the slowest case and the first failures."""
    counts: dict = {}
    for o in outcomes:
        counts.setdefault(o.kind, {}).setdefault(o.status, 0)
        counts[o.kind][o.status] += 1
    bad = [dataclasses.asdict(o) for o in outcomes if o.status in FAILURES]
    return {"cases": len(outcomes), "counts": counts,
            "tracebacks": sum(o.status == "traceback" for o in outcomes),
            "hangs": sum(o.status == "hang" for o in outcomes),
            "silent": sum(o.status == "silent" for o in outcomes),
            "flash_on_mutated_input": sum(o.status == "flash" for o in outcomes),
            "catalogue_refused": sum(o.mutation == "catalogue" and o.status == "refused"
                                     for o in outcomes),
            "slowest_s": max((o.seconds for o in outcomes), default=0.0),
            "failures": bad[:20]}


FAILURES = ("traceback", "hang", "silent", "flash")
"""The statuses that fail the fuzzer."""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mutants", type=int, default=30, help="mutants per file (default 30)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timeout", type=float, default=20.0, help="seconds per case (default 20)")
    ap.add_argument("--quick", action="store_true", help="one file per kind")
    ap.add_argument("--kind", action="append", default=[], help="only this target kind")
    ap.add_argument("--log-tunes", type=int, default=4,
                    help="whole tunes of mutated logs per part (table, sidecar; default 4)")
    args = ap.parse_args(argv)
    import resource

    t0 = time.perf_counter()
    outcomes = fuzz(args.mutants, args.seed, args.timeout, args.quick, tuple(args.kind),
                    args.log_tunes)
    result = {"benchmark": "fuzz", "mutants_per_file": args.mutants, "seed": args.seed,
              "wall_s": time.perf_counter() - t0,
              "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
              **summarise(outcomes)}
    print(json.dumps(result, indent=2))
    return 1 if any(result[k] for k in ("tracebacks", "hangs", "silent",
                                        "flash_on_mutated_input")) else 0


if __name__ == "__main__":
    sys.exit(main())
