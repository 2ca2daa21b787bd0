"""Run directories: ``result.json`` (with versions, options and seed), figures, ``report.md``."""
from __future__ import annotations

import platform
import sys
import time
from pathlib import Path

__all__ = ["provenance", "write_result", "write_report"]


def provenance(options: dict | None = None, seed=None) -> dict:
    import casadi
    import numpy
    import scipy

    from . import __version__

    return {"deccasadi": __version__, "casadi": casadi.__version__, "numpy": numpy.__version__,
            "scipy": scipy.__version__, "python": sys.version.split()[0], "platform": platform.platform(),
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "command": " ".join(sys.argv),
            "options": options or {}, "seed": seed}


def write_result(run_dir, result: dict, options=None, seed=None) -> Path:
    from .data.io import ensure_writable_dir
    from .jsonio import write_json_atomic

    d = ensure_writable_dir(run_dir)
    out = dict(result)
    out["provenance"] = provenance(options, seed)
    return write_json_atomic(d / "result.json", out)  # atomic: an interrupted write never leaves a half file


def write_report(run_dir, title: str, sections: list) -> Path:
    """``sections``: list of (heading, markdown text, [figure file names])."""
    d = Path(run_dir)
    lines = [f"# {title}", ""]
    for head, text, figs in sections:
        lines += [f"## {head}", "", text.strip(), ""]
        for f in figs or []:
            lines += [f"![{Path(f).stem}]({Path(f).name})", ""]
    p = d / "report.md"
    tmp = d / "report.md.tmp"
    try:
        tmp.write_text("\n".join(lines))
        tmp.replace(p)
    except OSError as e:
        from .jsonio import output_error

        tmp.unlink(missing_ok=True)
        raise output_error(p, e) from None
    return p


def table(rows: list, headers: list) -> str:
    """A small Markdown table."""
    out = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    for r in rows:
        out.append("| " + " | ".join(_fmt(v) for v in r) + " |")
    return "\n".join(out)


def stage_times(timing: dict, digits: int = 1) -> str:
    """"base fit 28.5 s, score tests 7.5 s, …": a run's wall time by stage (``timing_s``)."""
    return ", ".join(f"{k.replace('_', ' ')} {v:.{digits}f} s" for k, v in timing.items())


def _fmt(v):
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)
