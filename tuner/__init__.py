"""quadtune: tune quadcopter flight-controller PID gains from stand recordings and flight logs.

``import quadtune as qt`` is the public face: the verbs a lab script needs, each a thin name for
a function of one of the role subpackages (loaded on first use, so that ``import quadtune`` stays
fast and a CLI worker loads only what it runs)::

    import quadtune as qt
    rec = qt.load_recording("datasets/generated/paper_pitch_fig16.csv")
    fit = qt.fit([rec, "datasets/generated/paper_ident_chirp.csv"])
    run = qt.tune(fit, payload=qt.Payload(0.1, (0.0, 0.0, 0.05)))
    print(run.tune.to_pandas())

Units: SI inside the model (kg, m, s, N, N m, rad); angles in recordings, tables and reports in
degrees; every setting and column name ends in its unit (``_deg``, ``_s``, ``_hz``, ``_db``,
``_kg``, ``_pct`` ...), and a name without one is a fraction or a factor (see
:class:`quadtune.tuning.spec.TuneSpec`).

The subpackages, arrows pointing down (a room imports only from the rooms below it):

- :mod:`quadtune.app` -- pipeline (fit then tune), batch runs, the command line
- :mod:`quadtune.report` -- renders a run folder (HTML, PDF, Markdown, JSON); computes nothing
- :mod:`quadtune.tuning` -- the tuning spec, NLP, checks, baselines, margins
- :mod:`quadtune.identify` -- closed-loop, open-loop and rate-loop fits over one least-squares solver
- :mod:`quadtune.firmware` -- PX4, Betaflight, ArduPilot parameters: scales, ranges, files
- :mod:`quadtune.stand` -- stand interpretation, emulator, replay, open-loop simulation
- :mod:`quadtune.data` -- the recording format, sidecars, importers, atomic output
- :mod:`quadtune.model` -- the symbolic CasADi model (physics and numerics only)
"""

from importlib import import_module

__version__ = "0.1.0"

# public name -> module that defines it
_FACE = {
    # data
    "load_recording": "quadtune.data.recording",
    "Recording": "quadtune.data.recording",
    "import_log": "quadtune.data.importers",
    # model
    "load_vehicle": "quadtune.model",
    "Vehicle": "quadtune.model",
    "Payload": "quadtune.model",
    "Gains": "quadtune.model",
    "AxisGains": "quadtune.model",
    "FCConfig": "quadtune.model",
    "PhysicalParams": "quadtune.model",
    "ClosedLoop": "quadtune.model",
    "ModelOptions": "quadtune.model",
    "InputError": "quadtune.model",
    "ArgumentError": "quadtune.model",
    "NumericalError": "quadtune.model",
    "QuadtuneError": "quadtune.model",
    # stand
    "replay": "quadtune.stand.replay",
    # identify
    "FitResult": "quadtune.identify.fit",
    "fit_rate_loop": "quadtune.identify.rate_loop",
    # tuning
    "TuneSpec": "quadtune.tuning.tune",
    "Scenario": "quadtune.tuning.tune",
    "TuneResult": "quadtune.tuning.tune",
    "hover_loop_margins": "quadtune.tuning.margins",
    # firmware
    "write_formats": "quadtune.firmware.propose",
    "propose": "quadtune.firmware.propose",
    "read_params": "quadtune.firmware.propose",
    # report
    "write_report": "quadtune.report.report",
    # app
    "fit": "quadtune.app.api",
    "tune": "quadtune.app.api",
    "plan": "quadtune.app.api",
    "check": "quadtune.app.api",
    "tune_recordings": "quadtune.app.pipeline",
    "RunResult": "quadtune.app.pipeline",
    "batch": "quadtune.app.batch",
}

__all__ = ["__version__", *sorted(_FACE)]


def __getattr__(name: str):
    if name in _FACE:
        value = getattr(import_module(_FACE[name]), name)
        globals()[name] = value   # later look-ups skip this function
        return value
    raise AttributeError(f"module 'quadtune' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_FACE))
