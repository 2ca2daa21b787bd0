"""Command-line arguments for the CLI and the study scripts: argparse with its usage errors in
one line (exit status 2), like every other bad input, and number types with bounds."""
from __future__ import annotations

import argparse
import math

__all__ = ["ArgumentParser", "at_least"]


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
