"""Where the residual of a fit sits.

Each perturbation excites its own harmonics of the cycle (``stimuli.py``), so the
residual's power at those lines belongs to that perturbation's pathway (FS, VS,
F_h, F_s); power at the lines no perturbation excites is noise and nonlinear
distortion ("none"). Also: the split into a low band (below ``f_split``, default
0.5 Hz) and a high band, the whiteness of the residual (its autocorrelation
against the ±1.96/√n bounds of white noise) and its cross-correlation with
every input.
"""
from __future__ import annotations

import numpy as np

from ..fit.identifiability import WHITE_ABOVE_HZ
from ..fit.solver import REL_NOISE_FLOOR

__all__ = ["stimulus_lines", "attribute", "whiteness", "cross_correlation", "residual_analysis", "cycle_variation",
           "cycle_deviation", "SUSTAINED_RATIO",
           "periodicity_caveat", "INPUT_CHANNELS", "PERIODIC_RATIO"]

INPUT_CHANNELS = {"FS": "FS", "VS": "VS", "F_h": "F_h", "F_s": "F_s", "a_b": "a_b"}


def stimulus_lines(stimulus, rel_tol: float = 1e-6) -> dict:
    """{input: array of harmonic numbers k (of 1/period) the input excites}."""
    out = {}
    for name, ch in INPUT_CHANNELS.items():
        x = stimulus.channels.get(ch)
        if x is None or not np.any(x):
            continue
        X = np.abs(np.fft.rfft(x))
        X[0] = 0
        if X.max() == 0:
            continue
        out[name] = np.where(X > rel_tol * X.max())[0]
    return out


def attribute(residual, lines: dict, period: float, f_split: float = 0.5) -> dict:
    """Power of ``residual`` (one cycle) by input pathway and by band, as fractions of the total."""
    e = np.asarray(residual, float) - np.mean(residual)
    n = len(e)
    P = np.abs(np.fft.rfft(e)) ** 2
    P[1:(n + 1) // 2] *= 2  # one-sided
    P[0] = 0
    total = float(P.sum())
    f = np.arange(len(P)) / period
    owner = np.full(len(P), "none", dtype=object)
    for name, ks in lines.items():
        ks = ks[ks < len(P)]
        owner[ks] = name
    by_input = {name: float(P[owner == name].sum() / total) if total else 0.0 for name in (*lines, "none")}
    by_band = {"low": float(P[(f > 0) & (f < f_split)].sum() / total) if total else 0.0,
               "high": float(P[f >= f_split].sum() / total) if total else 0.0}
    return {"power": total / n**2, "by_input": by_input, "by_band": by_band, "f_split_hz": f_split}


#: cycles whose variation is at most this multiple of white measurement noise count as periodic
PERIODIC_RATIO = 3.0
#: a cycles' change whose later half holds less than this fraction of the earlier half's power
#: per cycle (``later_over_earlier``) dies out: a transient from the start, not a lasting change
TRANSIENT_RATIO = 0.25

#: noise-free cycles (``cycle_deviation``): a last cycle-to-cycle change at least this fraction
#: of the first does not die out
SUSTAINED_RATIO = 0.1


def cycle_deviation_power(x) -> np.ndarray:
    """Power of each cycle's deviation from the cycles' mean, per DFT line without the mean
    line: ``x`` is (cycles, samples per cycle); returns (cycles, lines)."""
    return np.abs(np.fft.rfft(x - x.mean(axis=0), axis=1)[:, 1:]) ** 2


def later_over_earlier(x, band=slice(None)) -> float | None:
    """Does the cycles' change last? Their deviation power per cycle (in the DFT lines ``band``)
    in the later half of the cycles ``x`` (cycles, samples; each half's deviations from its own
    mean) over that in the earlier half: ≈ 1 for a self-sustained oscillation or spontaneous
    sway, ≪ 1 for a transient from the start dying out (the self-oscillating zoo truths'
    lines: 0.81–1.42, its transients 0.002–0.007). None with fewer than four cycles."""
    m = x.shape[0] // 2
    if m < 2:
        return None

    def power(xs):
        return float(cycle_deviation_power(xs)[:, band].sum()) / (len(xs) - 1)
    early = power(x[:m])
    return power(x[-m:]) / early if early > 0 else None


def relative_deviation(x, offset: bool) -> float:
    """RMS of the cycles' ``x`` (cycles, samples) deviation from their mean cycle over the mean
    cycle's RMS — with its offset (``offset``) or about its own mean (the sway, a lean aside);
    inf when the mean cycle is zero and the cycles are not, 0 when both are."""
    mean = x.mean(axis=0)
    ref = float(np.sqrt(np.mean((mean if offset else mean - mean.mean()) ** 2)))
    dev = float(np.sqrt(np.mean((x - mean) ** 2)))
    return dev / ref if ref > 0 else (np.inf if dev > 0 else 0.0)


def cycle_deviation(x) -> dict:
    """How far noise-free cycles are from a periodic steady state, where ``cycle_variation``'s
    white-noise reference does not exist: ``x`` is (cycles, samples per cycle); ``relative`` is
    the RMS of the cycles' deviation from their mean over the mean cycle's RMS;
    ``last_to_first`` the RMS of the last cycle-to-cycle change over the first's (≈ 1: a
    self-sustained oscillation or a drift; ≪ 1: a transient dying out); ``sustained``: a
    deviation above the identifiability report's 0.1 % floor whose change does not die out
    (``last_to_first`` at least :data:`SUSTAINED_RATIO`)."""
    x = np.asarray(x, float)
    step = np.sqrt(np.mean(np.diff(x, axis=0) ** 2, axis=1)) if len(x) > 1 else np.zeros(0)
    rel = relative_deviation(x, offset=True)
    ratio = float(step[-1] / step[0]) if len(step) and step[0] > 0 else None
    return {"relative": rel, "last_to_first": ratio,
            "sustained": bool(rel >= REL_NOISE_FLOOR and (ratio or 0.0) >= SUSTAINED_RATIO)}


def cycle_variation(trials, skip: int = 1, f_noise: float = WHITE_ABOVE_HZ) -> dict:
    """Are the trials' cycles a periodic steady state? Per trial and sway signal, the deviation
    of each cycle (after the first ``skip``) from their mean, its power against that of a white
    measurement noise at the level of its power above ``f_noise`` Hz (where sway has next to
    none): ``ratio`` ≈ 1 for a periodic response plus white noise, ≫ 1 when the sway changes
    from cycle to cycle (a self-sustained oscillation, spontaneous sway, a drift — or a
    measurement noise correlated in time, whose power above ``f_noise`` is below its average:
    50-ms correlated noise on a periodic truth gives 4.3, 20 ms 2.0; the ratio cannot tell these
    apart); ``peak_hz`` is where the deviation's power peaks (of the worst signal). Cycle
    averaging (Eq. 7) and the A/B noise floor assume the first case. A signal whose cycles
    deviate from their mean by less than the noise floor no data go below (``relative``, the
    deviation's RMS over the zero-mean mean cycle's, under ``REL_NOISE_FLOOR``: a noise-free trial whose
    transient has decayed to 1e-5 of the sway) is periodic whatever its ratio: a change that
    small cannot raise any data's noise floor. The worst signal is the largest ratio among the
    others."""
    worst, by = None, {}
    for tr in trials:
        if tr.cycles - skip < 2:  # one cycle cannot vary from the others: nothing to tell
            continue
        n = tr.samples_per_cycle
        f = np.fft.rfftfreq(n, tr.dt)
        hi = f >= min(f_noise, 0.5 * f[-1])
        for k in ("LS", "TS"):
            x = tr.cycle_matrix(k)[skip:]
            P = cycle_deviation_power(x).sum(axis=0)
            level = float(np.mean(P[hi[1:]]))
            ratio = float(np.mean(P) / level) if level > 0 else (np.inf if np.any(P) else 1.0)
            rel = relative_deviation(x, offset=False)  # the sway, a lean's offset aside
            rec = {"ratio": ratio, "relative": rel, "peak_hz": float(f[1:][np.argmax(P)]),
                   "later_over_earlier": later_over_earlier(x),
                   "periodic": bool(ratio <= PERIODIC_RATIO or rel < REL_NOISE_FLOOR)}
            by[f"{tr.condition}:{k}"] = rec
            if worst is None or (not rec["periodic"], ratio) > (not worst[1]["periodic"], worst[1]["ratio"]):
                worst = (f"{tr.condition}:{k}", rec)
    if worst is None:
        return {"ratio": None, "peak_hz": None, "signal": None, "periodic": None, "by_signal": by}
    return {"ratio": worst[1]["ratio"], "relative": worst[1]["relative"], "peak_hz": worst[1]["peak_hz"],
            "signal": worst[0], "later_over_earlier": worst[1]["later_over_earlier"],
            "periodic": worst[1]["periodic"], "by_signal": by}


def periodicity_caveat(periodicity: dict, per_cycle: bool = False) -> str | None:
    """The sentence a result carries when ``cycle_variation`` finds the cycles not periodic
    (None when they are, or when it could not tell); ``per_cycle``: the fit compared each cycle
    (a lasting oscillation), so the change was followed, not taken for noise."""
    if not periodicity or periodicity.get("periodic") is not False:
        return None
    head = (f"the cycles are not a periodic steady state — they vary {periodicity['ratio']:.0f}× as much as white "
            f"measurement noise would ({periodicity['signal']}, peak at {periodicity['peak_hz']:.2f} Hz")
    tail = ("; it lasts, so every fit and error here compared each cycle with the same simulated cycle, whose phase a "
            "model follows (the averages would carry it as noise, which raises the noise floor and can hide an effect)"
            if per_cycle else "; cycle averages carry that as noise, which raises the noise floor and can hide an effect")
    lo = periodicity.get("later_over_earlier")
    if lo is not None and lo < TRANSIENT_RATIO:
        return (head + f"), and the change dies out over the cycles (the later half's {lo:.2g}× the earlier half's): "
                "a transient from the start (the model, started at rest with the stimulus, has its own; the held-out "
                "noise floor counts it as noise) — longer trials dilute it" + tail)
    return (head + ": a self-sustained oscillation, spontaneous sway, a drift, measurement noise correlated in time"
            + (", or a transient from the start (too few cycles to tell)" if lo is None else "") + ")" + tail)


def whiteness(residual, max_lag: int | None = None) -> dict:
    """Autocorrelation at lags 1..max_lag and the fraction outside ±1.96/√n (≈ 5 % if white)."""
    e = np.asarray(residual, float) - np.mean(residual)
    n = len(e)
    max_lag = max_lag or min(n // 4, 200)
    r = np.correlate(e, e, "full")[n - 1:n + max_lag] / (e @ e if e @ e > 0 else 1.0)
    bound = 1.96 / np.sqrt(n)
    outside = float(np.mean(np.abs(r[1:]) > bound))
    return {"lags": max_lag, "bound": bound, "fraction_outside": outside, "white": outside < 0.1,
            "acf_lag1": float(r[1]) if max_lag >= 1 else None}


def cross_correlation(residual, inp, max_lag: int | None = None) -> dict:
    """Largest normalised cross-correlation of the residual with an input over ±max_lag (circular,
    the signals are periodic), against the ±1.96/√n bound."""
    e = np.asarray(residual, float) - np.mean(residual)
    u = np.asarray(inp, float) - np.mean(inp)
    n = len(e)
    if not np.any(u) or not np.any(e):
        return {"max_abs": 0.0, "lag_s": None, "bound": 1.96 / np.sqrt(n), "significant": False}
    c = np.real(np.fft.ifft(np.fft.fft(e) * np.conj(np.fft.fft(u)))) / (np.linalg.norm(e) * np.linalg.norm(u))
    max_lag = max_lag or n // 4
    lags = np.r_[np.arange(0, max_lag + 1), np.arange(-max_lag, 0)]
    cc = c[lags % n]
    k = int(np.argmax(np.abs(cc)))
    bound = 1.96 / np.sqrt(n)
    return {"max_abs": float(abs(cc[k])), "lag_steps": int(lags[k]), "bound": bound,
            "significant": bool(abs(cc[k]) > bound)}


def residual_analysis(problem, params: dict, f_split: float = 0.5, sims=None) -> dict:
    """Residual (measured − fitted cycle average) per condition and signal, attributed.

    Returns {"conditions": {name: {signal: {...}}}, "pooled": {...}, "spectra": {...}}.
    """
    ev = problem.evaluate(params) if sims is None else {"simulations": sims}
    out, pooled_in, pooled_band, total_w = {}, {}, {"low": 0.0, "high": 0.0}, 0.0
    spectra = {}
    for s, c in zip(ev["simulations"], problem.conditions):
        avg = s.average(problem.skip)
        lines = stimulus_lines(c.stimulus)
        period = c.stimulus.period
        out[c.name] = {}
        for key in ("LS", "TS"):
            e = c.measured[key] - avg[key]
            a = attribute(e, lines, period, f_split)
            a["whiteness"] = whiteness(e)
            a["xcorr"] = {name: cross_correlation(e, c.stimulus.channels[ch])
                          for name, ch in INPUT_CHANNELS.items() if name in lines}
            a["rms"] = float(np.sqrt(np.mean(e**2)))
            a["relative_power"] = float(np.sum(e**2) / max(np.sum(c.measured[key] ** 2), 1e-300))
            out[c.name][key] = a
            w = float(np.sum(e**2))
            total_w += w
            for k, v in a["by_input"].items():
                pooled_in[k] = pooled_in.get(k, 0.0) + w * v
            for k in pooled_band:
                pooled_band[k] += w * a["by_band"][k]
            E = np.fft.rfft(e) / len(e)
            spectra[(c.name, key)] = {"f": np.arange(len(E)) / period, "amp": 2 * np.abs(E), "lines": lines}
    pooled = {"by_input": {k: v / total_w for k, v in pooled_in.items()} if total_w else {},
              "by_band": {k: v / total_w for k, v in pooled_band.items()} if total_w else {}}
    return {"conditions": out, "pooled": pooled, "spectra": spectra, "f_split_hz": f_split}
