"""Close the loop on data with an undeclared effect: does discovery name it?

    python problems/close_the_loop.py [--quick] [--effects a,b,...] [--noise SD] --out RUN_DIR

For every library effect at its documented moderate magnitude, for clean data and for an
effect outside the library (torque_saturation): simulate the three BalRoom-like conditions
with the base parameters of a Table IIa subject (moved away from the start set) and white
measurement noise, run ``discover`` without telling it the effect, and tabulate the truth
against the selection, the error before and after, and the ranking.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from deccasadi.model.body import Body  # noqa: E402
from deccasadi.sim.synthetic import simulate_trial  # noqa: E402
from deccasadi.loop.discover import discover  # noqa: E402
from deccasadi.model.effects import EFFECTS, LIBRARY  # noqa: E402
from deccasadi.data.io import Trial  # noqa: E402
from deccasadi.model.parameters import ParameterSet  # noqa: E402

QUICK_FIT = ("g_fs", "g_ls", "g_ga", "td_a")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="8-s cycles, two conditions, 4 fitted base parameters")
    ap.add_argument("--effects", default=None, help="comma-separated; 'none' is clean data")
    ap.add_argument("--noise", type=float, default=2e-4)
    ap.add_argument("--preset", default="subject2")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    from deccasadi.data.io import ensure_writable_dir
    from deccasadi.runs import write_discovery_figures as write_figures
    from deccasadi.plots import error_before_after, save
    from deccasadi.report import table, write_report, write_result

    out = ensure_writable_dir(a.out)
    cases = a.effects.split(",") if a.effects else (["force_lag", "none", "torque_saturation"] if a.quick else
                                                      [*LIBRARY, "none", "torque_saturation"])
    body = Body.winter()
    truth = ParameterSet.from_preset(a.preset, body)
    period, conds = (8.0, ("low", "high")) if a.quick else (16.0, ("low", "med", "high"))
    results = {}
    for k, case in enumerate(cases):
        eff = () if case == "none" else (case,)
        vals = {} if case == "none" else EFFECTS[case].moderate
        trials = []
        for i, c in enumerate(conds):
            t, d, m = simulate_trial(truth, body, c, 8, a.noise, 100 * k + i, eff, vals, period=period)
            trials.append(Trial(f"<{case}:{c}>", t, d, m))
        kw = {"fitted": QUICK_FIT, "base": truth.replace(**{p: ParameterSet.from_preset("start")[p] for p in QUICK_FIT}),
              "n_refit": 2} if a.quick else {}
        res = discover(trials, run_dir=out / case, progress=True, **kw)
        write_figures(res, out / case)
        results[case] = res
        print(f"{case:22s} -> selected {res['selected']} (best {res['best_candidate']}, confidence "
              f"{res['confidence']}); E_tot {res['baseline']['objective']:.4g} -> {res['after']['objective']:.4g}")
    correct = sum((results[c]["selected"] == (None if c in ("none", "torque_saturation") else c)) for c in cases)
    rows = [[c, results[c]["selected"] or "-", results[c]["best_candidate"] or "-", results[c]["confidence"],
             results[c]["baseline"]["objective"], results[c]["after"]["objective"],
             ", ".join(r["effect"] for r in results[c]["ranking"][:3])] for c in cases]
    fig = save(error_before_after(results), out / "error_before_after.png")
    write_result(out, {"cases": results, "correct": correct, "n": len(cases)}, options=vars(a))
    write_report(out, "Closing the loop on data with an undeclared effect", [
        ("Result", f"{correct} of {len(cases)} cases answered correctly (the library effect named; nothing "
         "selected for clean data or for the effect outside the library).\n\n" +
         table(rows, ["truth", "selected", "best candidate", "confidence", "E_tot before", "E_tot after",
                      "top of ranking"]), [fig.name]),
        ("Per case", "Each case's residual spectrum and before/after fit are in its own directory: " +
         ", ".join(f"`{c}/`" for c in cases) + ".", [])])
    print(f"{correct}/{len(cases)} correct; wrote {out / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
