"""The candidate library of a stand: every manoeuvre of the family at its largest amplitude,
with the information a fit gets from it, computed once per stand and kept in the cache.

A stand (its vehicle, gains, FC settings, filter, noise and limits) does not change between the
plans and checks of a session, and its library costs a few seconds: :func:`candidates` stores it
in ``$QUADTUNE_CACHE/design`` under a hash of everything it depends on (the inputs, the design's
named defaults and the source of the modules that compute it).
"""

from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np

from quadtune.model import InputError

from quadtune.identify import design_defaults as DD
from quadtune.identify.design import (Candidate, Manoeuvre, Stand, StandLimits, family,
                                      largest_amplitude)
from quadtune.identify.information import Information, run_information

__all__ = ["candidates", "library_path", "read_library", "write_library"]


def candidates(stand: Stand, names, limits: StandLimits, shapes=None, *,
               cache: bool = True) -> list:
    """Every manoeuvre of ``shapes`` (default :func:`family`) at its largest amplitude, with its
    information for a fit of ``names`` (nothing held out: a manoeuvre is part of the fit).

    The library of a stand (its vehicle, gains, FC settings, filter, noise and limits) is
    computed once and kept in the compile cache (``$QUADTUNE_CACHE/design``): a stand does not
    change between the plans and checks of a session, and its library costs a few seconds. The
    key holds every input and the source of the modules that compute it.

    Parameters
    ----------
    stand : Stand
    names : sequence of str
        Free parameters of the information.
    limits : StandLimits
    shapes : list of Manoeuvre, optional
    cache : bool
        Read and write the cached library.

    Returns
    -------
    list of Candidate

    Raises
    ------
    InputError
        No manoeuvre fits inside the limits.
    """
    shapes = family() if shapes is None else list(shapes)
    path = library_path(stand, names, limits, shapes) if cache else None
    out = read_library(path) if path is not None else None
    if out is None:
        out = []
        for shape in shapes:
            man = largest_amplitude(shape, stand, limits)
            if man is None:
                continue
            t = np.arange(int(round(man.duration_s / stand.dt))) * stand.dt
            sp = man.setpoints(t)
            y = stand.simulate(sp)
            info = run_information(stand.run(sp, y), names, stand.noise, validation_fraction=0.0)
            out.append(Candidate(manoeuvre=man, information=info, peaks=stand.peaks(y)))
        if path is not None and out:
            write_library(path, out)
    if not out:
        raise InputError("no manoeuvre of the family stays inside the stand's limits: widen the "
                         "motor command or angle range", field="limits")
    return out


def library_path(stand: Stand, names, limits: StandLimits, shapes) -> Path:
    """The cache file of a stand's candidate library: a hash of everything it depends on."""
    import hashlib
    import sys

    from quadtune.model.compile import cache_dir

    h = hashlib.sha256()
    run = stand.template
    for arr in (run.params.to_vector(), stand.gains.to_vector(), run.fc.to_vector(),
                [stand.noise.sd_n, stand.dt]):
        h.update(np.asarray(arr, float).tobytes())
    settings = {k: v for k, v in vars(DD).items() if k.isupper()}
    h.update(repr((run.options, tuple(names), limits, [m.to_dict() for m in shapes],
                   sorted(settings.items()), ca.__version__)).encode())
    for module in ("quadtune.identify.design", "quadtune.identify.library",
                   "quadtune.identify.information",
                   "quadtune.identify.fit", "quadtune.identify.parameters",
                   "quadtune.model.closed_loop", "quadtune.model.dynamics",
                   "quadtune.model.controller"):
        h.update(Path(sys.modules[module].__file__).read_bytes())
    return cache_dir() / "design" / f"library_{h.hexdigest()[:20]}.npz"


def read_library(path: Path) -> list | None:
    """The candidates stored at ``path``, or None (missing or unreadable: computed again)."""
    import json

    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            out = []
            for i, m in enumerate(meta["candidates"]):
                man = Manoeuvre(kind=m["kind"], axes=tuple(m["axes"]), hold_s=m["hold_s"],
                                band_hz=tuple(m["band_hz"]) if m["band_hz"] else None,
                                amplitude_deg=tuple(m["amplitude_deg"]),
                                duration_s=m["duration_s"])
                info = Information(names=tuple(meta["names"]), scales=z["scales"],
                                   nominal=z["nominal"], at=z["at"], jtj=z["jtj"][i],
                                   meat=z["meat"][i], residuals=int(m["residuals"]),
                                   duration_s=float(m["info_duration_s"]))
                out.append(Candidate(manoeuvre=man, information=info, peaks=m["peaks"]))
            return out
    except (OSError, KeyError, ValueError, TypeError):
        return None


def write_library(path: Path, cands: list) -> None:
    """Store the candidates at ``path`` (atomically; a failure only costs the next run)."""
    import json

    from quadtune.data.atomic import atomic_path

    first = cands[0].information
    meta = {"names": list(first.names),
            "candidates": [{**c.manoeuvre.to_dict(), "peaks": c.peaks,
                            "residuals": c.information.residuals,
                            "info_duration_s": c.information.duration_s} for c in cands]}
    try:
        with atomic_path(path, suffix=".npz") as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, meta=json.dumps(meta), scales=first.scales, nominal=first.nominal,
                         at=first.at, jtj=np.stack([c.information.jtj for c in cands]),
                         meat=np.stack([c.information.meat for c in cands]))
    except OSError:
        pass
