"""FRF files in the schema of the Freiburg lab's ``freiburg_np_frf.csv``.

One row per (subject, eye condition, segment, tilt amplitude, frequency bin)::

    subject,eyes,segment,tilt_pp_deg,freq_hz,frf_re,frf_im
    AB,closed,hip,0.5,0.05,1.92,0.61
    ...

=============  =======================================================================
column         meaning
=============  =======================================================================
subject        any label (initials)
eyes           ``open`` or ``closed``
segment        ``hip`` (hip-marker angle, leg in space) or ``shoulder`` (shoulder-minus-
               hip angle, trunk in space)
tilt_pp_deg    peak-to-peak amplitude of the PRTS tilt, deg (any positive value)
freq_hz        the centre of one of the lab's 11 bins (0.05, 0.15, 0.30, 0.40, 0.55, 0.70,
               0.90, 1.10, 1.35, 1.75, 2.20 Hz)
frf_re/frf_im  the complex FRF (deg per deg), or instead ``gain`` and ``phase_deg``
=============  =======================================================================

Other columns (``sex``, ``trans_amp``) are ignored; ``gain``/``phase_deg`` next to the complex
values must agree with them (within :data:`POLAR_TOL` of |H|: rounding passes, an edited gain,
a phase in radians or a gain in dB does not), since only the complex values are used. Any
subset of people, eye conditions, segments, amplitudes and bins may be given. Every problem is
refused with one line naming the file, the line and the field.
"""
from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np

from ..errors import InputError, check_comma_separated, read_text
from .frf import F_BINS

__all__ = ["read_frf_file", "FRF_COLUMNS", "SEGMENTS", "write_frf_file"]

FRF_COLUMNS = ("subject", "eyes", "segment", "tilt_pp_deg", "freq_hz", "frf_re", "frf_im")
SEGMENTS = ("hip", "shoulder")
BIN_TOL = 5e-3  # Hz
POLAR_TOL = 0.01  # |H − gain·e^{i·phase}| / |H| allowed where both forms are given


def _bin_of(f: float):
    i = int(np.argmin(np.abs(F_BINS - f)))
    return i if abs(F_BINS[i] - f) <= BIN_TOL else None


def read_frf_file(path) -> dict:
    """{(subject, eyes): {(segment, amp): {bin index: complex H}}} from an FRF CSV file."""
    path = Path(path)
    where = str(path)
    text = read_text(path)
    if not text.strip():
        raise InputError(f"{where}: file is empty")
    rd = csv.DictReader(io.StringIO(text))
    cols = [c.strip() for c in (rd.fieldnames or [])]
    rd.fieldnames = cols
    polar = "frf_re" not in cols and "frf_im" not in cols
    need = {"subject", "eyes", "segment", "tilt_pp_deg", "freq_hz"} | ({"gain", "phase_deg"} if polar else
                                                                       {"frf_re", "frf_im"})
    missing = sorted(need - set(cols))
    if missing:
        check_comma_separated(cols, where, "FRF files")
        raise InputError(f"{where}: missing column {missing[0]!r}; expected {', '.join(FRF_COLUMNS)} "
                         f"(or gain, phase_deg instead of frf_re, frf_im)")
    both = not polar and {"gain", "phase_deg"} <= set(cols)
    out: dict = {}
    n = 0
    for row in rd:
        i = rd.line_num  # the file line an editor shows (blank lines, which csv skips, counted)
        n += 1
        if None in row or any(v is None for v in row.values()):
            raise InputError(f"{where}: line {i} has a different number of fields than the header")

        def num(k):
            v = row[k].strip()
            try:
                x = float(v)
            except ValueError:
                raise InputError(f"{where}: line {i}, column {k!r}: {v!r} is not a number") from None
            if not math.isfinite(x):
                raise InputError(f"{where}: line {i}, column {k!r}: value is not finite ({v!r})")
            return x

        subj = row["subject"].strip()
        if not subj:
            raise InputError(f"{where}: line {i}, column 'subject' is empty")
        eyes = row["eyes"].strip()
        if eyes not in ("open", "closed"):
            raise InputError(f"{where}: line {i}, column 'eyes': {eyes!r} (expected 'open' or 'closed')")
        seg = row["segment"].strip()
        if seg not in SEGMENTS:
            raise InputError(f"{where}: line {i}, column 'segment': {seg!r} (expected 'hip' or 'shoulder')")
        amp = num("tilt_pp_deg")
        if not 0 < amp <= 20:
            raise InputError(f"{where}: line {i}, column 'tilt_pp_deg': {amp:g} deg outside (0, 20]")
        f = num("freq_hz")
        b = _bin_of(f)
        if b is None:
            raise InputError(f"{where}: line {i}, column 'freq_hz': {f:g} Hz is not one of the lab's bins "
                             f"({', '.join(f'{x:.2f}' for x in F_BINS)})")
        if polar:
            H = num("gain") * np.exp(1j * np.radians(num("phase_deg")))
        else:
            H = complex(num("frf_re"), num("frf_im"))
            if both:
                _check_polar(row, H, where, i)
        if abs(H) == 0:
            raise InputError(f"{where}: line {i}: the FRF is zero")
        d = out.setdefault((subj, eyes), {}).setdefault((seg, round(amp, 6)), {})
        if b in d:
            raise InputError(f"{where}: line {i}: {subj} {eyes} {seg} {amp:g} deg at {F_BINS[b]:.2f} Hz is given twice")
        d[b] = H
    if n == 0:
        raise InputError(f"{where}: no data rows")
    return out


def _check_polar(row, H, where, i):
    """Where a row gives both forms, gain/phase_deg must describe the complex value used (an
    empty or non-numeric gain or phase is not a second description: nothing to check)."""
    try:
        g, ph = float(row["gain"]), float(row["phase_deg"])
    except (TypeError, ValueError):
        return
    if not (math.isfinite(g) and math.isfinite(ph)):
        return
    dev = abs(H - g * np.exp(1j * np.radians(ph))) / abs(H)
    if dev > POLAR_TOL:
        raise InputError(f"{where}: line {i}: frf_re, frf_im (gain {abs(H):.4g}, phase "
                         f"{np.degrees(np.angle(H)):.1f} deg) and gain, phase_deg ({g:.4g}, {ph:.1f} deg) "
                         f"disagree by {100 * dev:.0f} % of |H|; give one form or make them agree")


def write_frf_file(path, data: dict) -> Path:
    """Write ``{(subject, eyes): {(segment, amp): complex array (11 bins) or {bin: H}}}``."""
    path = Path(path)
    rows = [",".join(FRF_COLUMNS)]
    for (subj, eyes), d in data.items():
        for (seg, amp), H in d.items():
            items = H.items() if isinstance(H, dict) else enumerate(np.asarray(H))
            for b, h in items:
                if not np.isfinite(h):  # a bin not measured is a row not written
                    continue
                rows.append(f"{subj},{eyes},{seg},{amp:g},{F_BINS[b]:.2f},{h.real:.10g},{h.imag:.10g}")
    path.write_text("\n".join(rows) + "\n")
    return path
