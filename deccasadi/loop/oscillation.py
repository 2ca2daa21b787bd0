"""Which library effect makes the loop oscillate as the data do? (a Hopf-onset diagnosis)

When the cycles are not a periodic steady state because the sway holds a self-sustained
oscillation (``residuals.cycle_variation``; here: a narrow spectral peak in the cycles'
deviations from their mean that lasts over the cycles — not a transient dying out), a fit on cycle averages cannot follow the oscillation's phase, so no
refit there can name the effect behind it (docs/model.md, "Are the cycles periodic?"). What
can still be said is where a loop of this structure starts to oscillate: in describing-
function terms a limit cycle exists when the quasi-linear loop (``model.linear``; each dead
zone replaced by its gain for the signal that reaches it) has a pair of eigenvalues on the
unit circle, at the oscillation's frequency. So, at the fitted base, each library effect is
switched on and grown along its documented direction (null → moderate, scaled by s, its
nuisance parameters at their defaults) until the loop's least-stable mode crosses the unit
circle (the onset s*, found by a grid and bisection; the dead zones' gains from a simulation
of the base on the condition that oscillates, which is what they are at an oscillation's
onset); the frequency of the crossing mode is compared with the data's peak. An effect whose
onset frequency lies within ``tol`` of the peak *can* make this oscillation, from that
magnitude on — a lower bound on its size, not an estimate (a limit cycle's amplitude, not
its onset, fixes the magnitude). An effect that never destabilises the loop in its range, or
does so at another frequency (or by a real eigenvalue: a fall, not an oscillation), cannot;
nor can one whose onset is negligible (below 5 % of its documented size: the base is then at
the brink by itself). When the fitted base's own least-stable mode sits at the line, weakly
damped or growing, that is said: the base alone can make the oscillation (in harmonic balance
a limit cycle of its own sits on the unit circle), or the fit bent its loop toward it — cycle
averages cannot tell which. Nothing is claimed from the diagnosis.
"""
from __future__ import annotations

import numpy as np

from ..errors import FallError
from ..model.effects import EFFECTS
from ..model.parameters import REGISTRY
from .residuals import TRANSIENT_RATIO, cycle_deviation_power, later_over_earlier

__all__ = ["oscillation_peak", "damping_ratio", "least_stable_mode", "onset", "diagnose", "sentence",
           "PEAK_SHARE", "PEAK_BAND", "SUSTAINED", "MIN_SCALE", "FREQ_TOL"]

#: share of the cycles' deviation power within ±PEAK_BAND of its peak frequency from which the
#: deviation counts as an oscillation (a line) rather than broadband change (a drift, spontaneous
#: sway, correlated noise)
PEAK_SHARE = 0.25
PEAK_BAND = 0.15
#: a line whose later cycles hold less than this fraction of the earlier cycles' deviation power
#: (per cycle) is a transient, not a self-sustained oscillation (``residuals.later_over_earlier``)
SUSTAINED = TRANSIENT_RATIO
#: an onset below this fraction of the effect's documented (moderate) size is no cause: the base
#: is at the brink of that oscillation by itself
MIN_SCALE = 0.05
#: the fitted base resonates at the line when its least-stable oscillatory mode lies within this
#: fraction of the line's frequency (plus half a bin) with a damping ratio below RESONANT_ZETA
RESONANT_FREQ = 0.05
RESONANT_ZETA = 0.1
#: an onset frequency within this fraction of the data's peak (plus half a frequency bin) is
#: consistent with it: the onset's mode sits 5-20 % above the limit cycle's own frequency (the
#: dead zones pass more of a grown oscillation; measured on the zoo's two self-oscillating truths)
FREQ_TOL = 0.2


def oscillation_peak(trials, skip: int = 1, f_min: float = 0.3, f_max: float = 10.0) -> dict | None:
    """The strongest line in the trials' cycle-to-cycle deviations: per trial and sway signal,
    the power spectrum of each cycle's deviation from the cycles' mean (as in
    ``cycle_variation``), its peak between ``f_min`` Hz (below it a drift has its power: one or
    two bins of an 8-s cycle) and ``f_max`` Hz (above it sway has next to no power:
    ``cycle_variation`` takes the white level there), refined between bins by a parabola through
    the log power, and the share of the deviation's power (all frequencies) within ±15 % of the
    peak frequency — a white deviation puts at most 6 % there. Returns the signal with the
    largest share (``condition``, ``signal``, ``hz``, ``bin_hz``, ``share``), or None when no
    trial has two cycles to compare."""
    best = None
    for i, tr in enumerate(trials):
        if tr.cycles - skip < 2:
            continue
        n = tr.samples_per_cycle
        f = np.fft.rfftfreq(n, tr.dt)[1:]
        for k in ("LS", "TS"):
            x = tr.cycle_matrix(k)[skip:]
            P = cycle_deviation_power(x).sum(axis=0)
            tot = float(P.sum())
            inband = (f >= f_min) & (f <= f_max)
            if tot <= 0 or not np.any(inband):
                continue
            j = int(np.argmax(np.where(inband, P, -1.0)))
            band = np.abs(f - f[j]) <= PEAK_BAND * f[j]
            df = float(f[1] - f[0]) if len(f) > 1 else float(f[0])
            hz = float(f[j])
            if 0 < j < len(f) - 1 and min(P[j - 1], P[j + 1]) > 0:  # parabolic peak of the log power
                a, b, c = np.log(P[j - 1]), np.log(P[j]), np.log(P[j + 1])
                if a - 2 * b + c < 0:
                    hz += df * float(np.clip(0.5 * (a - c) / (a - 2 * b + c), -0.5, 0.5))
            rec = {"trial": i, "condition": tr.condition, "signal": k, "hz": hz, "bin_hz": df,
                   "share": float(P[band].sum() / tot), "sustained": later_over_earlier(x, band)}
            if best is None or rec["share"] > best["share"]:
                best = rec
    return best


def damping_ratio(rho: float, hz: float, dt: float) -> float:
    """ζ of a discrete eigenvalue of modulus ``rho`` at ``hz`` (step ``dt``): −σ/|s| with
    s = ln λ / dt; negative for a growing mode."""
    sigma, omega = np.log(max(rho, 1e-300)) / dt, 2 * np.pi * hz
    return float(-sigma / np.hypot(sigma, omega)) if (sigma or omega) else 0.0


def least_stable_mode(lin, params, gains, oscillatory: bool = False) -> tuple:
    """(|λ|, frequency in Hz) of the quasi-linear loop's eigenvalue of largest modulus, leaving
    out what ``LinearizedLoop.stability`` leaves out (pure integrators of an input, eigenvalues
    at exactly 1) and, with ``oscillatory``, the real ones (the slow low-pass modes, 0.9994 at
    10 ms, would otherwise always be the answer)."""
    lam = lin.live_eigenvalues(lin.model.param_vector(params), gains)
    if oscillatory:
        lam = lam[np.abs(lam.imag) > 1e-9]
    if lam.size == 0:
        return 0.0, 0.0
    i = int(np.argmax(np.abs(lam)))
    return float(abs(lam[i])), float(abs(np.angle(lam[i])) / (2 * np.pi * lin.spec.dt))


def _directions(effect) -> list:
    """The paths along which ``effect`` is grown: (null, step, s_max) with the score parameters
    moving as null + s·(moderate − null) — all together and, for an effect with several, each
    alone (the others at their null: which one can make the oscillation); s_max keeps every
    moving parameter inside its range (at most 10)."""
    e = EFFECTS[effect]
    null = e.null()
    full = {p.name: e.moderate[p.name] - p.default for p in e.params if p.name in e.score}
    sets = [full] + ([{k: d} for k, d in full.items()] if len(full) > 1 else [])
    out = []
    for step in sets:
        s_max = 10.0
        for k, d in step.items():
            p = REGISTRY[k]
            if d > 0:
                s_max = min(s_max, (p.upper - p.default) / d)
            elif d < 0:
                s_max = min(s_max, (p.lower - p.default) / d)
        out.append((null, {k: d for k, d in step.items() if d != 0}, s_max))
    return out


def onset(lin, effect, direction, base_params, gains, grid: int = 30, iters: int = 12) -> dict:
    """The smallest scale s* along ``direction`` (one of ``_directions(effect)``) at which the
    quasi-linear loop ``lin`` (built with ``effect``) at ``base_params`` with dead-zone
    ``gains`` has a mode on or outside the unit circle, the frequency of that mode and the
    effect's moving values there; ``scale`` None when the loop stays stable over the whole
    range (or the direction is empty)."""
    null, step, s_max = direction
    out = {"effect": effect, "moving": sorted(step), "scale": None, "values": None, "mode_hz": None,
           "s_max": s_max}
    if not step or s_max <= 0:
        return out
    at = lambda s: base_params.replace(**{**null, **{k: null[k] + s * d for k, d in step.items()}})  # noqa: E731
    mode = lambda s: least_stable_mode(lin, at(s), gains)  # noqa: E731
    lo, m0 = 0.0, mode(0.0)
    out["rho_null"] = m0[0]
    if m0[0] >= 1.0:  # unstable already without it: nothing to grow
        out.update(scale=0.0, values={k: null[k] for k in step}, mode_hz=m0[1])
        return out
    hi = None
    for s in s_max * np.geomspace(1e-3, 1.0, grid):
        m = mode(s)
        if m[0] >= 1.0:
            hi, m_hi = float(s), m
            break
        lo = float(s)
    if hi is None:
        return out
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        m = mode(mid)
        if m[0] >= 1.0:
            hi, m_hi = mid, m
        else:
            lo = mid
    out.update(scale=hi, values={k: null[k] + hi * d for k, d in step.items()}, mode_hz=m_hi[1])
    return out


def sustained_line(trials, periodicity: dict | None) -> dict | None:
    """The cycles' lasting line (``oscillation_peak``'s record), or None: the cycles are
    periodic (or cannot be told), or their change is not a line (``PEAK_SHARE``) that lasts
    (``SUSTAINED``: a transient from the start, e.g. integral control's slow mode settling, is
    none). Such data are a self-sustained oscillation, which discovery fits cycle by cycle
    (docs/model.md, "Fitting the cycles themselves") and whose source it diagnoses."""
    if not periodicity or periodicity.get("periodic") is not False:
        return None
    peak = oscillation_peak(trials)
    if peak is None or peak["share"] < PEAK_SHARE or (peak["sustained"] is not None and peak["sustained"] < SUSTAINED):
        return None
    return peak


def diagnose(trials, conds, base_params, effects, periodicity: dict | None, dt: float = 0.01,
             tol: float = FREQ_TOL, base_effects=()) -> dict | None:
    """The Hopf-onset diagnosis of the module docstring, or None when the cycles are periodic
    (or cannot be told) or their change is not a line (``PEAK_SHARE``) that lasts (``SUSTAINED``:
    a transient from the start, e.g. integral control's slow mode settling, is none). ``conds``:
    the trials' fit conditions (for the stimulus of the oscillating one); ``effects``: the library
    candidates to grow; ``base_effects``: the effects the fitted model already has on (a fit
    with ``--effect``), part of its loop, not grown."""
    from ..model.dec import ModelSpec
    from ..model.linear import LinearizedLoop, statistical_gains
    from ..sim.simulator import Simulator

    peak = sustained_line(trials, periodicity)
    if peak is None:
        return None
    base_effects = tuple(base_effects)
    spec = ModelSpec(dt=dt, effects=base_effects)
    try:
        sim = Simulator(spec).run(base_params, conds[peak["trial"]].stimulus, 2, signals=True)
    except FallError:
        return None
    n = conds[peak["trial"]].stimulus.n
    gains = statistical_gains(sim, base_params, spec, window=slice(n, 2 * n))
    rho, hz = least_stable_mode(LinearizedLoop(spec), base_params, gains, oscillatory=True)
    zeta = damping_ratio(rho, hz, dt)
    # a weakly damped or growing mode of the fitted base at the line: the base alone can make the
    # oscillation (harmonic balance: a limit cycle of its own sits on the unit circle), or the fit
    # bent its loop toward it (then its parameters are biased by it) — cycle averages cannot tell
    resonant = bool(abs(hz - peak["hz"]) <= RESONANT_FREQ * peak["hz"] + 0.5 * peak["bin_hz"] and zeta < RESONANT_ZETA)
    onsets = []
    for e in effects:
        dirs = _directions(e)
        if e in base_effects or not any(st for _, st, _ in dirs):
            continue
        lin = LinearizedLoop(ModelSpec(dt=dt, effects=base_effects + (e,)))
        for d in dirs:
            o = onset(lin, e, d, base_params, gains)
            o["consistent"] = bool(o["scale"] is not None and o["scale"] >= MIN_SCALE and o["mode_hz"] > 0
                                   and abs(o["mode_hz"] - peak["hz"]) <= tol * peak["hz"] + 0.5 * peak["bin_hz"])
            onsets.append(o)
    return {"peak": peak, "base_mode": {"rho": rho, "hz": hz, "damping_ratio": zeta, "resonant": resonant},
            "gains": gains, "onsets": onsets,
            "consistent": sorted({o["effect"] for o in onsets if o["consistent"]}), "tolerance": tol}


def sentence(diag: dict | None) -> str | None:
    """The diagnosis in words (None without one)."""
    if not diag:
        return None
    pk, bm = diag["peak"], diag["base_mode"]
    head = (f"the cycles' change is an oscillation at {pk['hz']:.2f} Hz ({pk['condition']}:{pk['signal']}, "
            f"{100 * pk['share']:.0f} % of it within ±{100 * PEAK_BAND:.0f} %); the fitted base's least-stable mode is at "
            f"{bm['hz']:.2f} Hz (|λ| {bm['rho']:.4f}, damping ratio {bm['damping_ratio']:.3f})")
    if bm.get("resonant"):
        head += (" — the base's own loop is " + ("unstable" if bm["rho"] >= 1 else "close to its stability limit")
                 + " at the line: the base alone can make this oscillation, or its fit was bent toward it (its "
                 "parameters then biased by it); the base fit alone cannot tell which")
    cons = [o for o in diag["onsets"] if o["consistent"]]
    if not cons:
        return (head + f"; no library effect of at least {100 * MIN_SCALE:.0f} % of its documented size makes that base's "
                "quasi-linear loop start to oscillate near the line")
    by = {}
    for o in cons:
        by.setdefault(o["effect"], []).append(", ".join(f"{k} = {v:.3g}" for k, v in o["values"].items())
                                              + f" (onset at {o['mode_hz']:.2f} Hz)")
    return (head + "; library effects that make the loop start to oscillate near the line: "
            + "; ".join(f"{e} from " + " or ".join(v) for e, v in by.items())
            + " — a lower bound on the effect's size, not an estimate: cycle averages cannot follow the oscillation")
