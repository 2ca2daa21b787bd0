"""Do the 95 % intervals cover the truth? Noisy self-fits with temporally correlated noise.

    python problems/coverage.py [--quick] [--presets subject1,subject3] [--replicates 40]
                                [--noise 2e-4] [--corr-time 0.1] [--workers N] --out RUN_DIR

For each preset, ``--replicates`` data sets (three 16-s BalRoom-like conditions, 8 cycles)
with exponentially correlated measurement noise (SD ``--noise`` rad, correlation time
``--corr-time`` s), each fitted with all 22 parameters from a start with every parameter
moved by ±30 % (not from the truth), and analysed at the fit (``fit/identifiability.py``:
sandwich covariance with the noise spectrum estimated from the individual cycles). The
coverage of each parameter's 95 % interval, over the replicates where the report called it
identifiable and the fit converged. ``--quick``: 3 replicates of one preset on 8-s cycles,
two conditions, six parameters (for the tests).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

# the repository's package before anything installed (a stale install would run other code), then _common
sys.path[:0] = [str(Path(__file__).resolve().parents[1]), str(Path(__file__).resolve().parent)]
from deccasadi.args import ArgumentParser, at_least, guarded, study_options  # noqa: E402
from _common import problem, synthetic_conditions  # noqa: E402

from deccasadi.model.parameters import FITTED, ParameterSet  # noqa: E402

QUICK_FIT = ("g_fs", "t_fs", "g_ls", "g_ga", "td_h", "td_a")


def _replicate(shared, index, payload):
    """One replicate (runs in a worker): simulate, fit, analyse."""
    from deccasadi.fit.identifiability import analyze
    from deccasadi.sim.simulator import Simulator

    preset, rep = payload
    truth = ParameterSet.from_preset(preset)
    sim = Simulator()
    conds = synthetic_conditions(truth, shared["noise"], 1000 + rep, shared["period"], 8, shared["conditions"], sim=sim,
                                 corr_time=shared["corr_time"])
    prob = problem(conds, truth, fitted=shared["fitted"], cycles=8)
    rng = np.random.default_rng(rep)
    start = {k: truth[k] * rng.uniform(0.7, 1.3) for k in prob.fitted}
    sol = prob.transcription(threads=1).solve(params_start={**prob.base.values, **start})
    idn = analyze(prob, sol.params, converged=sol.converged, reason=sol.reason)
    cover = {}
    for j, k in enumerate(prob.fitted):
        lo, hi = idn.ci95[j]
        cover[k] = {"identifiable": k in idn.identifiable, "covered": bool(lo <= truth[k] <= hi),
                    "rel_error": sol.params[k] / truth[k] - 1, "rel_se": float(idn.std_errors[j] / abs(idn.values[j]))}
    return {"index": index, "success": True, "preset": preset, "rep": rep, "converged": sol.converged,
            "status": sol.status, "noise_source": idn.noise_source, "cover": cover}


def main(argv=None):
    ap = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    study_options(ap, "3 replicates of one preset on 8-s cycles, two conditions, six parameters")
    ap.add_argument("--presets", default="subject1,subject3", help="comma-separated presets to replicate")
    ap.add_argument("--replicates", type=at_least(1), default=40, help="noisy replicates per preset")
    ap.add_argument("--noise", type=at_least(0.0, float), default=2e-4, help="measurement noise SD (rad)")
    ap.add_argument("--corr-time", type=at_least(0.0, float), default=0.1,
                    help="the noise's exponential correlation time (s)")
    a = ap.parse_args(argv)
    import os

    from deccasadi.data.io import ensure_writable_dir
    from deccasadi.fit.runner import run_tasks
    from deccasadi.plots import coverage_bars, save
    from deccasadi.report import table, write_report, write_result

    out = ensure_writable_dir(a.out)
    presets = a.presets.split(",")[:1] if a.quick else a.presets.split(",")
    reps = 3 if a.quick else a.replicates
    shared = {"noise": a.noise, "corr_time": a.corr_time, "period": 8.0 if a.quick else 16.0,
              "conditions": ("low", "high") if a.quick else ("low", "med", "high"),
              "fitted": QUICK_FIT if a.quick else FITTED}
    tasks = [(i, (p, r)) for i, (p, r) in enumerate((p, r) for p in presets for r in range(reps))]
    t0 = time.perf_counter()
    recs = run_tasks(_replicate, shared, tasks, workers=a.workers or min(len(tasks), os.cpu_count() or 1),
                     run_dir=out, progress=True, label="replicates", journal="replicates.jsonl")
    recs = sorted(recs, key=lambda r: r["index"])
    names = shared["fitted"]
    cov = {}
    for p in presets:
        rs = [r for r in recs if r.get("success") and r["preset"] == p and r["converged"]]
        cov[p] = {}
        for k in names:
            hit = [r["cover"][k]["covered"] for r in rs if r["cover"][k]["identifiable"]]
            cov[p][k] = {"n": len(hit), "coverage": float(np.mean(hit)) if hit else None}
    summary = {"presets": presets, "replicates": reps, "converged": {p: sum(1 for r in recs if r.get("success")
                                                                          and r["preset"] == p and r["converged"])
                                                                    for p in presets},
               "coverage": cov, "wall_s": time.perf_counter() - t0}
    # the band is judged on the (preset, parameter) pairs with at least 10 replicates; with none
    # (a --quick run, or no replicate converged) there is nothing to judge: None, not a vacuous True
    judged = [v for p in cov for v in cov[p].values() if v["coverage"] is not None and v["n"] >= 10]
    summary["pairs_judged"] = len(judged)
    summary["all_identifiable_in_90_98"] = all(0.90 <= v["coverage"] <= 0.98 for v in judged) if judged else None
    fig = save(coverage_bars(cov, names), out / "coverage.png")
    write_result(out, {"summary": summary, "replicates": recs}, options=vars(a))
    rows = [[p, k, v["n"], v["coverage"]] for p in presets for k, v in cov[p].items()]
    write_report(out, "Coverage of the 95 % intervals (correlated noise)", [
        ("Summary", f"{len(presets)} preset(s) × {reps} replicates, noise {a.noise} rad with correlation time "
         f"{a.corr_time} s; converged: {summary['converged']}. Coverage per parameter over the replicates where it was "
         "called identifiable:\n\n" + table(rows, ["preset", "parameter", "replicates", "coverage"]), [fig.name]),
    ])
    band = summary["all_identifiable_in_90_98"]
    print(f"converged {summary['converged']}; every identifiable parameter in [0.90, 0.98]: "
          + (f"{band} ({len(judged)} preset-parameter pairs with >= 10 replicates)" if judged else
             "not judged (no preset-parameter pair with >= 10 replicates)") + f"; wrote {out / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(guarded(main, Path(__file__).name))
