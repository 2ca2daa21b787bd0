"""Compile CasADi Functions to C and load them back (a small on-disk cache).

The serialised Function (or a caller's description of it together with the package's
source code) is hashed; the shared library is built once per Function
(gcc ``-O1``, which compiles fastest and ran as fast as ``-O2`` here) and reused
by later calls and worker processes. Without a C compiler, or with
``DECCASADI_NO_COMPILE=1``, the Function is returned unchanged (CasADi's virtual
machine: about 4x slower, same results). ``prefetch`` starts a build in the background
(a gcc process) for a later ``compiled`` of the same Function to take, so independent
pieces of a problem compile side by side.
"""
from __future__ import annotations

import atexit
import hashlib
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np

__all__ = ["compiled", "prefetch", "cache_dir", "have_compiler", "compile_wait_s", "BufferedFunction"]


def cache_dir() -> Path:
    d = os.environ.get("DECCASADI_CACHE")
    base = Path(d) if d else Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "deccasadi"
    base = base / f"casadi-{ca.__version__}"
    base.mkdir(parents=True, exist_ok=True)
    return base


def have_compiler() -> str | None:
    if os.environ.get("DECCASADI_NO_COMPILE", "") not in ("", "0"):
        return None
    return shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")


_SOURCE_DIGEST = None


def source_digest() -> str:
    """SHA-256 of every source file of the package (computed once per process)."""
    global _SOURCE_DIGEST
    if _SOURCE_DIGEST is None:
        h = hashlib.sha256()
        root = Path(__file__).resolve().parent
        for f in sorted(root.rglob("*.py")):
            h.update(str(f.relative_to(root)).encode() + b"\0" + f.read_bytes())
        _SOURCE_DIGEST = h.hexdigest()
    return _SOURCE_DIGEST


_PENDING = {}  # library path -> (gcc process, C file, temporary library): builds started by prefetch()
_WAITED = [0.0]  # seconds this process has blocked on builds (compile_wait_s)


def compile_wait_s() -> float:
    """Seconds this process has blocked on C builds (:func:`compiled` and the C generation of
    :func:`prefetch`): what a cold cache costs the caller. A build started by ``prefetch``
    counts only for the part it was still running when :func:`compiled` asked for it."""
    return _WAITED[0]


@atexit.register
def _finish_pending():
    """Builds started and never asked for are finished into the cache (not left half-done)."""
    while _PENDING:
        so, build = _PENDING.popitem()
        _finish_build(build, so)


def _library(fn, flags, key):
    name = fn.name()
    ident = (f"{key}\0{source_digest()}".encode() if key is not None else fn.serialize().encode())
    digest = hashlib.sha256(ident + " ".join(flags).encode()).hexdigest()[:20]
    return cache_dir() / f"{name}_{digest}.so"


def _start_build(fn, so, flags, cc):
    """Write the C of ``fn`` and start gcc on it (a process: it runs while Python goes on)."""
    name = fn.name()
    with tempfile.TemporaryDirectory() as tmp:
        cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        cg.add(fn)
        cg.generate(tmp + os.sep)
        src = Path(tmp, f"{name}.c").read_bytes()
    stem = so.with_suffix("")
    c_file, tmp_so = Path(f"{stem}.{os.getpid()}.c"), Path(f"{stem}.{os.getpid()}.so")
    try:  # a cache that cannot be written (full, read-only): the interpreted Function is used
        c_file.write_bytes(src)
        proc = subprocess.Popen([cc, *flags, "-shared", "-fPIC", str(c_file), "-o", str(tmp_so), "-lm"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    except OSError:
        try:
            c_file.unlink(missing_ok=True)
        except OSError:
            pass
        return None
    return proc, c_file, tmp_so


def _finish_build(build, so) -> bool:
    proc, c_file, tmp_so = build
    try:
        proc.communicate()
        if proc.returncode == 0:
            os.replace(tmp_so, so)  # atomic: concurrent workers never see a half-written library
        return proc.returncode == 0
    except OSError:
        return False
    finally:
        c_file.unlink(missing_ok=True)
        tmp_so.unlink(missing_ok=True)


def prefetch(fn: ca.Function, flags=("-O1",), key: str | None = None) -> None:
    """Start compiling ``fn`` in the background (no-op if cached, pending or no compiler);
    a later :func:`compiled` of the same Function and key waits for that build instead of
    starting its own. Compiling the pieces of a problem side by side uses both cores of a
    cold first fit."""
    cc = have_compiler()
    if cc is None:
        return
    so = _library(fn, flags, key)
    if so.exists() or so in _PENDING:
        return
    t0 = time.perf_counter()
    build = _start_build(fn, so, flags, cc)  # the C generation blocks; gcc then runs on its own
    _WAITED[0] += time.perf_counter() - t0
    if build is not None:
        _PENDING[so] = build


def compiled(fn: ca.Function, flags=("-O1",), key: str | None = None) -> ca.Function:
    """``fn`` compiled to a shared library (cached), or ``fn`` itself if no compiler.

    The cache key is the serialised Function; for a large Function a caller may pass
    ``key``, a description of everything the Function is built from, which is hashed
    together with the package's source code instead (serialising a big graph costs
    about half a second)."""
    cc = have_compiler()
    if cc is None:
        return fn
    so = _library(fn, flags, key)
    if not so.exists():
        t0 = time.perf_counter()
        build = _PENDING.pop(so, None) or _start_build(fn, so, flags, cc)
        ok = build is not None and _finish_build(build, so)
        _WAITED[0] += time.perf_counter() - t0
        if not ok:
            return fn
    return ca.external(fn.name(), str(so))


class BufferedFunction:
    """Evaluate a CasADi Function on numpy arrays without copies through DM (``buffer()``):
    inputs are copied into preallocated column-major arrays (a vector given for a
    matrix input fills every column: the mapped Functions' shared inputs), outputs are
    returned as views of preallocated ones (overwritten by the next call)."""

    def __init__(self, fun, fixed):
        self.fun = fun
        self._buf, self._eval = fun.buffer()
        self._in = [np.zeros(fun.size_in(i), order="F") for i in range(fun.n_in())]
        self._out = [np.zeros(fun.size_out(i), order="F") for i in range(fun.n_out())]
        for bufs, sparsity, bind in ((self._in, fun.sparsity_in, self._buf.set_arg),
                                     (self._out, fun.sparsity_out, self._buf.set_res)):
            for i, a in enumerate(bufs):
                if sparsity(i).nnz() != a.size:
                    raise ValueError(f"{fun.name()}: buffered evaluation needs dense inputs and outputs")
                bind(i, memoryview(a.reshape(-1, order="F")))
        self._set(fixed)

    def _set(self, values):
        for i, v in values.items():
            v, dst = np.asarray(v, float), self._in[i]
            if v.ndim == 1 and dst.ndim == 2 and v.size == dst.shape[0]:
                dst[...] = v[:, None]
            else:
                dst[...] = v.reshape(dst.shape, order="F")

    def __call__(self, values):
        self._set(values)
        self._eval()
        return self._out
