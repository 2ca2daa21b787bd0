"""The thesis' fits to six subjects, on synthetic data made from the Table IIa subject presets.

    python problems/six_subjects.py [--quick] [--starts K] [--noise SD] [--seed S] --out RUN_DIR

For each preset subject1..subject6: simulate the three BalRoom-like conditions with white
measurement noise, fit all 22 parameters from K random starts around the thesis' start
values (one parameter set for the three conditions, Eq. 7), and report a table like
Table IIa (parameters, mean and sd over subjects, next to the true values), one like
Table IIb (VAF per condition and segment), and sway figures like Figs. 9 and 10.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

# the repository's package before anything installed (a stale install would run other code), then _common
sys.path[:0] = [str(Path(__file__).resolve().parents[1]), str(Path(__file__).resolve().parent)]
from deccasadi.args import ArgumentParser, at_least, guarded, study_options  # noqa: E402
from _common import FULL, QUICK, problem, synthetic_conditions  # noqa: E402

from deccasadi.model.parameters import FITTED, ParameterSet  # noqa: E402


def main(argv=None):
    ap = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    study_options(ap, "two subjects, 8-s cycles, 4 cycles, 1 start", workers=False)
    ap.add_argument("--starts", type=at_least(1), default=None, help="random starts per subject (default 3)")
    ap.add_argument("--noise", type=at_least(0.0, float), default=2e-4, help="measurement noise SD (rad)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the noise and the starts")
    a = ap.parse_args(argv)
    from deccasadi.data.io import ensure_writable_dir
    from deccasadi.plots import save, sway_fit
    from deccasadi.report import table, write_report, write_result

    out = ensure_writable_dir(a.out)
    st = QUICK if a.quick else FULL
    subjects = [1, 2] if a.quick else [1, 2, 3, 4, 5, 6]
    starts = a.starts or (1 if a.quick else 3)
    rows, fits, figs = {}, {}, []
    for i in subjects:
        truth = ParameterSet.from_preset(f"subject{i}")
        conds = synthetic_conditions(truth, a.noise, a.seed + i, st["period"], st["cycles"])
        prob = problem(conds, ParameterSet.from_preset("start"), cycles=st["cycles"])
        res = prob.fit("ipopt", starts=starts, seed=a.seed + i, progress=True, run_dir=out / f"subject{i}")
        fits[i] = res
        print(f"subject{i}: {res['message']}; mean VAF "
              f"{100 * np.mean([v for d in res['vaf'].values() for v in d.values()]):.2f} %")
        if i == 1 or i == subjects[-1]:
            ev = prob.evaluate(res["params"])
            fitted = {s.condition: s.average() for s in ev["simulations"]}
            figs.append(save(sway_fit(prob.conditions, fitted, title=f"subject{i}: measured (synthetic) and fitted sway "
                                      "(like Fig. 9)"), out / f"sway_subject{i}.png"))
            # like Fig. 10: a 4-s window of all three conditions
            import matplotlib.pyplot as plt

            fig, axes = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
            for c in prob.conditions:
                t = c.stimulus.time()
                m = (t >= 4) & (t < 8)
                for ax, key in zip(axes, ("TS", "LS")):
                    ln, = ax.plot(t[m], np.degrees(c.measured[key][m]), "-", label=f"{c.name} measured")
                    ax.plot(t[m], np.degrees(fitted[c.name][key][m]), "--", color=ln.get_color(), label=f"{c.name} fitted")
                    ax.set_ylabel(f"{key} (deg)")
            axes[1].set_xlabel("time in cycle (s)")
            axes[0].legend(fontsize=7, ncol=3)
            fig.suptitle(f"subject{i}: 4-s window of the three conditions (like Fig. 10)")
            figs.append(save(fig, out / f"window_subject{i}.png"))
        rows[i] = res
    # Table IIa-like: fitted parameters per subject with the truth
    head = ["param"] + [f"s{i} fit (true)" for i in subjects] + ["mean (sd) of fits"]
    t2a = []
    for n in FITTED:
        vals = [fits[i]["params"][n] for i in subjects]
        t2a.append([n] + [f"{fits[i]['params'][n]:.3g} ({ParameterSet.from_preset(f'subject{i}')[n]:.3g})"
                          for i in subjects] + [f"{np.mean(vals):.3g} ({np.std(vals):.2g})"])
    t2b = []
    for c in ("low", "med", "high"):
        for seg in ("LS", "TS"):
            t2b.append([c, seg] + [f"{100 * fits[i]['vaf'][c][seg]:.2f}" for i in subjects])
    within = {i: sum(abs(fits[i]["params"][n] / ParameterSet.from_preset(f"subject{i}")[n] - 1) < 0.05 for n in FITTED)
              for i in subjects}
    result = {"subjects": {f"subject{i}": {"params": fits[i]["params"], "vaf": fits[i]["vaf"],
                                           "objective": fits[i]["objective"], "within_5pct": within[i],
                                           "status": fits[i]["status"], "wall_s": fits[i]["wall_s"]}
                           for i in subjects},
              "settings": {"noise_sd_rad": a.noise, "starts": starts, **st}}
    write_result(out, result, options=vars(a), seed=a.seed)
    write_report(out, "Six synthetic subjects (Table IIa presets)", [
        ("Fitted parameters (like Table IIa)", table(t2a, head), []),
        ("VAF % per condition and segment (like Table IIb)", table(t2b, ["condition", "signal"] +
                                                                    [f"s{i}" for i in subjects]), []),
        ("Parameters within 5 % of the truth", ", ".join(f"subject{i}: {within[i]}/22" for i in subjects),
         [f.name for f in figs]),
    ])
    print(f"wrote {out / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(guarded(main, Path(__file__).name))
