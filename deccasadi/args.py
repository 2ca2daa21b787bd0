"""Command-line arguments for the CLI and the study scripts: argparse with its usage errors in
one line (exit status 2), like every other bad input, number types with bounds, and
:func:`guarded`, how every command ends (one line per error or warning, never a traceback)."""
from __future__ import annotations

import argparse
import math
import os
import sys
import warnings

__all__ = ["ArgumentParser", "at_least", "guarded", "study_options"]


class ArgumentParser(argparse.ArgumentParser):
    """argparse whose usage errors are one line naming the program and the option."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (--help shows the usage)\n")


def at_least(lo, kind=int, strict=False):
    """An argparse ``type``: a number (``kind``) ≥ ``lo`` (> with ``strict``); anything else
    is argparse's usage error naming the option, before any work is done."""
    def parse(text):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{'an integer' if kind is int else 'a number'} expected, got {text!r}")
        if not math.isfinite(v) or (v <= lo if strict else v < lo):
            raise argparse.ArgumentTypeError(f"must be {'>' if strict else '≥'} {lo}, got {text!r}")
        return v

    parse.__name__ = kind.__name__  # argparse names the type in its messages
    return parse


def study_options(ap, quick: str, workers: bool = True, resume: str | None = None) -> None:
    """The options the study scripts in ``problems/`` share, in one wording: ``--quick``
    (``quick`` says what it makes smaller; the tests run every script with it), ``--workers``
    (with ``workers``), ``--resume`` (``resume`` says what is kept; None: the script keeps
    nothing) and ``--out``."""
    ap.add_argument("--quick", action="store_true", help=f"{quick} (the tests' setting)")
    if workers:
        ap.add_argument("--workers", type=at_least(1), default=None,
                        help="worker processes (default: one per core)")
    if resume:
        ap.add_argument("--resume", action="store_true", help=resume)
    ap.add_argument("--out", required=True, help="run directory (result.json, report.md, figures)")


def _one_line_warning(prog):
    def show(message, category, filename, lineno, file=None, line=None):
        print(f"{prog}: warning: {str(message).splitlines()[0] if str(message) else category.__name__}",
              file=file or sys.stderr)
    return show


def guarded(fn, prog: str, debug: bool | None = None, debug_hint: str = "DECCASADI_DEBUG=1") -> int:
    """Run ``fn()`` as a command and return its exit status: the package's warnings (a journal
    repaired or redone) one line each; bad input (``InputError``, ``FallError``) one line,
    status 2; an interrupt one line, 130 (the journals keep what finished; ``--resume``
    continues); an ``OSError`` the output helpers did not wrap one line naming the file, 2;
    anything else one line, 1, saying how to see the traceback (``debug_hint``). ``debug``
    (default: the environment's ``DECCASADI_DEBUG=1``): Python's own warnings and tracebacks."""
    from .errors import FallError, InputError

    if debug is None:
        debug = os.environ.get("DECCASADI_DEBUG") == "1"
    try:
        with warnings.catch_warnings():
            if not debug:
                warnings.showwarning = _one_line_warning(prog)
            return fn() or 0
    except KeyboardInterrupt:
        print(f"{prog}: interrupted (what finished is in the run directory; use --resume)", file=sys.stderr)
        return 130
    except Exception as e:
        if debug:
            raise
        if isinstance(e, (InputError, FallError)):
            print(f"{prog}: error: {e}", file=sys.stderr)
            return 2
        if isinstance(e, OSError):  # a write the output helpers did not wrap (they raise InputError)
            where = f"{e.filename}: " if getattr(e, "filename", None) else ""
            print(f"{prog}: error: {where}{e.strerror or e} (everything written before is kept; --resume continues)",
                  file=sys.stderr)
            return 2
        first = str(e).splitlines()[0] if str(e) else ""
        print(f"{prog}: internal error: {type(e).__name__}: {first} ({debug_hint} for the traceback)", file=sys.stderr)
        return 1
