"""Identifiability at an optimum: sensitivities, SVD, correlations, standard errors, intervals.

The output sensitivity is the Jacobian of the residual vector of Eq. 7 (at the
residual samples the fit used, ``fit_every``, all conditions) with respect to the fitted
parameters, exact, chained through the shooting intervals' structured
sensitivities (``transcription.py``). With relative parameters
(∂r/∂log θ) the singular values compare like with like.

Covariance: the sandwich (JᵀJ)⁺ JᵀΣJ (JᵀJ)⁺ with the residual noise Σ taken as stationary
per block of rows (condition × signal) with the spectrum estimated from the spread of the
individual cycles about their mean (:func:`noise_spectra`): temporally correlated noise
widens the intervals as it should. Without individual cycles, the residual's own smoothed
spectrum (conservative: a misfit counts as noise). 95 % intervals in log space for positive
parameters. With a residual near zero (a noise-free self-fit) the noise is floored at 0.1 %
of the signal's RMS, so that "identifiable" means "determined to better than 10 % by data
with 0.1 % noise". At a point that is not a converged optimum no intervals are given.
Parameters in a weak direction, at a bound, or with a relative SE above 50 % are listed as
``unreliable`` (the linearisation cannot be trusted there) and never called identifiable.
Lack of fit (the residual more than 2x the noise from the cycles): the residual is taken as
the noise and nothing is called identifiable (docs/model.md, "Lack of fit").

Other minima: a linearisation at one point cannot see a second, distant minimum. Given the
other converged starts (``alternatives``), one whose cost lies within the 95 % likelihood-ratio
threshold of this point for a parameter (χ²₁ · C_jj/(JᵀJ)⁻¹_jj, the profile's threshold,
``fit/profile.py``) lies inside that parameter's profile-likelihood interval; where its value
is outside the linearised interval, the interval is widened to cover it and the parameter is
unreliable (never called identifiable).

Weak directions: right singular vectors whose singular value is below 1e-3 of
the largest; each is named in words by the parameters that dominate it.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .solver import REL_NOISE_FLOOR  # the one floor, shared with the convergence test

__all__ = ["Identifiability", "analyze", "output_sensitivity"]

WEAK_RATIO = 1e-3
IDENTIFIABLE_REL_SE = 0.10
#: residual RMS above this multiple of the noise RMS: lack of fit (the residual is taken as the noise)
LACK_OF_FIT = 2.0
#: ... and above this fraction of the 0.1 % floor (below it, the residual is rounding of an exact fit)
LACK_OF_FIT_MIN = 0.01
#: above this frequency (Hz) sway has next to no power: the cycles' spread there is measurement
#: noise (the one band: ``loop.residuals.cycle_variation`` takes its white level there too)
WHITE_ABOVE_HZ = 10.0
#: χ²₁ quantiles: the likelihood-ratio threshold of one parameter's interval, by level
#: (here and in the profile intervals, ``profile.py``)
CHI2_1 = {0.68: 0.9889, 0.9: 2.7055, 0.95: 3.8415, 0.99: 6.6349}


def output_sensitivity(problem, params: dict):
    """(r, J): the fit's residual vector at ``params`` (at the residual samples the fit
    used) and its exact Jacobian w.r.t. the fitted parameters (columns in
    ``problem.fitted`` order, unscaled units)."""
    ms = problem.transcription()
    vals = {**dict(zip(ms.model.param_names, ms.p_base)), **params}
    return ms.residual_jacobian(ms.theta_from_params(vals))


@dataclass
class Identifiability:
    names: tuple
    values: np.ndarray
    singular_values: np.ndarray
    condition_number: float
    sigma: float
    sigma_floored: bool
    std_errors: np.ndarray
    ci95: np.ndarray
    correlation: np.ndarray
    identifiable: list
    weak_directions: list = field(default_factory=list)
    n_residuals: int = 0
    notes: list = field(default_factory=list)
    noise_source: str = "white"
    unreliable: list = field(default_factory=list)
    converged: bool | None = None
    lr_scale: np.ndarray | None = None  # C_jj / (JᵀJ)⁻¹_jj: the profile threshold per χ² unit (profile.py)
    lack_of_fit: float | None = None  # residual RMS / noise RMS where above LACK_OF_FIT (then the residual is the noise)

    def to_json(self) -> dict:
        from ..jsonio import jsonable

        return jsonable({
            "parameters": list(self.names),
            "values": dict(zip(self.names, self.values)),
            "singular_values": self.singular_values,
            "condition_number": self.condition_number,
            "residual_sd": self.sigma,
            "residual_sd_floored": self.sigma_floored,
            "std_errors": dict(zip(self.names, self.std_errors)),
            "ci95": {n: list(ci) for n, ci in zip(self.names, self.ci95)},
            "relative_std_errors": dict(zip(self.names, self.std_errors / np.maximum(np.abs(self.values), 1e-300))),
            "correlation": self.correlation,
            "identifiable": self.identifiable,
            "not_identifiable": [n for n in self.names if n not in self.identifiable],
            "weak_directions": self.weak_directions,
            "n_residuals": self.n_residuals,
            "notes": self.notes,
            "noise_source": self.noise_source,
            "unreliable": self.unreliable,
            "converged": self.converged,
            "lack_of_fit": self.lack_of_fit,
        })

    def summary(self) -> str:
        lines = [f"condition number {self.condition_number:.3g}; identifiable: {', '.join(self.identifiable) or 'none'}"]
        for w in self.weak_directions:
            lines.append(f"weak: {w['words']}")
        return "\n".join(lines)


def noise_spectra(problem, params: dict, r, model_change: bool = True):
    """The noise of the fit's residual, as a power spectrum per block of residual rows (one
    block per condition and signal), and where it came from.

    With the individual cycles in the conditions (``FitCondition.cycles``): the cycles'
    deviations from their mean, less the model's own cycle-to-cycle change (the decaying
    transient from rest), at the fit's residual samples; their periodogram, averaged over the
    K cycles and corrected by K/(K − 1), divided by K (the noise of the average), scaled like
    the residual (``"cycles"``). Otherwise the residual's own periodogram smoothed over 7 lines
    (``"residual"``: it holds any misfit too, so it overstates the noise of a misspecified fit).
    ``model_change=False``: the data's cycle-to-cycle spread alone, the model's not removed —
    a change the model makes too (a self-sustained oscillation) then counts as noise: what a
    cycle average that cannot follow it can tell. Returns ([S_b], source): S_b has one value
    per DFT line of the block's ns samples, with Σ_k S_b,k / ns the expected noise power per
    sample."""
    from ..metrics import cycle_rows

    ms = problem.transcription()
    samples = ms.obj.samples
    ns = len(samples)
    conds = problem.conditions
    blocks = []
    if conds and all(c.cycles is not None and len(c.cycles["indices"]) >= 3 for c in conds):
        sims = problem.simulate(params)
        for c, sim in zip(conds, sims):
            n = c.stimulus.n
            for key in ("LS", "TS"):
                y = np.asarray(c.cycles[key], float)
                yh = cycle_rows(getattr(sim, key), n, sim.cycles, c.cycles["indices"])
                d = ((y - y.mean(0)) - ((yh - yh.mean(0)) if model_change else 0.0))[:, samples]
                d = d - d.mean(axis=1, keepdims=True)
                K = d.shape[0]
                P = np.abs(np.fft.fft(d, axis=1)) ** 2 / ns
                w = problem.weights[key] / (np.linalg.norm(c.measured[key][samples]) if problem.relative else 1.0)
                blocks.append(w ** 2 * P.mean(axis=0) * K / (K - 1) / K)
        return blocks, "cycles"
    return residual_spectra(r, ns), "residual"


def residual_spectra(r, ns: int) -> list:
    """The residual's own periodogram per block of ``ns`` rows, smoothed over 7 lines."""
    blocks = []
    for b in range(max(1, len(r) // ns)):
        P = np.abs(np.fft.fft(r[b * ns:(b + 1) * ns])) ** 2 / ns
        kern = np.ones(7) / 7
        blocks.append(np.real(np.fft.ifft(np.fft.fft(P) * np.fft.fft(np.r_[kern[3:], np.zeros(ns - 7), kern[:3]]))))
    return blocks


def _at_bound(names, vals, bounds, rel=1e-4):
    """The parameters at (or within IPOPT's interior distance of) a bound: within ``rel`` of
    the range for a finite range, within a factor 1 + 10·``rel`` of a positive bound
    otherwise (log-space parameters approach their floors geometrically)."""
    out = []
    for n, v in zip(names, vals):
        if n not in bounds:
            continue
        lo, hi = bounds[n]
        span = hi - lo if np.isfinite(lo) and np.isfinite(hi) else np.inf
        for b in (lo, hi):
            if not np.isfinite(b):
                continue
            near = abs(v - b) <= rel * span if np.isfinite(span) and span < 1e3 * max(abs(v), abs(b), 1e-300) else False
            if b > 0 and v > 0:
                near = near or abs(np.log(v / b)) <= 10 * rel
            if b == 0:
                near = near or v == 0
            if near:
                out.append(n)
                break
    return out


def _white_level(problem, spectra) -> float | None:
    """RMS per residual sample of a white noise at the level the noise spectra have above
    ``WHITE_ABOVE_HZ``, or None when the fit's samples do not reach that band (fewer than 8 lines)."""
    try:
        step = problem.fit_every * problem.spec.dt
    except AttributeError:
        return None
    f = np.abs(np.fft.fftfreq(len(spectra[0]), step))
    hf = f >= WHITE_ABOVE_HZ
    if hf.sum() < 8:
        return None
    return float(np.sqrt(np.mean([S[hf].mean() for S in spectra])))


def _sandwich_middle(Jrel, spectra):
    """Σ_b Re(Ĵ_bᴴ diag(S_b) Ĵ_b)/ns: Jᵀ Σ J for block-stationary noise with spectra S_b."""
    ns = len(spectra[0])
    M = np.zeros((Jrel.shape[1], Jrel.shape[1]))
    for b, S in enumerate(spectra):
        Jh = np.fft.fft(Jrel[b * ns:(b + 1) * ns], axis=0)
        M += np.real(Jh.conj().T @ (S[:, None] * Jh)) / ns
    return M


def _other_minima(problem, names, r, lr_scale, ci, alternatives) -> dict:
    """{parameter: [values]} of the ``alternatives`` (other fitted {name: value} points) whose
    cost at the fit's residual samples is within the 95 % likelihood-ratio threshold of
    ``r``'s for that parameter and whose value is outside its interval ``ci``."""
    ms = problem.transcription()
    base = dict(zip(ms.model.param_names, ms.p_base))
    f0 = float(r @ r)
    out = {}
    for alt in alternatives:
        try:
            ra = ms.residual(ms.theta_from_params({**base, **alt}))
        except Exception:  # noqa: BLE001 - a point whose simulation fails is no competitor
            continue
        dE = float(ra @ ra) - f0
        if not np.isfinite(dE):
            continue
        for j, n in enumerate(names):
            v = float(alt[n])
            if dE < CHI2_1[0.95] * lr_scale[j] and not (ci[j, 0] <= v <= ci[j, 1]):
                out.setdefault(n, []).append(v)
    return out


def analyze(problem, params: dict, r=None, J=None, converged=None, reason: str = "",
            alternatives=()) -> Identifiability:
    """Identifiability report at ``params`` (a fitted {name: value} mapping).

    Standard errors come from the sandwich covariance (JᵀJ)⁺ Jᵀ Σ J (JᵀJ)⁺ with the noise
    spectra of :func:`noise_spectra` — temporally correlated noise widens them as it should
    (docs/model.md, "Identifiability"). A fit whose noise is below 0.1 % relative (a noise-free
    self-fit) is judged with white noise at that floor. With ``converged=False`` no intervals
    are given (the point is not an optimum: a linearisation there says nothing about the
    uncertainty) and ``reason`` says why. ``alternatives``: the other converged starts' fitted
    values; one as good as this point within a parameter's likelihood-ratio threshold but
    outside its interval widens the interval and makes the parameter unreliable."""
    if r is None or J is None:
        r, J = output_sensitivity(problem, params)
    names = tuple(problem.fitted)
    vals = np.array([params[n] for n in names])
    N, p = J.shape
    # relative sensitivities for the SVD (a parameter at zero: unit scale)
    scale = np.where(np.abs(vals) > 1e-12, np.abs(vals), 1.0)
    Jrel = J * scale[None, :]
    U, sv, Vt = np.linalg.svd(Jrel, full_matrices=False)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
    n_blocks = max(1, 2 * len(getattr(problem, "conditions", [None])))
    n_per_signal = N / n_blocks
    floor = REL_NOISE_FLOOR / np.sqrt(n_per_signal)
    try:
        spectra, source = noise_spectra(problem, params, r)
    except Exception:  # noqa: BLE001 - a problem without the BalRoom structure: white from the residual
        spectra, source = None, "white"
    if spectra is not None and len(spectra) * len(spectra[0]) != N:
        spectra, source = None, "white"
    sigma = float(np.sqrt(np.mean([np.mean(S) for S in spectra]))) if spectra else float(np.sqrt(r @ r / max(N - p, 1)))
    # lack of fit: a residual far above the noise (from the cycles, or the floor) is a local
    # minimum or a missing effect; intervals that take the noise for the error would claim what
    # the fit cannot know, so the residual itself is taken as the noise (conservative)
    s_res = float(np.sqrt(r @ r / max(N - p, 1)))
    lack_of_fit = None
    ref = max(sigma, LACK_OF_FIT_MIN * floor)
    if source == "cycles" and sigma < floor:
        # below the floor (noise-free data) the cycles' spread with the model's change removed can
        # be misfit, not noise: a truth's own cycle-to-cycle change (a limit cycle, a drift) that
        # the model at this point makes differently. Measurement noise is broadband; the spread's
        # level where sway has none is the noise, and the rest of it does not excuse a residual
        white = _white_level(problem, spectra)
        if white is not None:
            ref = max(white, LACK_OF_FIT_MIN * floor)
    if source != "residual" and s_res > LACK_OF_FIT * ref and N % max(1, n_blocks) == 0:
        lack_of_fit = s_res / ref
        spectra, source = residual_spectra(r, N // n_blocks), "residual"
        sigma = float(np.sqrt(np.mean([np.mean(S) for S in spectra])))
    floored = sigma < floor
    keep = sv > 1e-12 * sv[0]
    Ainv = (Vt[keep].T / sv[keep] ** 2) @ Vt[keep]  # (JᵀJ)⁺ in relative units
    if floored or spectra is None:
        Cr = Ainv * max(sigma, floor) ** 2
    else:
        Cr = Ainv @ _sandwich_middle(Jrel, spectra) @ Ainv
    C = Cr * np.outer(scale, scale)
    s_eff = max(sigma, floor) ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        lr_scale = np.where(np.diag(Ainv) > 1e-300, np.diag(Cr) / np.diag(Ainv), s_eff)
    lr_scale = np.where(np.isfinite(lr_scale) & (lr_scale > 0), lr_scale, s_eff)
    se = np.sqrt(np.maximum(np.diag(C), 0))
    # a direction the pseudo-inverse dropped has infinite variance
    if (~keep).any():
        null_w = np.sum(Vt[~keep] ** 2, axis=0)
        se = np.where(null_w > 1e-3, np.inf, se)
    with np.errstate(invalid="ignore", divide="ignore"):
        d = np.sqrt(np.diag(C))
        corr = C / np.outer(d, d)
    rel_se = se / scale
    # intervals: in log space for a positive parameter (it stays positive), else linear
    pos = vals > 0
    with np.errstate(over="ignore", invalid="ignore"):
        ci = np.where(pos[:, None], np.column_stack([vals * np.exp(-1.96 * rel_se), vals * np.exp(1.96 * rel_se)]),
                      np.column_stack([vals - 1.96 * se, vals + 1.96 * se]))
    weak = []
    for i in np.where(sv < WEAK_RATIO * sv[0])[0]:
        v = Vt[i]
        order = np.argsort(-np.abs(v))
        main = [(names[j], float(v[j])) for j in order if abs(v[j]) > 0.25][:4]
        if len(main) == 1:
            words = f"{main[0][0]} barely changes the fit"
        else:
            words = " and ".join(f"{n} {'up' if c * main[0][1] > 0 else 'down'}" for n, c in main) + \
                    " together barely change the fit"
        weak.append({"singular_value_ratio": float(sv[i] / sv[0]), "combination": dict(main), "words": words,
                     "vector": dict(zip(names, map(float, v)))})
    in_weak = {n for w in weak for n in w["combination"]}
    try:  # a parameter at a bound: the optimum is not a stationary point in it, the linearisation is one-sided
        at_bound = set(_at_bound(names, vals, problem.bounds()))
    except (AttributeError, TypeError):
        at_bound = set()
    # (at a point that is not an optimum no interval is given: nothing to compare)
    others = _other_minima(problem, names, r, lr_scale, ci, alternatives) \
        if len(alternatives) and converged is not False else {}
    for j, n in enumerate(names):  # the interval covers the other minima (the confidence set has parts)
        if n in others:
            ci[j] = [np.nanmin([ci[j, 0], *others[n]]), np.nanmax([ci[j, 1], *others[n]])]
    unreliable = [n for n, s in zip(names, rel_se) if n in in_weak or s > 0.5 or n in at_bound or n in others]
    # identifiable: a small relative SE from a linearisation that can be trusted
    identifiable = [n for n, s in zip(names, rel_se) if s < IDENTIFIABLE_REL_SE and n not in unreliable]
    if lack_of_fit is not None:  # intervals at a point that does not fit the data say nothing about the truth
        identifiable = []
    notes = {"cycles": "noise from the spread of the individual cycles about their mean (the model's own "
                       "cycle-to-cycle change removed): its spectrum enters the intervals (sandwich covariance)",
             "residual": "noise from the residual's smoothed spectrum (lack of fit, or no individual cycles given): a misfit "
                         "counts as noise, so the intervals are conservative",
             "white": "white noise from the residual's variance"}
    notes = [notes[source]]
    if lack_of_fit is not None:
        notes.insert(0, f"lack of fit: the residual is {lack_of_fit:.3g}x the noise level (a local minimum, or an "
                        "effect the model lacks); the residual is taken as the noise, so the intervals are "
                        "conservative and hold only if the model is right; no parameter is called identifiable")
    if floored:
        notes.append(f"noise {sigma:.3g} below the floor {floor:.3g} (0.1 % relative noise): the floor is used")
    if unreliable:
        notes.append("linearised intervals unreliable (in a weak direction, at a bound, or relative SE above 50 %) for "
                     + ", ".join(unreliable) + ": their intervals are indicative only and none of them is called "
                     "identifiable (profile-likelihood intervals: ``deccasadi fit --profile``, fit/profile.py)")
    if others:
        notes.append("other converged starts fit as well within the 95 % likelihood-ratio threshold at values "
                     "outside the linearised intervals (a second minimum the local linearisation cannot see): "
                     + "; ".join(f"{n} at {', '.join(f'{v:.4g}' for v in vs)}" for n, vs in others.items())
                     + "; their intervals are widened to cover them")
    if converged is False:
        ci = np.full_like(ci, np.nan)
        notes.insert(0, f"no intervals: the fit did not converge ({reason or 'not a stationary point'})")
    out = Identifiability(names, vals, sv, cond, float(max(sigma, floor) if floored else sigma), bool(floored), se, ci,
                          corr, identifiable, weak, N, notes)
    out.noise_source, out.unreliable, out.converged, out.lr_scale = source, unreliable, converged, lr_scale
    out.lack_of_fit = lack_of_fit
    return out
