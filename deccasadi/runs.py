"""Run directories: the jobs behind ``deccasadi fit`` and ``deccasadi discover`` (and the
study scripts), each writing ``result.json``, figures and ``report.md``.

The application layer: it uses the fit and loop layers and writes what they compute;
nothing below it writes a figure or a report.
"""
from __future__ import annotations

from pathlib import Path

from .loop.discover import discover

__all__ = ["run_fit", "run_discover", "write_discovery_figures"]


def run_fit(trials, out, starts=1, seed=0, method="ipopt", workers=None, resume=False, progress=True,
            executor="local", scheduler=None, body=None, options=None, identifiability=True, profile=None,
            start="start", fitted=None, effects=None):
    """Fit trial files and write the run directory; returns the result.

    ``start``: a preset name or parameter JSON file (a fit's result.json too): the values not
    fitted and the centre of the random starts. ``effects``: {library effect: {parameter:
    value}} switched on in the fitted model; a parameter not given starts at the start file's
    value if it has one, else at the effect's moderate magnitude. ``fitted``: the parameters
    fitted (default the 22 of Table AI and the effects' parameters).

    ``profile``: profile-likelihood intervals (``fit/profile.py``) at a converged fit, for the
    parameters the linearisation calls unreliable (``True``) or for the given names."""
    from .model.dec import ModelSpec
    from .fit.identify import IdentificationProblem
    from .data.io import ensure_writable_dir
    from .plots import save, sway_fit
    from .report import table, write_report, write_result

    from .model.effects import EFFECTS
    from .model.parameters import FITTED, REGISTRY, check_fitted

    effects = dict(effects or {})
    fitted = check_fitted(fitted, "--fitted", default=FITTED + tuple(p for e in effects for p in EFFECTS[e].param_names))
    for n in fitted:
        owner = REGISTRY[n].effect
        if owner and owner not in effects:
            from .errors import InputError

            raise InputError(f"--fitted: {n!r} is a parameter of the effect {owner}, which is off; switch it on with "
                             f"--effect {owner}")
    prob = IdentificationProblem.from_trials(trials, body=body, spec=ModelSpec(effects=tuple(effects)), base=start,
                                             fitted=fitted, per_cycle="auto")
    given = {p: v for e, vals in effects.items() for p, v in {**EFFECTS[e].moderate, **vals}.items()
             if p in vals or p not in prob.base.overrides}
    prob.base = prob.base.replace(**given)
    ensure_writable_dir(out)  # after the inputs are read: bad input leaves no run directory
    if profile not in (None, False, True):
        from .errors import InputError

        bad = [n for n in profile if n not in prob.fitted]
        if bad:
            raise InputError(f"--profile: {bad[0]!r} is not a fitted parameter (fitted: {', '.join(prob.fitted)})")
    run = {"seed": seed, "workers": workers, "resume": resume, "progress": progress, "executor": executor,
           "scheduler": scheduler, **(options or {})}
    averages = None
    if run.get("max_time") is not None:  # one budget for the averages' fit and the fit
        from .fit.runner import deadline_after

        run["deadline"] = deadline_after(run["max_time"], "fit")
    if prob.per_cycle:
        # cycle by cycle a limit cycle's phase is a needle: more starts, the ends of the averages' fit
        # (blind to the phase) from the start's own values and the same random starts — each of them,
        # since which leads to the phase is luck — as discovery's base fit does (docs/model.md)
        pts = prob.starts(starts, seed)
        ends = prob.averages_ends(method, pts, starts=starts, run_dir=Path(out) / "averages", **run)
        if ends:
            run["start_points"] = pts + [{k: float(r["params"][k]) for k in prob.fitted} for _, r in ends]
            averages = [{"from": "the start's own values" if own else f"random start {r['index']}",
                         "objective": r.get("objective"), "start_index": starts + j,
                         "converged": bool(r.get("success"))} for j, (own, r) in enumerate(ends)]
    res = prob.fit(method, starts=starts, run_dir=out, **run)
    d = Path(out)
    result = res.to_json()
    result["averages_starts"] = averages  # cycle by cycle: the averages' fits whose ends were the last starts
    figs = []
    if res.get("params"):
        ev = prob.evaluate(res["params"])
        fitted = {s.condition: s.average(prob.skip) for s in ev["simulations"]}
        figs.append(save(sway_fit(prob.conditions, fitted, title=f"Measured and fitted sway ({method})"),
                         d / "fit.png"))
        if identifiability:
            from .fit.identifiability import analyze

            try:
                best = next((r for r in res["starts"] if r.get("index") == res.get("best_index")), {})
                ident = analyze(prob, res["params"], converged=bool(res.get("success")),
                                reason=best.get("reason") or res.get("message", ""),
                                alternatives=res.other_converged())
                result["identifiability"] = ident.to_json()
            except Exception as e:  # reported, never sinks the run
                ident = None
                result["identifiability"] = {"error": f"{type(e).__name__}: {e}"}
            if profile and ident is not None:
                if not res.get("success"):
                    result["identifiability"]["profile"] = {"error": "no profile: the fit did not converge"}
                else:
                    from .fit.profile import profile_intervals

                    names = None if profile is True else list(profile)
                    try:
                        result["identifiability"]["profile"] = profile_intervals(prob, res["params"], ident, names)
                    except Exception as e:  # reported, never sinks the run (the fit is written either way)
                        result["identifiability"]["profile"] = {"error": f"{type(e).__name__}: {e}"}
    from .loop.residuals import cycle_variation, periodicity_caveat

    # cycle averages (Eq. 7) assume a periodic steady state: say so when the data are not one
    result["periodicity"] = cycle_variation(prob.trials, prob.skip)
    caveat = periodicity_caveat(result["periodicity"], prob.per_cycle)
    osc, result["oscillation"] = None, None
    if res.get("params"):  # a line in the cycles' change: which library effect could make it (discover's check)
        from .loop.oscillation import diagnose, sentence
        from .model.effects import LIBRARY

        result["oscillation"] = diagnose(prob.trials, prob.conditions, prob.params(res["params"]), list(LIBRARY),
                                         result["periodicity"], prob.spec.dt, base_effects=prob.spec.effects)
        osc = sentence(result["oscillation"])
    result["trials"] = [str(t) for t in trials]
    result["compared"] = "each cycle" if prob.per_cycle else "cycle averages"
    write_result(d, result, options={"method": method, "starts": starts, "start": str(start), "workers": workers,
                                     "fitted": list(prob.fitted), "effects": {e: {p: prob.base[p] for p in
                                                                                 EFFECTS[e].param_names}
                                                                             for e in effects}, **(options or {})},
                 seed=seed)
    rows = [[c, f"{100 * v['LS']:.2f}", f"{100 * v['TS']:.2f}"] for c, v in (res.get("vaf") or {}).items()]
    avg_e = ", ".join(f"{a['objective']:.4g}" for a in averages or [] if a["objective"] is not None)
    write_report(d, f"Fit ({method}, {starts} start(s), seed {seed})", [
        ("Result", f"{res['message']}. E_tot = {res.get('objective')}"
         + (" (each cycle against the same simulated cycle: the cycles hold a lasting oscillation)" if prob.per_cycle
            else "")
         + (f"; the last {len(averages)} starts were the ends of the averages' fit from the start's own values "
            f"and the random starts (E_tot of the averages there {avg_e})" if averages else "") + "\n\n"
         + (f"**Caveat**: {caveat}.\n\n" if caveat else "") + (f"**Oscillation**: {osc}.\n\n" if osc else "")
         + table(rows, ["condition", "VAF LS %", "VAF TS %"]),
         [f.name for f in figs]),
        ("Parameters", table([[k, v] for k, v in (res.get("params") or {}).items()], ["parameter", "value"]), []),
        *_profile_section(result.get("identifiability", {}).get("profile")),
    ])
    return res, result


def _profile_section(prof) -> list:
    from .report import table

    if not prof:
        return []
    if "error" in prof:
        return [("Profile-likelihood intervals", prof["error"], [])]
    rows = []
    for n, p in prof.items():
        lo, hi = p["ci"]
        rows.append([n, f"{p['value']:.4g}", f"{lo:.4g}" + (" (open)" if p["open"][0] else ""),
                     f"{hi:.4g}" + (" (open)" if p["open"][1] else ""), len(p["points"]) - 1])
    notes = "\n".join(f"- {n}: {note}" for n, p in prof.items() for note in p["notes"])
    return [("Profile-likelihood intervals",
             "95 % intervals from the rise of the cost with the parameter held and the others refitted "
             "(threshold χ²₁ · C_jj/(JᵀJ)⁻¹_jj: the sandwich interval if the model were linear; fit/profile.py).\n\n"
             + table(rows, ["parameter", "value", "lower", "upper", "refits"]) + ("\n\n" + notes if notes else ""), [])]


def failed_fits(res: dict) -> list:
    """The person-eye records of an FRF study that did not succeed (each with its ``reason``)."""
    return [r for r in res.get("people") or [] if not r.get("success")]


def run_discover(paths, out, starts=1, seed=0, progress=True, resume=False, workers=None, executor="local",
                 scheduler=None, start="start", body=None, **kw) -> dict:
    """CLI entry: read trials, discover, write ``out/result.json``, figures and ``report.md``
    (``kw`` go to :func:`discover`: fitted, n_refit, effects, …). ``start``: a preset name or
    parameter JSON file, read with ``body`` (default the trials' headers') — the base fit's
    start and every value not fitted, as ``discover``'s ``base``."""
    from .data.io import ensure_writable_dir, read_trials, trials_body
    from .loop.discover import check_choices, check_conditions
    from .model.parameters import ParameterSet
    from .report import write_report, write_result

    check_choices(kw.get("fitted"), kw.get("effects"))  # bad input before the run directory is made
    trials = read_trials(paths)
    check_conditions(trials)
    named = None
    if kw.get("base") is None:
        named = str(start)
        kw["base"] = ParameterSet.resolve(named, body if body is not None else trials_body(trials))
    d = ensure_writable_dir(out)
    res = discover(trials, starts=starts, seed=seed, run_dir=d, resume=resume, progress=progress, workers=workers,
                   executor=executor, scheduler=scheduler, **kw)
    figs = write_discovery_figures(res, d)
    write_result(d, res, options={"starts": starts, **({"start": named} if named else {}),
                                  **{k: v for k, v in kw.items() if k != "base"}}, seed=seed)
    write_report(d, "Discovery", discovery_report_sections(res, figs))
    return res


def discovery_report_sections(res: dict, figs) -> list:
    """The report of a :func:`discover` result (after ``write_discovery_figures``)."""
    from .report import stage_times, table

    rows = [[r["effect"], "library" if r["library"] else ("augmentation" if r["augmentation"] else "-"),
             f"{r['score']:.3g}", f"{r['p_value']:.2g}",
             ", ".join(f"{k} = {v:g}" for k, v in (r.get("nuisance") or {}).items()) or "-"] for r in res["ranking"][:12]]
    has_c = bool(res.get("criterion", {}).get("heldout_condition"))

    def hcg(c):  # the held-out condition's gain: not run, cannot tell, or the number
        if has_c and c.get("heldout_condition_refit") is False:
            return "not run"
        if c.get("heldout_condition_informative") is False:
            return f"{c['heldout_condition_gain']:.3g} (cannot tell: within ±{c['heldout_condition_spread']:.2g})"
        return c.get("heldout_condition_gain")

    restart = lambda c: ("-" if not c.get("restart") else  # noqa: E731
                         f"{c['restart']['first_objective']:.4g} → {c['restart']['objective']:.4g}, "
                         + ("taken" if c["restart"]["won"] else "not taken")
                         if c["restart"].get("objective") is not None else c["restart"].get("reason", "failed"))
    crow = [[c["effect"], c.get("delta_bic"), c.get("heldout_gain"), hcg(c),
             c.get("explained_fraction"), ", ".join(c.get("on_bound") or []) or "-", restart(c), c.get("passes")]
            for c in res["candidates"]]
    band = lambda R: ", ".join(f"{k} {100 * v:.0f} %" for k, v in R["pooled"]["by_band"].items())  # noqa: E731
    b0, b1 = res["baseline"], res["after"]
    err = (f"E_tot (all cycles) before {b0['objective']:.4g}, after {b1['objective']:.4g}; on the held-out cycles "
           f"before {b0['objective_heldout']:.4g}"
           + (f"; on the held-out condition ({res['criterion']['heldout_condition']}) before "
              f"{b0['objective_heldout_condition']:.4g}" if b0.get("objective_heldout_condition") is not None else "")
           + f". Residual power by band before: {band(res['residual'])}; after: {band(res['residual_after'])}.")
    amb = ""
    if res.get("indistinguishable"):
        amb = ("Indistinguishable on these data (held-out errors within twice their sampling spread): "
               + ", ".join(a["effect"] for a in res["indistinguishable"]) + f"; {res['best_candidate']} is preferred "
               "(fewest parameters). " + " ".join(f"{q['words']}; to separate them: {q['separate_by']}."
                                                  for q in res.get("equivalences") or []))
    sections = [("Verdict", res["verdict"] + ("\n\n" + amb if amb else ""), []),
                ("Error before and after", err, [f.name for f in figs[1:2]])]
    fin = res.get("final")
    if fin and fin.get("params"):
        iv = fin.get("intervals") or {}
        prow = [[pn, v, fin["params_start"].get(pn), *(iv[pn] if isinstance(iv.get(pn), list) else (None, None))]
                for pn, v in fin["params"].items()]
        sections.append(("Final estimate", (
            f"{fin['effect']} refitted on {fin['data']} (the splits above were for choosing): E_tot "
            f"{fin['objective_start']:.4g} at the fitting cycles' estimate → {fin['objective']:.4g}"
            + (f". {fin['note']}" if fin.get("note") else "")
            + (f". Intervals from {fin['intervals_from']}" if fin.get("intervals_from") else "")
            + (f". No intervals: {fin['no_intervals']}" if fin.get("no_intervals") else "")
            + (". Not claimed: " + ", ".join(res["demoted"]["on_bound"]) + " on the bound of its range"
               if res.get("demoted") else "") + ".\n\n"
            + table(prow, ["parameter", "value (all data)", "fitting cycles' value", "95 % lower", "95 % upper"])), []))
    a = res.get("augmentation")
    if a:
        sections.append(("Beyond the library", (
            f"Entry point: {a['where']} ({a['entry_point']}). Shape: {a['shape']}. Band: "
            f"{100 * (a['band']['below_0.5Hz'] or 0):.0f} % of its correction below 0.5 Hz. Held-out cycles' error "
            f"{a['heldout_error_before']:.4g} → {a['heldout_error_after']:.4g}"
            + (f"; held-out condition's {a['heldout_condition_error_before']:.4g} → {a['heldout_condition_error_after']:.4g}"
               if a.get("heldout_condition_error_after") is not None else "")
            + (f". Resembles the library effect {a['resembles']} (cosine of the predicted corrections "
               f"{a['similarity'][a['resembles']]:.2f})." if a.get("resembles") else ". Resembles no library effect.")),
            [f.name for f in figs[2:3]]))
    osc = res.get("oscillation")
    if osc:
        from .loop.oscillation import MIN_SCALE, sentence

        orow = [[o["effect"], ", ".join(o["moving"]),
                 ("unstable at its null" if o["scale"] == 0 else ", ".join(f"{k} = {v:.4g}" for k, v in o["values"].items()))
                 if o["values"] else "stable in its range",
                 o["mode_hz"], o["consistent"]] for o in osc["onsets"]]
        text = sentence(osc)
        sections.append(("Self-sustained oscillation", (
            text[0].upper() + text[1:] + ".\n\nEach library effect is grown from its null along its documented direction "
            "until the fitted base's quasi-linear loop (dead zones at their describing gains) loses stability — the "
            f"onset; consistent: within {100 * osc['tolerance']:.0f} % of the line's frequency, at {100 * MIN_SCALE:.0f} % "
            "of its documented size or more.\n\n"
            + table(orow, ["effect", "moving", "onset at", "onset mode Hz", "consistent"])), []))
    sections += [
        ("Residual", "Power of the base fit's residual by perturbation pathway: " +
         ", ".join(f"{k} {100 * v:.0f} %" for k, v in res["residual"]["pooled"]["by_input"].items()), [figs[0].name]),
        ("Ranking (score test, best 12)", table(rows, ["candidate", "kind", "score", "p", "nuisance (best of its grid)"]), []),
        ("Refitted candidates", table(crow, ["candidate", "ΔBIC", "held-out cycles gain", "held-out condition gain",
                                              "explained", "on its bound", "restart (E on A)", "passes"])
         + ("" if not has_c else "\n\nA candidate that fails on the fitting cycles (ΔBIC) or the held-out ones "
            "is not refitted without the held-out condition (\"not run\"): it fails whatever that condition says.")
         + ("\n\nA refit that lowers the BIC but stays above " + f"{res['criterion'].get('retry_floor', 0):g}"
            + " × the noise floor is run again from the start set with the effect at its values (\"restart\"): "
            "the lower error is taken, unless the restart's base part alone is below the base fit."
            if any(c.get("restart") for c in res["candidates"]) else "")
         + "".join(f"\n\nWhy {c['effect']} was refitted: {c['refit_because']}." for c in res["candidates"]
                   if c.get("refit_because")),
         []),
    ]
    if res.get("timing_s"):
        sections.append(("Wall time by stage", f"{stage_times(res['timing_s'])}; total {res['wall_s']:.1f} s.", []))
    return sections


def write_discovery_figures(res: dict, d) -> list:
    """Write the residual spectrum, the before/after fit and (when there is one) the shape of
    the augmentation of a :func:`discover` result into ``d``, and drop the result's non-JSON
    members (``_spectra``, ``_conds``, ``_fits``); returns the figure paths."""
    from pathlib import Path

    from .plots import augmentation_shape, residual_spectrum, save

    d = Path(d)
    figs = [save(residual_spectrum(res["_spectra"], "Residual of the base fit, by perturbation"), d / "residual_spectrum.png"),
            save(_before_after_figure(res), d / "fit_before_after.png")]
    if res.get("augmentation"):
        figs.append(save(augmentation_shape(res["augmentation"]), d / "augmentation_shape.png"))
    for k in ("_spectra", "_conds", "_fits"):
        res.pop(k, None)
    return figs


def _before_after_figure(res):
    from .plots import sway_fit

    before, after = res["_fits"]
    fits, labels = [before], ["before"]
    eff = res["selected"] or res["best_candidate"] or (res.get("augmentation") or {}).get("effect")
    if after is not None:
        fits.append(after)
        labels.append(f"after (+{eff})")
    return sway_fit(res["_conds"], fits, title="Fit before and after adding the effect", labels=labels,
                    styles=("--", ":"))




def budget_sentence(budget) -> str:
    """What a time budget (a result's ``budget``: max_time_s, not_run, complete) left unrun, in
    one sentence; empty when there was none or it was enough."""
    from .fit.runner import budget_words

    if not budget or budget.get("complete"):
        return ""
    words = budget_words(budget["max_time_s"], budget["not_run"])
    return words[0].upper() + words[1:] + "; a resumed run (--resume) does them."


def run_fit_frf(path, out, eyes=("closed", "open"), discover=True, subjects=None, workers=None, resume=False,
                progress=True, executor="local", scheduler=None, fitted=None, max_iter=40, options=None, prior=True,
                prior_people=None, max_time=None) -> dict:
    """``deccasadi fit-frf``: fit the DEC model to the tilt FRFs in ``path`` (the schema of
    ``freiburg_np_frf.csv``, ``data/frf_files.py``) and write ``out/result.json`` (people,
    group fits, summary), ``people.jsonl`` (one line per person as it finishes; ``--resume``
    continues), figures and ``report.md``. ``max_time`` (s): the study's time budget
    (``frf_study``); what it left unrun is said in the report and ``summary["budget"]``."""
    import numpy as np

    from .data.io import ensure_writable_dir
    from .experiments.freiburg import load_freiburg
    from .experiments.frf_fit import ATYPICAL_Z, PRIOR_MIN_PEOPLE, frf_study
    from .plots import bode, frf_vaf_against_ceiling, population_z, save
    from .report import table, write_report, write_result

    d = ensure_writable_dir(out)
    data = load_freiburg(path=path)
    # a study-level problem with the data names the file
    res = frf_study(data, eyes=eyes, discover=discover, workers=workers, run_dir=d, resume=resume,
                    progress=progress, executor=executor, scheduler=scheduler, fitted=fitted, max_iter=max_iter,
                    subjects=subjects, prior=prior, prior_people=prior_people, max_time=max_time,
                    where="FRF study" if path is None else f"{path}: FRF study")
    eyes = tuple(res["group"])  # the requested eye conditions the data hold
    S = res["summary"]
    figs = [save(frf_vaf_against_ceiling(res["people"]), d / "frf_vaf_vs_ceiling.png")]
    zfig = ([save(population_z(res["people"], ATYPICAL_Z), d / "population_z.png")]
            if any(p.get("population_comparison") for p in res["people"]) else [])
    for e, g in res["group"].items():
        if "H_people_before" not in g:
            continue
        curves = [("measured", g["measured"], {"ls": "-", "marker": "o", "ms": 3}),
                  ("before (mean of the fits)", g["H_people_before"], {"ls": "--"}),
                  ("after", g["H_people_after"], {"ls": ":"})]
        figs.append(save(bode(curves, title=f"Group-mean tilt FRF, eyes {e}: measured and model "
                                           f"(frf_vaf {S.get(f'group_frf_vaf_before_{e}', float('nan')):.3f} before, "
                                           f"{S.get(f'group_frf_vaf_after_{e}', float('nan')):.3f} after)"),
                         d / f"bode_group_{e}.png"))
    for r in [p for p in res["people"] if p.get("success")][:2]:
        m = data[(r["subject"], r["eyes"])]
        from .experiments.frf_fit import as_complex

        curves = [("measured", m, {"ls": "-", "marker": "o", "ms": 3}),
                  ("fit", {k: as_complex(r["H"][f"{k[0]}_{k[1]}"]) for k in m}, {"ls": "--"})]
        figs.append(save(bode(curves, title=f"{r['subject']}, eyes {r['eyes']}: frf_vaf {r['frf_vaf']:.3f} "
                                           f"(ceiling {r['ceiling']:.3f})"), d / f"bode_{r['subject']}_{r['eyes']}.png"))
    shared_fig = []
    if S.get("systematic_heldout"):
        def _factor(by):
            return {(k.rsplit("_", 1)[0], float(k.rsplit("_", 1)[1])):
                    np.asarray(v["gain"]) * np.exp(1j * np.radians(v["phase_deg"])) for k, v in by["factor"].items()}

        styles = {"closed": {"ls": "-", "marker": "o", "ms": 3}, "open": {"ls": "--", "marker": "s", "ms": 3}}
        curves = [(f"eyes {e}, held out", _factor(v), styles.get(e, {})) for e, v in S["systematic_heldout"].items()]
        shared_fig = [save(bode(curves, title="Held-out amplitude: the misprediction the people share (measured / predicted; 1 = none)",
                                gain_label="factor K"), d / "shared_misprediction.png")]
    people = [{k: v for k, v in r.items() if k not in ("traceback",)} for r in res["people"]]
    write_result(d, {"people": people, "summary": S, "identifiability": res["identifiability"],
                     "group": {e: {k: v for k, v in g.items()} for e, g in res["group"].items()},
                     "population_effects": res.get("population_effects", [])},
                 options={"path": str(path), "eyes": list(eyes), "discover": discover, **(options or {})})

    def row(tag):
        x = S.get(tag) or {}

        def med(k):
            v = x.get(k) or {}
            return f"{v['median']:.3f} ({v['iqr'][0]:.2f}–{v['iqr'][1]:.2f})" if v.get("n") else "-"

        return [tag, x.get("frf_vaf_before", {}).get("n", 0), med("ceiling"), med("loo_group_mean"),
                med("frf_vaf_before"), med("frf_vaf_after"), med("heldout_frf_vaf"), med("other_amplitude"),
                f"{100 * x['beats_loo']:.0f} %" if x.get("beats_loo") is not None else "-",
                f"{100 * x['heldout_beats_loo']:.0f} %" if x.get("heldout_beats_loo") is not None else "-",
                ", ".join(f"{k} {v}" for k, v in (x.get("selected") or {}).items())]

    tab = table([row(t) for t in ("all", *[e for e in eyes if e in S])],
                ["", "n", "ceiling", "leave-one-out group mean", "frf_vaf before", "after", "held-out amplitude",
                 "own other amplitude × group ratio", "beats group mean in sample",
                 "held-out beats group mean", "selected"])
    pt = S.get("population_tests") or {}
    ptab = table([[k, v["n"], v["median_heldout_gain"], v["n_passing"], v["n_selected"], v["wilcoxon_p"]]
                  for k, v in pt.items()], ["effect", "people", "median held-out gain", "passing", "selected",
                                              "Wilcoxon p (gain > 0)"]) if pt else "not run"
    pe = S.get("population_effects") or {}
    perows = []
    for e, by in pe.items():
        for k, v in by.items():
            w, wo = v["heldout_frf_vaf_with"], v["heldout_frf_vaf_without"]
            vals = ", ".join(f"{pn} {x['median']:.3g}" for pn, x in v["values"].items() if x.get("n") and v["n"])
            if v.get("n_at_null"):
                vals += ("; " if vals else "") + f"the null for {v['n_at_null']} (not tested)"
            perows.append([f"{k} (eyes {e})", v["n"], vals,
                           f"{wo['median']:.3f}" if wo.get("n") else "-", f"{w['median']:.3f}" if w.get("n") else "-",
                           v["median_heldout_gain"], v["n_better"], v["wilcoxon_p"]])
    if perows:
        ptab += ("\n\nAt the population level (the effect's parameters at the median of the *other* people's fits on "
                 "both amplitudes, held fixed; the base fitted on one amplitude predicts the other):\n\n"
                 + table(perows, ["effect", "people", "value (median over people)", "held-out frf_vaf without",
                                  "with", "median held-out gain", "people better", "Wilcoxon p (gain > 0)"]))
    pri = S.get("prior") or {}
    ml_med = (S.get("all") or {}).get("frf_vaf_ml", {}).get("median")
    prior_txt = (" Every person's fits are MAP estimates under an empirical-Bayes population prior (centre and "
                 "spread of the other people's maximum-likelihood fits, from "
                 + ", ".join(f"{v} eyes {k}" for k, v in (pri.get("ml_fits") or {}).items()) + "; "
                 + f"{pri.get('people_with_prior')} person-eye fits had one); the maximum-likelihood fits themselves score a "
                 f"median in-sample frf_vaf of {ml_med:.3f}." if pri.get("used") and ml_med is not None else
                 " Maximum-likelihood person fits (no population prior)." if S["n"] else "")
    sy = S.get("systematic_heldout") or {}
    sytxt = ("What of the held-out amplitude's error the people share (each person's prediction times the *other* "
             "people's least-squares complex factor per signal and bin, systematic_heldout): "
             + "; ".join(f"eyes {e}: held-out frf_vaf {v['heldout_frf_vaf']['median']:.3f} → {v['corrected']['median']:.3f} "
                         f"(median gain {v['median_gain']:+.3f}, {v['n_better']} of {v['n']} better)" for e, v in sy.items())
             + ". A small gain bounds what any mechanism shared by the population could add to the held-out "
               "prediction (with few people the others' factor carries their noise and the gain can be negative)."
             if sy else "")
    unex = "\n\n".join(f"eyes {e}: " + ", ".join(f"{k} {100 * v:.0f} %" for k, v in (S.get(f"unexplained_{e}") or {}).items()
                                               if v is not None) for e in eyes)
    failed = failed_fits(res)
    ftxt = (" Failed: " + "; ".join(f"{r.get('subject')} eyes {r.get('eyes')} ({r.get('reason')})" for r in failed) + "."
            if failed else "")
    btxt = budget_sentence(S.get("budget"))
    ftxt += f" {btxt}" if btxt else ""
    atyp = []
    for e in eyes:
        a = (S.get(e) or {}).get("atypical") or {}
        if a.get("n"):
            by = ", ".join(f"{n} {c}" for n, c in a["by_parameter"].items()) or "none"
            atyp.append(f"eyes {e}: {a['n_any']} of {a['n']} person-eye fits have a parameter with |z| ≥ {ATYPICAL_Z:g} "
                        f"(a normal population would give {a['expected_any_normal']:.1f}); by parameter: {by}"
                        + (f"; {a['withdrawn_by_profile']} more had |z| ≥ {ATYPICAL_Z:g} at the fit's curvature and "
                           "not on the profile of their objective" if a.get("withdrawn_by_profile") else ""))
    listed = [f"- {r['subject']}, eyes {r['eyes']}: " + "; ".join(r["atypical"]) for r in res["people"] if r.get("atypical")]
    comp_txt = ("Each person's maximum-likelihood fit against the *other* people's with the same eye condition "
                "(the first pass of the population prior): per fitted parameter z = (θ̃ − the others' median) / "
                "sqrt(τ² + SE²), τ the others' spread less their estimation noise, SE the person's own standard "
                "error (a parameter their data do not determine is never atypical); θ̃ in log units for positive "
                "parameters. A parameter with |z| ≥ the threshold is confirmed on the profile of the person's "
                "objective (held at the others' median, the rest refitted: the SE a quadratic objective would need "
                "for that deviance, if larger) — the curvature alone misses a second valley. "
                "Atypical of *these* people, not a diagnosis: with healthy people as the reference, "
                f"|z| ≥ {ATYPICAL_Z:g} says where a person differs and by how much.\n\n" + "\n\n".join(atyp)
                + ("\n\n" + "\n".join(listed[:30]) + (f"\n- … and {len(listed) - 30} more (result.json, `atypical`)"
                                                        if len(listed) > 30 else "") if listed else "")
                if atyp else "Not made: it needs the first pass of maximum-likelihood fits (the population prior) "
                             f"and at least {PRIOR_MIN_PEOPLE + 1} people per eye condition.")
    write_report(d, "Tilt FRFs: fits, baselines and closing the loop", [
        ("Population", f"{S['n_ok']} of {S['n']} person-eye fits succeeded in {S['wall_s']:.0f} s.{ftxt} Fitted per person "
         f"(decided by the identifiability at the group fit): {S['fitted']}.{prior_txt} Medians (IQR):\n\n" + tab,
         [f.name for f in figs[:1]]),
        ("Group-mean FRFs", "frf_vaf of the mean of the people's model FRFs against the measured group mean: " +
         ", ".join(f"eyes {e} {S.get(f'group_frf_vaf_before_{e}', float('nan')):.3f} before, "
                   f"{S.get(f'group_frf_vaf_after_{e}', float('nan')):.3f} after" for e in eyes) +
         ". Gain ratio of the smaller to the larger amplitude below 0.4 Hz (measured / model): " +
         "; ".join(f"eyes {e}: " + ", ".join(f"{seg} {v['measured']:.2f} / {v['model']:.2f}"
                                             for seg, v in (S.get(f"gain_ratio_below_0.4Hz_{e}") or {}).items())
                   for e in eyes), [f.name for f in figs[1:]]),
        ("Each person against the other people", comp_txt, [f.name for f in zfig]),
        ("The loop", ptab, []),
        ("What stays unexplained", "Residual power relative to the measured FRF power, per segment and band:\n\n"
         + unex + ("\n\n" + sytxt if sytxt else ""), [f.name for f in shared_fig]),
    ])
    return res
