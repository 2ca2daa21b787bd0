"""Recovery from where a user starts: random truths far from the start preset.

    python problems/recovery.py [--quick] [--truths 8] [--starts 4] [--seed 0] [--method ipopt] [--workers N] [--resume] --out RUN_DIR

Each truth draws every fitted parameter log-uniformly between 0.5× the smallest and 2× the
largest of the six Table IIa subjects' values (clipped to the bounds; a truth that falls in
any condition is redrawn). Its noise-free BalRoom-like data (three 16-s conditions, 8 cycles)
are fitted from the ``start`` preset with ``--starts`` starts (each parameter in ±30 %
of its start value) by ``--method`` (the package's default ``ipopt``, or a peer such as
``lsq_exact``: the same truths, starts and convergence test, for comparing formulations). Per truth: whether the best start converged (``solver.py``), its lowest
VAF, the parameters within 1 % and 5 % of the truth, and whether every parameter the
identifiability report calls identifiable is within 1 % and inside its 95 % interval, and how far
the truth's noise-free cycles are from a periodic steady state (``loop.residuals.cycle_deviation``;
a truth that oscillates or drifts by itself: its cycle-to-cycle change is exactly reproducible
from rest at the truth, but a fit that ends elsewhere takes it for noise, and then the
interval, not 1 %, is what the report promises; docs/model.md, "Are the cycles periodic?"). ``--quick``: 2 truths, 2 starts,
8-s cycles, 4 cycles, two conditions (for the tests).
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
from _common import FULL, QUICK, problem, synthetic_conditions  # noqa: E402

from deccasadi.errors import FallError  # noqa: E402
from deccasadi.fit.identify import METHODS  # noqa: E402
from deccasadi.model.parameters import FITTED, PRESETS, REGISTRY, ParameterSet  # noqa: E402


def draw_truth(rng, td_min: float) -> dict:
    """One random truth: log-uniform between 0.5 × min and 2 × max of the six subjects."""
    out = {}
    for n in FITTED:
        vals = [PRESETS[f"subject{i}"][n] for i in range(1, 7)]
        lo, hi = 0.5 * min(vals), 2.0 * max(vals)
        p = REGISTRY[n]
        lo, hi = max(lo, p.lower, td_min if p.kind == "delay" else 0.0, 1e-12), min(hi, p.upper)
        out[n] = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
    return out


def main(argv=None):
    ap = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    study_options(ap, "2 truths, 2 starts, 8-s cycles, 4 cycles, two conditions",
                  resume="keep the starts already in OUT/truthK/starts.jsonl (the analysis is redone)")
    ap.add_argument("--truths", type=at_least(1), default=8, help="random truths to recover")
    ap.add_argument("--starts", type=at_least(1), default=4, help="random starts within ±30 %% of the start preset, per truth")
    ap.add_argument("--seed", type=int, default=0, help="seed of the truths and the starts")
    ap.add_argument("--method", default="ipopt", choices=METHODS, help="fitting method")
    a = ap.parse_args(argv)
    from deccasadi.fit.identifiability import analyze
    from deccasadi.loop.residuals import cycle_deviation
    from deccasadi.data.io import ensure_writable_dir
    from deccasadi.model.dec import ModelSpec
    from deccasadi.plots import recovery_truths, save
    from deccasadi.report import table, write_report, write_result
    from deccasadi.sim.simulator import Simulator

    out = ensure_writable_dir(a.out)
    st = QUICK if a.quick else FULL
    n_truths, n_starts = (2, 2) if a.quick else (a.truths, a.starts)
    conds_names = ("low", "high") if a.quick else ("low", "med", "high")
    rng = np.random.default_rng(a.seed)
    sim = Simulator(ModelSpec())
    start = ParameterSet.from_preset("start")
    rows, results, t0 = [], [], time.perf_counter()
    for k in range(n_truths):
        for attempt in range(50):  # a truth that falls is redrawn
            tv = draw_truth(rng, sim.spec.td_min)
            truth = start.replace(**tv)
            try:
                conds = synthetic_conditions(truth, 0.0, a.seed + k, st["period"], st["cycles"], conds_names, sim=sim)
                break
            except FallError:
                continue
        prob = problem(conds, start, cycles=st["cycles"])  # fitted from the start preset
        pts = prob.starts(n_starts, a.seed + k)
        res = prob.fit(a.method, start_points=pts, workers=a.workers, run_dir=out / f"truth{k}", progress=False,
                       resume=a.resume)
        best = res["starts"][res["best_index"]] if res.get("params") else {}
        rec = {"truth": tv, "draws": attempt + 1, "converged": bool(best.get("converged")),
               "status": best.get("status"), "vaf_min": None, "params": res.get("params")}
        if res.get("params"):
            rec["vaf_min"] = float(min(min(v.values()) for v in res["vaf"].values()))
            err = {n: res["params"][n] / tv[n] - 1 for n in FITTED}
            rec["relative_error"] = err
            rec["within_1pct"] = sum(abs(e) < 0.01 for e in err.values())
            rec["within_5pct"] = sum(abs(e) < 0.05 for e in err.values())
            if rec["converged"]:
                ident = analyze(prob, res["params"], converged=True, alternatives=res.other_converged())
                rec["lack_of_fit"] = ident.lack_of_fit
                rec["identifiable"] = ident.identifiable
                rec["identifiable_within_1pct"] = all(abs(err[n]) < 0.01 for n in ident.identifiable)
                rec["identifiable_worst_error"] = max((abs(err[n]) for n in ident.identifiable), default=0.0)
                ci = dict(zip(ident.names, ident.ci95))
                rec["identifiable_in_interval"] = all(ci[n][0] <= tv[n] <= ci[n][1] for n in ident.identifiable)
            else:
                rec["identifiable"] = None
                rec["identifiable_within_1pct"] = None
                rec["identifiable_in_interval"] = None
            rec["starts_converged"] = sum(bool(s.get("converged")) for s in res["starts"])
        # noise-free data that are not a periodic steady state (the truth's own sustained oscillation
        # or drift): a fit that does not reproduce it takes it for noise (docs/model.md, "Are the
        # cycles periodic?")
        devs = {f"{c.name}:{key}": cycle_deviation(c.cycles[key]) for c in prob.conditions for key in ("LS", "TS")}
        rec["cycle_deviation"] = max(devs.values(), key=lambda d: d["relative"])
        rec["not_periodic"] = [k for k, d in devs.items() if d["sustained"]]
        rec["periodic"] = not rec["not_periodic"]
        results.append(rec)
        lof = rec.get("lack_of_fit")
        rows.append([k, rec["converged"], rec["status"],
                     f"{1 - rec['vaf_min']:.1e}" if rec["vaf_min"] is not None else None,
                     rec.get("within_1pct"), rec.get("within_5pct"),
                     len(rec.get("identifiable") or []), rec.get("identifiable_within_1pct"),
                     rec.get("identifiable_worst_error"), rec.get("identifiable_in_interval"),
                     f"{lof:.3g}" if lof else "-", rec.get("starts_converged"),
                     f"{rec['cycle_deviation']['relative']:.1e}" + ("" if rec["periodic"] else " (sustained)")])
        print(f"truth {k}: converged {rec['converged']} ({rec['status']}), VAF {rec['vaf_min']}, within 1 % "
              f"{rec.get('within_1pct')}, 5 % {rec.get('within_5pct')}, identifiable {len(rec.get('identifiable') or [])} "
              f"all within 1 %: {rec.get('identifiable_within_1pct')}, in their intervals: "
              f"{rec.get('identifiable_in_interval')}; periodic {rec['periodic']}", flush=True)
    ok = [r for r in results if r["converged"] and (r["vaf_min"] or 0) >= 0.9999]
    summary = {"truths": n_truths, "converged_with_vaf_9999": len(ok),
               "identifiable_within_1pct": sum(bool(r.get("identifiable_within_1pct")) for r in results),
               "identifiable_in_interval": sum(bool(r.get("identifiable_in_interval")) for r in results),
               "periodic": sum(r["periodic"] for r in results),
               "median_within_1pct": float(np.median([r.get("within_1pct") or 0 for r in results])),
               "median_within_5pct": float(np.median([r.get("within_5pct") or 0 for r in results])),
               "wall_s": time.perf_counter() - t0}
    fig = save(recovery_truths(results, FITTED), out / "recovery.png")
    write_result(out, {"summary": summary, "truths": results}, options=vars(a), seed=a.seed)
    write_report(out, f"Recovery from the start preset to random truths ({a.method})", [
        ("Summary", f"{summary['converged_with_vaf_9999']} of {n_truths} truths: the best start converged with VAF ≥ "
         f"99.99 %; for {summary['identifiable_within_1pct']} every parameter the identifiability report calls "
         f"identifiable is within 1 %, for {summary['identifiable_in_interval']} inside its 95 % interval. Median "
         f"parameters within 1 % / 5 %: {summary['median_within_1pct']:.0f} / {summary['median_within_5pct']:.0f} of "
         f"22. {summary['periodic']} of {n_truths} truths' noise-free cycles are a periodic steady state; the "
         "others change from cycle to cycle by themselves (a sustained oscillation or drift of the truth: "
         "reproducible from rest at the truth, taken for noise by a fit that ends elsewhere).\n\n" +
         table(rows, ["truth", "converged", "status", "1 − lowest VAF", "within 1 %", "within 5 %", "identifiable",
                      "identifiable within 1 %", "worst identifiable error", "identifiable in interval",
                      "lack of fit", "starts converged", "cycle deviation"]),
         [fig.name]),
    ])
    print(f"{summary}; wrote {out / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(guarded(main, Path(__file__).name))
