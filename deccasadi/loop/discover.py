"""Close the loop: fit, find the residual, trace it to an effect the model lacks, add it.

Procedure (``discover``; docs/model.md, "Discovery")
-----------------------------------------------------
1. **Split the data.** Cycles 2, 4, 6, 8 (set A) are for fitting, cycles 3, 5, 7 (set B)
   are held out (with more cycles, every even-numbered one is in A, every odd one after the
   first in B): A and B see the same periodic steady state with independent noise, so
   ‖avg_A − avg_B‖² estimates the noise floor. With two or more conditions, the condition
   with the largest support-surface tilt is also held out (set C): a candidate is refitted
   on the other conditions and must predict it — data that *differ* from the fitted ones,
   which an effect that merely compensates for another misfit fails.
2. **Base fit** on A (IPOPT, ``starts`` random starts around the start set).
3. **Residual** of the base fit, attributed to the input pathways and bands.
4. **Score every candidate without refitting**: one forward-sensitivity pass of the model
   with every candidate switched on at its null (the model is then the base model exactly)
   gives the exact sensitivity to every candidate's score parameters; each candidate's
   Lagrange-multiplier score ΔSSR/σ² (the first-order error reduction with the base free to
   re-adjust and the candidate's parameters feasible) and its χ² p-value. Candidates: the
   effect library and, beyond it, generic augmentations at each entry point of the loop
   (``model/effects.py``: a static odd nonlinearity or a first-order dynamic term on a
   sensor, a PD command, an actuator or a passive torque).
5. **Refit the best few library candidates** (``n_refit``) on A, started along the score
   step (the fraction of it with the smallest forward error; nothing from any documented
   magnitude); the ones that pass on A and B (step 6) also on the conditions without C. A
   refit that lowers the BIC but leaves more than ``RETRY_FLOOR`` × the noise floor is run
   again, while no candidate of the round has reached that, from the start set with the
   effect at its values (the base parameters then start free of their compensation for the
   missing effect); the lower error wins, unless the restart's base part alone beats the base
   fit (then the base fit was not at its optimum and the gain is not the effect's: the first
   refit stands). A known equivalent (``EQUIVALENCES``) of the best passing candidate that
   the score tests left out of the refits is refitted too (``refit_because``).
6. **Choose**: a candidate passes if its BIC on A is lower than the base's by more than 10,
   its error on B lower by more than 10 %, and its error on C lower by more than 10 % (the
   base refitted on the same conditions) — unless C cannot tell: the difference lies within
   twice its sampling spread (``_estimate_spread``), and then A and B decide, said so.
   Candidates whose held-out errors differ by less than twice their sampling spread are
   **indistinguishable on these data**: they are
   reported together, the one with the fewest parameters is preferred, and the known
   equivalences between library effects are named (torque feedback with G → 1 is integral
   action with K_I = 1/τ). The **confidence** of the choice is the fraction of the
   reducible error on A it removes, clipped to [0, 1]; below 0.75 nothing is claimed.
7. **Final estimate**: a selected library effect is refitted on every cycle, 2–8, of every
   condition from its fit on A, and, if that leaves more than ``RETRY_FLOOR`` × the noise floor, also from
   the start set with the effect at A's values (the lower error wins); its values and 95 %
   intervals are reported as ``final`` (the splits were for choosing; the estimate uses all
   the data; a final fit that does not converge gives no intervals: then A's, said so). If
   that estimate (A's without a final fit) puts a parameter on a bound of its range other
   than its null, the effect is not claimed (``demoted``): it stands in for something the
   library lacks — unless that bound is the limit in which it is a known equivalent that
   passed too off its bounds (G_tf = 1: integral action); then that equivalent is chosen,
   with its own final estimate and check.
8. **Beyond the library**: when no library candidate is selected, the best augmentations
   are refitted and judged by the same three tests; one that passes is reported as
   ``augmentation`` — its entry point, shape (in words and as a curve), the band it acts in,
   the held-out errors before and after, and the library effect its correction resembles.

When the cycles are not periodic because the sway holds a self-sustained oscillation (a line
in their cycle-to-cycle change that lasts), a cycle average cannot follow its phase, so every
fit and error of steps 2–7 compares **each cycle** with the same simulated cycle instead
(``per_cycle``; the floor is then the white noise of one cycle, ``_white_noise``; result key
``criterion.compared``), and the verdict says which library effects make the fitted base's
loop oscillate near that frequency and from what size on (``oscillation``;
``loop/oscillation.py``). Those effects — or, where the fitted base makes the line by itself,
those that make the start set's loop do so — are refitted in step 5 whatever their score
(a score at the null sees a stable loop), from just past their onset (``oscillation_start``;
docs/model.md, "Fitting the cycles themselves").
"""
from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
from scipy.optimize import lsq_linear
from scipy.stats import chi2

from ..errors import FallError, InputError
from ..fit.identifiability import WEAK_RATIO
from ..fit.runner import budget_words, deadline_after, past_deadline as _past
from ..data.io import read_trials, trials_body
from ..model.effects import AUGMENTATIONS, ENTRY_POINTS, EFFECTS, LIBRARY, entry_words

__all__ = ["discover", "lm_score", "score_step_start", "CYCLES_A", "CYCLES_B", "cycle_split", "EQUIVALENCES", "score_candidates",
           "intervals_given"]

def cycle_split(cycles: int) -> tuple:
    """(A, B): the 0-based cycles fitted (the even-numbered ones, 2, 4, …) and held out (the
    odd ones after the first, which is dropped: the transient from rest), of ``cycles``."""
    return tuple(range(1, cycles, 2)), tuple(range(2, cycles, 2))


CYCLES_A, CYCLES_B = cycle_split(8)  # 0-based: cycles 2, 4, 6, 8 and 3, 5, 7 (8 cycles, the thesis' trials)
BIC_MARGIN = 10.0
HELDOUT_GAIN = 0.10
CONFIDENT = 0.75
#: a refit (candidate on A, or the final fit) leaving more than this multiple of the noise floor
#: is run again from the start set with the effect at its values (docs/model.md, "Discovery"):
#: at the truth the error is within 0.92–1.07× the floor on every periodic zoo case of two zoos
#: (38), and a fitted optimum lies below the truth's error, so more than 1.15× is a fit that has
#: not reached it (1.5 let an end at 1.42× stand, the lag 5 % off with an interval missing it)
RETRY_FLOOR = 1.15
#: function evaluations of the final fit's Gauss-Newton first start (single shooting)
FINAL_MAX_NFEV = 30
#: the options of a refit that starts at the converged base fit (with the candidate's score
#: step): its polish stages end when a step gains less than 1e-6 of the objective (the
#: package's 1e-10 elsewhere). Such a refit is judged by BIC (margin 10 on N log(ssr ratio),
#: N ≈ 10⁴ residuals: a relative change of 1e-3) and held-out gains (10 %), orders above
#: what the stages' crawl adds; measured on the bench discovery: 746 → 500 s, the same
#: selection and after-error (docs/model.md, "Convergence"). Starts from afar (the
#: restarts from the start set, the final fit) keep the package's tolerance.
NEAR_START = {"polish_ftol": 1e-6}
#: known equivalences between library effects (in a limit of their parameters)
EQUIVALENCES = [
    {"effects": ("torque_feedback", "integral_control"),
     "words": "positive low-pass torque feedback with G_tf → 1 acts as integral action with K_I ≈ 1/τ_tf",
     "separate_by": "a longer perturbation period or content below 1/(2π τ_tf): the two differ at the lowest "
                    "frequencies, where the feedback's gain stays finite",
     # the parameters whose bound is the limit in which the first effect is the second
     "limit": {"torque_feedback": ("g_tf",)}},
    {"effects": ("activation_lag", "force_lag"),
     "words": "a lag of the active torques and a lag of the rod forces both delay the response to the pushes",
     "separate_by": "the support-surface tilt: only an activation lag changes the response to it"},
]


def _conditions(trials, dt, cycles=None):
    return [tr.fit_condition(dt, 1, cycles) for tr in trials]


def _problem(conds, base, fitted, effects=(), cycles=8, per_cycle=False):
    from ..fit.identify import IdentificationProblem
    from ..model.dec import ModelSpec

    return IdentificationProblem(conds, base=base, fitted=fitted, spec=ModelSpec(effects=tuple(effects)), cycles=cycles,
                                 per_cycle=per_cycle)


def _ssr_against(prob, params, conds, with_averages=False) -> tuple:
    """(E_tot, vaf[, averages]) of ``params`` (a fitted mapping of prob) against the measured
    averages of ``conds`` (the same stimuli as prob's, other cycles) — against their cycles,
    one by one, if prob fits cycle by cycle (``per_cycle``; the VAFs are the averages')."""
    from ..metrics import vaf

    sims = prob.simulate(params)
    e, v, avgs = 0.0, {}, {}
    for s, c in zip(sims, conds):
        avg = s.average(prob.skip)
        e += float(np.sum(prob.error_vector(s, c) ** 2))
        v[c.name] = {k: vaf(avg[k], c.measured[k]) for k in ("LS", "TS")}
        avgs[c.name] = avg
    return (e, v, avgs) if with_averages else (e, v)


def _relative_noise(condsA, condsB, nA=len(CYCLES_A), nB=len(CYCLES_B)) -> dict:
    """{(condition, signal): the noise variance of the A average relative to the signal's
    power}, from avg_A − avg_B (nA and nB cycles; A's share of its variance (1/nA)/(1/nA + 1/nB)).
    Their sum is the noise floor: the expected E_tot of a perfect model on the A averages
    (relative units, Eq. 7)."""
    share = (1 / nA) / (1 / nA + 1 / nB)
    out = {}
    for a, b in zip(condsA, condsB):
        for k in ("LS", "TS"):
            d = a.measured[k] - b.measured[k]
            out[(a.name, k)] = float(np.sum(d ** 2)) * share / float(np.sum(a.measured[k] ** 2) + 1e-300)
    return out


def score_candidates(condsA, base_params, fitted, candidates, cycles=8, per_cycle=False) -> list:
    """Score test of every candidate at its null from one sensitivity pass of the model with
    all of them switched on (at their nulls it is the base model exactly). Returns one dict per
    candidate, best first: score, p-value, the predicted step, the predicted reduction and the
    predicted correction of the residual (for comparing candidates' shapes).

    A candidate with a ``score_grid`` (a nuisance parameter not identified at the null, such as
    the dynamic family's τ) is scored at each of its grid values too, one more pass per value
    for all such candidates together: its score is the largest (a sup-score), its p-value the
    χ² one times the grid's size (Bonferroni, capped at 1), and ``nuisance`` holds the value
    that gave it (the refit starts there)."""
    from ..fit.identifiability import output_sensitivity

    cands = list(candidates)
    nb = len(fitted)

    def one_pass(names, nuisance, J_base=None):
        """Scores of ``names`` with their nuisances at ``nuisance``; with ``J_base`` (the base
        parameters' sensitivity: the same at every nuisance, the model being the base model)
        only the score parameters' columns are computed."""
        score_params = tuple(pn for c in names for pn in EFFECTS[c].score)
        nulls = {k: v for c in names for k, v in EFFECTS[c].null().items()}
        own = () if J_base is not None else tuple(fitted)
        prob = _problem(condsA, base_params.replace(**{**nulls, **nuisance}), own + score_params, names, cycles,
                        per_cycle)
        r, J = output_sensitivity(prob, {k: prob.base[k] for k in prob.fitted})
        if J_base is not None:
            J = np.hstack([J_base, J])
        sigma2 = float(r @ r) / max(len(r) - nb, 1)
        res = {}
        for c in names:
            cols = [nb + score_params.index(pn) for pn in EFFECTS[c].score]
            res[c] = lm_score(r, np.hstack([J[:, :nb], J[:, cols]]), nb, EFFECTS[c], sigma2)
        return r, J[:, :nb], res

    r, J_base, best = one_pass(cands, {})
    ssr0 = float(r @ r)
    points = {c: _grid_points(EFFECTS[c]) for c in cands}
    nuis = {c: points[c][0] for c in cands}
    for k in range(1, max(len(v) for v in points.values())):
        names = [c for c in cands if k < len(points[c])]  # every gridded candidate at its k-th value, one pass
        _, _, res = one_pass(names, {pn: v for c in names for pn, v in points[c][k].items()}, J_base)
        for c in names:
            if res[c]["score"] > best[c]["score"]:
                best[c], nuis[c] = res[c], points[c][k]
    out = []
    for c in cands:
        e, sc = EFFECTS[c], best[c]
        p = min(1.0, sc["p_value"] * len(points[c]))  # Bonferroni over the values the sup was taken over
        out.append({"effect": c, "library": e.library, "augmentation": e.augmentation, "score": sc["score"],
                    "df": len(e.score), "p_value": float(p), "predicted_reduction_fraction":
                    sc["reduction"] / ssr0 if ssr0 > 0 else 0.0, "step": sc["step"], "nuisance": nuis[c],
                    "_correction": sc["correction"]})
    return sorted(out, key=lambda d: -d["score"]), r


def _grid_points(effect) -> list:
    """The nuisance values at which ``effect`` is scored: its registry defaults first (the one
    pass with every candidate), then each of its ``score_grid`` values not equal to them."""
    from ..model.parameters import REGISTRY

    default = {pn: float(REGISTRY[pn].default) for pn in effect.score_grid}
    pts = [default]
    for vals in zip(*effect.score_grid.values()):
        pt = dict(zip(effect.score_grid, map(float, vals)))
        if pt not in pts:
            pts.append(pt)
    return pts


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


def score_step_start(base_start: dict, effect, step: dict, nuisance: dict | None = None) -> dict:
    """``base_start`` with the effect's parameters at the score test's linear prediction from
    their null values, clipped into the bounds (no closer than 0.1 % of the range to a bound);
    a nuisance parameter of the score test (not in ``step``) at the value its sup-score chose
    (``nuisance``, for an effect with a ``score_grid``), else at its registry default. Nothing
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
            start[pn] = float((nuisance or {}).get(pn, p.default))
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
    """One candidate's refit (runs in a worker process)."""
    from ..fit.identify import run_start

    # rest: the method ("ipopt", default, or a peer for a start at the optimum), then options
    ps, start, *rest = payload
    m = rest[0] if rest else "ipopt"
    rec = run_start(ps, index, start, m, {"threads": shared.get("threads", 1), "max_nfev": shared.get("max_nfev", 100),
                                          **(rest[1] if len(rest) > 1 else {})})
    rec["label"] = shared["labels"][index]
    return rec


def _prediction(name, params, conds, base_params, fitted, cycles, per_cycle=False):
    """What candidate ``name`` (or "base") with ``params`` predicts of ``conds``: per condition,
    {LS, TS: (records, samples)} — one record, the cycle average, or with ``per_cycle`` the
    conditions' cycles, each (zero-mean over them all, as compared)."""
    from ..metrics import cycle_rows

    e = EFFECTS.get(name)
    eff = (name,) if e else ()
    bp = base_params.replace(**e.null()) if e else base_params
    prob = _problem(conds, bp, tuple(fitted) + (e.param_names if e else ()), eff, cycles)
    out = []
    for s, c in zip(prob.simulate(params), conds):
        if per_cycle:
            cyc = {k: cycle_rows(getattr(s, k), c.stimulus.n, s.cycles, c.cycles["indices"]) for k in ("LS", "TS")}
            out.append({k: v - v.mean() for k, v in cyc.items()})
        else:
            out.append({k: v[None, :] for k, v in s.average(prob.skip).items()})
    return out


def _spread(pred_a, pred_b, conds, sigma2_rel) -> float:
    """Sampling spread (SD) of the difference of two models' held-out errors on ``conds``:
    the data's noise enters both errors only through the difference of the two predictions
    (``_prediction``'s: K records of a condition), Var(E_a − E_b) ≈ 4 Σ (ŷ_a − ŷ_b)² σ²/(K²‖ȳ‖⁴)
    (σ² the noise variance per sample of one record — the average, from the A/B cycle split,
    or one cycle, the white level — ``sigma2_rel`` relative to the signal's power)."""
    var = 0.0
    for a1, a2, c in zip(pred_a, pred_b, conds):
        for k in ("LS", "TS"):
            nrm2 = float(np.sum(c.measured[k] ** 2))
            s2 = sigma2_rel[(c.name, k)] * nrm2 / len(c.measured[k])  # noise variance per sample
            K = a1[k].shape[0]
            var += 4 * float(np.sum((a1[k] - a2[k]) ** 2)) * s2 / (K * K * nrm2 ** 2)
    return float(np.sqrt(var))


#: directions of a fit's parameters whose singular value (columns scaled to unit norm) is below
#: this fraction of the largest are left out of a held-out error's spread: the identifiability
#: report's weak directions, where a linearization is not to be trusted (zoo case 8, a vestibular
#: dead zone: the base's spread with them 1.64 on a held-out error of 0.0225, without 1.5e-4)
SPREAD_RCOND = WEAK_RATIO


def _spread_rows(prob_fit, params, prob_pred, sigma2_rel) -> tuple:
    """(u, v): to first order, the change of a model's error on ``prob_pred``'s data (a condition
    it was not fitted to) that the noise ε in its fit on ``prob_fit``'s data makes is uᵀε, v the
    variance of ε per residual row. Linearized, δE ≈ 2 r_Pᵀ J_P δθ, δθ = (JᵀJ)⁺ Jᵀ ε from the fit's
    residual Jacobian J (columns scaled to unit norm, its weak directions left out), so
    u = J (JᵀJ)⁺ 2 J_Pᵀ r_P; v: a white noise per row (``sigma2_rel`` per condition and signal,
    relative to the signal's power, spread over that signal's rows — the fit's own residual would
    count a misfit as noise). Two models fitted to the same data see the same ε: the spread of
    their errors' difference is √(Σ v (u₁ − u₂)²) (``_estimate_spread``'s ``other``)."""
    from ..fit.identifiability import output_sensitivity

    r, J = output_sensitivity(prob_fit, params)
    rows = len(r) // (2 * len(prob_fit.conditions))  # per condition: LS then TS, each K cycles (1: the average)
    v = np.concatenate([np.full(rows, sigma2_rel[(c.name, k)] * prob_fit.weights[k] ** 2 / rows)
                        for c in prob_fit.conditions for k in ("LS", "TS")])
    if len(v) != len(r):
        raise ValueError(f"spread: {len(r)} residual rows do not split into {2 * len(prob_fit.conditions)} signals")
    rP, JP = output_sensitivity(prob_pred, params)
    scale = np.linalg.norm(J, axis=0)
    scale = np.where(scale > 0, scale, 1.0)
    Js = J / scale
    _, sv, Vt = np.linalg.svd(Js, full_matrices=False)
    keep = sv > SPREAD_RCOND * sv[0]
    Ainv = (Vt[keep].T / sv[keep] ** 2) @ Vt[keep]
    return Js @ (Ainv @ (2 * JP.T @ rP / scale)), v


def _estimate_spread(prob_fit, params, prob_pred, sigma2_rel, other=None) -> float:
    """Sampling spread (SD) of a model's error on ``prob_pred``'s data (a condition it was not
    fitted to) that comes from the noise in its fit on ``prob_fit``'s data, at the fit's
    ``params`` (``_spread_rows``; equal to √(gᵀ Cov δθ g) with the sandwich covariance
    (JᵀJ)⁺ JᵀVJ (JᵀJ)⁺). With ``other`` — (u, v) of a second model fitted to the same data — the
    spread of the difference of the two errors: both fits see the same noise, so their changes
    are correlated (on the Monte Carlo of ``problems/heldout_spread_mc.py``, 0.7–0.97 for a
    wrong candidate and the base; adding the two variances overstated that spread up to 3×).
    A model whose prediction depends on parameters the fitted conditions leave loose (a limit
    cycle's phase on weakly determined gains) has a wide spread: its held-out error then says
    little either way."""
    return _spread_of(_spread_rows(prob_fit, params, prob_pred, sigma2_rel), other)


def _spread_of(rows, other=None) -> float:
    """The spread √(Σ v u²) of a model's (u, v) (``_spread_rows``), or with ``other`` — (u, v) of a
    second model fitted to the same data — of the difference of their errors, √(Σ v (u − u₂)²)."""
    u, v = rows
    if other is not None:
        if len(other[0]) != len(u):
            raise ValueError(f"spread: {len(u)} and {len(other[0])} residual rows: not the same data")
        u = u - other[0]
    return float(np.sqrt(float(np.sum(v * u ** 2))))


def _white_noise(condsA, f_noise: float | None = None) -> dict:
    """{(condition, signal): the variance of a white measurement noise in one cycle relative to
    the signal's power} — the expected per-cycle error of a perfect model (the floor of a fit
    cycle by cycle): the level of the cycles' power above ``f_noise`` Hz (``WHITE_ABOVE_HZ``,
    where sway has next to none; as ``residuals.cycle_variation`` takes it): in each 5-Hz band
    from there to the Nyquist frequency the median periodogram line over ln 2 (a white line is
    exponentially distributed), the lowest band's. A limit cycle's sharp turns leave power up
    there that falls with frequency (on the zoo's case 0, at its truth, the data's mean level
    above 10 Hz is 2.3× the noise's, the top band's median 1.3–2×): the estimate is high by
    that, never low by a harmonic."""
    from ..fit.identifiability import WHITE_ABOVE_HZ

    out = {}
    for c in condsA:
        n = c.stimulus.n
        f = np.fft.rfftfreq(n, c.stimulus.dt)
        f0 = min(f_noise or WHITE_ABOVE_HZ, 0.5 * f[-1])
        bands = [(f >= lo) & (f < lo + 5.0) for lo in np.arange(f0, max(f[-1], f0 + 1e-9), 5.0)]
        bands = [b for b in bands if b.sum() >= 4] or [f >= f0]
        for k in ("LS", "TS"):
            y = np.asarray(c.cycles[k], float)
            P = np.abs(np.fft.rfft(y - y.mean(axis=1, keepdims=True), axis=1)) ** 2 / n  # σ² per line if white
            s2 = min(float(np.median(P[:, b])) for b in bands) / np.log(2)
            out[(c.name, k)] = s2 * n / float(np.sum(c.measured[k] ** 2) + 1e-300)
    return out


def _describe_augmentation(name: str, params: dict) -> dict:
    """The fitted augmentation in words and as a curve."""
    e = EFFECTS[name]
    entry = e.augmentation
    if name.startswith("aug_cross"):
        return _describe_cross(entry, params)
    stage, sig, X, words = ENTRY_POINTS[entry]
    if name.startswith("aug_threshold"):
        T = params[f"t_{entry}"]
        shape = (f"dead zone: signals within ±{T:.3g} pass as zero, larger ones reduced by {T:.3g} "
                 f"(a threshold, {100 * T / X:.2g} % of the entry's typical size {X:g})")
        from ..model.effects import threshold_shape

        x = np.linspace(-2.5 * max(T, 0.1 * X), 2.5 * max(T, 0.1 * X), 101)
        curve = {"x": x, "y": threshold_shape(x, T, X), "kind": "static"}
    elif name.startswith("aug_static"):
        c = params[f"c3_{entry}"]
        if c > 0:
            x10 = X * np.sqrt((1 / 0.81 - 1) / c)
            shape = f"gain falls with the signal's size: 10 % lower at |x| ≈ {x10:.3g}, saturation-like"
        else:
            x10 = X * np.sqrt((1.21 - 1) / max(-c, 1e-12))
            shape = f"gain grows with the signal's size: 10 % higher at |x| ≈ {x10:.3g} (a stiffening or dead-zone-like shape)"
        from ..model.effects import odd_shape

        x = np.linspace(-2.5 * X, 2.5 * X, 101)
        curve = {"x": x, "y": odd_shape(x, float(c), X), "kind": "static"}
    else:
        g, tau = params[f"g_{entry}"], params[f"tau_{entry}"]
        shape = (f"{'lags' if g > 0 else 'leads'}: {abs(g):.2g} of the signal passes a first-order lag of τ = {tau:.3g} s "
                 f"(corner {1 / (2 * np.pi * tau):.2g} Hz)")
        f = np.logspace(-2, np.log10(3), 60)
        H = 1 + g * (1 / (1 + 2j * np.pi * f * tau) - 1)
        curve = {"f": f, "gain": np.abs(H), "phase_deg": np.degrees(np.angle(H)), "kind": "dynamic"}
    return {"entry_point": entry, "where": words, "stage": stage, "signal": sig, "shape": shape, "curve": curve}


def _describe_cross(entry: str, params: dict) -> dict:
    """A cross-joint augmentation in words and as a line: the added term against the other
    joint's signal that drives it."""
    from ..model.effects import COUPLING_ENTRY, CROSS_PARTNER

    g = params[f"x_{entry}"]
    if entry == COUPLING_ENTRY:
        stage, sig, X = "passive", "T_pas", ENTRY_POINTS["ankle_passive"][2]
        shape = (f"coupling: each joint's passive torque also depends on the other joint's angle, "
                 f"off-diagonal stiffness {g:.2g} × √(K_pas,a K_pas,h) ({'opposing' if g > 0 else 'aiding'} "
                 f"the other joint's deflection)")
        xl, yl = "other joint's angle (rad)", "added passive torque per unit stiffness (rad)"
        slope = -g
    else:
        stage, sig, X, words = ENTRY_POINTS[entry]
        o_stage, o_sig, Xo, owords = ENTRY_POINTS[CROSS_PARTNER[entry]]
        if stage == "passive":
            shape = (f"coupling: the {'hip' if sig == 'lf' else 'ankle'} angle drives the joint's passive stiffness "
                     f"with {g:.2g} of the weight of the joint's own angle")
            xl, yl, slope = "other joint's angle (rad)", "added passive torque per unit stiffness (rad)", -g
        else:
            shape = f"coupling: {g * X / Xo:.2g} × the {owords} is added to it"
            xl, yl, slope = f"{o_sig} (other joint)", f"added to {sig}", g * X / Xo
        X = Xo
    x = np.linspace(-2.5 * X, 2.5 * X, 51)
    return {"entry_point": entry, "where": entry_words(entry), "stage": stage, "signal": sig, "shape": shape,
            "curve": {"x": x, "y": slope * x, "kind": "cross", "x_label": xl, "y_label": yl}}


#: a fitted effect parameter within this fraction of its range of a bound that is not its null
#: value is "on its bound"
ON_BOUND = 1e-4


def on_bound(effect, params: dict) -> list:
    """The parameters of ``effect`` that ``params`` put on a bound of their range other than the
    null value. A library effect the fit pushes to the edge of its plausible range is not the
    mechanism at the value it was fitted at: it is standing in for something the library lacks
    (e.g. positive torque feedback with τ_tf at its 0.5-s floor standing in for an extra
    proprioceptive delay); such a candidate is not claimed."""
    out = []
    for p in effect.params:
        v, tol = params.get(p.name), ON_BOUND * (p.upper - p.lower)
        if v is None:
            continue
        for b in (p.lower, p.upper):
            if abs(v - b) <= tol and not (p.default is not None and abs(p.default - b) <= tol):
                out.append(p.name)
    return out


def heldout_gain(before: float, after: float) -> float:
    """Relative reduction of a held-out error, (before − after) / before. A model that falls
    (error ∞) where the base also falls gains nothing; one that stays up where the base falls
    gains 1 (the fall removed); a zero error before leaves nothing to gain."""
    if not np.isfinite(before):
        return 1.0 if np.isfinite(after) else 0.0
    if not before > 0:
        return 0.0
    return float((before - after) / before) if np.isfinite(after) else -np.inf


class _OutOfTime(Exception):
    """A round's fits did not all start before the discovery's deadline (``max_time``)."""


def check_conditions(trials) -> None:
    """Discovery holds one condition out to test each candidate on data it was not fitted to —
    what stops a wrong effect that merely compensates (issue 13) — so it needs two or more."""
    if len(trials) < 2:
        raise InputError(f"{trials[0].path}: discover needs trials of at least two conditions (one is held out to "
                         f"test each candidate on data it was not fitted to); got one ({trials[0].condition})")


def check_choices(fitted=None, effects=None) -> tuple[tuple, tuple]:
    """discover's ``fitted`` (default the 22 of Table AI) and ``effects`` (the candidates,
    default the library) checked, with one-line errors: registry names, no effect parameter
    among the base's fitted ones, candidates that are effects of the model (not the aug_*
    augmentations, which are tried by themselves)."""
    from ..model.effects import check_effect_name
    from ..model.parameters import FITTED as FITTED_ALL
    from ..model.parameters import REGISTRY, check_fitted

    fitted = check_fitted(fitted, "discover: fitted", default=FITTED_ALL)
    for n in fitted:
        if REGISTRY[n].effect:
            raise InputError(f"discover: fitted: {n!r} is a parameter of the effect {REGISTRY[n].effect}; the base "
                             "model is fitted without effects (name the effect among the candidates)")
    if effects is None:
        return fitted, tuple(LIBRARY)
    if isinstance(effects, str):
        effects = (effects,)
    lib = tuple(check_effect_name(e, "discover: candidates") for e in effects)
    if not lib:
        raise InputError("discover: candidates is empty (leave it out for the library)")
    aug = [e for e in lib if e in AUGMENTATIONS]
    if aug:
        raise InputError(f"discover: candidates: {aug[0]!r} is an augmentation; they are tried by themselves when no "
                         "candidate explains the residual")
    return fitted, lib


def discover(trials, starts: int = 1, seed: int = 0, n_refit: int = 3, effects=None, augment: bool = True,
             n_augment: int = 2, run_dir=None, resume=False, progress=False, workers=None, base_start=None,
             dt: float = 0.01, fitted=None, base=None, executor="local", scheduler=None, final_refit: bool = True,
             max_time: float | None = None) -> dict:
    """Run the procedure of the module docstring on trials (trial objects or their files);
    returns the result dict.

    ``fitted``: the base parameters fitted (default the 22 of Table AI); ``base``: the
    ParameterSet of every other value (default the start preset with the trials' body);
    ``effects``: the library candidates (default the library); ``augment``: try the generic
    augmentations when no library effect is selected; ``final_refit``: refit the chosen model
    on every cycle of every condition for the reported values (``final``; the choice itself
    uses the splits only).

    ``max_time``: a time budget (s) for the run. Checked between fits: no fit starts after it
    (the base fit always runs, from its first start at least; a fit begun runs to its end), and
    what was not evaluated is named in ``budget`` and in the verdict, which is then undecided
    where the missing fits would have decided. Nothing is lost: resumed from its run directory (``run_dir``,
    ``resume=True``), the run keeps the finished fits and goes on.
    """
    from ..fit.identify import fit
    from ..fit.runner import run_tasks
    from ..model.parameters import ParameterSet
    from .oscillation import diagnose as diagnose_oscillation
    from .oscillation import sentence as oscillation_sentence
    from .oscillation import sustained_line
    from .residuals import attribute, cycle_variation, periodicity_caveat, residual_analysis, stimulus_lines

    trials = list(trials)
    if not trials:
        raise InputError("discover: no trials given")
    FITTED, lib = check_choices(fitted, effects)
    if isinstance(starts, bool) or not isinstance(starts, int) or starts < 1:
        raise InputError(f"discover: starts must be a positive integer, got {starts!r}")
    deadline = deadline_after(max_time, "discover")
    if all(isinstance(t, (str, os.PathLike)) for t in trials):
        trials = read_trials(trials)
    t_start = time.perf_counter()
    timing = {}  # wall time of each stage, s
    not_run = []  # what the time budget left unevaluated (words)

    def lap(stage, t0):  # a stage run twice (the final estimate of a fallback) counts both
        timing[stage] = round(timing.get(stage, 0.0) + time.perf_counter() - t0, 2)
        return time.perf_counter()
    for tr in trials:
        if tr.cycles < 8:
            raise InputError(f"{tr.path}: discovery needs at least 8 cycles (fit on 2, 4, 6, 8; test on 3, 5, 7), "
                             f"the trial has {tr.cycles}")
    check_conditions(trials)
    cyc = min(tr.cycles for tr in trials)
    cA, cB = cycle_split(cyc)  # (a trial with more cycles than another: its surplus in the final fit only)
    periodicity = cycle_variation(trials)
    # a self-sustained oscillation in the cycles: every fit and error cycle by cycle (the averages
    # cannot follow its phase; docs/model.md, "Fitting the cycles themselves")
    pc = sustained_line(trials, periodicity) is not None
    condsA = _conditions(trials, dt, cA)
    condsB = _conditions(trials, dt, cB)
    # (cycle by cycle, a trial's cycles beyond the shortest trial's have no simulated cycle to meet)
    condsAll = _conditions(trials, dt, tuple(range(1, cyc)) if pc else None)
    start_set = base if base is not None else ParameterSet.from_preset("start", trials_body(trials))
    # the held-out condition: the largest support-surface tilt
    amp = [float(np.max(np.abs(c.stimulus.channels.get("FS", np.zeros(1))))) for c in condsAll]
    ic = int(np.argmax(amp))  # two or more conditions (check_conditions)
    keepC = [i for i in range(len(condsAll)) if i != ic]
    t = time.perf_counter()
    # 2. base fit on A
    probA = _problem(condsA, start_set, FITTED, (), cyc, pc)
    pts = [base_start] if base_start else None
    base_starts = None  # cycle by cycle: the base fit's starts, (whence, error on A) each
    if pc:
        # cycle by cycle a limit cycle's phase is a needle: from the start set the fit can stall far
        # from the data (zoo seed 1 case 1, seed 2 case 2: VAF below 5 %). The averages' fit is blind
        # to the phase and gets the stimulus response; every end of it (from the start set's own
        # values, without a given base start, and from the random starts: which end finds the phase
        # is luck, not the averages' error — round 2's case 2) is a start of the per-cycle fit, and
        # the lowest error on A wins (docs/model.md, "Fitting the cycles themselves")
        pts = list(pts or probA.starts(starts, seed))
        ends = probA.averages_ends("ipopt", pts, own=not base_start, starts=starts, seed=seed, workers=workers,
                                   run_dir=(Path(run_dir) / "base_averages") if run_dir else None, resume=resume,
                                   progress=progress, executor=executor, scheduler=scheduler, deadline=deadline)
        if _past(deadline) and len(ends) < len(pts) + (not base_start):
            not_run.append("some starts of the averages' fit that begins the base fit")
        whence = ["the start set"] * len(pts)
        for own, r in ends:
            pts.append({k: float(r["params"][k]) for k in FITTED})
            whence.append("the averages' fit from the start set's own values" if own
                          else "the averages' fit from a start of the start set")
    pts = pts or probA.starts(starts, seed)
    base_kw = dict(seed=seed, workers=workers, run_dir=(Path(run_dir) / "base") if run_dir else None, resume=resume,
                   progress=progress, executor=executor, scheduler=scheduler)
    base_fit = fit(probA, "ipopt", start_points=pts, deadline=deadline, **base_kw)
    if len(base_fit.get("not_run") or []) == len(pts):  # the budget ran out before it began: it runs, from one start
        base_fit = fit(probA, "ipopt", start_points=pts[:1], **base_kw)
        base_fit["not_run"] = list(range(1, len(pts)))
    if base_fit.get("not_run"):
        not_run.append(f"{len(base_fit['not_run'])} of the base fit's {len(pts)} starts (it always runs, from one "
                       "start at least)")
    if not base_fit.get("params"):
        raise InputError(f"discovery: the base fit failed ({base_fit['message']})")
    if pc:  # the lowest error on A, converged or not: the base error is every candidate's reference
        ends = [r for r in base_fit["starts"] if r.get("params") and r.get("objective") is not None]
        best = min(ends, key=lambda r: r["objective"])
        base_fit.update(params=best["params"], objective=best["objective"], status=best.get("status"),
                        success=bool(best.get("success")))
        base_starts = [{"start": whence[r["index"]], "objective": r.get("objective"), "status": r.get("status"),
                        "chosen": r is best} for r in base_fit["starts"]]
    base_params = probA.params(base_fit["params"])
    probAll = _problem(condsAll, start_set, FITTED, (), cyc, pc)
    e0, v0, fit_before = _ssr_against(probAll, base_fit["params"], condsAll, True)
    before = {"objective": e0, "vaf": v0}
    ssrA0 = _ssr_against(probA, base_fit["params"], condsA)[0]
    ssrB0 = _ssr_against(probA, base_fit["params"], condsB)[0]
    # noise variance per signal (relative to its power) from the A/B split: for spreads, and the floor
    # (cycle by cycle: the white measurement noise of one cycle, the same floor for any cycles)
    sigma2_rel = _white_noise(condsA) if pc else _relative_noise(condsA, condsB, len(cA), len(cB))
    floor = float(sum(sigma2_rel.values()))
    floor_all = floor if pc else floor * len(cA) / (len(cA) + len(cB))
    resid = residual_analysis(probAll, base_fit["params"])
    t = lap("base_fit", t)
    lib = list(lib)
    # a self-sustained oscillation in the cycles: which library effect makes the loop oscillate so
    oscillation = diagnose_oscillation(trials, condsAll, base_params, lib, periodicity, dt)
    if oscillation is not None:
        t = lap("oscillation", t)
    # 4. score tests: the library and the augmentations, one sensitivity pass
    cands = lib + (list(AUGMENTATIONS) if augment else [])
    ranking, r_base = score_candidates(condsA, base_params, FITTED, cands, cyc, pc)
    corr = {d["effect"]: d.pop("_correction") for d in ranking}
    N = sum(2 * c.stimulus.n * (len(c.cycles["indices"]) if pc else 1) for c in condsA)  # residuals compared
    # fitted cycle by cycle, the library effects that make the fitted base's loop oscillate near the
    # data's line are refitted too, whatever their score (a score at the null sees a stable loop: no
    # small lag makes a limit cycle), each from just past its onset (``oscillation_start``) with the
    # base at its fit; where the fitted base makes the line by itself (bent toward it: nothing is
    # consistent there), those that make the start set's loop oscillate near it, from the start set
    osc_starts, osc_from = {}, {}  # name -> the refit's start (every fitted value); -> whose base
    if pc and oscillation is not None:
        at_fit = {k: base_fit["params"][k] for k in FITTED}
        for n in oscillation["consistent"]:
            v = oscillation_start(oscillation, n) if n in lib else None
            if v is not None:
                osc_starts[n], osc_from[n] = {**at_fit, **v}, "the fitted base"
        osc0 = diagnose_oscillation(trials, condsAll, start_set, lib, periodicity, dt)
        at_set = {k: start_set[k] for k in FITTED}
        for n in (osc0 or {}).get("consistent", []):
            v = oscillation_start(osc0, n) if n in lib and n not in osc_starts else None
            if v is not None:
                osc_starts[n], osc_from[n] = {**at_set, **v}, "the start set"
        oscillation["refits"] = {n: {"base": osc_from[n], "start": {pn: osc_starts[n][pn] for pn in EFFECTS[n].param_names}}
                                 for n in osc_starts}
    t = lap("score_tests", t)

    # the base refitted without the held-out condition and its error there: once per discovery
    # (shared by the library and the augmentation rounds)
    base_C = {}

    def refit_round(names, seeds=None, tag=""):
        """Refit the candidates ``names`` on A (all conditions), and the base on A without the
        held-out condition; judge each on A (BIC) and B; refit the ones that pass those two on
        A without the held-out condition and judge them on it. (A candidate that fails on A or
        B fails whatever C says, so its refit without C is not run — the same choice, at 3 to 5
        fits instead of 7 for three candidates.) ``seeds``: {name: a start (every fitted value)}
        of a continuation over conditions — the candidate is fitted on A without the held-out
        condition from there first, and on A from that end (fewer conditions, fewer phases to
        meet: round 6's case 1), its refit without C then from its A end; ``tag``: its journals'
        prefix."""
        probs, fits = {}, {}
        seeds = seeds or {}

        def delta_bic(ssr, e):
            return N * np.log(max(ssr, 1e-300) / max(ssrA0, 1e-300)) + len(e.param_names) * np.log(N)

        restarted = set()  # the candidates whose restart from the start set won on A

        def task(name, tag):
            e = EFFECTS[name]
            conds = condsA if tag == "A" else [condsA[i] for i in keepC]  # A-C, A-C seed: without C
            prob = _problem(conds, base_params.replace(**e.null()), FITTED + e.param_names, (name,), cyc, pc)
            probs[(name, tag)] = prob
            if tag == "A" and name in seeds:  # the continuation's second stage, from its first's end
                first = fits.get((name, "A-C seed")) or {}
                return prob.to_spec(), dict(first.get("params") or seeds[name]), "ipopt", NEAR_START
            if tag == "A-C seed":
                return prob.to_spec(), seeds[name], "ipopt", NEAR_START
            if tag == "A-C" and (name in restarted or name in seeds or osc_from.get(name) == "the start set"):
                # its refit on A began from afar (the start set) and reached its basin: the refit
                # without C starts at that end, as the base's does at the base fit — a second start
                # from afar on less data is a second gamble (zoo case 20: from the start set it ended
                # 30 000× above its refit on A)
                return prob.to_spec(), dict(fits[(name, "A")]["params"]), "ipopt", NEAR_START
            if name in osc_starts and not any(x["effect"] == name and x["p_value"] < 0.05 for x in ranking):
                # (a start from the start set is a start from afar: the package's polish tolerance)
                return prob.to_spec(), osc_starts[name], "ipopt", NEAR_START if osc_from[name] == "the fitted base" else {}
            d = next(x for x in ranking if x["effect"] == name)
            start = score_step_start({k: base_fit["params"][k] for k in FITTED}, e, d["step"], d.get("nuisance"))
            return prob.to_spec(), _backtrack(prob, start, e, d["step"]), "ipopt", NEAR_START

        def run(labels, specs, journal):
            if not labels:
                return
            nw = workers or min(2, len(specs))
            # a lone refit (often the one without C), workers not set: it gets the core the idle worker
            # would leave (threads over the shooting intervals)
            thr = 2 if workers is None and nw == 1 and executor == "local" and (os.cpu_count() or 1) >= 2 else 1
            recs = run_tasks(_refit_task, {"labels": labels, "threads": thr}, list(enumerate(specs)),
                             workers=nw, run_dir=run_dir, resume=resume,
                             progress=progress, label="candidate refits", journal=journal, executor=executor,
                             scheduler=scheduler, identity=labels, deadline=deadline)
            fits.update({labels[r["index"]]: r for r in recs})
            if any(lab not in fits for lab in labels):  # the budget ran out before they all started
                raise _OutOfTime

        if seeds:
            pre = [(name, "A-C seed") for name in names if name in seeds]
            run(pre, [task(name, "A-C seed") for name, _ in pre], f"refits_{tag}{names[0]}_seed.jsonl")
        labels = [(name, "A") for name in names]
        specs = [task(name, "A") for name in names]
        first = not base_C
        if first:
            pb = _problem([condsA[i] for i in keepC], start_set, FITTED, (), cyc, pc)
            labels.append(("base", "A-C"))
            specs.append((pb.to_spec(), {k: base_fit["params"][k] for k in FITTED}, "ipopt", NEAR_START))
        run(labels, specs, f"refits_{tag}{names[0]}.jsonl")
        if first:
            rb = fits.get(("base", "A-C"))
            pC = rb["params"] if rb and rb.get("params") else {k: base_fit["params"][k] for k in FITTED}
            probC = _problem([condsAll[ic]], start_set, FITTED, (), cyc, pc)
            try:
                base_C["ssr"] = _ssr_against(probC, pC, [condsAll[ic]])[0]
            except FallError:  # the base fitted without it predicts a fall there: its error is unbounded
                base_C["ssr"] = np.inf
            base_C.update(params=pC, problem=pb, pred_problem=probC)
        ssrC0 = base_C.get("ssr")

        def condition_spread(name, prob_fit, prob_pred, params, ssrC):
            """The sampling spread of the candidate's held-out condition error less the base's:
            the noise in the two fits without C (one noise: they fit the same data, so the
            difference of their changes, ``_estimate_spread`` with ``other``), and the held-out
            condition's own noise through the two predictions' difference (``_spread``; other
            data, so the variances add); ∞ where either falls there (a fall is no noise)."""
            if not (np.isfinite(ssrC) and np.isfinite(ssrC0)):
                return np.inf
            # the held-out condition's noise: all its cycles (an average of more cycles than A's)
            s2C = {k: v * (1.0 if pc else len(cA) / (len(cA) + len(cB))) for k, v in sigma2_rel.items()}
            try:
                if "rows" not in base_C:  # the base's part and prediction: once per discovery
                    base_C["pred"] = _prediction("base", base_C["params"], [condsAll[ic]], base_params, FITTED, cyc, pc)
                    base_C["rows"] = _spread_rows(base_C["problem"], base_C["params"], base_C["pred_problem"],
                                                  sigma2_rel)
                pred = _prediction(name, params, [condsAll[ic]], base_params, FITTED, cyc, pc)
                sd_noise = _spread(pred, base_C["pred"], [condsAll[ic]], s2C)
                # the two fits' part: both are fitted to the same conditions' data, one noise
                sd = _estimate_spread(prob_fit, params, prob_pred, sigma2_rel, other=base_C["rows"])
            except (FallError, ValueError, np.linalg.LinAlgError):  # no spread: the condition's gain decides
                return np.inf
            # every part grows with the noise's SD; the noise no higher than the lowest error a fitted
            # model reached (``floor_r``: cycle by cycle the white level is raised by a limit cycle's
            # sharp turns — 13× on round 2's case 2)
            scale = min(1.0, floor_r / floor) if floor > 0 else 1.0
            return float(np.sqrt(scale * (sd ** 2 + sd_noise ** 2)))

        out, fitted_A = [], []  # every candidate; those whose refit on A gave parameters (judged on A and B)
        retry = []  # (name, candidate, params, error on A) of the refits run again from the start set
        for name in names:
            e = EFFECTS[name]
            rec = fits.get((name, "A")) or {}
            c = {"effect": name, "library": e.library, "augmentation": e.augmentation, "success": bool(rec.get("success")),
                 "status": rec.get("status"), "converged": rec.get("converged"), "reason": rec.get("reason")}
            out.append(c)
            if not rec.get("params"):
                continue
            probE = probs[(name, "A")]
            params = rec["params"]
            ssrA = _ssr_against(probE, params, condsA)[0]
            if ssrA > ssrA0:  # nested: a refit worse than the base ended in a poorer local minimum
                params = {**base_fit["params"], **e.null()}
                ssrA = ssrA0
                c["note"] = "refit ended above the base error; the effect is kept at its null value"
            if delta_bic(ssrA, e) < -BIC_MARGIN and ssrA > RETRY_FLOOR * floor:
                retry.append((name, c, params, ssrA))
            c["params"], c["all_params"], c["ssr_fit"] = {pn: params[pn] for pn in e.param_names}, params, ssrA
            fitted_A.append(c)
        # a refit that explains something but stays far above the floor: again from the start set
        # (only while no candidate of the round has reached the floor: then the data are explained
        # and the choice among the candidates is the held-out tests')
        if any(c["ssr_fit"] <= RETRY_FLOOR * floor for c in fitted_A):
            retry = []
        if retry:
            labelsR = [(name, "A restart") for name, *_ in retry]
            startsR = [_from_start_set(start_set, FITTED, EFFECTS[name], p) for name, _, p, _ in retry]
            run(labelsR, [(probs[(name, "A")].to_spec(), s0) for (name, *_), s0 in zip(retry, startsR)],
                f"refits_{tag}{names[0]}_restart.jsonl")
            for name, c, _, ssr1 in retry:
                e, rr = EFFECTS[name], fits.get((name, "A restart")) or {}
                info = {"start": "the start set with the effect at the first refit's values", "objective": None,
                        "won": False}
                c["restart"] = info
                if not rr.get("params"):
                    info["reason"] = rr.get("reason") or "the restart failed"
                    continue
                probE = probs[(name, "A")]
                ssr2 = _ssr_against(probE, rr["params"], condsA)[0]
                try:  # the restart's base part alone: below the base fit, the base fit was not at its optimum
                    ssr2_null = _ssr_against(probE, {**rr["params"], **e.null()}, condsA)[0]
                except FallError:
                    ssr2_null = np.inf
                info.update(objective=float(ssr2), objective_effect_null=float(ssr2_null),
                            first_objective=float(ssr1))
                if ssr2 < ssr1 and ssr2_null >= ssrA0:
                    info["won"] = True
                    restarted.add(name)
                    fits[(name, "A")] = rr
                    c.update(status=rr.get("status"), converged=rr.get("converged"), reason=rr.get("reason"),
                             params={pn: rr["params"][pn] for pn in e.param_names}, all_params=rr["params"],
                             ssr_fit=ssr2)
                elif ssr2 < ssr1:
                    info["reason"] = "its base part alone is below the base fit: the gain is not the effect's"
        # fitted cycle by cycle the floor is the white level of one cycle, which a limit cycle's sharp
        # turns raise (docs/model.md): it cannot lie above the lowest error a fitted model reached
        floor_r = min([floor] + [c["ssr_fit"] for c in fitted_A]) if pc else floor
        for c in fitted_A:
            name, e, params, ssrA = c["effect"], EFFECTS[c["effect"]], c["all_params"], c["ssr_fit"]
            probE = probs[(name, "A")]
            ssrB = _ssr_against(probE, params, condsB)[0]
            dbic = delta_bic(ssrA, e)
            gainB = (ssrB0 - ssrB) / ssrB0 if ssrB0 > 0 else 0.0
            reducible = ssrA0 - floor_r
            explained = float(np.clip((ssrA0 - ssrA) / reducible, 0.0, 1.0)) if reducible > 0 else 0.0
            c.update(ssr_heldout=ssrB,
                     delta_bic=float(dbic), heldout_gain=float(gainB), explained_fraction=explained,
                     passes=bool(dbic < -BIC_MARGIN and gainB > HELDOUT_GAIN),
                     heldout_condition_gain=None, heldout_condition_refit=False)
        # the held-out condition, for the candidates that pass on A and B
        labelsC = [(c["effect"], "A-C") for c in fitted_A if c["passes"]]
        for c in fitted_A:  # which were refitted without the held-out condition (the report's "not run")
            c["heldout_condition_refit"] = (c["effect"], "A-C") in labelsC
        run(labelsC, [task(name, "A-C") for name, _ in labelsC], f"refits_{tag}{names[0]}_C.jsonl")
        for c in fitted_A:
            e, name, params = EFFECTS[c["effect"]], c["effect"], c["all_params"]
            probE = probs[(name, "A")]
            rec = fits.get((name, "A")) or {}
            passes = c["passes"]
            if passes:
                rc = fits.get((name, "A-C")) or {}
                if rc.get("params"):
                    probCe = _problem([condsAll[ic]], base_params.replace(**e.null()), FITTED + e.param_names, (name,), cyc, pc)
                    try:
                        ssrC = _ssr_against(probCe, rc["params"], [condsAll[ic]])[0]
                    except FallError:
                        ssrC = np.inf
                    gainC = heldout_gain(ssrC0, ssrC)
                    sdC = informative = None
                    if not gainC > HELDOUT_GAIN:
                        # a refusal only where the difference from the base is beyond twice its
                        # sampling spread; within it, no evidence either way: A and B decide (said so)
                        sdC = condition_spread(name, probs[(name, "A-C")], probCe, rc["params"], ssrC)
                        informative = not (np.isfinite(sdC) and abs(ssrC - ssrC0) < 2 * sdC)
                    c.update(ssr_heldout_condition=float(ssrC), heldout_condition_gain=float(gainC),
                             all_params_C=rc["params"],
                             heldout_condition=condsAll[ic].name, heldout_condition_spread=sdC,
                             heldout_condition_informative=informative)
                    passes = passes and (gainC > HELDOUT_GAIN or informative is False)
                else:
                    passes = False
            c["on_bound"] = on_bound(e, params)  # judged on the reported estimate, after the final fit
            c["passes"] = bool(passes)
            if not passes:  # intervals only where a candidate can be reported (a selected one gets the final's)
                c["intervals"] = None
                continue
            try:
                from ..fit.identifiability import analyze

                ident = analyze(probE, params, converged=bool(rec.get("converged")), reason=rec.get("reason") or "")
                c["intervals"] = {pn: list(ident.ci95[list(ident.names).index(pn)]) for pn in e.param_names}
            except Exception as ex:  # noqa: BLE001 - reported, never sinks the run
                c["intervals"] = {"error": str(ex)}
        return out, ssrC0

    def indistinguishable(best, others):
        """(candidate, spread) of the ``others`` whose held-out error on B is within twice its
        sampling spread of ``best``'s (they explain these data equally well)."""
        pred_best = _prediction(best["effect"], best["all_params"], condsB, base_params, FITTED, cyc, pc)
        out = []
        for c in others:
            if c is best:
                continue
            try:
                sd = _spread(pred_best, _prediction(c["effect"], c["all_params"], condsB, base_params, FITTED, cyc, pc),
                             condsB, sigma2_rel)
            except FallError:
                sd = 0.0
            if abs(c["ssr_heldout"] - best["ssr_heldout"]) < 2 * sd:
                out.append((c, sd))
        return out

    def firm(cands):
        """The candidates the held-out condition confirmed, if any passed so; else all: one it
        could not tell about is never preferred to one it confirmed (not for fewer parameters
        either, when the two are indistinguishable on the held-out cycles)."""
        return [c for c in cands if c.get("heldout_condition_informative") is not False] or list(cands)

    def condition_words(c, joiner=" and"):
        """The held-out condition's part of a verdict (after the held-out cycles', ``joiner``)."""
        if c.get("heldout_condition_gain") is None:
            return ""
        if c.get("heldout_condition_informative") is False:
            return (f"; the held-out condition cannot tell (its error {base_C['ssr']:.3g} → "
                    f"{c['ssr_heldout_condition']:.3g}, "
                    f"{100 * c['heldout_condition_gain']:+.0f} %, within twice its sampling spread "
                    f"±{c['heldout_condition_spread']:.2g}: the fitted conditions leave its prediction loose), "
                    "so the choice rests on the fitted conditions' held-out cycles")
        return f"{joiner} the held-out condition's by {100 * c['heldout_condition_gain']:.0f} %"

    # 5. refit the best library candidates (evidence at the null first)
    top = [d["effect"] for d in ranking if d["library"] and d["p_value"] < 0.05][:n_refit]
    top += [n for n in osc_starts if n not in top]
    candidates, ssrC0, library_cut = [], None, False
    try:
        if top and _past(deadline):
            raise _OutOfTime
        if top:
            candidates, ssrC0 = refit_round(top)
    except _OutOfTime:  # the round's finished fits stay in its journals, for a resumed run
        library_cut = True
        not_run.append("the refits of the library candidates (" + ", ".join(top) + ")")
    passing = [c for c in candidates if c.get("passes")]
    # 5b. a known equivalent of the best candidate that the score tests did not rank among the
    # refits (integral control at K_I 0.4 scored 18th beside torque feedback's first on a sine-sum
    # tilt, and torque feedback at G_tf 0.98 was claimed): refit it too, so that the two are
    # compared on the held-out tests and the equivalence can be said, not hidden
    if passing and not library_cut:
        best0 = min(passing, key=lambda c: c.get("ssr_heldout_condition", c["ssr_heldout"]))
        scored = {d["effect"] for d in ranking if d["library"]}
        extra = [o for q in EQUIVALENCES if best0["effect"] in q["effects"] for o in q["effects"]
                 if o != best0["effect"] and o in scored and o not in top]
        why = f"a known equivalent of {best0['effect']}"
        if extra and _past(deadline):
            not_run.append("the refit of " + ", ".join(extra) + f" ({why})")
        elif extra:
            try:
                more, ssrC0 = refit_round(extra)
            except _OutOfTime:
                more = []
                not_run.append("the refit of " + ", ".join(extra) + f" ({why})")
            for c in more:
                c["refit_because"] = why
            candidates += more
            passing = [c for c in candidates if c.get("passes")]
    t = lap("library_refits", t)
    # 6–7. choose, estimate on all the data, and check the bounds; a choice whose estimate sits on a
    # bound that is the limit where it becomes a known equivalent (G_tf → 1: integral action) is
    # that equivalent, if it passed too: it is chosen instead, with its own final estimate and check
    def choose(passing, tag=""):
        """Steps 6–7 for the candidates that ``passing`` lists: the choice among them, its final
        estimate on all the data and the bound check (with the fallback to a known equivalent);
        returns the choice's state (a dict of what the result reports). ``tag``: its final fit's
        journals' prefix."""
        nonlocal t
        pool, first_demoted = passing, None
        for _attempt in range(2):
            selected, confidence, verdict, ambiguous = None, None, "", []
            after, after_params, fit_after, best, after_effect = before, base_fit["params"], None, None, None
            if pool:
                ranked = firm(pool)
                best = min(ranked, key=lambda c: c.get("ssr_heldout_condition", c["ssr_heldout"]))
                # indistinguishable: held-out errors within twice their sampling spread of the best
                ambiguous = [{"effect": c["effect"], "ssr_heldout": c["ssr_heldout"], "spread": sd}
                             for c, sd in indistinguishable(best, ranked)]
                if ambiguous:  # prefer the fewest parameters among the indistinguishable
                    group = [best] + [c for c in ranked if c["effect"] in {a["effect"] for a in ambiguous}]
                    best = min(group, key=lambda c: (len(EFFECTS[c["effect"]].param_names), c["ssr_heldout"]))
                confidence = best["explained_fraction"]
                probE = _problem(condsAll, base_params.replace(**EFFECTS[best["effect"]].null()),
                                 FITTED + EFFECTS[best["effect"]].param_names, (best["effect"],), cyc, pc)
                e1, v1, fit_after = _ssr_against(probE, best["all_params"], condsAll, True)
                after, after_params, after_effect = {"objective": e1, "vaf": v1}, best["all_params"], best["effect"]
                if confidence >= CONFIDENT:
                    selected = best["effect"]
                    verdict = (f"{selected} explains {100 * confidence:.0f} % of the reducible error, lowers BIC by "
                               f"{-best['delta_bic']:.0f}, the held-out cycles' error by "
                               f"{100 * best['heldout_gain']:.0f} %"
                               + condition_words(best))
                else:
                    verdict = (f"best candidate {best['effect']} passes the held-out tests but explains only "
                               f"{100 * confidence:.0f} % of the reducible error: not claimed")
            equivalences = [q for q in EQUIVALENCES if best and best["effect"] in q["effects"]
                            and any(a["effect"] in q["effects"] for a in ambiguous)]
            # 7. the selected library effect's final estimate, on every cycle (2 on) of every condition: the
            # splits were for choosing; the reported values use all the data (tighter by about √(7/4) on 8 cycles)
            final = None
            if final_refit and selected is not None and _past(deadline):
                not_run.append(f"the final estimate of {selected} on every cycle (its values are the fit on the "
                               f"fitting cycles')")
            elif final_refit and selected is not None:
                final = _final_fit(condsAll, base_params, start_set, FITTED, after_effect, after_params, cyc, run_dir,
                                   resume, progress, floor_all, deadline,
                                   journal_tag=tag + ("" if first_demoted is None else f"{after_effect}_"),
                                   per_cycle=pc)
                not_run.extend(final.pop("not_run", []))
                fitted_all = final.pop("all_params", None)
                if fitted_all:
                    after_params = fitted_all
                    probE = _problem(condsAll, base_params.replace(**EFFECTS[after_effect].null()),
                                     FITTED + EFFECTS[after_effect].param_names, (after_effect,), cyc, pc)
                    e1, v1, fit_after = _ssr_against(probE, after_params, condsAll, True)
                    after = {"objective": e1, "vaf": v1}
                # a final fit that did not converge gives no intervals: then the selected fit's on A (fewer
                # cycles, so wider; at its own values), said so — but only if they contain the reported
                # estimate: an interval that excludes its own value says nothing about it (seen where the fit
                # on A was bent, −16 % and −20 % off, and the unconverged final fit moved on to within 2 %)
                chosen = best  # its record (an effect refitted twice, from the base and seeded, has two)
                names = EFFECTS[after_effect].param_names
                iv = chosen.get("intervals")
                if not intervals_given(final.get("intervals"), names) and intervals_given(iv, names):
                    est = final.get("params") or {}
                    if all(pn in est and iv[pn][0] <= est[pn] <= iv[pn][1] for pn in names):
                        final["intervals"] = iv
                        cyc_words = ", ".join(str(c + 1) for c in cA)
                        final["intervals_from"] = (f"the fit on the fitting cycles ({cyc_words}), at its values: the "
                                                   "final fit did not converge, so it gives none")
                    else:
                        final["no_intervals"] = ("the final fit did not converge, so it gives none, and the "
                                                 "intervals of the fit on the fitting cycles (at its values) do "
                                                 "not contain its estimate")
                t = lap("final_estimate", t)
            # a selected effect whose reported estimate (on all the data; without a final fit, on A) has a
            # parameter on a bound of its range other than its null is standing in for something else
            src = final if (final or {}).get("params") else best  # both carry on_bound of their params
            reported = (src or {}).get("params") or {}
            bound = ((src or {}).get("on_bound") or []) if selected is not None else []
            demoted = None
            if bound:
                demoted = {"effect": selected, "on_bound": bound, "params": dict(reported)}
                verdict = (f"{selected} would explain {100 * confidence:.0f} % of the reducible error, but its estimate"
                           + (" on all the data" if (final or {}).get("params") else "") + " puts "
                           + ", ".join(f"{pn} = {reported[pn]:.4g}" for pn in bound)
                           + " on the bound of its range: it stands in for something else; not claimed")
                selected = None
                after, after_params, fit_after, after_effect = before, base_fit["params"], None, None
            if demoted is None or first_demoted is not None:
                break
            limits = [q for q in EQUIVALENCES if demoted["effect"] in q.get("limit", {})
                      and set(demoted["on_bound"]) <= set(q["limit"][demoted["effect"]])]
            twins = {o for q in limits for o in q["effects"]} - {demoted["effect"]}
            fallback = [c for c in passing if c["effect"] in twins and not c.get("on_bound")]
            if not fallback:
                break
            first_demoted, pool = demoted, fallback[:1]
        if first_demoted is not None:
            demoted = first_demoted
            equivalences = [q for q in EQUIVALENCES if {demoted["effect"], pool[0]["effect"]} <= set(q["effects"])]
            verdict = (f"{demoted['effect']} would explain it at " + ", ".join(f"{pn} = {demoted['params'][pn]:.4g}"
                                                                              for pn in demoted["on_bound"])
                       + ", on the bound of its range — the limit where it is its known equivalent "
                       + f"{pool[0]['effect']}, "
                       + "which passed too: " + (verdict if selected is not None else verdict[0].lower() + verdict[1:]))
        return {"selected": selected, "confidence": confidence, "verdict": verdict, "ambiguous": ambiguous,
                "after": after, "after_params": after_params, "fit_after": fit_after, "best": best,
                "after_effect": after_effect, "equivalences": equivalences, "final": final, "demoted": demoted}

    def seeded_resemblance(a, augmentation, desc):
        """The library effect X the passing augmentation ``a`` resembles, refitted from its fit: a
        continuation over conditions from the augmentation's fit without the held-out condition
        (its base part, X from its score test there), judged by the same tests (``refit_round``).
        Run only where X's own refit from the base fit (if the score tests ranked it) ended above
        the augmentation's error on A: where the base fit is far from the data, its score tests
        rank poorly (round 6's case 1, torque feedback on a self-oscillating base: p = 1 at the
        base fit, while the augmentation at the ankle PD command found the limit cycle's phase on
        two conditions, its base part's estimate gains there within 6 % of the truth's). Returns
        the choice (``choose``) if X passes and is selected, else None (X stays among the
        candidates)."""
        nonlocal candidates, t
        X = augmentation["resembles"]
        if X is None or X not in lib:
            return None
        earlier = [c for c in candidates if c["effect"] == X and c.get("ssr_fit") is not None]
        if any(c["ssr_fit"] <= a["ssr_fit"] for c in earlier):
            return None
        why = (f"the augmentation at the {desc['where']} resembles it: refitted from that augmentation's fit "
               "without the held-out condition, then on every fitting condition")
        if _past(deadline):
            not_run.append(f"the refit of {X} ({why})")
            return None
        # with its known equivalents (as a library choice's are, 5b): the two are then compared
        names = [X] + [o for q in EQUIVALENCES if X in q["effects"] for o in q["effects"] if o != X and o in lib]
        src = a.get("all_params_C") or a["all_params"]
        at = base_params.replace(**{k: src[k] for k in FITTED})
        condsAC = [condsA[i] for i in keepC]
        seeds = {}
        try:
            scored = score_candidates(condsAC, at, FITTED, names, cyc, pc)[0]
        except (FallError, ValueError, np.linalg.LinAlgError):  # its base part alone falls there: no start
            return None
        for d in scored:
            e = EFFECTS[d["effect"]]
            probAC = _problem(condsAC, at.replace(**e.null()), FITTED + e.param_names, (e.name,), cyc, pc)
            start = score_step_start({k: src[k] for k in FITTED}, e, d["step"], d.get("nuisance"))
            seeds[e.name] = _backtrack(probAC, start, e, d["step"])
        try:
            more, _ = refit_round(names, seeds=seeds, tag="seeded_")
        except _OutOfTime:
            not_run.append(f"the refit of {', '.join(names)} ({why})")
            return None
        t = lap("resemblance_refits", t)
        for c in more:
            c["refit_because"] = why if c["effect"] == X else (f"a known equivalent of {X}, which the augmentation at "
                                                               f"the {desc['where']} resembles: refitted the same way")
        candidates += more
        passed = [c for c in more if c.get("passes")]
        chosen = choose(passed, tag="seeded_") if passed else None
        if chosen is None or chosen["selected"] is None:
            return None
        sel = next(c for c in more if c["effect"] == chosen["selected"])
        chosen["verdict"] += (f" ({sel['refit_because']}; at the base fit its score test ranked it "
                              f"{rank_of(sel['effect'])})")
        return chosen

    def rank_of(name):
        """``name``'s place among the library's score tests at the base fit (words)."""
        order = [d["effect"] for d in ranking if d["library"]]
        p = next((d["p_value"] for d in ranking if d["effect"] == name), None)
        return (f"{order.index(name) + 1} of {len(order)}" + (f", p {p:.2g}" if p is not None else "")
                if name in order else "nowhere")

    choice = choose(passing)
    (selected, confidence, verdict, ambiguous, after, after_params, fit_after, best, after_effect, equivalences,
     final, demoted) = (choice[k] for k in CHOICE_KEYS)

    # 8. beyond the library
    augmentation = None
    if selected is None and augment:
        top_aug = [d["effect"] for d in ranking if d["augmentation"] and d["p_value"] < 0.05][:n_augment]
        aug_cands = []
        try:
            if top_aug and (not_run or _past(deadline)):  # the budget is spent (or ran out before)
                raise _OutOfTime
            if top_aug:
                aug_cands, _ = refit_round(top_aug)
        except _OutOfTime:
            not_run.append("the refits of the augmentations beyond the library (" + ", ".join(top_aug) + ")")
        candidates += aug_cands
        aug_pass = [c for c in aug_cands if c.get("passes")]
        if aug_pass:
            aug_pass = firm(aug_pass)
            a = min(aug_pass, key=lambda c: c.get("ssr_heldout_condition", c["ssr_heldout"]))
            desc = _describe_augmentation(a["effect"], a["params"])
            # other entry points that explain the data as well (within twice the sampling spread)
            alternatives = [{"effect": c["effect"], "entry_point": c["augmentation"], "ssr_heldout": c["ssr_heldout"],
                             "spread": sd} for c, sd in indistinguishable(a, aug_pass)]
            # which library effect's predicted correction this augmentation's resembles
            ca_ = corr[a["effect"]]
            sims = {lname: float(abs(ca_ @ corr[lname]) / (np.linalg.norm(ca_) * np.linalg.norm(corr[lname]) + 1e-300))
                    for lname in lib if lname in corr}
            near = max(sims, key=sims.get) if sims else None
            band = _band_of(ca_, condsA, attribute, stimulus_lines)
            probE = _problem(condsAll, base_params.replace(**EFFECTS[a["effect"]].null()),
                             FITTED + EFFECTS[a["effect"]].param_names, (a["effect"],), cyc, pc)
            e1, v1, fit_after = _ssr_against(probE, a["all_params"], condsAll, True)
            after, after_params, after_effect = {"objective": e1, "vaf": v1}, a["all_params"], a["effect"]
            augmentation = {**desc, "effect": a["effect"], "params": a["params"], "band": band,
                            "heldout_error_before": ssrB0, "heldout_error_after": a["ssr_heldout"],
                            "heldout_condition_error_before": ssrC0,
                            "heldout_condition_error_after": a.get("ssr_heldout_condition"),
                            "heldout_condition_informative": a.get("heldout_condition_informative"),
                            "explained_fraction": a["explained_fraction"],
                            "resembles": near if near and sims[near] > 0.8 else None,
                            "similarity": sims, "indistinguishable": alternatives}
            verdict = ((verdict + "; ") if verdict else "") + (
                f"no library effect explains the residual; an augmentation at the {desc['where']} does: "
                f"{desc['shape']}; held-out error {ssrB0:.3g} → {a['ssr_heldout']:.3g}"
                + condition_words(a, joiner=",")
                + (f", resembling {near}" if augmentation["resembles"] else "")
                + (" (indistinguishable on these data from the same shape at: "
                   + ", ".join(entry_words(x["entry_point"]) for x in alternatives) + ")" if alternatives else ""))
            # 8b. the library effect whose correction the augmentation's resembles, refitted from the
            # augmentation's fit where its own refit (if the score ranked it) did not get as close
            chosen = seeded_resemblance(a, augmentation, desc)
            if chosen is not None:
                (selected, confidence, verdict, ambiguous, after, after_params, fit_after, best, after_effect,
                 equivalences, final, demoted) = (chosen[k] for k in CHOICE_KEYS)
                augmentation = None
        t = lap("augmentation_refits", t)
    if library_cut:  # nothing was judged: no verdict either way
        verdict = "undecided"
    if not verdict:
        top_in = max(resid["pooled"]["by_input"].items(), key=lambda kv: kv[1]) if resid["pooled"]["by_input"] else ("?", 0)
        verdict = (f"no candidate passes (BIC margin {BIC_MARGIN}, held-out gains {100 * HELDOUT_GAIN:.0f} %); the "
                   + (f"residual sits mostly off every stimulus's lines ({100 * top_in[1]:.0f} %), " if top_in[0] == "none"
                      else f"residual sits mostly at the {top_in[0]} lines ({100 * top_in[1]:.0f} %), ")
                   + f"{100 * resid['pooled']['by_band'].get('low', 0):.0f} % below {resid['f_split_hz']} Hz")
    if not_run:
        verdict += ("; " + budget_words(max_time, not_run)
                    + (" — resuming the run directory keeps the fits done and goes on" if run_dir else ""))
    caveat = periodicity_caveat(periodicity, pc)
    if caveat:
        verdict += f". Caveat: {caveat}"
    if oscillation is not None:
        verdict += f"; {oscillation_sentence(oscillation)}"
    resid_after = resid
    if after_effect is not None:
        ea = EFFECTS[after_effect]
        resid_after = residual_analysis(_problem(condsAll, base_params.replace(**ea.null()), FITTED + ea.param_names,
                                                 (after_effect,), cyc, pc), after_params)
    return {
        "baseline": {**before, "fit_cycles": [c + 1 for c in cA], "objective_fit": ssrA0,
                     "objective_heldout": ssrB0, "objective_heldout_condition": ssrC0,
                     "params": base_fit["params"], "status": base_fit.get("status"),
                     "converged": bool(base_fit.get("success")), "starts": base_starts},
        "residual": {"pooled": resid["pooled"], "conditions": resid["conditions"], "f_split_hz": resid["f_split_hz"]},
        "residual_after": {"pooled": resid_after["pooled"], "effect": after_effect},
        "ranking": [{k: d[k] for k in ("effect", "library", "augmentation", "score", "p_value", "df",
                                        "predicted_reduction_fraction", "step", "nuisance")} for d in ranking],
        "candidates": [{k: v for k, v in c.items() if k not in ("all_params", "all_params_C")} for c in candidates],
        "selected": selected,
        "demoted": demoted,
        "best_candidate": best["effect"] if best else None,
        "indistinguishable": ambiguous,
        "equivalences": equivalences,
        "confidence": confidence,
        "augmentation": augmentation,
        "verdict": verdict,
        "final": final,
        "after": after,
        "params": after_params,
        "noise_floor": floor,
        "periodicity": periodicity,
        "oscillation": oscillation,
        "criterion": {"fit_on_cycles": [c + 1 for c in cA], "heldout_cycles": [c + 1 for c in cB],
                      "compared": "each cycle" if pc else "cycle averages",
                      "heldout_condition": condsAll[ic].name,
                      "bic_margin": BIC_MARGIN, "heldout_gain": HELDOUT_GAIN, "confident_explained": CONFIDENT,
                      "retry_floor": RETRY_FLOOR},
        "budget": None if max_time is None else {"max_time_s": float(max_time), "not_run": not_run,
                                                  "complete": not not_run},
        "wall_s": time.perf_counter() - t_start,
        "timing_s": timing,
        "_spectra": resid["spectra"],
        "_conds": condsAll,
        "_fits": (fit_before, fit_after),
    }


#: the state of a choice among passing candidates (``discover``'s ``choose``), in the order unpacked
CHOICE_KEYS = ("selected", "confidence", "verdict", "ambiguous", "after", "after_params", "fit_after", "best",
               "after_effect", "equivalences", "final", "demoted")

#: an effect refitted because it can make the data's oscillation starts this far past its onset
#: (its size there, from the null, × 1.25): just past the Hopf onset its loop oscillates near the line
OSC_START = 1.25


def oscillation_start(diag: dict, name: str) -> dict | None:
    """The start of ``name``'s refit on data with a lasting oscillation: its parameters (every
    one, the nuisances at their defaults) at ``OSC_START`` × its onset along the first direction
    of the diagnosis ``diag`` (``loop.oscillation.diagnose``) that is consistent with the line —
    the joint one first, then each segment alone. None when none is."""
    e = EFFECTS[name]
    o = next((o for o in diag["onsets"] if o["effect"] == name and o["consistent"]), None)
    if o is None:
        return None
    from ..model.parameters import REGISTRY

    null = e.null()
    return {**null, **{k: float(np.clip(null[k] + OSC_START * (v - null[k]), REGISTRY[k].lower, REGISTRY[k].upper))
                       for k, v in o["values"].items()}}


def _from_start_set(start_set, fitted, effect, values) -> dict:
    """The start of a second refit: the fitted base parameters at the start set the base fit
    began from (free of the compensation for the missing effect it learnt), the effect's
    parameters at ``values``."""
    return {**{k: float(start_set[k]) for k in fitted}, **{pn: values[pn] for pn in effect.param_names}}


def intervals_given(iv, names) -> bool:
    """Does ``iv`` hold a finite 95 % interval for every parameter in ``names``? (None or NaN
    ends: an analysis that gave none, e.g. at a fit that did not converge.)"""
    return isinstance(iv, dict) and all(
        isinstance(iv.get(pn), (list, tuple)) and len(iv[pn]) == 2
        and all(v is not None and np.isfinite(v) for v in iv[pn]) for pn in names)


def _final_fit(condsAll, base_params, start_set, fitted, name, start, cycles, run_dir, resume, progress,
               floor_all=None, deadline=None, journal_tag: str = "", per_cycle: bool = False) -> dict:
    """The chosen model refitted on every cycle (2 on) of every condition from its fit on the
    fitting cycles; if that leaves more than ``RETRY_FLOOR`` × the noise floor of the
    all-cycle averages (``floor_all``), also from the start set the base fit began from with
    the effect at that fit's values (the base parameters then start free of the compensation
    for the missing effect they learnt in the base fit — on a zoo case this second start
    reached the truth's error where the first stayed 13× above it). The lower error wins; if
    it did not converge, IPOPT continues from it (``continued``). Its values and 95 %
    intervals are reported. A start the ``deadline`` (``time.time()``) stops is named in
    ``not_run``. ``journal_tag`` prefixes its journals' names (a fallback's final fit must not
    overwrite the first choice's)."""
    from ..fit.identifiability import analyze
    from ..fit.runner import run_tasks

    e = EFFECTS[name]
    prob = _problem(condsAll, base_params.replace(**e.null()), tuple(fitted) + e.param_names, (name,), cycles,
                    per_cycle)
    x0 = {k: start[k] for k in prob.fitted}
    x1 = _from_start_set(start_set, fitted, e, start)
    labels = [("final", "fitting cycles' estimate"), ("final", "start set with the effect's estimate")]
    # the first start sits next to its optimum (more cycles of the same conditions): single-shooting
    # Gauss-Newton with exact sensitivities finishes it in a few steps where the multiple-shooting
    # NLP pays its set-up and end game (full-size bench: discovery 388 s with IPOPT here, 278 s
    # without a final fit); the second start is a whole fit from afar: IPOPT
    tasks = [(0, (prob.to_spec(), x0, "lsq_exact")), (1, (prob.to_spec(), x1, "ipopt"))]

    not_run = []

    def run(i):
        recs = run_tasks(_refit_task, {"labels": labels, "threads": 2, "max_nfev": FINAL_MAX_NFEV}, tasks[i:i + 1],
                         workers=1, run_dir=run_dir, resume=resume, progress=progress, label="final fit",
                         journal=f"final_{journal_tag}{i}.jsonl", identity=(labels, FINAL_MAX_NFEV), deadline=deadline)
        if not recs:
            not_run.append(f"the final fit's start from the {labels[i][1]}")
        return recs

    ends = {}  # index -> simulated error of the start's end (each simulated once)

    def end_error(r):
        if r["index"] not in ends:
            ends[r["index"]] = _ssr_against(prob, r["params"], condsAll)[0] if r.get("params") else None
        return ends[r["index"]]

    def choose(recs):
        """The end with the lowest error; a converged end within 0.1 % of it is the same point
        (the multiple-shooting optimum and the simulated error differ by the gaps) and is
        preferred. Only ends within 0.1 % above the start count; None if there is none."""
        ok = [r for r in recs if end_error(r) is not None and end_error(r) <= e0 * (1 + 1e-3)]
        if not ok:
            return None
        low = min(end_error(r) for r in ok)
        same = [r for r in ok if end_error(r) <= low * (1 + 1e-3)]
        return min(same, key=lambda r: (not r.get("converged"), end_error(r)))

    e0 = _ssr_against(prob, x0, condsAll)[0]
    recs = run(0)
    first = end_error(recs[0]) if recs else None
    retry = floor_all is None or first is None or not first <= RETRY_FLOOR * floor_all
    if retry:
        recs = recs + run(1)
    best = choose(recs)
    # the best end not converged (the first start's evaluations ran out on a bent valley, or IPOPT
    # stopped): IPOPT continues from it — next to its optimum in a few iterations — so that the
    # reported estimate is an optimum and its intervals are its own (unseen rounds: 2 of 12 library
    # cases ended here unconverged, with no interval at the reported value)
    continued = best is not None and not best.get("converged")
    if continued:
        tasks.append((2, (prob.to_spec(), {k: best["params"][k] for k in prob.fitted}, "ipopt")))
        labels.append(("final", "continued from the best end"))
        recs = recs + run(2)
        best = choose(recs)
    out = {"effect": name, "data": f"cycles 2-{cycles} of every condition", "objective_start": e0,
           "params_start": {pn: x0[pn] for pn in e.param_names}, "starts": [], "noise_floor": floor_all,
           "second_start": bool(retry), "continued": bool(continued), "not_run": not_run}
    for r in sorted(recs, key=lambda r: r["index"]):
        out["starts"].append({"start": labels[r["index"]][1], "objective": end_error(r), "status": r.get("status"),
                              "converged": bool(r.get("converged")), "reason": r.get("reason")})
    best_e = e0 if best is None else end_error(best)
    if best is None:
        params, conv = x0, False
        out.update(note="no final start ended below the fitting cycles' estimate; the values are that estimate",
                   start=None)
    else:
        params, conv = best["params"], bool(best.get("converged"))
        out.update(status=best.get("status"), start=labels[best["index"]][1])
    out.update(params={pn: params[pn] for pn in e.param_names}, objective=best_e, all_params=dict(params),
               converged=conv)
    out["on_bound"] = on_bound(e, params)
    try:
        why = out["note"] if best is None else (best.get("reason") or "its end is not a stationary point")
        others = [r["params"] for r in recs if r is not best and r.get("converged") and r.get("params")]
        ident = analyze(prob, params, converged=conv, reason="" if conv else why, alternatives=others)
        out["intervals"] = {pn: list(ident.ci95[list(ident.names).index(pn)]) for pn in e.param_names}
    except Exception as ex:  # noqa: BLE001 - reported, never sinks the run
        out["intervals"] = {"error": str(ex)}
    return out


def _band_of(correction, conds, attribute, stimulus_lines) -> dict:
    """Where a predicted correction of the residual acts: its power below / above 0.5 Hz."""
    ns = len(correction) // (2 * len(conds))
    low = high = 0.0
    for i, c in enumerate(conds):
        lines = stimulus_lines(c.stimulus)
        lines = {k: v[v < ns // 2] for k, v in lines.items()}
        for s in range(2):
            seg = correction[(2 * i + s) * ns:(2 * i + s + 1) * ns]
            a = attribute(seg, lines, c.stimulus.period)
            w = float(seg @ seg)
            low += w * a["by_band"]["low"]
            high += w * a["by_band"]["high"]
    tot = low + high
    return {"below_0.5Hz": low / tot if tot else None, "above_0.5Hz": high / tot if tot else None}
