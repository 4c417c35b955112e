"""Compile generated C modules with cffi, cached on disk, MPI-safe.

A module is named by the SHA-1 of its source, cdef and compiler inputs, and lives in
``$MPIC_FENICSX_CACHE_DIR`` or ``$XDG_CACHE_HOME/mpic_fenicsx`` (default
``~/.cache/mpic_fenicsx``).  A process that misses a module takes an
exclusive lock file for it (``fcntl.flock``), compiles in a private temporary
directory and atomically renames the shared object into the cache; the other ranks
(or concurrent test processes) block on the lock and then load the finished file.
No MPI collective is involved, so a rank may compile alone.
"""

from __future__ import annotations

import fcntl
import importlib.machinery
import importlib.util
import io
import os
import shutil
import sys
import sysconfig
import tempfile
from contextlib import redirect_stdout
from pathlib import Path

import cffi
import ffcx.codegeneration

__all__ = ["cache_dir", "compile_module", "num_compilations"]

_COMPILE_ARGS = ["-std=c17", "-O2", "-g0", "-Wno-unused-variable", "-Wno-unused-const-variable"]

#: Number of C compilations done by this process (tests use it to check caching).
_counter = {"compilations": 0, "loads": 0}
_loaded: dict[str, object] = {}
#: (source or key, cdef) -> loaded module: a hit costs one dict lookup, not a SHA-1 of the source.
_by_text: dict[tuple[str, str], object] = {}


def num_compilations() -> int:
    """C compilations done by this process (all ranks count their own). Not collective."""
    return _counter["compilations"]


def cache_dir() -> Path:
    """Directory of the JIT cache (``MPIC_FENICSX_CACHE_DIR`` if set). Not collective."""
    d = os.environ.get("MPIC_FENICSX_CACHE_DIR")
    if d:
        return Path(d)
    base = os.environ.get("XDG_CACHE_HOME", str(Path.home() / ".cache"))
    return Path(base) / "mpic_fenicsx"


def _module_name(source: str, cdef: str) -> str:
    import hashlib

    h = hashlib.sha1()
    for s in (
        source,
        cdef,
        str(_COMPILE_ARGS),
        str(sysconfig.get_config_var("SOABI")),
        cffi.__version__,
    ):
        h.update(s.encode())
        h.update(b"\0")
    return "mpic_module_" + h.hexdigest()[:24]


def _so_path(directory: Path, name: str) -> Path | None:
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        p = directory / (name + suffix)
        if p.exists():
            return p
    return None


def _load(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, str(path))
    if spec is None:
        raise ModuleNotFoundError(f"unable to load JIT module {path}")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _compile(directory: Path, name: str, source: str, cdef: str) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    lock = directory / (name + ".lock")
    with open(lock, "w") as lf:
        fcntl.flock(lf, fcntl.LOCK_EX)
        try:
            if _so_path(directory, name) is not None:
                return
            tmp = Path(tempfile.mkdtemp(prefix=name + "_", dir=directory))
            try:
                ffi = cffi.FFI()
                ffi.set_source(
                    name,
                    source,
                    include_dirs=[ffcx.codegeneration.get_include_path()],
                    extra_compile_args=_COMPILE_ARGS,
                    libraries=[] if sys.platform.startswith("win32") else ["m"],
                )
                ffi.cdef(cdef)
                f = io.StringIO()
                with redirect_stdout(f):
                    so = ffi.compile(tmpdir=str(tmp), verbose=False)
                _counter["compilations"] += 1
                so = Path(so)
                (directory / (name + ".c")).write_text(source)
                os.replace(so, directory / so.name)
            finally:
                shutil.rmtree(tmp, ignore_errors=True)
        finally:
            fcntl.flock(lf, fcntl.LOCK_UN)


def compile_module(comm, source: str, cdef: str, key: str | None = None):
    """Return the loaded cffi module for a source (compiling it at most once).

    Not collective: every process that misses the module takes the lock file; the
    first compiles, the others then find the finished shared object and load it.
    ``comm`` is accepted for symmetry with DOLFINx's JIT and is not used.

    Args:
        comm: Unused.
        source: C source.
        cdef: cffi declarations.
        key: If given, the module is named by it instead of by the source (for
            generated sources whose text varies between processes although the
            module they make does not).
    """
    text = (source if key is None else key, cdef)
    hit = _by_text.get(text)
    if hit is not None:
        return hit
    name = _module_name(*text)
    if name in _loaded:
        _by_text[text] = _loaded[name]
        return _loaded[name]
    directory = cache_dir()
    path = _so_path(directory, name)
    if path is None:
        _compile(directory, name, source, cdef)
        path = _so_path(directory, name)
        if path is None:
            raise RuntimeError(f"JIT module {name} missing from {directory}")
    mod = _load(path, name)
    _counter["loads"] += 1
    _loaded[name] = mod
    _by_text[text] = mod
    return mod
