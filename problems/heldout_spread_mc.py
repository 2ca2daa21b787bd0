"""Monte Carlo check of the held-out condition's sampling spread (discovery's "cannot tell" rule).

    python problems/heldout_spread_mc.py [--quick] [--draws 40] [--effect force_lag] [--scale 1]
        [--noise 3e-4] [--period 4] [--candidates force_lag,activation_lag] [--noisy all|fit|C]
        [--resume] --out RUN_DIR

Discovery judges a candidate on the held-out condition C (the largest tilt) by the change of its
error there against the base's, E_C(candidate) − E_C(base), and calls that change informative only
beyond twice its sampling spread: the two models' fits without C carry the noise of their data
(one noise: the same data) into their predictions of C (``discover._estimate_spread``,
linearized), and C's own noise enters the difference of the two predictions
(``discover._spread``); those two parts' variances are added. This study
draws the measurement noise again and again on one truth (three BalRoom-like conditions of
``--period`` s, 8 cycles, four base parameters fitted — the tests' size): per draw it fits the
base and each candidate on the conditions without C (warm from their noise-free fits), takes
their errors on C, and computes the spread discovery would quote from that draw's A/B split.
The empirical SD of the differences over the draws is what the quoted spread estimates; the
report gives the ratio of the quoted spread's median to it, each model's own share, and the
correlation of the two models' errors (both fits see the same noise, which the sum of variances
ignores). ``--noisy fit`` or ``C`` draws the noise in one place only, to take the parts apart.

RUN_DIR holds draws.jsonl (a line per finished draw: ``--resume`` keeps them and goes on),
result.json, report.md and spread.png.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from deccasadi.args import ArgumentParser, at_least, guarded, study_options  # noqa: E402

FIT = ("g_fs", "g_ls", "g_ga", "td_a")
CONDS = ("low", "med", "high")  # C: the last, the largest tilt (as discovery chooses it)


def setup(effect: str, scale: float):
    """(body, truth, the effect's values): the thesis' subject 2 with ``effect`` at ``scale`` ×
    its documented moderate magnitude (a nuisance such as τ_tf too)."""
    from deccasadi.model.body import Body
    from deccasadi.model.effects import EFFECTS
    from deccasadi.model.parameters import ParameterSet

    body = Body.winter()
    return body, ParameterSet.from_preset("subject2", body), {pn: float(scale * v)
                                                              for pn, v in EFFECTS[effect].moderate.items()}


def trials_of(a, body, truth, values, draw):
    """The three trials of noise draw ``draw`` (None: noise-free)."""
    from deccasadi.data.io import Trial
    from deccasadi.sim.synthetic import simulate_trial

    out = []
    for i, c in enumerate(CONDS):
        t, d, m = simulate_trial(truth, body, c, 8, 0.0 if draw is None else a.noise, 7919 * (draw or 0) + i,
                                 (a.effect,), values, period=a.period)
        out.append(Trial(f"<{c}>", t, d, m))
    return out


def one_draw(a, body, truth, values, names, draw, starts):
    """Per model in ``names``: its fit without C (warm from ``starts``), its error on C and its part
    of the quoted spread; per candidate, the C-noise part of its difference with the base."""
    from deccasadi.loop import discover as D
    from deccasadi.model.effects import EFFECTS

    noisy = trials_of(a, body, truth, values, draw)
    clean = trials_of(a, body, truth, values, None) if draw is not None and a.noisy != "all" else noisy
    cA, cB = D.cycle_split(8)
    # the quoted spread from the noisy draw's A/B split, as discovery has it, wherever the noise is put
    s2 = D._relative_noise(D._conditions(noisy, 0.01, cA), D._conditions(noisy, 0.01, cB), len(cA), len(cB))
    s2C = {k: v * len(cA) / (len(cA) + len(cB)) for k, v in s2.items()}
    condsA = D._conditions(noisy if a.noisy in ("all", "fit") else clean, 0.01, cA)
    condC = D._conditions(noisy if a.noisy in ("all", "C") else clean, 0.01, None)[-1]
    out, preds = {}, {}
    for name in names:
        e = EFFECTS.get(name)
        eff = (name,) if e else ()
        bp = truth.replace(**e.null()) if e else truth
        fitted = FIT + (e.param_names if e else ())
        pf = D._problem(condsA[:-1], bp, fitted, eff, 8)
        ms = pf.transcription(threads=1)
        sol = ms.solve(params_start={**dict(zip(ms.model.param_names, ms.p_base)), **starts[name]})
        theta = {k: float(sol.params[k]) for k in fitted}
        pc = D._problem([condC], bp, fitted, eff, 8)
        out[name] = {"params": theta, "E_C": D._ssr_against(pc, theta, [condC])[0], "status": sol.status}
        if draw is None:  # the noise-free fits: only the draws' starts
            continue
        preds[name] = D._prediction(name, theta, [condC], truth, FIT, 8)
        rows = D._spread_rows(pf, theta, pc, s2)
        out[name]["sd_fit"] = D._spread_of(rows)
        if name == "base":
            rows_base = rows
        else:  # discovery's: the two fits' part of the difference (one noise), and C's own noise
            out[name]["sd_fit_difference"] = D._spread_of(rows, rows_base)
            out[name]["sd_noise"] = D._spread(preds[name], preds["base"], [condC], s2C)
    return out


def summarize(records, names) -> dict:
    """Per candidate: the empirical SD of E_C(candidate) − E_C(base) over the draws, the quoted
    spread's median and their ratio, and the share of draws the rule calls informative."""
    b = np.array([r["base"]["E_C"] for r in records])
    res = {"base": {"sd_E_C": float(np.std(b, ddof=1)),
                    "quoted_sd_fit_median": float(np.median([r["base"]["sd_fit"] for r in records]))}}
    for n in names[1:]:
        c = np.array([r[n]["E_C"] for r in records])
        d = c - b
        quoted = np.array([np.hypot(r[n]["sd_fit_difference"], r[n]["sd_noise"]) for r in records])
        # the two fits' parts added as if independent (discovery's rule until the forty-first stop)
        added = np.array([np.sqrt(r[n]["sd_fit"] ** 2 + r["base"]["sd_fit"] ** 2 + r[n]["sd_noise"] ** 2)
                          for r in records])
        sd = float(np.std(d, ddof=1))
        res[n] = {"sd_E_C": float(np.std(c, ddof=1)),
                  "quoted_sd_fit_median": float(np.median([r[n]["sd_fit"] for r in records])),
                  "quoted_sd_noise_median": float(np.median([r[n]["sd_noise"] for r in records])),
                  "mean_difference": float(np.mean(d)), "sd_difference": sd,
                  "quoted_spread_median": float(np.median(quoted)),
                  "ratio_quoted_to_empirical": float(np.median(quoted) / sd) if sd > 0 else None,
                  "added_spread_median": float(np.median(added)),
                  "ratio_added_to_empirical": float(np.median(added) / sd) if sd > 0 else None,
                  "corr_with_base": float(np.corrcoef(c, b)[0, 1]) if np.std(c) > 0 and np.std(b) > 0 else None,
                  "informative_share": float(np.mean(np.abs(d) >= 2 * quoted))}
    return res


def main(argv=None):
    ap = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    study_options(ap, "3 draws", workers=False, resume="keep the draws already in OUT/draws.jsonl")
    ap.add_argument("--draws", type=at_least(2), default=40, help="noise draws (default 40)")
    ap.add_argument("--effect", default="force_lag", help="the library effect in the truth (default force_lag)")
    ap.add_argument("--scale", type=at_least(0.0, float, strict=True), default=1.0,
                    help="its size, × its documented moderate magnitude (default 1)")
    ap.add_argument("--noise", type=at_least(0.0, float, strict=True), default=3e-4,
                    help="measurement noise SD, rad (default 3e-4)")
    ap.add_argument("--period", type=at_least(0.0, float, strict=True), default=4.0, help="cycle length, s (default 4)")
    ap.add_argument("--candidates", default="force_lag,activation_lag",
                    help="the library effects judged against the base, comma-separated")
    ap.add_argument("--noisy", choices=("all", "fit", "C"), default="all",
                    help="where the noise is drawn: the fitted conditions and C (discovery's case), or one of them")
    a = ap.parse_args(argv)
    from deccasadi.data.io import ensure_writable_dir
    from deccasadi.errors import InputError
    from deccasadi.model.effects import EFFECTS
    from deccasadi.plots import save
    from deccasadi.report import table, write_report, write_result

    cands = [n for n in a.candidates.split(",") if n]
    for opt, n in [("--effect", a.effect)] + [("--candidates", n) for n in cands]:
        if n not in EFFECTS or not EFFECTS[n].library:
            known = ", ".join(sorted(x for x in EFFECTS if EFFECTS[x].library))
            raise InputError(f"{opt}: {n!r} is not a library effect (one of {known})")
    draws = 3 if a.quick else a.draws
    out = ensure_writable_dir(a.out)
    journal = out / "draws.jsonl"
    body, truth, values = setup(a.effect, a.scale)
    names = ["base"] + cands
    ref = one_draw(a, body, truth, values, names, None,
                   {n: {k: truth[k] for k in FIT} | ({} if n == "base" else EFFECTS[n].null()) for n in names})
    starts = {n: ref[n]["params"] for n in names}  # every draw's fits start at the noise-free fits
    done = {}
    if a.resume and journal.exists():
        for line in journal.read_text().splitlines():
            r = json.loads(line)
            done[r["draw"]] = r
    with journal.open("a" if a.resume else "w") as fh:
        for k in range(1, draws + 1):
            if k not in done:
                done[k] = {"draw": k, **one_draw(a, body, truth, values, names, k, starts)}
                fh.write(json.dumps(done[k]) + "\n")
                fh.flush()
                print(f"draw {k}: " + "  ".join(f"{n} E_C {done[k][n]['E_C']:.5g}" for n in names), flush=True)
    recs = [done[k] for k in sorted(done) if k <= draws]
    models = summarize(recs, names)
    fig = save(_figure(recs, names, models), out / "spread.png")
    write_result(out, {"effect": a.effect, "values": values, "draws": len(recs),
                       "noise_free_E_C": {n: ref[n]["E_C"] for n in names}, "models": models}, options=vars(a))
    rows = [[n, m["mean_difference"], m["sd_difference"], m["quoted_spread_median"], m["ratio_quoted_to_empirical"],
             m["ratio_added_to_empirical"], m["corr_with_base"], m["informative_share"]]
            for n, m in models.items() if n != "base"]
    write_report(out, "The held-out condition's sampling spread, by Monte Carlo", [
        ("Setting", f"Truth: subject 2 with {a.effect} {values}; noise {a.noise:g} rad ({a.noisy}); "
                    f"{len(recs)} draws; cycles of {a.period:g} s; C = the {CONDS[-1]} condition.", []),
        ("Quoted against empirical", table(rows, ["candidate", "mean E_C − E_C(base)", "empirical SD",
                                                  "quoted (median)", "quoted / empirical",
                                                  "parts added as independent / empirical", "corr. with base",
                                                  "informative share"])
         + "\n\nQuoted: discovery's spread (the two fits' part of the difference from one noise, and the "
           "held-out condition's own noise); added as independent: each fit's part alone, the variances added.",
         [fig.name])])
    return 0


def _figure(recs, names, models):
    """Each candidate's E_C − E_C(base) over the draws, with ± twice the quoted spread's median."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(names) - 1, figsize=(4.2 * (len(names) - 1), 3.4), squeeze=False)
    for ax, n in zip(axes[0], names[1:]):
        d = np.array([r[n]["E_C"] - r["base"]["E_C"] for r in recs])
        m = models[n]
        ax.hist(d, bins=max(5, len(d) // 4), color="0.6")
        for s in (-2, 2):
            ax.axvline(m["mean_difference"] + s * m["quoted_spread_median"], color="C0",
                       label="± 2 quoted" if s > 0 else None)
            ax.axvline(m["mean_difference"] + s * m["sd_difference"], color="C3", ls="--",
                       label="± 2 empirical SD" if s > 0 else None)
        ax.set_title(n, fontsize=9)
        ax.set_xlabel("E_C − E_C(base)")
        ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


if __name__ == "__main__":
    sys.exit(guarded(main, Path(__file__).name))
