"""Plain-data files: JSON that reads with one-line errors, values made JSON-safe, and
writes that survive interruption (atomic replace; whole-line journal appends).

The lowest layer of the package: every other module may use it, it uses none of them
but ``errors``.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from .errors import InputError, read_json, read_text

__all__ = ["jsonable", "read_json", "read_text", "write_json_atomic", "append_line", "DiskFullError",
           "output_error"]


def jsonable(x):
    """``x`` with numpy arrays and scalars turned into lists and numbers, tuples into lists,
    keys into strings, complex numbers into [re, im], and non-finite floats into None (JSON
    has no NaN)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if np.isfinite(v) else None
    if isinstance(x, (complex, np.complexfloating)):
        return [jsonable(float(x.real)), jsonable(float(x.imag))]  # [re, im]
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, np.integer):
        return int(x)
    return x


class DiskFullError(InputError):
    """A file could not be written (disk full, quota, read-only): one line naming the file.

    An :class:`~deccasadi.errors.InputError`, so the CLI prints it and exits with status 2."""


def output_error(path, e: OSError) -> DiskFullError:
    """The one-line error for an ``OSError`` raised while writing ``path``."""
    import errno

    what = {errno.ENOSPC: "no space left on the device", errno.EDQUOT: "disk quota exceeded",
            errno.EROFS: "read-only file system", errno.EACCES: "permission denied"}.get(e.errno, e.strerror or str(e))
    return DiskFullError(f"{path}: cannot write ({what}); everything written before is kept")


def write_json_atomic(path, data, indent=2) -> Path:
    """Write ``data`` (made :func:`jsonable`) to ``path`` through a temporary file and an atomic
    rename: an interrupted or failed write never leaves a half file, and the old one survives."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(json.dumps(jsonable(data), indent=indent))
        tmp.replace(path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise output_error(path, e) from None
    return path


def append_line(path, record) -> None:
    """Append one JSON record as one line, flushed and synced. The line is written with a
    single ``write`` call; if that fails (a full disk), the bytes that did reach the file are
    truncated away again, so the journal stays a sequence of complete lines."""
    path = Path(path)
    line = (json.dumps(jsonable(record)) + "\n").encode()
    with open(path, "ab") as f:
        size = f.tell()
        try:
            f.write(line)
            f.flush()
            os.fsync(f.fileno())
        except OSError as e:
            try:
                f.truncate(size)
            except OSError:
                pass
            raise output_error(path, e) from None
