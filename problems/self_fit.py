"""The self-fit study: parameter recovery from five starts (like Fig. 11) and identifiability.

    python problems/self_fit.py [--quick] [--preset subject1] [--starts 5] [--mc N] --out RUN_DIR

Noise-free data from a preset; starts drawn within ±30 % of the truth; recovery plot of every
start (estimate / truth); the identifiability report at the best fit (singular values,
correlation matrix, intervals, weak directions in words); with --mc N, a Monte Carlo check of
the 95 % intervals' coverage on N noisy self-fits.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


# the repository's package before anything installed (a stale install would run other code), then _common
sys.path[:0] = [str(Path(__file__).resolve().parents[1]), str(Path(__file__).resolve().parent)]
from deccasadi.args import ArgumentParser, at_least, guarded, study_options  # noqa: E402
from _common import FULL, QUICK, problem, synthetic_conditions  # noqa: E402

from deccasadi.model.parameters import FITTED, ParameterSet  # noqa: E402


def main(argv=None):
    ap = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    study_options(ap, "8-s cycles, 4 cycles, 2 starts", workers=False)
    ap.add_argument("--preset", default="subject1", help="the truth (a preset)")
    ap.add_argument("--starts", type=at_least(1), default=5, help="random starts within ±30 %% of the truth")
    ap.add_argument("--mc", type=at_least(0), default=0, help="noisy replicates for the coverage check")
    ap.add_argument("--noise", type=at_least(0.0, float), default=5e-4, help="measurement noise SD of the replicates (rad)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the starts and the noise")
    a = ap.parse_args(argv)
    from deccasadi.fit.identifiability import analyze
    from deccasadi.data.io import ensure_writable_dir
    from deccasadi.plots import correlation_heatmap, recovery, save, singular_values
    from deccasadi.report import table, write_report, write_result

    out = ensure_writable_dir(a.out)
    st = QUICK if a.quick else FULL
    starts = 2 if a.quick else a.starts
    truth = ParameterSet.from_preset(a.preset)
    conds = synthetic_conditions(truth, 0.0, a.seed, st["period"], st["cycles"])
    prob = problem(conds, truth, cycles=st["cycles"])
    pts = prob.starts(starts, a.seed, center={n: truth[n] for n in FITTED})
    res = prob.fit("ipopt", start_points=pts, progress=True, run_dir=out)
    ident = analyze(prob, res["params"])
    ests = [r["params"] for r in res["starts"] if r.get("params")]
    figs = [save(recovery(ests, truth.values, FITTED, title=f"Recovery from {starts} starts within ±30 % "
                          f"({a.preset}, noise-free; like Fig. 11)"), out / "recovery.png"),
            save(singular_values(ident.singular_values), out / "singular_values.png"),
            save(correlation_heatmap(ident.correlation, FITTED), out / "correlation.png")]
    best = res["params"]
    err = {n: best[n] / truth[n] - 1 for n in FITTED}
    rows = [[n, truth[n], best[n], f"{100 * err[n]:+.3f} %", "yes" if n in ident.identifiable else "no"] for n in FITTED]
    mc = None
    if a.mc:
        hits, tot = 0, 0
        for rep in range(a.mc):
            nc = synthetic_conditions(truth, a.noise, 1000 + rep, st["period"], st["cycles"])
            pr = problem(nc, truth, cycles=st["cycles"])
            sol = pr.transcription().solve(params_start={**pr.base.values, **{n: truth[n] for n in FITTED}})
            idn = analyze(pr, sol.params)
            for n, (lo, hi) in zip(FITTED, idn.ci95):
                if n in idn.identifiable:
                    hits += lo <= truth[n] <= hi
                    tot += 1
        mc = {"replicates": a.mc, "intervals": tot, "covered": hits, "coverage": hits / max(tot, 1)}
        print(f"coverage of 95 % intervals (identifiable parameters): {hits}/{tot}")
    within1 = [n for n in ident.identifiable if abs(err[n]) < 0.01]
    result = {"params": best, "truth": {n: truth[n] for n in FITTED}, "relative_error": err,
              "vaf": res["vaf"], "starts": [{k: r.get(k) for k in ("index", "status", "objective", "params", "wall_s")}
                                            for r in res["starts"]],
              "identifiability": ident.to_json(), "identifiable_within_1pct": within1, "monte_carlo": mc}
    write_result(out, result, options=vars(a), seed=a.seed)
    vmin = min(min(d.values()) for d in res["vaf"].values())
    write_report(out, f"Self-fit of {a.preset} (noise-free)", [
        ("Recovery", f"Best of {starts} starts: lowest VAF {100 * vmin:.4f} %. {len(ident.identifiable)} parameters "
         f"called identifiable; {len(within1)} of them recovered within 1 %.\n\n" +
         table(rows, ["parameter", "truth", "estimate", "error", "identifiable"]), [figs[0].name]),
        ("Identifiability", ident.summary().replace("\n", "\n\n"), [figs[1].name, figs[2].name]),
        ("Coverage", str(mc) if mc else "not run (use --mc N)", []),
    ])
    print(f"VAF >= {100 * vmin:.4f} %; identifiable {len(ident.identifiable)}, within 1 %: {len(within1)}")
    return 0


if __name__ == "__main__":
    sys.exit(guarded(main, Path(__file__).name))
