"""Which parameter carries the amplitude dependence of the tilt FRFs.

The DEC makes the Freiburg FRFs amplitude dependent through its dead zones (and, when on, the
cubic ankle stiffness); the measured group FRFs are more amplitude dependent than that (the
0.5° hip gain below 0.4 Hz is 1.24× the 1° one eyes closed, 1.28× eyes open, the group fit
1.13× / 1.18×). A researcher's next question is *where* the rest enters: which gain or time
constant would have to differ between the amplitudes — a sensory reweighting in the DEC's
terms if it is a sensory gain, a changed motor command if it is a PD gain.

:func:`amplitude_scan` answers it on the group mean FRFs by a nested comparison: the model
with every fitted parameter shared by the amplitudes against, for each candidate X in turn,
the same model with X free per amplitude (:class:`AmplitudeSplit`, one parameter more per
extra amplitude). Both are fitted from the shared fit, with the same defect-correction rounds
(time-domain errors, :func:`~.frf_fit.fit_frf`), and ranked by the error the split removes. An
F test on the nested sums of squares (Bonferroni over the candidates) says whether a split is
more than a parameter's worth of fitting noise; as with every F test on a misspecified model
it counts the remaining misfit as noise, so the ranking and the error removed, not the p
value alone, are the result (docs/model.md, "Freiburg: where the amplitude dependence enters").
"""
from __future__ import annotations

import numpy as np

from ..data.frf import F_BINS
from ..errors import InputError
from .freiburg import SEGMENTS, TRANSLATIONS
from .frf_fit import (FRF_SEARCH_FITTED, STABILITY_SCALE, FRFModel, _sse, _summary_stats, as_complex, fit_frf, fit_group, frf_vaf,
                      group_mean)

__all__ = ["AmplitudeSplit", "amplitude_scan", "amplitude_law", "gain_ratio_low"]

#: bands of the error report (Hz)
BANDS = {"below 0.3 Hz": (0.0, 0.3), "0.3-1 Hz": (0.3, 1.0), "above 1 Hz": (1.0, np.inf)}


class _SplitPar:
    """θ̃ bounds of an :class:`AmplitudeSplit`: the shared model's, then the split parameter's
    once more per extra amplitude."""

    def __init__(self, par, j, k):
        self.base, self.j, self.k = par, j, k

    @property
    def n(self) -> int:
        return self.base.n + self.k

    @property
    def theta_lower(self):
        return np.r_[self.base.theta_lower, np.repeat(self.base.theta_lower[self.j], self.k)]

    @property
    def theta_upper(self):
        return np.r_[self.base.theta_upper, np.repeat(self.base.theta_upper[self.j], self.k)]

    def clip(self, theta):
        return np.clip(np.asarray(theta, float), self.theta_lower, self.theta_upper)


class AmplitudeSplit:
    """The FRF search model of several amplitudes with every fitted parameter shared except
    ``split``, which takes its own value at each amplitude. θ̃ = [θ̃ of the shared model (``split``
    at the first amplitude), ``split``'s θ̃ at the second amplitude, …]. Duck-types
    :class:`~.frf_fit.FRFModel` for :func:`~.frf_fit.fit_frf` (search FRFs with exact
    derivatives, stability, the time-domain simulation and its defect correction)."""

    def __init__(self, eyes, fitted, base, split, amplitudes=(0.5, 1.0), effects=(), translations=TRANSLATIONS):
        amps = tuple(sorted(set(float(a) for a in amplitudes)))
        if len(amps) < 2:
            raise InputError(f"amplitude split: needs two amplitudes or more, got {amps}")
        if split not in fitted:
            raise InputError(f"amplitude split: {split!r} is not among the fitted parameters")
        self.amplitudes, self.split = amps, split
        self.models = [FRFModel(eyes, fitted, base, effects, amplitudes=(a,), translations=translations) for a in amps]
        m0 = self.models[0]
        self.j = m0.fitted.index(split)
        self.n0 = m0.par.n
        self.par = _SplitPar(m0.par, self.j, len(amps) - 1)
        self.rounds = m0.rounds
        self.fitted = m0.fitted + tuple(f"{split}@{a:g}" for a in amps[1:])
        self.signals_theta = None

    def _theta(self, theta, i):
        th = np.array(theta[:self.n0], float)
        if i:
            th[self.j] = theta[self.n0 + i - 1]
        return th

    def _col(self, i):
        """The column of the split θ̃ that amplitude i's own split parameter is."""
        return self.j if i == 0 else self.n0 + i - 1

    def theta(self, shared_theta, split_theta=None) -> np.ndarray:
        """θ̃ of a shared model's θ̃, the split parameter at ``split_theta`` (one per extra
        amplitude; default: the shared value at every amplitude)."""
        th = np.asarray(shared_theta, float)
        extra = np.repeat(th[self.j], len(self.amplitudes) - 1) if split_theta is None else np.asarray(split_theta, float)
        return np.r_[th, extra]

    def start(self, values) -> np.ndarray:
        """θ̃ of the split model at the fitted parameters' ``values`` (a ParameterSet or dict),
        the split parameter at its value there at every amplitude. θ̃ is relative to the
        model's own base (:class:`~..fit.parametrization.Parametrization`), so it is computed
        by the model's own map, never carried over from another model's θ̃."""
        m0 = self.models[0]
        return self.theta(m0.par.theta({n: values[n] for n in m0.fitted}))

    @property
    def signals(self):
        return None if any(m.signals is None for m in self.models) else True

    def params(self, theta) -> dict:
        out = self.models[0].params(self._theta(theta, 0))
        for i, a in enumerate(self.amplitudes[1:], 1):
            out[f"{self.split}@{a:g}"] = self.models[i].params(self._theta(theta, i))[self.split]
        return out

    def values(self, theta) -> dict:
        """{amplitude: the split parameter's physical value there}."""
        return {a: self.models[i].params(self._theta(theta, i))[self.split] for i, a in enumerate(self.amplitudes)}

    def _widen(self, d, i):
        """Derivatives w.r.t. amplitude i's model θ̃ (last axis n0) → w.r.t. the split θ̃."""
        out = np.zeros(d.shape[:-1] + (self.par.n,), d.dtype)
        out[..., :self.n0] = d
        if i:
            out[..., self.j] = 0.0
            out[..., self._col(i)] = d[..., self.j]
        return out

    def H(self, theta, derivatives=False, amplitudes=None):
        out, dout = {}, {}
        for i, (a, m) in enumerate(zip(self.amplitudes, self.models)):
            if amplitudes is not None and a not in amplitudes:
                continue
            res = m.H(self._theta(theta, i), derivatives=derivatives)
            H, dH = res if derivatives else (res, {})
            out.update(H)
            dout.update({k: self._widen(v, i) for k, v in dH.items()})
        return (out, dout) if derivatives else out

    def stability(self, theta, derivatives=False):
        ex, dex = 0.0, np.zeros(self.par.n)
        for i, m in enumerate(self.models):
            e, de = m.stability(self._theta(theta, i), derivatives=derivatives)
            ex += e
            if derivatives:
                dex += self._widen(de, i)
        return (ex, dex) if derivatives else (ex, None)

    def update_signals(self, theta) -> dict:
        H = {}
        for i, m in enumerate(self.models):
            H.update(m.update_signals(self._theta(theta, i)))
        self.signals_theta = np.array(theta, float)
        return H


def gain_ratio_low(H: dict, amplitudes, f_max: float = 0.4) -> dict:
    """{segment: mean over the bins below ``f_max`` of |H(smallest amplitude)| / |H(largest)|}."""
    low = F_BINS < f_max
    A, B = min(amplitudes), max(amplitudes)
    return {seg: float(np.nanmean(np.abs(H[(seg, A)][low]) / np.abs(H[(seg, B)][low])))
            for seg in SEGMENTS if (seg, A) in H and (seg, B) in H}


def _band_sse(H, measured, keys) -> dict:
    """{"segment band": Σ|ΔH|² over the measured bins of that segment and band}."""
    out = {}
    for seg in SEGMENTS:
        for name, (lo, hi) in BANDS.items():
            band = (F_BINS >= lo) & (F_BINS < hi)
            out[f"{seg} {name}"] = sum(float(np.sum(np.abs(H[k] - measured[k])[band & np.isfinite(measured[k])] ** 2))
                                       for k in keys if k[0] == seg)
    return out


#: two non-nested splits are told apart when Vuong's z of their per-bin losses exceeds this
#: (two-sided 5 %)
VUONG_Z = 1.96


def _bin_losses(H, measured, keys) -> np.ndarray:
    """|ΔH|² at every measured bin of ``keys`` (H in a record's JSON-able form or complex)."""
    out = []
    for k in keys:
        h = as_complex(H[f"{k[0]}_{k[1]:g}"])
        ok = np.isfinite(measured[k])
        out.append(np.abs(h[ok] - measured[k][ok]) ** 2)
    return np.concatenate(out)


def _vuong_z(loss, loss_best) -> float:
    """Vuong's (1989) statistic for two non-nested models fitted to the same data: the mean
    per-bin loss difference over its standard error (≥ 0 against the best; below
    :data:`VUONG_Z` the data do not prefer the best)."""
    d = np.asarray(loss, float) - np.asarray(loss_best, float)
    sd = float(np.std(d, ddof=1)) if d.size > 1 else 0.0
    if sd == 0.0:
        return 0.0 if not np.any(d) else float("inf")
    return float(np.sum(d) / (np.sqrt(d.size) * sd))


def _n_residuals(measured, keys) -> int:
    return 2 * sum(int(np.sum(np.isfinite(measured[k]))) for k in keys)


#: trust regions (in θ̃, log units for most parameters) of the successive passes of
#: :func:`_fit_until_stalled`: a pass that does not improve is retried in the next smaller one
TRUST = (None, 0.3, 0.1, 0.03)


def _fit_until_stalled(model, G, keys, theta, max_iter, passes=6) -> dict:
    """:func:`~.frf_fit.fit_frf` from ``theta``, defect-corrected from the start, continued from
    its end (fresh dead-zone signals, new rounds) while the time-domain frf_vaf rises by 1e-5;
    a pass that does not improve is retried within the next smaller trust region
    (:data:`TRUST`), up to ``passes`` passes. The corrected search model is exact only where
    its correction was taken: a long step can end worse in time than it started (fit_frf then
    keeps the start), a short one goes on improving. The shared model and every split are
    fitted alike, so their errors compare."""
    res, t = None, 0
    for _ in range(passes):
        nxt = fit_frf(model, G, keys, starts=[theta if res is None else res["theta"]], n_random=0,
                      max_iter=max_iter, correct_start=True, trust=TRUST[t])
        if res is None or nxt["frf_vaf"] > res["frf_vaf"] + 1e-5:
            res = nxt
        elif t + 1 < len(TRUST):
            t += 1
        else:
            break
    return res


#: at most this many rounds of splits; another one only if a collapsed split beats the shared
#: fit by more than STAGE_GAIN of its error
MAX_STAGES, STAGE_GAIN = 3, 1e-3


def _collapsed_best(m, G, keys, recs, b, max_iter):
    """The best shared-model point among the splits collapsed — each split fit with its split
    parameter set to its value at one amplitude, for every amplitude, simulated in time and
    continued by :func:`_fit_until_stalled` from the best — or None. The shared model's own fit
    can stall where a split, started at the same point, moves on: then a collapsed split is a
    better shared fit, and the nested comparison must be against it."""
    from ..errors import FallError

    best = None
    for r in recs:
        for a, v in r["values"].items():
            p = {n: r["params"][n] for n in m.fitted if n in r["params"]}
            p[r["parameter"]] = v
            th = m.par.theta({n: p.get(n, b[n]) for n in m.fitted})
            try:
                H = m.update_signals(th)
            except FallError:
                continue
            sse = _sse(H, G, keys)
            if best is None or sse < best[0]:
                best = (sse, th, H, f"{r['parameter']} split collapsed to its {a}° value")
    if best is None:
        return None
    sse, th, H, how = best
    res = _fit_until_stalled(m, G, keys, th, max_iter)
    if _sse(res["H"], G, keys) >= sse:  # the continuation ended worse: keep the collapsed point
        res = {"theta": th, "params": m.params(th), "H": H, "frf_vaf": frf_vaf(H, G, keys), "converged": False,
               "status": "collapsed split"}
    return {**res, "sse": _sse(res["H"], G, keys), "from": how}


def split_task(shared, index, payload) -> dict:
    """One candidate of :func:`amplitude_scan` (a :func:`~..fit.runner.run_tasks` task)."""
    from scipy.stats import f as f_dist

    name = payload
    G, keys = shared["measured"], shared["keys"]
    sm = AmplitudeSplit(shared["eyes"], shared["fitted"], shared["base"], name, shared["amplitudes"],
                        effects=shared["effects"])
    th = sm.start(shared["base"])
    res = _fit_until_stalled(sm, G, keys, th, shared["max_iter"])
    sse0, sse1 = shared["sse"], _sse(res["H"], G, keys)
    kept = sse1 > sse0  # the start (the shared fit) is a point of the split model: never report worse
    if kept:
        res = {**res, "theta": th, "H": shared["H"], "frf_vaf": shared["frf_vaf"], "params": sm.params(th),
               "status": f"the shared fit kept (the split's own fit ended worse: {res['status']})"}
        sse1 = sse0
    n, p = shared["n_residuals"], sm.par.n
    k = sm.par.k
    dof = n - p
    F = max(sse0 - sse1, 0.0) / k / (sse1 / dof) if sse1 > 0 and dof > 0 else float("inf")
    pval = float(f_dist.sf(F, k, dof)) if dof > 0 else float("nan")
    vals = sm.values(res["theta"])
    bands = _band_sse(res["H"], G, keys)
    return {"index": index, "success": True, "parameter": name, "values": {f"{a:g}": v for a, v in vals.items()},
            "ratio": float(vals[sm.amplitudes[0]] / vals[sm.amplitudes[-1]]) if vals[sm.amplitudes[-1]] else None,
            "sse": sse1, "frf_vaf": res["frf_vaf"], "reduction": 1.0 - sse1 / sse0 if sse0 > 0 else 0.0,
            "F": F, "p": pval, "gain_ratio": gain_ratio_low(res["H"], sm.amplitudes),
            "band_reduction": {b: (1.0 - v / shared["bands"][b]) if shared["bands"][b] > 0 else None
                               for b, v in bands.items()},
            "status": res["status"], "converged": res["converged"], "kept_shared": kept, "params": res["params"],
            "H": {f"{k[0]}_{k[1]:g}": res["H"][k] for k in keys}}


def amplitude_scan(data: dict, eyes: str, base=None, group=None, candidates=None, fitted=FRF_SEARCH_FITTED,
                   effects=(), max_iter: int = 80, alpha: float = 0.05, workers: int = 1, run_dir=None,
                   resume: bool = False, progress: bool = False) -> dict:
    """Where the amplitude dependence of the group mean FRFs of ``eyes`` enters (module doc).

    ``data``: people's FRFs (:func:`~.freiburg.load_freiburg` form), at least two amplitudes.
    ``group``: a group fit (:func:`~.frf_fit.fit_group`; fitted here if not given) whose
    parameters are the starting point; the shared model is refitted from it until it stalls
    (:func:`_fit_until_stalled`) and every split starts at its end, fitted alike; a split whose own
    fit ends worse than that start keeps the start (``kept_shared``: the shared fit is a point
    of every split model, so no split is reported worse than it). ``candidates``:
    the parameters tried free per amplitude (default all of ``fitted``; one outside it is
    added to the shared fit).

    Returns the shared fit (frf_vaf, sse, gain ratios below 0.4 Hz of data and model), the
    candidates ranked by the fraction of the shared fit's error their split removes, each with
    its values per amplitude, F, p and the Bonferroni-adjusted p, the error removed per band;
    ``significant`` (adjusted p < ``alpha``, in rank order) and ``indistinguishable``: the
    significant splits the data cannot tell from the best one (Vuong's z of the per-bin errors
    below :data:`VUONG_Z`; the best one included) — report them together."""
    from ..fit.runner import run_tasks
    from ..model.parameters import ParameterSet

    base = base or ParameterSet.from_preset("start")
    G = group_mean(data, eyes)
    if not G:
        raise InputError(f"amplitude scan: nobody has eye condition {eyes!r}")
    amps = sorted({a for _, a in G})
    if len(amps) < 2:
        raise InputError(f"amplitude scan: the {eyes}-eyes data hold one amplitude ({amps}); two are needed")
    from ..model.parameters import check_fitted

    fitted = check_fitted(fitted, "amplitude scan")
    candidates = check_fitted(candidates, "amplitude scan", default=fitted, what="candidates")
    # a candidate outside the fitted set (e.g. a passive stiffness) is fitted shared as well, so
    # that its split is nested in the shared model
    fitted = tuple(fitted) + tuple(c for c in candidates if c not in fitted)
    if group is None:
        group = fit_group(data, eyes, base, fitted, max_iter=2 * max_iter)
    b = base.replace(**group["params"])
    keys = sorted(G)
    m = FRFModel(eyes, fitted, b, effects, amplitudes=amps)
    th0 = m.par.theta({n: b[n] for n in m.fitted})
    # fitted until it stalls: every split starts at its end, and a shared fit stopped short
    # would credit each split with the rest of it
    res0 = _fit_until_stalled(m, G, keys, th0, max_iter)
    n_res, stages = _n_residuals(G, keys), []
    for stage in range(MAX_STAGES):
        b = b.replace(**res0["params"])
        sse0 = _sse(res0["H"], G, keys)
        stages.append({"sse": sse0, "frf_vaf": res0["frf_vaf"], "from": res0.get("from", "group fit")})
        shared = {"measured": G, "keys": keys, "eyes": eyes, "fitted": tuple(fitted), "base": b, "amplitudes": amps,
                  "effects": tuple(effects), "max_iter": max_iter,
                  "sse": sse0, "n_residuals": n_res, "bands": _band_sse(res0["H"], G, keys),
                  "H": res0["H"], "frf_vaf": res0["frf_vaf"]}
        recs = run_tasks(split_task, shared, list(enumerate(candidates)), workers=workers, run_dir=run_dir,
                         resume=resume, progress=progress, label=f"amplitude splits ({eyes}, stage {stage + 1})",
                         journal=f"splits_{eyes}_{stage + 1}.jsonl", persistent=True)
        better = _collapsed_best(m, G, keys, [r for r in recs if r.get("success")], b, max_iter)
        if better is None or better["sse"] >= sse0 * (1 - STAGE_GAIN):
            break
        res0 = better  # a shared-model point better than the shared fit: the splits again from there
    ok = sorted((r for r in recs if r.get("success")), key=lambda r: -r["reduction"])
    for r in ok:
        r["p_adjusted"] = min(1.0, r["p"] * len(candidates))
    significant = [r for r in ok if r["p_adjusted"] < alpha]
    if significant:  # which of the significant splits the data cannot tell from the best (Vuong)
        lb = _bin_losses(significant[0]["H"], G, keys)
        significant[0]["vuong_z"] = 0.0
        for r in significant[1:]:
            r["vuong_z"] = _vuong_z(_bin_losses(r["H"], G, keys), lb)
    return {"eyes": eyes, "amplitudes": amps, "n_people": sum(1 for _, e in data if e == eyes),
            "shared": {"frf_vaf": res0["frf_vaf"], "sse": sse0, "n_residuals": shared["n_residuals"],
                       "n_parameters": m.par.n, "params": res0["params"],
                       "gain_ratio": gain_ratio_low(res0["H"], amps), "bands": shared["bands"],
                       "H": {f"{k[0]}_{k[1]:g}": res0["H"][k] for k in keys}},
            "measured_gain_ratio": gain_ratio_low(G, amps),
            "candidates": ok, "failed": [r for r in recs if not r.get("success")],
            "significant": [r["parameter"] for r in significant], "alpha": alpha,
            "indistinguishable": [r["parameter"] for r in significant if r["vuong_z"] < VUONG_Z],
            "shared_converged": bool(res0["converged"]), "stages": stages}


# --- the amplitude law on the people ----------------------------------------------------------
#: a person's factor is searched within [1/LAW_RANGE, LAW_RANGE] (and the parameter's bounds)
LAW_RANGE = 10.0
#: defect-correction rounds of a person's factor search (the time-domain simulation at the
#: current factor corrects the quasi-linear model, then the factor is searched again)
LAW_ROUNDS = 3


def _law_model(shared, eyes, name, params_a, b):
    """The one-parameter search model of amplitude ``b`` at a person's fit ``params_a`` (the
    held-out fit on the other amplitude), and that fit's value of ``name``."""
    base = shared["base"].replace(**shared["group"][eyes]).replace(**params_a)
    m = FRFModel(eyes, (name,), base, shared.get("effects", ()), amplitudes=(b,))
    x0 = float(base[name])
    if not x0 > 0:
        raise InputError(f"amplitude law: {name} is {x0:g} in the fit at the other amplitude; a factor on it is not defined")
    return m, x0


def _factor_theta(m, t: float) -> np.ndarray:
    """θ̃ of the one-parameter model at factor ``t`` on its base value."""
    return np.array([np.log(t) if m.par.log[0] else t])


def _local_min(f, u0: float, lo: float, hi: float, w: float = 0.4, moves: int = 8) -> float:
    """The minimum of f nearest u0 within [lo, hi]: a bounded Brent search in the window
    u0 ± w, the window moved to the minimum while that lies at the window's edge (a search over
    the whole range lands in whichever valley it samples first: the factor's error has several,
    and instability plateaus between them)."""
    from scipy.optimize import minimize_scalar

    u = u0
    for _ in range(moves):
        a, b = max(lo, u - w), min(hi, u + w)
        u = float(minimize_scalar(f, bounds=(a, b), method="bounded", options={"xatol": 1e-4}).x)
        if not ((u - a < 0.02 * w and a > lo) or (b - u < 0.02 * w and b < hi)):
            break
    return u


def law_factor_task(shared, index, payload) -> dict:
    """First pass of :func:`amplitude_law`, one person, parameter X and direction a → b: the
    factor on X that, applied to the person's fit on amplitude a alone (frf_study's held-out
    fit), best predicts the person's measured FRFs at b. Searched on the quasi-linear model
    corrected by the time-domain simulation at the current factor (:data:`LAW_ROUNDS` rounds);
    the errors reported are time-domain. Never raises (a failure is recorded)."""
    from ..errors import FallError

    subject, eyes, measured, name, a, b, params_a = payload
    rec = {"index": index, "subject": subject, "eyes": eyes, "parameter": name, "a": a, "b": b}
    try:
        m, x0 = _law_model(shared, eyes, name, params_a, b)
        keys = [k for k in measured if k[1] == b]
        lo = max(1.0 / LAW_RANGE, m.par.lower[0] / x0)
        hi = min(LAW_RANGE, m.par.upper[0] / x0)
        H = m.update_signals(_factor_theta(m, 1.0))
        sse1 = _sse(H, measured, keys)
        power = sum(float(np.sum(np.abs(measured[k][np.isfinite(measured[k])]) ** 2)) for k in keys)
        best = (sse1, 1.0)
        t = 1.0
        for _ in range(LAW_ROUNDS):
            q0 = m.H(_factor_theta(m, t))
            corr = {k: H[k] - q0[k] for k in keys}

            def f(u):
                th = _factor_theta(m, float(np.exp(u)))
                q = m.H(th)
                # the fits' own instability term (fit_frf): zero while the quasi-linear loop is
                # stable, an FRF's worth of error at an excess of STABILITY_SCALE (a hard cut-off
                # at 0 rejected every factor of fits that sit on the margin, as the eyes-open
                # fits do: excess 1e-7)
                return _sse({k: q[k] + corr[k] for k in keys}, measured, keys) + power * (m.stability(th)[0] / STABILITY_SCALE) ** 2

            t_new = float(np.exp(_local_min(f, np.log(t), np.log(lo), np.log(hi))))
            try:
                H = m.update_signals(_factor_theta(m, t_new))
            except FallError:
                break
            sse = _sse(H, measured, keys)
            if sse < best[0]:
                best = (sse, t_new)
            if abs(np.log(t_new / t)) < 1e-3:
                break
            t = t_new
        rec.update(success=True, factor=best[1], sse_at_1=sse1, sse=best[0], value_at_a=x0,
                   at_bound=bool(min(abs(np.log(best[1] / lo)), abs(np.log(best[1] / hi))) < 1e-2))
    except Exception as e:  # noqa: BLE001 - recorded; the run goes on
        rec.update(success=False, reason=f"{type(e).__name__}: {e}"[:300])
    return rec


def law_predict_task(shared, index, payload) -> dict:
    """Second pass of :func:`amplitude_law`: the person's amplitude b predicted in time from
    the fit on a with X times the *other* people's median factor. Never raises (a fall is
    recorded as ``fell``)."""
    from ..errors import FallError

    subject, eyes, measured, name, a, b, params_a, factor = payload
    rec = {"index": index, "subject": subject, "eyes": eyes, "parameter": name, "a": a, "b": b, "factor": factor}
    try:
        m, x0 = _law_model(shared, eyes, name, params_a, b)
        keys = [k for k in measured if k[1] == b]
        H = m.time_domain.model_frf({name: x0 * factor}, amplitudes=(b,))
        rec.update(success=True, sse=_sse(H, measured, keys), frf_vaf=frf_vaf(H, measured, keys))
    except FallError as e:
        rec.update(success=False, fell=True, reason=f"FallError: {e}"[:300])
    except Exception as e:  # noqa: BLE001 - recorded
        rec.update(success=False, reason=f"{type(e).__name__}: {e}"[:300])
    return rec


def _factors_by_direction(f1) -> dict:
    """{(eyes, parameter, a, b): {subject: factor}} of the first pass's successful records."""
    out = {}
    for r in f1:
        if r.get("success"):
            out.setdefault((r["eyes"], r["parameter"], r["a"], r["b"]), {})[r["subject"]] = r["factor"]
    return out


def amplitude_law(data: dict, records: list, group: dict, candidates, base=None, effects=(), alpha: float = 0.05,
                  min_gain: float = 0.05, min_people: int = 6, workers: int = 1, run_dir=None, resume: bool = False,
                  progress: bool = False) -> dict:
    """Does an amplitude dependence of one parameter, common to the population, predict each
    person's held-out amplitude better (docs/model.md, "Freiburg: the amplitude law on the
    people")? The per-person counterpart of :func:`amplitude_scan`, tested the way the loop's
    population effects are: nothing of the person's held-out amplitude is used for the person.

    ``records``: :func:`~.frf_fit.frf_study`'s people (each with ``heldout`` — the fit on one
    amplitude alone, ``{amplitude: {"params": …}}`` — and, for the baseline comparison,
    ``loo_group_mean``); ``group``: {eyes: the group fit's parameters}; ``candidates``: the
    parameters X to try (e.g. the scan's significant ones), a list or {eyes: list}.

    1. For every person, X and direction a → b: the factor on X that, applied to the fit on a,
       best predicts b (:func:`law_factor_task`).
    2. Each person's b predicted from the fit on a with X times the median of the *other*
       people's factors (same eyes and direction; at least ``min_people`` of them), simulated
       in time (:func:`law_predict_task`), against the same fit unchanged.
    Per eyes and X: the population factors per direction (and their product: an amplitude law
    gives ≈ 1, a correction of the one-amplitude fits that is not about amplitude gives the
    square of one factor), each person's held-out gain (relative Σ|ΔH|², mean over directions),
    its median, the people it helps, the one-sided Wilcoxon p with Bonferroni over the
    candidates, the median held-out frf_vaf before and after and the median of each person's
    change, the share of people whose held-out prediction beats the leave-one-out group mean
    before and after, and ``supported``: adjusted p < ``alpha`` and a median gain above
    ``min_gain`` (the per-person loop's 5 %: a law that removes less than that of the median
    person's held-out error is not worth a mechanism, however consistent)."""
    from scipy.stats import wilcoxon

    from ..fit.runner import labelled, run_tasks
    from ..model.parameters import ParameterSet, check_fitted

    base = base or ParameterSet.from_preset("start")
    eyes_all = sorted({r["eyes"] for r in records if r.get("success")})
    cands = {e: tuple(candidates.get(e, ()) if isinstance(candidates, dict) else candidates) for e in eyes_all}
    for e, cs in cands.items():
        if cs:
            check_fitted(cs, f"amplitude law, eyes {e}", what="candidates")
        if e not in group:
            raise InputError(f"amplitude law: no group fit for eyes {e!r}")
    people = {}
    for r in records:
        if not r.get("success") or not r.get("heldout") or not cands.get(r["eyes"]):
            continue
        key = (r["subject"], r["eyes"])
        if key not in data:
            raise InputError(f"amplitude law: record {key} has no measured FRFs in the data")
        people[key] = {float(a): v["params"] for a, v in r["heldout"].items() if isinstance(v, dict) and "params" in v}
    shared = {"base": base, "group": group, "effects": tuple(effects)}
    t1 = []
    for (s, e), fits in sorted(people.items()):
        amps = sorted({amp for _, amp in data[(s, e)]})
        for name in cands[e]:
            for a, pa in sorted(fits.items()):
                for b in amps:
                    if b != a:
                        t1.append((len(t1), (s, e, data[(s, e)], name, a, b, pa)))
    f1 = run_tasks(law_factor_task, shared, t1, workers=workers, run_dir=run_dir, resume=resume, progress=progress,
                   label="amplitude law: factors", journal="law_factors.jsonl", persistent=True)
    f1 = labelled(f1, t1, ("subject", "eyes", None, "parameter", "a", "b"))
    first = {(r["subject"], r["eyes"], r["parameter"], r["a"], r["b"]): r for r in f1 if r.get("success")}
    by_dir = _factors_by_direction(f1)
    t2 = []
    for _, (s, e, meas, name, a, b, pa) in t1:
        if (s, e, name, a, b) not in first:
            continue
        others = [v for o, v in by_dir[(e, name, a, b)].items() if o != s]
        if len(others) >= min_people:
            t2.append((len(t2), (s, e, meas, name, a, b, pa, float(np.median(others)))))
    f2 = run_tasks(law_predict_task, shared, t2, workers=workers, run_dir=run_dir, resume=resume, progress=progress,
                   label="amplitude law: predictions", journal="law_predictions.jsonl", persistent=True)
    f2 = labelled(f2, t2, ("subject", "eyes", None, "parameter", "a", "b"))
    loo = {(r["subject"], r["eyes"]): r.get("loo_group_mean") for r in records}
    out = {}
    for e in eyes_all:
        n_c = max(1, len(cands[e]))
        res_e = {}
        for name in cands[e]:
            dirs = sorted((a, b) for ee, n, a, b in by_dir if ee == e and n == name)
            factors = {f"{a:g}->{b:g}": _summary_stats(by_dir[(e, name, a, b)].values()) for a, b in dirs}
            per, n_fell = {}, 0
            for p in f2:
                if p["eyes"] != e or p["parameter"] != name or not (p.get("success") or p.get("fell")):
                    continue
                f = first[(p["subject"], e, name, p["a"], p["b"])]
                meas = data[(p["subject"], e)]
                den = sum(float(np.sum(np.abs(meas[k][np.isfinite(meas[k])]) ** 2)) for k in meas if k[1] == p["b"])
                if p.get("fell"):  # the law made the person fall: a lost prediction, not a dropped one
                    n_fell += 1
                    per.setdefault(p["subject"], []).append((-1.0, 1.0 - f["sse_at_1"] / den, np.nan))
                    continue
                per.setdefault(p["subject"], []).append(((f["sse_at_1"] - p["sse"]) / f["sse_at_1"],
                                                        1.0 - f["sse_at_1"] / den, p["frf_vaf"]))
            subjects = sorted(per)
            g = np.array([np.mean([x[0] for x in per[s]]) for s in subjects])
            before = [float(np.mean([x[1] for x in per[s]])) for s in subjects]
            after = [float(np.mean([x[2] for x in per[s]])) for s in subjects]
            pv = float(wilcoxon(g, alternative="greater").pvalue) if len(g) >= 6 and np.any(g != 0) else float("nan")
            pa_ = min(1.0, pv * n_c) if np.isfinite(pv) else float("nan")
            lg = [loo.get((s, e)) for s in subjects]
            has = [i for i, v in enumerate(lg) if v is not None and np.isfinite(v)]
            prod = None
            if len(dirs) == 2 and dirs[0] == dirs[1][::-1]:
                m0, m1 = (factors[f"{a:g}->{b:g}"].get("median") for a, b in dirs)
                prod = m0 * m1 if m0 is not None and m1 is not None else None
            res_e[name] = {
                "n": len(g), "n_fell": n_fell, "factors": factors, "reciprocity": prod,
                "median_heldout_gain": float(np.median(g)) if len(g) else None, "n_better": int(np.sum(g > 0)),
                "wilcoxon_p": pv, "p_adjusted": pa_,
                "heldout_frf_vaf_before": _summary_stats(before), "heldout_frf_vaf_after": _summary_stats(after),
                "heldout_frf_vaf_change": _summary_stats(np.subtract(after, before)),
                "beats_loo_before": float(np.mean([before[i] > lg[i] for i in has])) if has else None,
                "beats_loo_after": float(np.mean([after[i] > lg[i] for i in has])) if has else None,
                "supported": bool(np.isfinite(pa_) and pa_ < alpha and np.median(g) > min_gain),
                "people": {s: {"gain": float(gi), "before": b_, "after": a_}
                           for s, gi, b_, a_ in zip(subjects, g, before, after)},
                "failed": [r.get("reason") for r in f1 + f2
                           if not r.get("success") and r["eyes"] == e and r["parameter"] == name][:5]}
            res_e[name]["people"] = {s: {k: (None if isinstance(v, float) and not np.isfinite(v) else v)
                                         for k, v in d.items()} for s, d in res_e[name]["people"].items()}
        out[e] = res_e
    return out
