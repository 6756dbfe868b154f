"""Compiled (C code generation + gcc) variants of CasADi functions, cached on disk.

``compiled(f)`` generates C for ``f``, compiles it into a shared library in the cache folder
(``$QUADTUNE_CACHE`` or ``~/.cache/quadtune``) and loads it with ``casadi.external``. The key is
a hash of the generated source and the compiler flags, so a changed model recompiles and an
unchanged one loads in milliseconds. Without a working compiler it warns once and returns ``f``.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import threading
import warnings
from pathlib import Path

import casadi as ca

__all__ = ["compiled", "cache_dir", "compiler_available"]

DEFAULT_FLAGS = ("-O3", "-march=native", "-ffast-math", "-fPIC")
"""Compile flags. Linking is a separate step without -ffast-math, so that gcc does not add the
start-up code that switches the whole process to flush-to-zero arithmetic."""
_warned = set()


def cache_dir() -> Path:
    """Folder of the compiled functions."""
    root = os.environ.get("QUADTUNE_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "quadtune"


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
        _warn_once(f"no C compiler '{cc}' found; using the uncompiled CasADi function")
        return f
    name = f.name()
    with tempfile.TemporaryDirectory(prefix="quadtune_cg_") as tmp:
        src_name = f"{name}.c"
        cg = ca.CodeGenerator(src_name, {"with_header": False})
        cg.add(f)
        if with_jacobian:
            cg.add(f.jacobian())
        cg.generate(str(Path(tmp)) + os.sep)  # no chdir: other threads may be compiling too
        src = Path(tmp) / src_name
        code = src.read_bytes()
        key = hashlib.sha256(code + " ".join(flags).encode() + ca.__version__.encode()
                             + _cpu_id().encode()).hexdigest()[:16]
        out_dir = cache_dir()
        lib = out_dir / f"{name}_{key}.so"
        if not lib.exists():
            out_dir.mkdir(parents=True, exist_ok=True)
            tmp_lib = Path(tmp) / "f.so"
            obj = Path(tmp) / "f.o"
            proc = subprocess.run([cc, *flags, "-c", str(src), "-o", str(obj)],
                                  capture_output=True, text=True)
            if proc.returncode == 0:
                proc = subprocess.run([cc, "-shared", str(obj), "-o", str(tmp_lib), "-lm"],
                                      capture_output=True, text=True)
            if proc.returncode != 0:
                _warn_once(f"compiling {name} failed ({proc.stderr.strip()[:200]}); "
                           "using the uncompiled CasADi function")
                return f
            partial = out_dir / f".{lib.name}.{os.getpid()}.{threading.get_ident()}"
            shutil.copyfile(tmp_lib, partial)
            os.replace(partial, lib)
    return ca.external(name, str(lib))


def _cpu_id() -> str:
    """The processor model and features: libraries built with -march=native are CPU-specific."""
    import platform

    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
        keep = [ln for ln in lines if ln.startswith(("model name", "flags", "Features"))][:2]
    except OSError:
        keep = []
    return platform.machine() + platform.processor() + "".join(keep)


def _warn_once(msg: str) -> None:
    if msg not in _warned:
        _warned.add(msg)
        warnings.warn(msg, RuntimeWarning, stacklevel=3)
