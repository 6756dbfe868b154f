"""Batch tuning: wall time of 20 single-recording groups with 1 and with 2 worker processes.

Makes 20 recordings in a temporary folder from the emulated ones in datasets/generated (the four
without payload, cropped to 8..12 s from the start), each with its own small change of the roll
D cut-off in ``[fc.gains.roll]`` so that every recording is its own group. A warm-up batch over
two of them compiles the CasADi functions into the cache first (not timed); then the same 20
groups run with ``--jobs-a`` and with ``--jobs-b`` workers into fresh output folders. Prints JSON
with both wall times, the speed-up and whether both runs proposed the same gains, and for each
run the CPU time of the batch (its groups' workers and the main process), the cores it kept busy
and the cores that other processes of the machine kept busy meanwhile (``/proc/stat``): a
speed-up below the number of workers while other processes are busy is contention for the cores.

    python benchmarks/batch.py [--jobs-a 1] [--jobs-b 2] [--groups 20] [--report none|html|pdf]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from quadtune.app.batch import batch  # noqa: E402
from quadtune.tuning.tune import TuneSpec  # noqa: E402

GEN = ROOT / "datasets" / "generated"
VEHICLE = ROOT / "datasets" / "vehicles" / "paper_x.toml"
SOURCES = ("paper_pitch_fig16", "paper_roll_fig16", "paper_ident_chirp", "paper_yaw_steps")
RATE_HZ = 500


def make_inputs(folder: Path, n: int) -> list[Path]:
    """``n`` cropped copies of the generated recordings, each with distinct FC gains."""
    made = []
    for k in range(n):
        src = SOURCES[k % len(SOURCES)]
        seconds = 8 + (k // len(SOURCES)) % 5                 # 8 .. 12 s
        lines = (GEN / f"{src}.csv").read_text().splitlines()
        rows = min(len(lines) - 1, seconds * RATE_HZ)
        dest = folder / f"rec{k:02d}_{src}_{seconds}s.csv"
        dest.write_text("\n".join(lines[:rows + 1]) + "\n")
        toml = (GEN / f"{src}.toml").read_text()
        toml = toml.replace('file = "../vehicles/paper_x.toml"', f'file = "{VEHICLE.as_posix()}"')
        toml = toml.replace("d_cutoff_hz = 60.0", f"d_cutoff_hz = {60.0 + 0.25 * (k + 1):.2f}", 1)
        dest.with_suffix(".toml").write_text(toml)
        made.append(dest)
    return made


def _machine_busy_s() -> float | None:
    """CPU time [s] all processes of the machine have used (``/proc/stat``), or None."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()[1:]
    except OSError:
        return None
    ticks = [int(v) for v in fields]
    idle = ticks[3] + (ticks[4] if len(ticks) > 4 else 0)
    return (sum(ticks[:8]) - idle) / os.sysconf("SC_CLK_TCK")


def _own_cpu_s() -> float:
    """CPU time [s] of this process."""
    return time.process_time()


def _gains(out: Path, summary) -> dict:
    return {g.name: json.loads((out / g.name / "gains.json").read_text())["after"]
            for g in summary.groups if g.status == "tuned"}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs-a", type=int, default=1, help="workers of the first run")
    ap.add_argument("--jobs-b", type=int, default=2, help="workers of the second run")
    ap.add_argument("--groups", type=int, default=20, help="recordings (= groups)")
    ap.add_argument("--report", choices=("none", "html", "pdf"), default="html",
                    help="report per group (default html, no PDF)")
    ap.add_argument("--full-spec", action="store_true",
                    help="the default TuneSpec (DE baseline, multi-start) instead of the quick one")
    args = ap.parse_args(argv)
    spec = TuneSpec() if args.full_spec else TuneSpec(de_baseline=False, multistart=0)
    options = dict(spec=spec, progress=False, report=args.report != "none",
                   report_pdf=args.report == "pdf")
    with tempfile.TemporaryDirectory(prefix="quadtune_bench_batch_") as tmp:
        tmp = Path(tmp)
        inputs = tmp / "in"
        inputs.mkdir()
        make_inputs(inputs, args.groups)
        warm_in = tmp / "warm_in"
        warm_in.mkdir()
        make_inputs(warm_in, 2)
        t0 = time.perf_counter()
        batch(warm_in, tmp / "warm_out", jobs=1, **options)
        warm_s = time.perf_counter() - t0
        runs = {}
        for label, jobs in (("a", args.jobs_a), ("b", args.jobs_b)):
            out = tmp / f"out_{label}"
            busy0, own0 = _machine_busy_s(), _own_cpu_s()
            t0 = time.perf_counter()
            summary = batch(inputs, out, jobs=jobs, **options)
            wall = time.perf_counter() - t0
            # the workers' CPU time, as each measured it for its groups, plus this process's
            own = _own_cpu_s() - own0 + sum(g.cpu_time_s for g in summary.groups)
            busy = _machine_busy_s()
            others = None if busy0 is None else max(busy - busy0 - own, 0.0) / wall
            runs[label] = {"jobs": jobs, "wall_s": wall, "summary": summary, "out": out,
                           "cpu_s": own, "others": others}
        a, b = runs["a"], runs["b"]
        same = _gains(a["out"], a["summary"]) == _gains(b["out"], b["summary"])
        result = {
            "benchmark": "batch", "machine": platform.machine(), "cpus": os.cpu_count(),
            "python": platform.python_version(), "groups": args.groups,
            "spec": "full" if args.full_spec else "quick (no DE baseline, no random starts)",
            "report": args.report, "warm_up_s": warm_s,
            "runs": [{"jobs": r["jobs"], "wall_s": round(r["wall_s"], 2),
                      "tuned": sum(g.status == "tuned" for g in r["summary"].groups),
                      "failures": len(r["summary"].failures),
                      "cpu_s": round(r["cpu_s"], 1),
                      "batch_cores": round(r["cpu_s"] / r["wall_s"], 2),
                      "other_processes_cores": None if r["others"] is None
                      else round(r["others"], 2),
                      "median_group_s": round(statistics.median(
                          g.wall_time_s for g in r["summary"].groups), 2)}
                     for r in (a, b)],
            "speedup": round(a["wall_s"] / b["wall_s"], 3),
            "target_speedup": 1.7,
            "same_gains": same,
        }
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
