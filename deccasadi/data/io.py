"""Trial files: reading and writing, with one-line errors for bad input.

Format (CSV, SI units, angles in rad)
-------------------------------------
::

    # deccasadi trial v1
    # condition: high
    # period: 16
    # body: {"height": 1.70, "mass": 68}
    t,FS,VS,Fh,Fs,LS,TS
    0.0,0.0,0.0,0.0,0.0,0.0,0.0
    ...

``t`` in s (uniform, starting anywhere), ``FS`` support-surface tilt (rad), ``VS``
visual-scene tilt (rad), ``Fh``/``Fs`` rod forces at hip and shoulder (N),
``LS``/``TS`` leg and trunk angles from vertical (rad). The ``# key: value``
lines (or a sidecar ``TRIAL.json`` with the same keys) give at least the
``condition`` name and the ``period`` (s) of the perturbation cycle; ``body``
(a JSON object for :meth:`deccasadi.body.Body.from_json`) and any other keys are
kept as metadata; ``dt`` and ``cycles``, when given, must agree with what the data
say. The trial should hold whole cycles; the first is dropped when averaging. Reading
never executes anything in the file.
"""
from __future__ import annotations

import csv
import difflib
import io as _io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError, check_comma_separated, read_json, read_text

__all__ = ["Trial", "read_trial", "write_trial", "COLUMNS", "ensure_writable_dir"]

COLUMNS = ("t", "FS", "VS", "Fh", "Fs", "LS", "TS")
ANGLE_COLUMNS = ("FS", "VS", "LS", "TS")
#: An angle column whose largest magnitude exceeds this (rad, about 29°) is taken to be in degrees.
DEGREE_SUSPICION = 0.5


@dataclass
class Trial:
    """One trial: time series of the stimuli and responses, and its metadata."""

    path: str
    t: np.ndarray
    data: dict  # column -> array
    meta: dict = field(default_factory=dict)

    @property
    def condition(self) -> str:
        return str(self.meta["condition"])

    @property
    def period(self) -> float:
        return float(self.meta["period"])

    @property
    def dt(self) -> float:
        return float(self.t[1] - self.t[0])

    @property
    def samples_per_cycle(self) -> int:
        return int(round(self.period / self.dt))

    @property
    def cycles(self) -> int:
        return len(self.t) // self.samples_per_cycle

    def cycle_matrix(self, column: str) -> np.ndarray:
        """The whole cycles of ``column``, one per row (cycles × samples per cycle)."""
        n = self.samples_per_cycle
        return np.asarray(self.data[column][:self.cycles * n], float).reshape(self.cycles, n)

    def cycle_average(self, column: str, skip: int = 1, zero_mean: bool = False, cycles=None) -> np.ndarray:
        """Average over the cycles after the first ``skip`` (or over the cycle indices ``cycles``)."""
        from ..sim.simulator import cycle_average

        if cycles is None:
            return cycle_average(self.data[column], self.samples_per_cycle, skip, zero_mean)
        x = self.cycle_matrix(column)
        bad = [c for c in cycles if not 0 <= c < self.cycles]
        if bad:
            raise InputError(f"{self.path}: cycle {bad[0]} does not exist ({self.cycles} cycles)")
        avg = x[list(cycles)].mean(axis=0)
        return avg - avg.mean() if zero_mean else avg

    def body(self):
        from ..model.body import Body

        b = self.meta.get("body")
        if b is None:
            return None
        return Body.from_json(b, where=f"{self.path}: body")

    def fit_condition(self, dt: float, skip: int = 1, cycles=None):
        """The trial as a :class:`~deccasadi.transcription.FitCondition` on the model grid ``dt``:
        cycle-averaged stimuli (rates by spectral differentiation) and responses. ``cycles``
        selects the cycles whose responses are averaged (default: all after ``skip``); the
        stimuli are always averaged over all cycles after ``skip``."""
        from ..model.stimuli import Stimulus
        from .condition import FitCondition

        n_file = self.samples_per_cycle
        n_model = self.period / dt
        if abs(n_model - round(n_model)) > 1e-6:
            raise InputError(f"{self.path}: the model step {dt} s does not divide the period {self.period} s")
        n_model = int(round(n_model))
        f_max = 0.5 / max(dt, self.dt)  # band limit of the coarser grid
        avg = {k: self.cycle_average(k, skip) for k in ("FS", "VS", "Fh", "Fs")}
        for k in ("LS", "TS"):
            avg[k] = self.cycle_average(k, skip, cycles=cycles)
        tc = np.arange(n_file) * self.dt
        stim = Stimulus.from_samples(self.condition, tc, {"FS": avg["FS"], "VS": avg["VS"], "F_h": avg["Fh"],
                                                          "F_s": avg["Fs"]}, dt, self.period, f_max=f_max,
                                     meta={"source": self.path})
        # the individual cycles that were averaged (their spread estimates the noise of the average)
        used = list(cycles) if cycles is not None else list(range(skip, self.cycles))
        n = self.samples_per_cycle
        per = {k: self.data[k][:self.cycles * n].reshape(self.cycles, n)[used] for k in ("LS", "TS")}
        if n_file == n_model:
            meas = {"LS": avg["LS"], "TS": avg["TS"]}
        else:
            res = Stimulus.from_samples("resp", tc, {"F_h": avg["LS"], "F_s": avg["TS"]}, dt, self.period, f_max=f_max)
            meas = {"LS": res.channels["F_h"], "TS": res.channels["F_s"]}
            per = {k: np.vstack([Stimulus.from_samples("c", tc, {"F_h": c}, dt, self.period, f_max=f_max).channels["F_h"]
                                 for c in v]) for k, v in per.items()}
        return FitCondition(self.condition, stim, meas, cycles={"indices": used, **per})


def _parse_header(lines, path):
    meta = {}
    for ln in lines:
        s = ln[1:].strip()
        if not s or ":" not in s:
            continue
        k, _, v = s.partition(":")
        k, v = k.strip(), v.strip()
        if k == "deccasadi trial v1" or k.startswith("deccasadi trial"):
            continue
        if v.startswith("{") or v.startswith("["):
            try:
                v = json.loads(v)
            except json.JSONDecodeError as e:
                raise InputError(f"{path}: header field {k!r} is malformed JSON ({e.msg})") from None
        meta[k] = v
    return meta


def looks_like_degrees(data: dict):
    """(column, its largest |value|) of the first angle column above :data:`DEGREE_SUSPICION`
    rad — what a trial file refuses as degrees — or None."""
    for c in ANGLE_COLUMNS:
        mx = float(np.max(np.abs(data[c])))
        if mx > DEGREE_SUSPICION:
            return c, mx
    return None


def read_trial(path, expect_condition: str | None = None) -> Trial:
    """Read and validate a trial file. Every problem is one line naming the file,
    the column or row and what is wrong."""
    path = Path(path)
    where = str(path)
    text = read_text(path)
    if not text.strip():
        raise InputError(f"{where}: file is empty")
    lines = text.splitlines()
    header = [ln for ln in lines if ln.startswith("#")]
    # file line numbers (1-based) of the non-comment lines: messages name the line an editor shows
    numbered = [(k, ln) for k, ln in enumerate(lines, start=1) if ln.strip() and not ln.startswith("#")]
    body = [ln for _, ln in numbered]
    line_of = [k for k, _ in numbered]  # line_of[0]: the column names, line_of[j]: data sample j - 1
    meta = _parse_header(header, where)
    side = path.with_suffix(".json")
    if side.exists():
        extra = read_json(side)
        if not isinstance(extra, dict):
            raise InputError(f"{side}: expected a JSON object")
        meta.update(extra)
    if not body:
        raise InputError(f"{where}: no data rows (only comments)")
    reader = csv.reader(_io.StringIO("\n".join(body)))
    cols = [c.strip() for c in next(reader)]
    check_comma_separated(cols, where, "trial files")
    for c in COLUMNS:
        if c not in cols:
            spare = [x for x in cols if x not in COLUMNS]
            close = difflib.get_close_matches(c, spare, n=1, cutoff=0.5)
            hint = f" (found {close[0]!r}: misspelt?)" if close else ""
            raise InputError(f"{where}: missing column {c!r}{hint}; expected columns {', '.join(COLUMNS)}")
    unknown = [c for c in cols if c not in COLUMNS]
    if unknown:
        close = difflib.get_close_matches(unknown[0], COLUMNS, n=1, cutoff=0.5)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise InputError(f"{where}: unknown column {unknown[0]!r}{hint}")
    if len(set(cols)) != len(cols):
        raise InputError(f"{where}: a column appears twice in the header")
    rows = []
    for i, r in enumerate(reader, start=1):
        if len(r) != len(cols):
            raise InputError(f"{where}: line {line_of[i]} has {len(r)} fields, expected {len(cols)}")
        try:
            rows.append([float(v) for v in r])
        except ValueError:
            bad = next(v for v in r if not _is_float(v))
            raise InputError(f"{where}: line {line_of[i]}: {bad!r} is not a number") from None
    if len(rows) < 4:
        raise InputError(f"{where}: only {len(rows)} data rows")
    arr = np.array(rows)
    data = {c: arr[:, cols.index(c)] for c in COLUMNS}
    for c in COLUMNS:
        bad = ~np.isfinite(data[c])
        if bad.any():
            i = int(np.argmax(bad))
            raise InputError(f"{where}: column {c!r}, line {line_of[i + 1]}: value is {float(data[c][i])} (not finite)")
    t = data.pop("t")
    dts = np.diff(t)
    if np.any(dts <= 0):
        i = int(np.argmax(dts <= 0))
        raise InputError(f"{where}: column 't' is not increasing at line {line_of[i + 2]} "
                         f"({float(t[i]):g} s -> {float(t[i + 1]):g} s)")
    dt = float(np.median(dts))
    if np.max(np.abs(dts - dt)) > 1e-6 * max(dt, 1e-9) + 1e-9:
        i = int(np.argmax(np.abs(dts - dt)))
        raise InputError(f"{where}: column 't' is not uniformly sampled (step {dts[i]:g} s at line {line_of[i + 2]}, "
                         f"median {dt:g} s)")
    deg = looks_like_degrees(data)
    if deg:
        raise InputError(f"{where}: column {deg[0]!r} reaches {deg[1]:.3g}, which looks like degrees; angles must be in rad")
    for k in ("condition", "period"):
        if k not in meta:
            raise InputError(f"{where}: header field {k!r} is missing (a '# {k}: ...' line or the sidecar JSON)")
    try:
        period = float(meta["period"])
    except (TypeError, ValueError):
        raise InputError(f"{where}: header field 'period' must be a number of seconds, got {meta['period']!r}") from None
    if not (math.isfinite(period) and period > 0):
        raise InputError(f"{where}: header field 'period' must be positive, got {meta['period']!r}")
    n = period / dt
    if abs(n - round(n)) > 1e-6 * n:
        raise InputError(f"{where}: the sampling step {dt:g} s does not divide the period {period:g} s")
    n = int(round(n))
    if len(t) < 2 * n:
        raise InputError(f"{where}: {len(t)} samples hold less than two cycles of {n} (period {period:g} s)")
    if len(t) % n:
        raise InputError(f"{where}: {len(t)} samples are not a whole number of cycles of {n} (period {period:g} s)")
    # header fields the data also say: a contradiction is refused, not one of them silently used
    for k, have, fmt in (("dt", dt, "{:g} s"), ("cycles", len(t) // n, "{}")):
        if k in meta:
            try:
                said = float(meta[k])
            except (TypeError, ValueError):
                raise InputError(f"{where}: header field {k!r} must be a number, got {meta[k]!r}") from None
            if not abs(said - have) <= 1e-6 * abs(have):
                raise InputError(f"{where}: header field {k!r} is {meta[k]} but the data have "
                                 f"{fmt.format(have)} ({'column t' if k == 'dt' else 'samples / period'})")
    if expect_condition is not None and str(meta["condition"]) != expect_condition:
        raise InputError(f"{where}: condition is {meta['condition']!r}, expected {expect_condition!r}")
    # regular grid: store the exact multiples (removes rounding noise of printed times)
    t = t[0] + dt * np.arange(len(t))
    trial = Trial(where, t, data, meta)
    if "body" in meta:
        trial.body()  # validate now: one line naming the field
    return trial


def _is_float(v):
    try:
        float(v)
        return True
    except ValueError:
        return False


def read_trials(paths, unweighted=()) -> list:
    """Read several trial files; they must be distinct conditions with equal periods.
    ``unweighted``: sway signals ("LS", "TS") the fit weights 0, which may be constant (a
    segment not measured, filled with zeros)."""
    trials = [read_trial(p) for p in paths]
    if not trials:
        raise InputError("no trial files given")
    # a fit needs a response to a perturbation: a dead sway channel or a trial without any stimulus
    # would give a fit of nothing (VAF undefined) rather than an error
    for tr in trials:
        for c in ("LS", "TS"):
            if c not in unweighted and np.ptp(tr.data[c]) == 0.0:
                raise InputError(f"{tr.path}: column {c!r} is constant ({tr.data[c][0]:g} rad): no sway recorded "
                                 f"(a segment not measured is fitted with weights={{{c!r}: 0}})")
        if all(np.ptp(tr.data[c]) == 0.0 for c in ("FS", "VS", "Fh", "Fs")):
            raise InputError(f"{tr.path}: columns FS, VS, Fh and Fs are all constant: no perturbation in the trial")
    seen = {}
    for tr in trials:
        if tr.condition in seen:
            raise InputError(f"{tr.path}: condition {tr.condition!r} is given twice (also in {seen[tr.condition]})")
        seen[tr.condition] = tr.path
    periods = {tr.period for tr in trials}
    if len(periods) > 1:
        raise InputError(f"{trials[-1].path}: period {trials[-1].period:g} s differs from {trials[0].path}'s "
                         f"{trials[0].period:g} s; all trials need the same cycle")
    lengths = {len(tr.t) * tr.dt for tr in trials}
    if max(lengths) - min(lengths) > 1e-6:
        short, long_ = (min(trials, key=lambda tr: len(tr.t) * tr.dt), max(trials, key=lambda tr: len(tr.t) * tr.dt))
        raise InputError(f"{short.path}: {len(short.t) * short.dt:g} s long, but {long_.path} is "
                         f"{len(long_.t) * long_.dt:g} s; the trials of one fit need the same number of cycles")
    return trials


def trials_body(trials):
    """The body the trials' headers give (None if none does); one person per fit, so headers
    that disagree (beyond float formatting, relative 1e-9) are refused naming the field."""
    from dataclasses import asdict

    bodies = [(tr, b) for tr in trials if (b := tr.body()) is not None]
    if not bodies:
        return None
    first, body = bodies[0]
    a = asdict(body)
    for tr, b in bodies[1:]:
        c = asdict(b)
        off = [k for k in a if (a[k] is None) != (c[k] is None)
               or (a[k] is not None and not np.isclose(a[k], c[k], rtol=1e-9, atol=0.0))]
        if off:
            raise InputError(f"{tr.path}: body {off[0]} = {c[off[0]]:g} differs from {first.path}'s {a[off[0]]:g} "
                             "(one person per fit; --body sets one for all trials)")
    return body


def write_trial(path, t, data: dict, meta: dict) -> Path:
    """Write a trial CSV (columns :data:`COLUMNS`) with ``# key: value`` header lines."""
    path = Path(path)
    ensure_writable_dir(path.parent if str(path.parent) else Path("."))
    lines = ["# deccasadi trial v1"]
    for k, v in meta.items():
        lines.append(f"# {k}: {json.dumps(v) if isinstance(v, (dict, list)) else v}")
    lines.append(",".join(COLUMNS))
    cols = [np.asarray(t)] + [np.asarray(data[c]) for c in COLUMNS[1:]]
    arr = np.column_stack(cols)
    buf = _io.StringIO()
    np.savetxt(buf, arr, delimiter=",", fmt="%.10g")
    try:
        path.write_text("\n".join(lines) + "\n" + buf.getvalue())
    except OSError as e:
        raise InputError(f"{path}: cannot write ({e.strerror})") from None
    return path


def ensure_writable_dir(d) -> Path:
    """Create ``d`` if needed and check that files can be written there (one-line error)."""
    d = Path(d)
    try:
        d.mkdir(parents=True, exist_ok=True)
        probe = d / ".deccasadi_write_test"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise InputError(f"{d}: output directory cannot be written ({e.strerror or e})") from None
    return d
