"""Close the loop: fit, find the residual, trace it to an effect the model lacks, add it.

Procedure (``discover``)
------------------------
1. **Split the cycles.** Cycles 2, 4, 6, 8 (set A) are for fitting, cycles 3, 5, 7
   (set B) are held out. A and B see the same periodic steady state with
   independent noise, so ‖avg_A − avg_B‖² also estimates the noise floor of the fit.
2. **Base fit** on A (IPOPT, ``starts`` random starts around the start preset).
3. **Residual** of the base fit (on the average of all cycles 2–8), attributed to
   the input pathways and bands (``residuals.py``).
4. **Score every library effect without refitting**: a Lagrange-multiplier (score)
   test at the effect's null value. With r the base residual and J = [J_base, J_E]
   its exact sensitivity to the base parameters and the effect's score parameters
   (one forward-sensitivity pass of the model with the effect switched on at its
   null), the first-order reduction of the error from adding the effect, with the
   base parameters free to re-adjust and the effect's parameters kept feasible
   (a time constant cannot be negative), is ΔSSR = ‖r‖² − min ‖r + J δ‖². The score
   is ΔSSR/σ² (χ² with as many degrees of freedom as score parameters under the
   null); its p-value is reported. Also reported: how well the predicted correction
   J δ matches where the residual sits (cosine of their by-input attributions).
5. **Refit the best few in full** (``n_refit``, default 3) on A with the effect's
   parameters free, started from the score test's linear prediction.
6. **Choose** with a criterion that penalises complexity and checks generalisation:
   a candidate passes if its BIC on A is lower than the base's by more than 10
   (N ln(SSR/N) + k ln N) *and* its error on the held-out cycles B is lower than
   the base's by more than 10 %. Among those passing, the lowest held-out error
   wins. Its **confidence** is the fraction of the reducible error on A it removes,
   (SSR_base − SSR_E)/(SSR_base − floor); below 0.75 the effect is only reported
   as the best candidate and ``selected`` is null ("an effect outside the library
   may be at work"). When no candidate passes, ``selected`` is null and the
   residual attribution says where the unexplained error sits.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
from scipy.optimize import lsq_linear
from scipy.stats import chi2

from ..model.effects import EFFECTS, LIBRARY
from ..errors import InputError

__all__ = ["discover", "score_effects", "lm_score", "score_step_start", "CYCLES_A", "CYCLES_B"]

CYCLES_A = (1, 3, 5, 7)  # 0-based: cycles 2, 4, 6, 8
CYCLES_B = (2, 4, 6)  # cycles 3, 5, 7
BIC_MARGIN = 10.0
HELDOUT_GAIN = 0.10
CONFIDENT = 0.75


def _conditions(trials, dt, cycles=None):
    return [tr.fit_condition(dt, 1, cycles) for tr in trials]


def _problem(conds, base, fitted, effects=(), cycles=8):
    from ..model.dec import ModelSpec
    from ..fit.identify import IdentificationProblem

    return IdentificationProblem(conds, base=base, fitted=fitted, spec=ModelSpec(effects=tuple(effects)), cycles=cycles)


def _ssr_against(prob, params, conds, with_averages=False) -> tuple:
    """(E_tot, vaf[, averages]) of ``params`` (a fitted mapping of prob) against the measured
    averages of ``conds`` (the same stimuli as prob's, other cycles)."""
    from ..metrics import error_vector, vaf

    sims = prob.simulate(params)
    e, v, avgs = 0.0, {}, {}
    for s, c in zip(sims, conds):
        avg = s.average(prob.skip)
        e += float(np.sum(error_vector(avg, c.measured, prob.weights, prob.relative) ** 2))
        v[c.name] = {k: vaf(avg[k], c.measured[k]) for k in ("LS", "TS")}
        avgs[c.name] = avg
    return (e, v, avgs) if with_averages else (e, v)


def _noise_floor(condsA, condsB, nA=len(CYCLES_A), nB=len(CYCLES_B)) -> float:
    """Expected E_tot of a perfect model on the A averages (relative units, Eq. 7)."""
    f = 0.0
    for a, b in zip(condsA, condsB):
        for k in ("LS", "TS"):
            d = a.measured[k] - b.measured[k]
            f += float(np.sum(d**2)) * (1 / nA) / (1 / nA + 1 / nB) / float(np.sum(a.measured[k] ** 2))
    return f


def score_effects(condsA, base_params, fitted, cycles=8, effects=None, progress=False) -> list:
    """Score test of every effect at its null value (no refit). Returns a list of dicts."""
    from ..fit.identifiability import output_sensitivity
    from .residuals import attribute, stimulus_lines

    effects = list(effects or LIBRARY)
    out = []
    sigma2 = None
    for name in effects:
        e = EFFECTS[name]
        base = base_params.replace(**e.null())
        prob = _problem(condsA, base, tuple(fitted) + e.score, (name,), cycles)
        vals = {k: base[k] for k in prob.fitted}
        r, J = output_sensitivity(prob, vals)
        nb = len(fitted)
        if sigma2 is None:
            sigma2 = float(r @ r) / max(len(r) - nb, 1)
        sc = lm_score(r, J, nb, e, sigma2)
        score, red, ssr0, delta_step, corr = sc["score"], sc["reduction"], float(r @ r), sc["step"], sc["correction"]
        # where the predicted correction sits, against where the residual sits
        match = _attribution_match(r, corr, condsA, attribute, stimulus_lines)
        out.append({"effect": name, "score": score, "df": len(e.score), "p_value": sc["p_value"],
                    "predicted_reduction": red, "predicted_reduction_fraction": red / ssr0 if ssr0 > 0 else 0.0,
                    "step": delta_step, "match": match})
        if progress:
            print(f"  score {name}: {score:.3g}")
    return sorted(out, key=lambda d: -d["score"])


def lm_score(r, J, nb: int, effect, sigma2: float | None = None) -> dict:
    """Score (Lagrange-multiplier) test of ``effect``'s score parameters at their null.

    ``r`` is the base fit's residual, ``J = [J_base, J_effect]`` its sensitivity to the nb
    base parameters and to the effect's score parameters. Returns the first-order error
    reduction from adding the effect with the base free to re-adjust and the effect's
    parameters kept feasible (bounded least squares), the score ΔSSR/σ², its χ² p-value,
    the predicted step of the effect's parameters and the predicted correction J δ.
    """
    from ..model.parameters import REGISTRY

    lo, hi = np.full(J.shape[1], -np.inf), np.full(J.shape[1], np.inf)
    for j, pn in enumerate(effect.score):
        p = REGISTRY[pn]
        if p.default <= p.lower + 1e-15:
            lo[nb + j] = 0.0
        if p.default >= p.upper - 1e-15:
            hi[nb + j] = 0.0
    cs = np.linalg.norm(J, axis=0)
    cs = np.where(cs > 0, cs, 1.0)
    full = lsq_linear(J / cs, -r, bounds=(lo, hi), method="bvls", lsmr_tol="auto")
    base_only = np.linalg.lstsq(J[:, :nb] / cs[:nb], -r, rcond=None)[0]
    ssr0 = float(r @ r)
    red_full = ssr0 - float(np.sum((r + (J / cs) @ full.x) ** 2))
    red_base = ssr0 - float(np.sum((r + (J[:, :nb] / cs[:nb]) @ base_only) ** 2))
    red = max(red_full - red_base, 0.0)
    if sigma2 is None:
        sigma2 = ssr0 / max(len(r) - nb, 1)
    score = red / sigma2 if sigma2 > 0 else 0.0
    delta = full.x / cs
    return {"score": float(score), "p_value": float(chi2.sf(score, len(effect.score))), "reduction": red,
            "step": {pn: float(delta[nb + j]) for j, pn in enumerate(effect.score)},
            "correction": (J / cs) @ full.x}


def _attribution_match(r, corr, conds, attribute, stimulus_lines):
    """Cosine similarity of the by-input attributions (power-weighted) of the residual and of
    the predicted correction. Both are at the fit's residual samples, which still span one
    cycle, so harmonic k is still k/period."""
    ns = len(r) // (2 * len(conds))
    va, vb = [], []
    for i, c in enumerate(conds):
        lines = stimulus_lines(c.stimulus)
        lines = {k: v[v < ns // 2] for k, v in lines.items()}
        for s in range(2):
            seg = slice((2 * i + s) * ns, (2 * i + s + 1) * ns)
            ar = attribute(r[seg], lines, c.stimulus.period)
            ac = attribute(corr[seg], lines, c.stimulus.period)
            keys = sorted(ar["by_input"])
            va += [ar["by_input"][k] * ar["power"] for k in keys]
            vb += [ac["by_input"][k] * ac["power"] for k in keys]
    va, vb = np.array(va), np.array(vb)
    den = np.linalg.norm(va) * np.linalg.norm(vb)
    return float(va @ vb / den) if den > 0 else 0.0


def score_step_start(base_start: dict, effect, step: dict) -> dict:
    """``base_start`` with the effect's parameters at the score test's linear prediction from
    their null values, clipped into the bounds (no closer than 0.1 % of the range to a bound);
    a nuisance parameter of the score test (not in ``step``) at its registry default. Nothing
    here depends on the effect's documented moderate magnitude: how far along the step the
    refit starts is decided by the forward error (``_backtrack``)."""
    from ..model.parameters import REGISTRY

    start = dict(base_start)
    for pn in effect.param_names:
        p = REGISTRY[pn]
        span = p.upper - p.lower
        if pn in step:
            v = p.default + float(step[pn])
            start[pn] = float(np.clip(v, p.lower + 1e-3 * span, p.upper - 1e-3 * span))
        else:
            start[pn] = float(p.default)
    return start


STEP_FRACTIONS = (1.0, 0.5, 0.25, 0.1, 0.03, 0.01)


def _backtrack(prob, start, effect, step):
    """The refit's start along the score test's step: the fraction of it (from the null
    value) whose forward simulation has the smallest error. The error is far from
    monotone along the step when the base parameters compensated for the missing effect
    (activation lag, full-size close-the-loop case: E = 0.053 at the null, 0.11 at 1 %
    of the step, 13 at 10 %, 2.2 at 100 %; the refit from 100 % stalled at E = 0.89,
    from 1 % or 10 % it recovered τ = 0.0303 s, truth 0.03) — docs/model.md."""
    from ..errors import FallError

    moved = [pn for pn in effect.param_names if pn in step]
    if not moved:
        return start
    null = effect.null()
    best, best_e = start, np.inf
    for a in STEP_FRACTIONS:
        s = {**start, **{pn: null[pn] + a * (start[pn] - null[pn]) for pn in moved}}
        try:
            err = prob.evaluate(s)["objective"]
        except FallError:
            continue
        if np.isfinite(err) and err < best_e:
            best, best_e = s, err
    return best


def _refit_task(shared, index, payload):
    """One candidate's full refit on A (runs in a worker process)."""
    from ..fit.identify import IdentificationProblem, run_start

    ps, start = payload
    rec = run_start(ps, index, start, "ipopt", {"threads": shared.get("threads", 1)})
    rec["effect"] = shared["names"][index]
    return rec


def discover(trials, starts: int = 1, seed: int = 0, n_refit: int = 3, effects=None, run_dir=None, resume=False,
             progress=False, workers=None, base_start=None, dt: float = 0.01, fitted=None, base=None,
             executor="local", scheduler=None) -> dict:
    """Run the procedure of the module docstring on trial objects; returns the result dict.

    ``fitted``: the base parameters fitted (default the 22 of Table AI); ``base``: the
    ParameterSet of every other value (default the start preset with the trials' body);
    ``effects``: the candidates (default the library).
    """
    from ..fit.identify import IdentificationProblem, fit
    from ..model.parameters import FITTED as FITTED_ALL
    from ..model.parameters import ParameterSet
    from .residuals import residual_analysis
    from ..fit.runner import run_tasks

    t_start = time.perf_counter()
    for tr in trials:
        if tr.cycles < 8:
            raise InputError(f"{tr.path}: discovery needs 8 cycles (fit on 2, 4, 6, 8; test on 3, 5, 7), "
                             f"the trial has {tr.cycles}")
    cyc = min(tr.cycles for tr in trials)
    condsA = _conditions(trials, dt, CYCLES_A)
    condsB = _conditions(trials, dt, CYCLES_B)
    condsAll = _conditions(trials, dt, None)
    body = trials[0].body()
    start_set = base if base is not None else ParameterSet.from_preset("start", body)
    FITTED = tuple(fitted) if fitted else FITTED_ALL
    # 2. base fit on A
    probA = _problem(condsA, start_set, FITTED, (), cyc)
    pts = [base_start] if base_start else None
    base_fit = fit(probA, "ipopt", starts=starts, seed=seed, start_points=pts, workers=workers,
                   run_dir=(Path(run_dir) / "base") if run_dir else None, resume=resume, progress=progress,
                   executor=executor, scheduler=scheduler)
    if not base_fit.get("params"):
        raise InputError(f"discovery: the base fit failed ({base_fit['message']})")
    base_params = probA.params(base_fit["params"])
    probAll = _problem(condsAll, start_set, FITTED, (), cyc)
    e0, v0, fit_before = _ssr_against(probAll, base_fit["params"], condsAll, True)
    before = {"objective": e0, "vaf": v0}
    fit_after = None
    ssrA0 = _ssr_against(probA, base_fit["params"], condsA)[0]
    ssrB0 = _ssr_against(probA, base_fit["params"], condsB)[0]
    floor = _noise_floor(condsA, condsB)
    # 3. residual
    resid = residual_analysis(probAll, base_fit["params"])
    # 4. score tests
    ranking = score_effects(condsA, base_params, FITTED, cyc, effects, progress=progress)
    # 5. refit the best few
    top = [d for d in ranking[:n_refit]]
    tasks, names = [], []
    for i, d in enumerate(top):
        e = EFFECTS[d["effect"]]
        bp = base_params.replace(**e.null())
        prob = _problem(condsA, bp, FITTED + e.param_names, (e.name,), cyc)
        start = score_step_start({k: base_fit["params"][k] for k in FITTED}, e, d["step"])
        start = _backtrack(prob, start, e, d["step"])
        tasks.append((i, (prob.to_spec(), start)))
        names.append(d["effect"])
    recs = run_tasks(_refit_task, {"names": names, "threads": 1}, tasks, workers=workers or min(2, len(tasks)),
                     run_dir=run_dir, resume=resume, progress=progress, label="candidate refits",
                     journal="candidates.jsonl", executor=executor, scheduler=scheduler)
    recs = sorted(recs, key=lambda r: r["index"])
    N = sum(2 * c.stimulus.n for c in condsA)
    candidates = []
    for rec in recs:
        name = names[rec["index"]]
        e = EFFECTS[name]
        c = {"effect": name, "success": bool(rec.get("success")), "status": rec.get("status"),
             "reason": rec.get("reason")}
        if rec.get("params"):
            probE = _problem(condsA, base_params.replace(**e.null()), FITTED + e.param_names, (name,), cyc)
            ssrA = _ssr_against(probE, rec["params"], condsA)[0]
            if ssrA > ssrA0:  # the model is nested: a refit worse than the base ended in a poorer
                # local minimum; the base fit with the effect at its null is the better candidate
                rec["params"] = {**base_fit["params"], **e.null()}
                ssrA = ssrA0
                c["note"] = "refit ended above the base error; the effect is kept at its null value"
            ssrB = _ssr_against(probE, rec["params"], condsB)[0]
            k = len(e.param_names)
            dbic = N * np.log(max(ssrA, 1e-300) / max(ssrA0, 1e-300)) + k * np.log(N)
            gain = (ssrB0 - ssrB) / ssrB0 if ssrB0 > 0 else 0.0
            explained = (ssrA0 - ssrA) / max(ssrA0 - floor, 1e-300)
            c.update(params={pn: rec["params"][pn] for pn in e.param_names}, ssr_fit=ssrA, ssr_heldout=ssrB,
                     delta_bic=float(dbic), heldout_gain=float(gain), explained_fraction=float(explained),
                     passes=bool(dbic < -BIC_MARGIN and gain > HELDOUT_GAIN), all_params=rec["params"])
            try:
                from ..fit.identifiability import analyze

                ident = analyze(probE, rec["params"])
                c["intervals"] = {pn: list(ident.ci95[list(ident.names).index(pn)]) for pn in e.param_names}
            except Exception as ex:  # reported, never sinks the run
                c["intervals"] = {"error": str(ex)}
        candidates.append(c)
    passing = [c for c in candidates if c.get("passes")]
    best = min(passing, key=lambda c: c["ssr_heldout"]) if passing else None
    selected, confidence, verdict = None, None, ""
    after, after_params = before, base_fit["params"]
    if best is not None:
        confidence = max(0.0, min(1.0, best["explained_fraction"]))
        probE = _problem(condsAll, base_params.replace(**EFFECTS[best["effect"]].null()),
                         FITTED + EFFECTS[best["effect"]].param_names, (best["effect"],), cyc)
        e1, v1, fit_after = _ssr_against(probE, best["all_params"], condsAll, True)
        after = {"objective": e1, "vaf": v1}
        after_params = best["all_params"]
        if confidence >= CONFIDENT:
            selected = best["effect"]
            verdict = (f"{selected} explains {100 * confidence:.0f} % of the reducible error, lowers BIC by "
                       f"{-best['delta_bic']:.0f} and the held-out error by {100 * best['heldout_gain']:.0f} %")
        else:
            verdict = (f"best candidate {best['effect']} passes the criterion but explains only "
                       f"{100 * confidence:.0f} % of the reducible error: not claimed (an effect outside the library "
                       f"may be at work)")
    else:
        top_in = max(resid["pooled"]["by_input"].items(), key=lambda kv: kv[1]) if resid["pooled"]["by_input"] else ("?", 0)
        verdict = (f"no candidate passes (BIC margin {BIC_MARGIN}, held-out gain {100 * HELDOUT_GAIN:.0f} %); the "
                   f"residual sits mostly at the {top_in[0]} lines ({100 * top_in[1]:.0f} %), "
                   f"{100 * resid['pooled']['by_band'].get('low', 0):.0f} % below {resid['f_split_hz']} Hz")
    return {
        "baseline": {**before, "fit_cycles": [c + 1 for c in CYCLES_A], "objective_fit": ssrA0,
                     "objective_heldout": ssrB0, "params": base_fit["params"], "status": base_fit.get("status")},
        "residual": {"pooled": resid["pooled"], "conditions": resid["conditions"], "f_split_hz": resid["f_split_hz"]},
        "ranking": [{k: d[k] for k in ("effect", "score", "p_value", "df", "predicted_reduction_fraction", "match",
                                        "step")} for d in ranking],
        "candidates": [{k: v for k, v in c.items() if k != "all_params"} for c in candidates],
        "selected": selected,
        "best_candidate": best["effect"] if best else None,
        "confidence": confidence,
        "verdict": verdict,
        "after": after,
        "params": after_params,
        "noise_floor": floor,
        "criterion": {"fit_on_cycles": [c + 1 for c in CYCLES_A], "heldout_cycles": [c + 1 for c in CYCLES_B],
                      "bic_margin": BIC_MARGIN, "heldout_gain": HELDOUT_GAIN, "confident_explained": CONFIDENT},
        "wall_s": time.perf_counter() - t_start,
        "_spectra": resid["spectra"],
        "_conds": condsAll,
        "_fits": (fit_before, fit_after),
    }
