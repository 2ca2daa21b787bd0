"""Compile CasADi Functions to C and load them back (a small on-disk cache).

The serialised Function (or a caller's description of it together with the package's
source code) is hashed; the shared library is built once per Function
(gcc ``-O1``, which compiles fastest and ran as fast as ``-O2`` here) and reused
by later calls and worker processes. Without a C compiler, or with
``DECCASADI_NO_COMPILE=1``, the Function is returned unchanged (CasADi's virtual
machine: about 4x slower, same results).
"""
from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np

__all__ = ["compiled", "cache_dir", "have_compiler", "BufferedFunction"]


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


def compiled(fn: ca.Function, flags=("-O1",), key: str | None = None) -> ca.Function:
    """``fn`` compiled to a shared library (cached), or ``fn`` itself if no compiler.

    The cache key is the serialised Function; for a large Function a caller may pass
    ``key``, a description of everything the Function is built from, which is hashed
    together with the package's source code instead (serialising a big graph costs
    about half a second)."""
    cc = have_compiler()
    if cc is None:
        return fn
    name = fn.name()
    ident = (f"{key}\0{source_digest()}".encode() if key is not None else fn.serialize().encode())
    key = hashlib.sha256(ident + " ".join(flags).encode()).hexdigest()[:20]
    d = cache_dir()
    so = d / f"{name}_{key}.so"
    if not so.exists():
        with tempfile.TemporaryDirectory() as tmp:
            cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
            cg.add(fn)
            cg.generate(tmp + os.sep)
            src = Path(tmp, f"{name}.c").read_bytes()
        c_file = d / f"{name}_{key}.{os.getpid()}.c"
        c_file.write_bytes(src)
        tmp_so = d / f"{name}_{key}.{os.getpid()}.so"
        try:
            subprocess.run([cc, *flags, "-shared", "-fPIC", str(c_file), "-o", str(tmp_so), "-lm"],
                           check=True, capture_output=True)
            os.replace(tmp_so, so)  # atomic: concurrent workers never see a half-written library
        except (subprocess.CalledProcessError, OSError):
            return fn
        finally:
            c_file.unlink(missing_ok=True)
            tmp_so.unlink(missing_ok=True)
    return ca.external(name, str(so))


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
