"""A zoo of undeclared effects: does discovery name what is there, and only that?

    python problems/discovery_zoo.py [--quick] [--seed 0] [--period 8] [--cases 0-5,27] [--workers N]
        [--resume [--report-only]] --out RUN_DIR

Generated cases, each on its own random base truth (every fitted parameter of a random
Table IIa subject moved by a factor in 0.8–1.25) with white measurement noise of a random
SD in 1e-4–5e-4 rad, three BalRoom-like conditions, 8 cycles:

* every visible library effect at 3 random magnitudes (0.3–2.5× its documented moderate
  magnitude; a nuisance parameter such as τ_tf also random), 18 cases;
* effects outside the library, 2 each: torque saturation, an ankle–hip passive coupling, a
  dead zone on the vestibular signal, an extra transport delay of the proprioceptive ankle
  angle (four cascaded lags: no augmentation has that form; added later, cases 27–28), a tanh
  saturation of the support-surface tilt velocity estimate (a disturbance estimate, not a
  sensor or a torque; tanh is not the static family's shape; added last, cases 29–30);
* 3 clean cases.

A case whose truth falls is redrawn; one whose truth oscillates by itself is kept (a user's
data can do that too), and each case records how far its cycles are from a periodic steady
state (``loop.residuals.cycle_variation``: the cycle-to-cycle variation against white
noise). Discovery fits the 22 base parameters from the subject's Table IIa values (within
±25 % of the truth: the base truth was drawn around them) and is told nothing about the
effect. Per case: what was selected, the augmentation
and its entry point, the parameters' errors, the held-out errors. Targets (issue 13):
library effects named right ≥ 90 % with their parameters within 10 %; clean: nothing in
every case; outside the library: no library effect claimed ≥ 90 %, the augmentation at the
right entry point ≥ 2/3 with the held-out error reduced by ≥ 50 %. ``--quick``: 3 cases
(one library effect, one outside, one clean) on 4-s cycles with four base parameters.

RUN_DIR holds cases.jsonl (a line per finished case), result.json, report.md and
confusion.png, and cases/NN: case NN's discovery run directory, every fit's journal — to trace
a case, and so that ``--resume`` goes on inside a case that was interrupted.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from deccasadi.errors import FallError  # noqa: E402
from deccasadi.model.effects import EFFECTS, LIBRARY  # noqa: E402
from deccasadi.loop.discover import intervals_given  # noqa: E402
from deccasadi.loop.residuals import PERIODIC_RATIO  # noqa: E402
from deccasadi.model.parameters import FITTED, REGISTRY, ParameterSet  # noqa: E402
from deccasadi.args import ArgumentParser, at_least, guarded, study_options  # noqa: E402

#: visible library effects (a lean set point is invisible in zero-mean sway: docs/model.md)
VISIBLE = tuple(e for e in LIBRARY if e != "vestibular_bias")
OUTSIDE = ("torque_saturation", "hip_ankle_coupling", "vestibular_dead_zone", "proprioceptive_delay",
           "tilt_estimate_saturation")
#: the outside effects of the first zoo (each at 2 cases, interleaved); the ones added later come
#: last, each in its own pair of cases, so that the earlier cases keep their seeds (and a journal
#: of them stays valid)
OUTSIDE_FIRST = 3
#: the entry points at which an augmentation counts as right for each effect outside the library
#: (the ankle command reaches the actuator through a pure delay: the two are the same place here)
RIGHT_ENTRY = {"torque_saturation": {"ankle_actuator", "ankle_command"},
               "hip_ankle_coupling": {"ankle_passive", "hip_passive", "ankle_hip_passive"},
               "vestibular_dead_zone": {"vestibular_sensor"},
               "proprioceptive_delay": {"ankle_proprioception"},
               "tilt_estimate_saturation": {"tilt_velocity_estimate"}}
QUICK_FIT = ("g_fs", "g_ls", "g_ga", "td_a")


def draw_case(rng, effect, fitted, td_min):
    """A random base truth around a random subject, the effect's values, and the noise."""
    subj = f"subject{rng.integers(1, 7)}"
    nominal = ParameterSet.from_preset(subj)
    vals = {}
    for n in fitted:
        p = REGISTRY[n]
        lo = max(p.lower, td_min if p.kind == "delay" else p.lower)
        vals[n] = float(np.clip(nominal[n] * rng.uniform(0.8, 1.25), lo, p.upper))
    eff = {}
    if effect:
        e = EFFECTS[effect]
        for pn in e.param_names:
            p = REGISTRY[pn]
            if pn in e.score:  # 0.3-2.5 x the moderate deviation from the null
                v = p.default + rng.uniform(0.3, 2.5) * (e.moderate[pn] - p.default)
            else:  # a nuisance parameter: anywhere in a plausible part of its range
                v = float(np.exp(rng.uniform(np.log(max(p.lower, 0.5)), np.log(min(p.upper, 10.0)))))
            eff[pn] = float(np.clip(v, p.lower, p.upper))
    return subj, nominal, vals, eff, float(np.exp(rng.uniform(np.log(1e-4), np.log(5e-4))))


#: the zoo's inputs: three BalRoom-like conditions (support-surface tilt 0.02, 0.03, 0.04 rad
#: peak, the visual scene and the pushes at their defaults), white measurement noise
CONDITIONS = ("low", "med", "high")


def sine_sum_stimulus(cond: str, period: float, seed: int, dt: float = 0.01):
    """Another input than the BalRoom's multisines (``problems/discovery_inputs.py``): a
    support-surface tilt of six sines (near 0.05, 0.15, 0.3, 0.55, 0.9, 1.5 Hz, on the period's
    lines; amplitudes falling 1 → 0.15, random phases) scaled to the condition's peak tilt, a
    10-N hip push at the period line nearest 0.25 Hz in the "med" condition only, no visual scene."""
    from deccasadi.model.stimuli import FS_PEAK, Stimulus

    n = int(round(period / dt))
    t = np.arange(n) * dt
    rng = np.random.default_rng(seed)
    lines = np.maximum(1, np.round(np.array([0.05, 0.15, 0.3, 0.55, 0.9, 1.5]) * period)) / period
    fs = sum(a * np.sin(2 * np.pi * f * t + ph)
             for a, f, ph in zip([1, 0.8, 0.5, 0.35, 0.25, 0.15], lines, rng.uniform(0, 2 * np.pi, 6)))
    sig = {"FS": FS_PEAK[cond] * fs / np.max(np.abs(fs))}
    if cond == "med":
        sig["F_h"] = 10.0 * np.sin(2 * np.pi * max(1, round(0.25 * period)) / period * t)
    return Stimulus.from_samples(cond, t, sig, dt, period, f_max=5.0)


def make_case(shared, payload):
    """The generated trials of a case and its truth: (trials, subject, nominal, truth, effect
    values, noise SD). A truth that falls is redrawn. ``payload``: (effect, seed) or (effect,
    seed, inputs) with inputs a dict of any of ``conditions``, ``period`` (s), ``peaks`` (of the
    visual scene and the pushes: ``model.stimuli.condition``) and ``noise_corr_time`` (s:
    exponentially correlated measurement noise) — other inputs than the zoo's own
    (``problems/discovery_inputs.py``), or ``tilt_sines`` (a period, s: :func:`sine_sum_stimulus`
    instead of the BalRoom-like conditions)."""
    from deccasadi.data.io import Trial
    from deccasadi.model.body import Body
    from deccasadi.sim.synthetic import simulate_trial

    effect, seed, *more = payload
    inputs = more[0] if more else {}
    rng = np.random.default_rng(seed)
    body = Body.winter()
    for _ in range(30):
        subj, nominal, vals, eff, noise = draw_case(rng, effect, shared["fitted"], 0.025)
        truth = nominal.replace(**vals)
        try:
            trials = []
            for i, c in enumerate(inputs.get("conditions", CONDITIONS)):
                stim = sine_sum_stimulus(c, inputs["tilt_sines"], seed) if "tilt_sines" in inputs else None
                t, d, m = simulate_trial(truth, body, c, 8, noise, seed * 10 + i, (effect,) if effect else (), eff,
                                         period=inputs.get("period", shared["period"]), peaks=inputs.get("peaks"),
                                         noise_corr_time=inputs.get("noise_corr_time", 0.0), stimulus=stim)
                trials.append(Trial(f"<{effect}:{c}>", t, d, m))
            return trials, subj, nominal, truth, eff, noise
        except FallError:
            continue
    raise FallError(f"case {payload}: every truth drawn falls")


def resolution_at_truth(shared, payload, case=None) -> dict | None:
    """What the data can tell about a library case's effect, at its truth: the Cramér–Rao
    relative SD of each score parameter (the base parameters free, on every cycle 2–8 of every
    condition, as the final estimate is fitted; σ² from the residual at the truth, i.e. the
    noise), and whether the data resolve every one to 10 % (twice the SD within 10 %). An
    estimator can do no better on average: a case the data do not resolve cannot be judged
    on "within 10 %" alone. ``relative_sd_cycle_spread``: the same with the data's
    cycle-to-cycle spread as the noise (``noise_spectra(model_change=False)``, sandwich
    covariance) — for a truth that oscillates by itself, what a fit on cycle averages, which
    cannot follow the oscillation's phase, can tell (for a periodic one the two agree)."""
    from deccasadi.fit.identifiability import _sandwich_middle, noise_spectra, output_sensitivity
    from deccasadi.loop.discover import _conditions, _problem

    effect = payload[0]
    if effect is None or effect not in VISIBLE:
        return None
    trials, _, _, truth, eff, _ = case or make_case(shared, payload)  # ``case``: make_case's, if made already
    e = EFFECTS[effect]
    conds = _conditions(trials, 0.01, None)
    prob = _problem(conds, truth.replace(**eff), tuple(shared["fitted"]) + e.param_names, (effect,), 8)
    r, J = output_sensitivity(prob, {k: prob.base[k] for k in prob.fitted})
    sigma2 = float(r @ r) / max(len(r) - J.shape[1], 1)
    cs = np.linalg.norm(J, axis=0)
    cs = np.where(cs > 0, cs, 1.0)
    Ainv = np.linalg.pinv((J / cs).T @ (J / cs))
    cov = sigma2 * Ainv / np.outer(cs, cs)
    rel = lambda C: {pn: float(np.sqrt(max(C[prob.fitted.index(pn), prob.fitted.index(pn)], 0.0)) / abs(eff[pn]))  # noqa: E731
                     for pn in e.score}
    sd = rel(cov)
    # the same with the data's cycle-to-cycle spread as the noise (sandwich covariance of the
    # least-squares fit): a self-sustained oscillation the truth makes counts as noise, as it does
    # for a cycle average that cannot follow its phase
    spectra, _ = noise_spectra(prob, {k: prob.base[k] for k in prob.fitted}, r, model_change=False)
    sd_c = rel(Ainv @ _sandwich_middle(J / cs, spectra) @ Ainv / np.outer(cs, cs))
    resolved = lambda d: all(2 * v < 0.10 for v in d.values())  # noqa: E731
    return {"relative_sd": sd, "resolved_to_10pct": resolved(sd), "relative_sd_cycle_spread": sd_c,
            "resolved_cycle_spread": resolved(sd_c)}


def run_case(shared, index, payload, cases_dir=None, resume=False) -> dict:
    """One case (runs in a worker). ``cases_dir``: the discovery keeps its run directory (every
    fit's journal) in ``cases_dir/NN``, and with ``resume`` a case interrupted part-way goes on
    from there instead of starting again."""
    from deccasadi.loop.discover import discover

    effect = payload[0]
    fitted = shared["fitted"]
    case = make_case(shared, payload)
    trials, subj, nominal, truth, eff, noise = case
    t0 = time.perf_counter()
    res = discover(trials, fitted=fitted, base=nominal, n_refit=shared["n_refit"], workers=1, augment=True,
                   run_dir=Path(cases_dir) / f"{index:02d}" if cases_dir else None, resume=bool(resume and cases_dir))
    rec = {"index": index, "success": True, "truth_effect": effect, "truth_values": eff, "subject": subj,
           "noise": noise, "selected": res["selected"], "best_candidate": res["best_candidate"],
           "confidence": res["confidence"], "indistinguishable": [a["effect"] for a in res["indistinguishable"]],
           "augmentation": None, "verdict": res["verdict"], "wall_s": time.perf_counter() - t0,
           "heldout_before": res["baseline"]["objective_heldout"],
           "heldout_condition_before": res["baseline"]["objective_heldout_condition"],
           "ranking_top": [r["effect"] for r in res["ranking"][:5]], "demoted": res.get("demoted"),
           "periodicity": {k: res["periodicity"][k] for k in ("ratio", "peak_hz", "signal", "periodic")},
           # every refitted candidate's held-out tests (which one decided, and whether the held-out
           # condition could tell: its difference from the base beyond twice its sampling spread)
           "candidates": [{k: c.get(k) for k in ("effect", "passes", "delta_bic", "heldout_gain",
                                                 "heldout_condition_gain", "heldout_condition_spread",
                                                 "heldout_condition_informative")} for c in res["candidates"]]}
    osc = res.get("oscillation")
    if osc:  # the Hopf-onset diagnosis of a self-sustained oscillation (loop/oscillation.py)
        rec["oscillation"] = {"hz": osc["peak"]["hz"], "consistent": osc["consistent"],
                              "base_resonant": osc["base_mode"]["resonant"], "base_mode_hz": osc["base_mode"]["hz"],
                              "base_damping_ratio": osc["base_mode"]["damping_ratio"]}
    if res["selected"]:
        c = next(c for c in res["candidates"] if c["effect"] == res["selected"])
        fin = res.get("final") or {}
        # the reported values: the final fit on all the data (the fit on the fitting cycles if there is none)
        est = fin.get("params") or c["params"]
        rec["estimates"], rec["estimates_fit_cycles"] = est, c["params"]
        iv = fin.get("intervals") if fin.get("params") else c.get("intervals")
        rec["intervals"] = iv  # the 95 % intervals the discovery reports for the effect
        if fin:  # did the final fit end at an optimum (after IPOPT continued an unconverged end)?
            rec["final"] = {k: fin.get(k) for k in ("converged", "continued", "start", "second_start")}
        if res["selected"] == effect:
            rec["param_errors"] = {pn: est[pn] / eff[pn] - 1 if eff[pn] else None for pn in EFFECTS[effect].score}
            rec["param_errors_fit_cycles"] = {pn: c["params"][pn] / eff[pn] - 1 if eff[pn] else None
                                              for pn in EFFECTS[effect].score}
        rec["heldout_after"] = c["ssr_heldout"]
    rec["resolution"] = resolution_at_truth(shared, payload, case)
    a = res.get("augmentation")
    if a:
        rec["augmentation"] = {"effect": a["effect"], "entry_point": a["entry_point"], "shape": a["shape"],
                               "heldout_before": a["heldout_error_before"], "heldout_after": a["heldout_error_after"],
                               "alternatives": [x["entry_point"] for x in a["indistinguishable"]],
                               "resembles": a["resembles"]}
    return rec


def judge(rec) -> dict:
    """Right or wrong, by the targets of the module docstring."""
    t = rec["truth_effect"]
    if t is None:
        return {"kind": "clean", "right": rec["selected"] is None and rec["augmentation"] is None}
    if t in OUTSIDE:
        a = rec["augmentation"] or {}
        entries = {a.get("entry_point")} | set(a.get("alternatives") or []) if a else set()
        at_right = bool(entries & RIGHT_ENTRY[t])
        reduced = bool(a and a["heldout_after"] < 0.5 * a["heldout_before"])
        return {"kind": "outside", "no_library_claim": rec["selected"] is None, "augmentation_right": at_right,
                "heldout_halved": reduced, "right": rec["selected"] is None and at_right and reduced}
    errs = rec.get("param_errors") or {}
    named = rec["selected"] == t or (t in rec["indistinguishable"] and rec["selected"] is not None)
    within = named and rec["selected"] == t and all(e is not None and abs(e) < 0.10 for e in errs.values())
    # does the interval the user is shown contain the truth (None: not named, or no interval recorded)
    iv = rec.get("intervals") if rec["selected"] == t else None
    covered = None
    if intervals_given(iv, errs):  # None or NaN ends, or none recorded: no interval was given, not judged
        tv = rec["truth_values"]
        covered = all(iv[pn][0] <= tv[pn] <= iv[pn][1] for pn in errs)
    res = rec.get("resolution") or {}
    return {"kind": "library", "named": named, "params_within_10pct": within, "right": named and within,
            "truth_in_interval": covered, "resolved": res.get("resolved_to_10pct"),
            "resolved_cycle_spread": res.get("resolved_cycle_spread"),
            "periodic": (rec.get("periodicity") or {}).get("periodic")}


def main(argv=None):
    ap = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    study_options(ap, "3 cases (one library effect, one outside, one clean) on 4-s cycles with four base parameters",
                  resume="keep the cases already in OUT/cases.jsonl")
    ap.add_argument("--seed", type=int, default=0, help="which zoo: the seed of its cases (truths, magnitudes, noise)")
    ap.add_argument("--period", type=at_least(0.0, float, strict=True), default=8.0,
                    help="cycle length of the generated conditions (s)")
    ap.add_argument("--report-only", action="store_true",
                    help="with --resume: report the cases in the journal and run no more (a partial zoo)")
    ap.add_argument("--cases", default=None,
                    help="run only these case indices, e.g. 0-5,27 (each keeps its seed: a subset is the same "
                         "cases as in the whole zoo; add --resume to add them to an existing run directory)")
    a = ap.parse_args(argv)
    import os

    from deccasadi.data.io import ensure_writable_dir
    from deccasadi.fit.runner import run_tasks
    from deccasadi.plots import confusion_matrix, save
    from deccasadi.report import table, write_report, write_result

    out = ensure_writable_dir(a.out)
    if a.quick:
        cases = ["force_lag", "torque_saturation", None]
        shared = {"fitted": QUICK_FIT, "period": 4.0, "n_refit": 2}
    else:
        # kinds interleaved (each round: every library effect, every outside effect, a clean case), so that
        # the cases finished first are a fair sample if a run is stopped and read with --resume
        first, later = list(OUTSIDE[:OUTSIDE_FIRST]), list(OUTSIDE[OUTSIDE_FIRST:])
        rounds = [list(VISIBLE) + first + [None], list(VISIBLE) + first + [None], list(VISIBLE) + [None],
                  *[[e, e] for e in later]]
        cases = [c for r in rounds for c in r]
        shared = {"fitted": FITTED, "period": a.period, "n_refit": 3}
    tasks = [(i, (c, a.seed * 1000 + i)) for i, c in enumerate(cases)]
    if a.cases:
        keep = case_indices(a.cases, len(cases))
        tasks = [t for t in tasks if t[0] in keep]
    t0 = time.perf_counter()
    # --report-only: the journal's cases of this zoo (crashed ones and another run's left out), none run
    # each case's discovery keeps its fits' journals in OUT/cases/NN (a case can be traced, and
    # a resumed zoo goes on inside the case it was in); the fingerprint is still ``shared``'s
    recs = run_tasks(run_case, shared, tasks, str(out / "cases"), a.resume,
                     workers=a.workers or min(len(tasks), os.cpu_count() or 1), run_dir=out, resume=a.resume,
                     progress=not a.report_only, label="cases", journal="cases.jsonl", journalled_only=a.report_only)
    if a.report_only:
        have = {r["index"] for r in recs}
        tasks = [t for t in tasks if t[0] in have]
    cases = [payload[0] for _, payload in tasks]  # the cases this run covers
    recs = sorted(recs, key=lambda r: r["index"])
    payloads = dict(tasks)
    for r in recs:
        res = r.get("resolution")
        if r.get("success") and res is not None and "relative_sd_cycle_spread" not in res:
            # a case journalled before the cycle-spread resolution existed: it depends on the truth
            # and the generated data only (no fit), so it is computed now
            r["resolution"] = resolution_at_truth(shared, payloads[r["index"]])
        if r.get("success"):
            r["judged"] = judge(r)
    ok = [r for r in recs if r.get("success")]
    lib = [r for r in ok if r["judged"]["kind"] == "library"]
    outs = [r for r in ok if r["judged"]["kind"] == "outside"]
    clean = [r for r in ok if r["judged"]["kind"] == "clean"]
    frac = lambda xs, k: float(np.mean([x["judged"][k] for x in xs])) if xs else None  # noqa: E731
    summary = {"cases": len(cases), "failed": len(recs) - len(ok), "wall_s": time.perf_counter() - t0,
               "library_named_right": frac(lib, "right"), "library_named": frac(lib, "named"),
               "clean_nothing_claimed": frac(clean, "right"),
               "outside_no_library_claim": frac(outs, "no_library_claim"),
               "outside_augmentation_right_entry": frac(outs, "augmentation_right"),
               "outside_heldout_halved": frac(outs, "heldout_halved"),
               "library_truth_in_interval": frac([r for r in lib if r["judged"]["truth_in_interval"] is not None],
                                                 "truth_in_interval"),
               "library_resolved": frac([r for r in lib if r["judged"]["resolved"] is not None], "resolved"),
               "library_resolved_named_right": frac([r for r in lib if r["judged"]["resolved"]], "right"),
               "library_resolved_cycle_spread": frac([r for r in lib if r["judged"]["resolved_cycle_spread"] is not None],
                                                     "resolved_cycle_spread"),
               "library_resolved_cycle_spread_named_right": frac([r for r in lib if r["judged"]["resolved_cycle_spread"]],
                                                                 "right"),
               "library_periodic_named_right": frac([r for r in lib if r["judged"]["periodic"]], "right"),
               "median_case_s": float(np.median([r["wall_s"] for r in ok])) if ok else None}
    fig = save(confusion_matrix(ok), out / "confusion.png")
    write_result(out, {"summary": summary, "cases": recs}, options=vars(a), seed=a.seed)
    rows = [case_row(r) for r in ok]
    write_report(out, "Discovery zoo", [
        ("Summary", f"{len(ok)} of {len(cases)} cases ran. Library effects named right with their parameters within "
         f"10 %: {_share(lib, 'right')}; clean, nothing claimed: {_share(clean, 'right')}; outside the library, no "
         f"library claim: {_share(outs, 'no_library_claim')}, augmentation at the right entry point: "
         f"{_share(outs, 'augmentation_right')}, held-out error halved: {_share(outs, 'heldout_halved')}. "
         f"Named with their effect's 95 % interval recorded, the interval contains the truth: "
         f"{_share([r for r in lib if r['judged']['truth_in_interval'] is not None], 'truth_in_interval')}. "
         f"Library cases whose data resolve the effect's parameters to 10 % (Cramér–Rao at the truth, twice the SD "
         f"within 10 %): {_share([r for r in lib if r['judged']['resolved'] is not None], 'resolved')}; of those, "
         f"named right: {_share([r for r in lib if r['judged']['resolved']], 'right')}. The same with the data's "
         f"cycle-to-cycle spread as the noise (a self-sustained oscillation of the truth counts as noise, as it does for a "
         f"cycle average that cannot follow its phase): resolved "
         f"{_share([r for r in lib if r['judged']['resolved_cycle_spread'] is not None], 'resolved_cycle_spread')}; "
         f"of those, named right: {_share([r for r in lib if r['judged']['resolved_cycle_spread']], 'right')}. "
         f"Library cases whose data are a "
         f"periodic steady state (cycle-to-cycle variation at most {PERIODIC_RATIO:g}× white noise, "
         f"`loop.residuals.cycle_variation`), named right: {_share([r for r in lib if r['judged']['periodic']], 'right')}.",
         [fig.name]),
        ("By effect", table(_by_effect(ok), ["truth", "cases", "right", "named / right entry"]), []),
        ("Cases", table(rows, CASE_HEADERS), []),
    ])
    print(f"{summary}\nwrote {out / 'report.md'}")
    return 0


CASE_HEADERS = ["truth", "selected", "augmentation entry", "right", "parameter error", "Cramér–Rao SD at the truth",
                "the same, cycle spread as noise", "cycle variation / white noise", "noise", "s"]


def case_row(r) -> list:
    """A judged case's row of the report's table (``CASE_HEADERS``)."""
    res = r.get("resolution") or {}
    pct = lambda d, f: ", ".join(f"{k} {100 * v:{f}} %" for k, v in (d or {}).items() if v is not None)  # noqa: E731
    return [r["truth_effect"] or "clean", r["selected"] or "-", (r["augmentation"] or {}).get("entry_point", "-"),
            r["judged"]["right"], pct(r.get("param_errors"), "+.1f"), pct(res.get("relative_sd"), ".1f"),
            pct(res.get("relative_sd_cycle_spread"), ".3g"), _ratio(r), f"{r['noise']:.1e}", round(r["wall_s"])]


def case_indices(spec: str, n: int) -> set:
    """Case indices from ``--cases`` ("0-5,27"); a bad or out-of-range entry exits with one line."""
    out = set()
    for part in str(spec).split(","):
        try:
            lo, _, hi = part.strip().partition("-")
            lo, hi = int(lo), int(hi or lo)
        except ValueError:
            raise SystemExit(f"discovery_zoo: --cases: {part.strip()!r} is not an index or a range like 0-5")
        if not 0 <= lo <= hi < n:
            raise SystemExit(f"discovery_zoo: --cases: {part.strip()!r} is outside the cases 0-{n - 1}")
        out |= set(range(lo, hi + 1))
    return out


def _by_effect(recs) -> list:
    """Per effect in the data: cases, right, and named (library) or at the right entry (outside)."""
    rows = []
    for t in sorted({r["truth_effect"] or "clean" for r in recs}):
        rs = [r for r in recs if (r["truth_effect"] or "clean") == t]
        j = [r["judged"] for r in rs]
        key = {"library": "named", "outside": "augmentation_right"}.get(j[0]["kind"])
        rows.append([t, len(rs), sum(x["right"] for x in j), sum(x[key] for x in j) if key else "-"])
    return rows


def _ratio(rec) -> str:
    """The case's cycle-to-cycle variation against white noise, and where it peaks."""
    pv = rec.get("periodicity") or {}
    return f"{pv['ratio']:.3g} (peak {pv['peak_hz']:.2g} Hz)" if pv.get("ratio") is not None else "-"


def _share(recs, key) -> str:
    """"k of n (p %)" of the judged cases with ``key`` true."""
    k = sum(bool(r["judged"][key]) for r in recs)
    return f"{k} of {len(recs)} ({100 * k / len(recs):.0f} %)" if recs else "no cases"


if __name__ == "__main__":
    sys.exit(guarded(main, Path(__file__).name))
