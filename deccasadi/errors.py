"""Exceptions with one-line messages that name the file, field and problem."""
from __future__ import annotations


class InputError(ValueError):
    """Bad user input: a file, field or value the package refuses.

    The message is one line naming where the problem is (file, column, row,
    parameter) and what is wrong. The CLI prints it and exits with status 2.
    """


class FallError(RuntimeError):
    """A simulation left the upright region or turned non-finite."""

    def __init__(self, message: str, time: float | None = None, condition: str | None = None):
        super().__init__(message)
        self.time = time
        self.condition = condition


class NotFittedError(RuntimeError):
    """A result-dependent method was called before the object was fitted."""


def read_text(path) -> str:
    """A text file's content, or an InputError naming the file (missing, unreadable, binary)."""
    from pathlib import Path

    path = Path(path)
    try:
        return path.read_text()
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a directory") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text file") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror})") from None


def read_json(path):
    """Parsed JSON of a file, or an InputError naming the file and where the JSON breaks."""
    import json
    from pathlib import Path

    path = Path(path)
    text = read_text(path)
    if not text.strip():
        raise InputError(f"{path}: file is empty")
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: malformed JSON at line {e.lineno} column {e.colno}: {e.msg}") from None


def check_comma_separated(cols, where: str, what: str) -> None:
    """A CSV header read as one column that holds another separator (``;`` from a spreadsheet
    in a comma-decimal locale, a tab, ``|``): say so, instead of a missing column."""
    if len(cols) == 1:
        sep = next((c for c in ";\t|" if c in cols[0]), None)
        if sep is not None:
            raise InputError(f"{where}: the header is one column ({cols[0][:60]!r}): the file is separated by "
                             f"{sep!r}; {what} are comma-separated")
