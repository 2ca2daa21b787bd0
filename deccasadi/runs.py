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
            executor="local", scheduler=None, body=None, options=None, identifiability=True):
    """Fit trial files and write the run directory; returns the result."""
    from .model.dec import ModelSpec
    from .fit.identify import IdentificationProblem
    from .data.io import ensure_writable_dir
    from .plots import save, sway_fit
    from .report import table, write_report, write_result

    ensure_writable_dir(out)
    prob = IdentificationProblem.from_trials(trials, body=body, spec=ModelSpec())
    res = prob.fit(method, starts=starts, seed=seed, workers=workers, run_dir=out, resume=resume, progress=progress,
                   executor=executor, scheduler=scheduler, **(options or {}))
    d = Path(out)
    result = res.to_json()
    figs = []
    if res.get("params"):
        ev = prob.evaluate(res["params"])
        fitted = {s.condition: s.average(prob.skip) for s in ev["simulations"]}
        figs.append(save(sway_fit(prob.conditions, fitted, title=f"Measured and fitted sway ({method})"),
                         d / "fit.png"))
        if identifiability:
            from .fit.identifiability import analyze

            try:
                result["identifiability"] = analyze(prob, res["params"]).to_json()
            except Exception as e:  # reported, never sinks the run
                result["identifiability"] = {"error": f"{type(e).__name__}: {e}"}
    result["trials"] = [str(t) for t in trials]
    write_result(d, result, options={"method": method, "starts": starts, "workers": workers, **(options or {})},
                 seed=seed)
    rows = [[c, f"{100 * v['LS']:.2f}", f"{100 * v['TS']:.2f}"] for c, v in (res.get("vaf") or {}).items()]
    write_report(d, f"Fit ({method}, {starts} start(s), seed {seed})", [
        ("Result", f"{res['message']}. E_tot = {res.get('objective')}\n\n" + table(rows, ["condition", "VAF LS %", "VAF TS %"]),
         [f.name for f in figs]),
        ("Parameters", table([[k, v] for k, v in (res.get("params") or {}).items()], ["parameter", "value"]), []),
    ])
    return res, result


def run_discover(paths, out, starts=1, seed=0, progress=True, resume=False, workers=None, executor="local",
                 scheduler=None, **kw) -> dict:
    """CLI entry: read trials, discover, write ``out/result.json``, figures and ``report.md``
    (``kw`` go to :func:`discover`: fitted, base, n_refit, effects)."""
    from .data.io import ensure_writable_dir, read_trials
    from .report import table, write_report, write_result

    trials = read_trials(paths)
    d = ensure_writable_dir(out)
    res = discover(trials, starts=starts, seed=seed, run_dir=d, resume=resume, progress=progress, workers=workers,
                   executor=executor, scheduler=scheduler, **kw)
    figs = write_discovery_figures(res, d)
    write_result(d, res, options={"starts": starts, "n_refit": 3}, seed=seed)
    rows = [[r["effect"], f"{r['score']:.3g}", f"{r['p_value']:.2g}", f"{r['match']:.2f}"] for r in res["ranking"]]
    crow = [[c["effect"], c.get("delta_bic"), c.get("heldout_gain"), c.get("explained_fraction"), c.get("passes")]
            for c in res["candidates"]]
    write_report(d, "Discovery", [
        ("Verdict", res["verdict"], []),
        ("Error before and after", f"E_tot before {res['baseline']['objective']:.4g}, after {res['after']['objective']:.4g}",
         [f.name for f in figs[1:]]),
        ("Residual", "Power of the base fit's residual by perturbation pathway: " +
         ", ".join(f"{k} {100 * v:.0f} %" for k, v in res["residual"]["pooled"]["by_input"].items()), [figs[0].name]),
        ("Ranking (score test)", table(rows, ["effect", "score", "p", "match"]), []),
        ("Refitted candidates", table(crow, ["effect", "ΔBIC", "held-out gain", "explained", "passes"]), []),
    ])
    return res


def write_discovery_figures(res: dict, d) -> list:
    """Write the residual spectrum and the before/after fit of a :func:`discover` result into ``d`` and
    drop the result's non-JSON members (``_spectra``, ``_conds``, ``_fits``); returns the figure paths."""
    from pathlib import Path

    from .plots import residual_spectrum, save

    d = Path(d)
    figs = [save(residual_spectrum(res["_spectra"], "Residual of the base fit, by perturbation"), d / "residual_spectrum.png"),
            save(_before_after_figure(res), d / "fit_before_after.png")]
    for k in ("_spectra", "_conds", "_fits"):
        res.pop(k, None)
    return figs


def _before_after_figure(res):
    from .plots import sway_fit

    before, after = res["_fits"]
    fits, labels = [before], ["before"]
    eff = res["selected"] or res["best_candidate"]
    if after is not None:
        fits.append(after)
        labels.append(f"after (+{eff})")
    return sway_fit(res["_conds"], fits, title="Fit before and after adding the effect", labels=labels,
                    styles=("--", ":"))


