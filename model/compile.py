"""Compiled (C code generation + gcc) variants of CasADi functions, cached on disk.

``compiled(f)`` generates C for ``f``, compiles it into a shared library in the cache folder
(``$QUADTUNE_CACHE`` or ``~/.cache/quadtune``) and loads it with ``casadi.external``. The key is
a hash of the generated source and the compiler flags, so a changed model recompiles and an
unchanged one loads in milliseconds. Without a working compiler it warns once and returns ``f``.
``compiled_progressive(f)`` returns a quick -O1 build at once and swaps in the -O3 build when a
low-priority background process has compiled it into the cache (first calls need not wait for
the optimiser). ``$QUADTUNE_BUILD`` (:func:`build_mode`) trades that first call's latency for
CPU time: ``once`` compiles each library once, before its first call; ``quick`` only with the
quick flags.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shlex
import shutil
import subprocess
import tempfile
import threading
import time
import warnings
from pathlib import Path

import casadi as ca

try:
    import fcntl
except ImportError:  # not on POSIX: builds are not serialised (a race costs a second build)
    fcntl = None

__all__ = ["compiled", "compiled_progressive", "progressive_source", "Progressive", "wait_for_builds",
           "remove_stale_builds", "cache_dir", "build_mode", "BUILD_ENV",
           "compiler_available", "shared_library", "warn_once", "DEFAULT_FLAGS", "QUICK_FLAGS",
           "LINK_FLAGS", "BUILD_TIMEOUT_S"]

DEFAULT_FLAGS = ("-O3", "-march=native", "-ffp-contract=off", "-fno-math-errno", "-fPIC")
"""Compile flags. IEEE arithmetic in the source's order (no -ffast-math, no fused
multiply-add contraction), so that every optimisation level computes the same bits: the quick
build of :func:`compiled_progressive` and the optimised one give the same answers, whichever a
process happens to load. ``-fno-math-errno`` only lets ``sqrt`` compile inline (measured on a
tuning block: the same speed as -ffast-math, bit-identical across -O1/-O2/-O3)."""
LINK_FLAGS = ("-shared", "-Wl,-Bsymbolic")
"""Link flags of every shared library. ``-Bsymbolic`` binds the library's calls to its own
functions inside it: the loops' calls of the step they were generated with
(:mod:`.c_rollout`, :mod:`.c_gradient`), and CasADi's calls of its global helpers
(``<file>_fmax``, ``_dot``, ...), none of which a same-named symbol of the process or of
another library may then replace. (CasADi loads each library with ``RTLD_LOCAL``, so only
the global scope could; the libraries of :data:`~.c_rollout.ROLLOUT_FLAGS` bind at compile
time already, through ``-fno-semantic-interposition``; for CasADi's own code it also removes a
PLT jump per helper call.)"""
QUICK_FLAGS = ("-O1",) + DEFAULT_FLAGS[1:]
"""Flags of the quick first build of :func:`compiled_progressive`: about 2x less compile time
than -O3 for the tuning blocks, about 1.5-2x slower code (measured on 2 cores, gcc 12)."""
BUILD_TIMEOUT_S = 600.0
"""A background build older than this [s] is taken for dead (its marker is removed)."""
BUILD_ENV = "QUADTUNE_BUILD"
"""The environment variable of :func:`build_mode`."""
_warned = set()
_PENDING: list = []
_PENDING_LOCK = threading.Lock()


def cache_dir() -> Path:
    """Folder of the compiled functions."""
    root = os.environ.get("QUADTUNE_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "quadtune"


def build_mode() -> str:
    """How libraries are compiled, from ``$QUADTUNE_BUILD``:

    - ``""`` (unset, the default): :func:`compiled` with its flags; :func:`compiled_progressive`
      a quick build now and the optimised one in the background (short first-call latency, two
      compiles per library on a cold cache);
    - ``"once"``: every library compiled once, before its first call: those of
      :func:`compiled_progressive` (the tuning blocks, called thousands of times a tune) with
      their optimised flags, those of :func:`compiled` (the fit's chunks, called a few hundred
      times a fit) with the quick ones: the least CPU time on a cold cache (the test suite,
      tests/conftest.py);
    - ``"quick"``: every library with the quick flags only (:data:`QUICK_FLAGS`' optimisation
      level in place of the optimised one), no optimised build (the least compile time).

    Every level computes the same bits (:data:`DEFAULT_FLAGS`): the mode changes speed only.
    """
    mode = os.environ.get(BUILD_ENV, "")
    if mode not in ("", "once", "quick"):
        raise ValueError(f"${BUILD_ENV} = {mode!r}: expected 'once', 'quick' or nothing")
    return mode


def _quick(flags) -> tuple:
    """``flags`` with :data:`QUICK_FLAGS`' optimisation level in place of theirs."""
    return tuple(QUICK_FLAGS[0] if f.startswith("-O") else f for f in flags)


def compiler_available(cc: str | None = None) -> bool:
    """Whether the C compiler (``$CC`` or ``gcc``) is on the PATH."""
    return shutil.which(cc or os.environ.get("CC", "gcc")) is not None


def compiled(f: ca.Function, flags=DEFAULT_FLAGS, cc: str | None = None,
             with_jacobian: bool = False) -> ca.Function:
    """A compiled equivalent of ``f``, or ``f`` itself when no compiler works.

    Parameters
    ----------
    f : casadi.Function
    flags : sequence of str
        Compiler flags.
    cc : str, optional
        Compiler command (default ``$CC`` or ``gcc``).
    with_jacobian : bool
        Also compile ``f.jacobian()``, so that the loaded function can be differentiated
        (e.g. inside an NLP) without leaving compiled code.

    Returns
    -------
    casadi.Function
        Same inputs and outputs as ``f``.
    """
    cc = cc or os.environ.get("CC", "gcc")
    if not compiler_available(cc):
        warn_once(f"no C compiler '{cc}' found; using the uncompiled CasADi function")
        return f
    if build_mode():   # "once" or "quick": the quick level
        flags = _quick(flags)
    with tempfile.TemporaryDirectory(prefix="quadtune_cg_") as tmp:
        src = _source(f, with_jacobian, Path(tmp))
        lib = shared_library(f.name(), src, flags, cc)
    return f if lib is None else ca.external(f.name(), str(lib))


class Progressive:
    """A compiled function available at once from a quick build, and from the fully
    optimised build as soon as that is compiled (by a background process, at low priority).

    Attributes
    ----------
    function : casadi.Function
        The best build loaded so far (the original function when no compiler works).
    companions : dict of str to casadi.Function
        The functions compiled into the same library (``companions`` of
        :func:`compiled_progressive`), by name, from the same build as ``function``.
    optimised : bool
        ``function`` is the fully optimised build.
    """

    def __init__(self, function: ca.Function, optimised: bool, thread=None,
                 companions: dict | None = None):
        self.function, self.optimised = function, optimised
        self.companions = dict(companions or {})
        self._thread = thread

    def _load(self, lib: Path, optimised: bool) -> None:
        self.companions = {name: ca.external(name, str(lib)) for name in self.companions}
        self.function, self.optimised = ca.external(self.function.name(), str(lib)), optimised

    def wait(self, timeout: float | None = None) -> bool:
        """Wait for the optimised build (up to ``timeout`` [s]); whether it is loaded."""
        if self._thread is not None:
            self._thread.join(timeout)
        return self.optimised


def compiled_progressive(f: ca.Function, with_jacobian: bool = False, flags=DEFAULT_FLAGS,
                         quick_flags=QUICK_FLAGS, cc: str | None = None,
                         companions=()) -> Progressive:
    """:func:`compiled` without waiting for the optimiser: when the ``flags`` build is not in
    the cache yet, a ``quick_flags`` build (several times faster to compile, ~2x slower to
    run) is returned at once and the ``flags`` build is compiled into the cache by a
    background process (at low priority; it finishes even when this process ends first), then
    swapped in (:attr:`Progressive.function`).

    Parameters
    ----------
    f : casadi.Function
    with_jacobian : bool
        As :func:`compiled`.
    flags, quick_flags : sequence of str
        The optimised and the quick build's compiler flags (``quick_flags`` None: ``f`` itself,
        uncompiled, until the optimised build is loaded).
    cc : str, optional
        Compiler command (default ``$CC`` or ``gcc``).
    companions : sequence of casadi.Function
        More functions compiled into the same library (e.g. one that returns ``f``'s value
        and Jacobian in one pass), loaded with it: :attr:`Progressive.companions`.

    Returns
    -------
    Progressive
    """
    return progressive_source(f, lambda tmp: _source(f, with_jacobian, tmp, companions),
                              companions, flags, quick_flags, cc)


def progressive_source(f: ca.Function, write_source, companions=(), flags=DEFAULT_FLAGS,
                       quick_flags=QUICK_FLAGS, cc: str | None = None,
                       link_flags=LINK_FLAGS) -> Progressive:
    """:func:`compiled_progressive` of a library whose C source ``write_source(folder) -> path``
    writes (e.g. hand-written loops around generated functions): it exports functions named as
    ``f`` and each of ``companions``, with their inputs and outputs. ``f`` and ``companions``
    are what :class:`Progressive` holds when no compiler works (uncompiled equivalents)."""
    cc = cc or os.environ.get("CC", "gcc")
    out = Progressive(f, False, companions={c.name(): c for c in companions})
    if not compiler_available(cc):
        warn_once(f"no C compiler '{cc}' found; using the uncompiled CasADi function")
        return out
    name = f.name()
    out_dir = cache_dir()
    out_dir.mkdir(parents=True, exist_ok=True)
    remove_stale_builds(out_dir)
    tmp = Path(tempfile.mkdtemp(prefix=".build_", dir=out_dir))  # outlives this process
    src = write_source(tmp)
    lib = shared_library(name, src, flags, cc, build=False, link_flags=link_flags)
    if lib.exists():
        shutil.rmtree(tmp, ignore_errors=True)
        out._load(lib, True)
        return out
    mode = build_mode()
    if mode == "once":   # the optimised build, now
        built = shared_library(name, src, flags, cc, link_flags=link_flags)
        shutil.rmtree(tmp, ignore_errors=True)
        if built is not None:
            out._load(built, True)
        return out
    if mode == "quick" and quick_flags is None:
        quick_flags = _quick(flags)
    quick = (None if quick_flags is None
             else shared_library(name, src, quick_flags, cc, link_flags=link_flags))
    if quick is not None:
        out._load(quick, False)
    if mode == "quick":   # and no optimised build
        shutil.rmtree(tmp, ignore_errors=True)
        return out
    # the optimised build runs in its own session: a process that ends first leaves it to
    # finish into the cache for the next one
    obj, part = tmp / "f.o", tmp / "f.so"
    marker = out_dir / f".{lib.name}.building"  # one build per library, across processes
    try:
        if time.time() - marker.stat().st_mtime > BUILD_TIMEOUT_S:
            marker.unlink()  # left behind by a build that was killed
    except OSError:
        pass
    proc = None
    try:
        fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        os.close(fd)
        nice = "nice -n 19 " if shutil.which("nice") else ""
        script = (f"{nice}{shlex.join([cc, *flags, '-c', str(src), '-o', str(obj)])} && "
                  f"{shlex.join([cc, *link_flags, str(obj), '-o', str(part), '-lm'])} && "
                  f"mv -f {shlex.quote(str(part))} {shlex.quote(str(lib))}; "
                  f"rm -rf {shlex.quote(str(tmp))} {shlex.quote(str(marker))}")
        proc = subprocess.Popen(["sh", "-c", script], stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL, start_new_session=True)
    except FileExistsError:  # another process builds it
        shutil.rmtree(tmp, ignore_errors=True)

    def swap():
        if proc is not None:
            proc.wait()
        else:
            t_end = time.time() + BUILD_TIMEOUT_S
            while not lib.exists() and marker.exists() and time.time() < t_end:
                time.sleep(0.2)
        if lib.exists():
            out._load(lib, True)

    out._thread = threading.Thread(target=swap, name=f"compile {name}", daemon=True)
    with _PENDING_LOCK:
        _PENDING.append(out)
    out._thread.start()
    return out


def remove_stale_builds(folder: Path, age_s: float = BUILD_TIMEOUT_S) -> list:
    """Remove the build folders (``.build_*``) in ``folder`` older than ``age_s`` [s]: left
    behind by background builds that were killed (a live one finishes well within it).
    Returns the removed paths."""
    removed, now = [], time.time()
    for d in folder.glob(".build_*"):
        try:
            if d.is_dir() and now - d.stat().st_mtime > age_s:
                shutil.rmtree(d, ignore_errors=True)
                removed.append(d)
        except OSError:  # removed by another process meanwhile
            pass
    return removed


def wait_for_builds(timeout: float | None = None) -> None:
    """Wait for every optimised build :func:`compiled_progressive` started in the background
    (e.g. before timing warm calls, or before a process exits and abandons them)."""
    with _PENDING_LOCK:
        pending = list(_PENDING)
        _PENDING.clear()
    for p in pending:
        p.wait(timeout)


def _source(f: ca.Function, with_jacobian: bool, tmp: Path, companions=()) -> Path:
    """Generate the C source of ``f`` (and its Jacobian, and ``companions``) into the folder
    ``tmp``."""
    src_name = f"{f.name()}.c"
    cg = ca.CodeGenerator(src_name, {"with_header": False})
    cg.add(f)
    if with_jacobian:
        cg.add(f.jacobian())
    for c in companions:
        cg.add(c)
    cg.generate(str(tmp) + os.sep)  # no chdir: other threads may be compiling too
    return tmp / src_name


def shared_library(name: str, src: Path, flags, cc: str, build: bool = True,
                   link_flags=LINK_FLAGS) -> Path | None:
    """The cached shared library of the C source ``src`` built with ``flags`` and linked with
    ``link_flags`` (compiled first when missing and ``build``; None when compiling fails).

    The key is a hash of the source, the flags, the CasADi version and the processor.

    Parameters
    ----------
    name : str
        The library's name (its file is ``<cache>/<name>_<key>.so``).
    src : pathlib.Path
        The C source.
    flags, link_flags : sequence of str
        Compile and link flags (linking without -ffast-math).
    cc : str
        Compiler command.
    build : bool
        Compile when missing (else return the path it would have).

    Returns
    -------
    pathlib.Path or None
    """
    code = src.read_bytes()
    key = hashlib.sha256(code + " ".join(flags).encode() + " ".join(link_flags).encode()
                         + ca.__version__.encode() + _cpu_id().encode()).hexdigest()[:16]
    out_dir = cache_dir()
    lib = out_dir / f"{name}_{key}.so"
    if lib.exists() or not build:
        return lib
    out_dir.mkdir(parents=True, exist_ok=True)
    with _build_lock(out_dir / f".{lib.name}.lock"):
        if lib.exists():    # built by the process or thread that held the lock
            return lib
        return _build(name, src, lib, flags, cc, link_flags)


@contextlib.contextmanager
def _build_lock(path: Path):
    """One build of a library at a time, across threads and processes (an advisory lock on
    ``path``, released when its holder ends, however it ends); none without ``fcntl``."""
    if fcntl is None:
        yield
        return
    with open(path, "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _build(name: str, src: Path, lib: Path, flags, cc: str, link_flags) -> Path | None:
    """Compile and link ``src`` into ``lib`` (written atomically); None when compiling fails."""
    out_dir = lib.parent
    tag = f"{os.getpid()}.{threading.get_ident()}"
    obj, tmp_lib = src.with_suffix(f".{tag}.o"), src.with_suffix(f".{tag}.so")
    proc = subprocess.run([cc, *flags, "-c", str(src), "-o", str(obj)],
                          capture_output=True, text=True)
    if proc.returncode == 0:
        proc = subprocess.run([cc, *link_flags, str(obj), "-o", str(tmp_lib), "-lm"],
                              capture_output=True, text=True)
    if proc.returncode != 0:
        warn_once(f"compiling {name} failed ({proc.stderr.strip()[:200]}); "
                   "using the uncompiled CasADi function")
        return None
    partial = out_dir / f".{lib.name}.{tag}"
    shutil.copyfile(tmp_lib, partial)
    os.replace(partial, lib)
    return lib


def _cpu_id() -> str:
    """The processor model and features: libraries built with -march=native are CPU-specific."""
    import platform

    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
        keep = [ln for ln in lines if ln.startswith(("model name", "flags", "Features"))][:2]
    except OSError:
        keep = []
    return platform.machine() + platform.processor() + "".join(keep)


def warn_once(msg: str) -> None:
    """Warn with ``msg`` once per process (a RuntimeWarning)."""
    if msg not in _warned:
        _warned.add(msg)
        warnings.warn(msg, RuntimeWarning, stacklevel=3)
