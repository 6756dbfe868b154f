"""Named defaults of the application room (batch, CLI), each with the reason for its value.

Changing a value here changes what ``quadtune batch`` and the CLI do: group names, resumption
hashes and command defaults. Formats and file names are here too, so that a reader finds every
fixed choice of the room in one place.
"""

from __future__ import annotations

__all__ = [
    "BATCH_FORMAT", "LOCK_NAME", "HASH_CHUNK_BYTES", "SHORT_HASH_CHARS", "MAX_NAME_CHARS",
    "NOTE_MAX_CHARS", "DASK_KEY_HASH_CHARS", "TIME_DECIMALS",
    "WATCHDOG_PERIOD_S", "LOCK_CHECK_PERIOD_S", "ORPHAN_EXIT_STATUS", "IGNORED_SHOWN",
    "SIMULATE_DURATION_S", "SIMULATE_MAX_S", "HORIZON_MAX_S", "DEMO_MANOEUVRE_S", "DEMO_STEP_DEG",
    "DEMO_STEP_S", "LOG_TUNE_DIR", "PAIR_DIR",
]

# ---- batch: files and formats --------------------------------------------------------------

BATCH_FORMAT = 1
"""Version of ``batch.json``; part of the content hash, so a new format redoes every group."""

LOCK_NAME = ".quadtune-batch.lock"
"""File in the output folder that one batch at a time holds locked (hidden: not a result)."""

# ---- batch: hashing and names --------------------------------------------------------------

HASH_CHUNK_BYTES = 1 << 20
"""Files are hashed in 1 MiB pieces: bounded memory for large Parquet logs, few system calls."""

SHORT_HASH_CHARS = 8
"""Hex digits of a hash in a group's folder name: 32 bits tell a few thousand groups apart and
keep the name readable."""

MAX_NAME_CHARS = 80
"""Longest group folder name: well below the 255 bytes of common file systems, with room for the
``.<name>.tmp-<pid>`` temporary folder."""

DASK_KEY_HASH_CHARS = 12
"""Hex digits of the input hash in a Dask task key: readable on the dashboard; the key also
holds the process id and a time stamp, so it is unique without more."""

# ---- batch: workers -------------------------------------------------------------------------

WATCHDOG_PERIOD_S = 0.5
"""How often a local worker checks that its batch process is alive [s]: an orphan ends well
within a second (the acceptance asks < 10 s); one ``os.kill`` and one ``/proc`` read per period
cost nothing next to a fit."""

LOCK_CHECK_PERIOD_S = 1.0
"""How often a running group task checks that its batch still holds the output folder's lock
[s] (:func:`quadtune.app.runners.stops_with_its_batch`): a Dask worker of a dead batch stops
within about a second (plus the compiled solve in progress); one lock-file read a second costs
nothing next to a fit."""

ORPHAN_EXIT_STATUS = 70
"""Exit status of a worker that ends because its batch died (``EX_SOFTWARE``): tells it apart
from a crash in the logs."""

# ---- batch: summary ------------------------------------------------------------------------

NOTE_MAX_CHARS = 120
"""A failure's note in the printed table is cut to one terminal-wide line."""

IGNORED_SHOWN = 5
"""Files named per reason in the printed list of ignored files (the rest counted): the table
stays readable with a folder of licences and notes; ``summary.json`` lists them all."""

TIME_DECIMALS = 3
"""Wall and CPU times in ``summary.csv`` to the millisecond: finer digits are timer noise."""

# ---- CLI: simulation and demo --------------------------------------------------------------

SIMULATE_MAX_S = 600.0
"""Longest ``quadtune simulate`` [s]: ten minutes of flight at the loop rate, beyond any
manoeuvre the paper's checks simulate (seconds)."""
HORIZON_MAX_S = 1.0
"""Longest prediction horizon of ``quadtune fit-rate --horizon`` [s]: the rate loop settles in
tens of milliseconds; a second is a typing error (ms for s)."""

SIMULATE_DURATION_S = 4.0
"""``quadtune simulate --duration`` [s]: a step of the paper's gains settles within ~1 s; 4 s
shows the settled tail."""

DEMO_MANOEUVRE_S = 2.0
"""Length of each open-loop manoeuvre of ``quadtune demo`` [s]: the paper's checks last 2 s."""

DEMO_STEP_DEG = 12.0
"""Pitch step of ``quadtune demo`` [deg]: the paper's Fig. 16 step."""

DEMO_STEP_S = 4.0
"""Length of the demo's closed-loop step [s] (as :data:`SIMULATE_DURATION_S`)."""

LOG_TUNE_DIR = "log_tune"
"""Sub-folder of a flight log's batch group with its tuning from the log (report.json, report,
FC file when flashable)."""

# ---- before/after pairs of flight logs (the batch's pairs/ folder) ------------------------

PAIR_DIR = "pairs"
"""Folder of the batch's output with one before/after comparison per pair of logs of one craft
with different gains."""
