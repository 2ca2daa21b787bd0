"""Fit the DEC model to the Freiburg tilt FRFs of 49 people and close the loop on them.

    python problems/freiburg_frf.py [--data DIR] [--subjects XX,YY|all] [--eyes open|closed|both]
                                    [--quick] [--workers N] [--resume] [--executor dask --scheduler ADDR]
                                    --out RUN_DIR

One parameter set per person and eye condition, fitted to both tilt amplitudes and both
segments at once (FRF_FITTED, relative complex error per bin); then the effect library,
selected on held-out data (fit on 0.5°, test on 1°). Writes RUN_DIR/result.json
(people, summary), people.jsonl (one line per person as it finishes: --resume continues),
Bode figures and report.md. Data: ../shared/data/freiburg (see its README).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from deccasadi.errors import InputError  # noqa: E402
from deccasadi.experiments.freiburg import AMPS, DEFAULT_DATA, FreiburgExperiment, FreiburgProblem, frf_vaf, load_freiburg, \
    person_task  # noqa: E402


def _H(rec, key):
    d = rec.get(key)
    return None if d is None else {(k.rsplit("_", 1)[0], float(k.rsplit("_", 1)[1])): np.array([complex(*z) for z in v])
                                    for k, v in d.items()}


def timing_study(params, eyes="closed"):
    """How much the undocumented relative timing of tilt and translation matters: model FRFs
    with the translation started 0, 2.5 and 5 s after the tilt (same parameters)."""
    out = {}
    ref = None
    for shift in (0.0, 2.5, 5.0):
        fp = FreiburgProblem({}, eyes, translation_shift=shift)
        H = fp.model_frf(params)
        if ref is None:
            ref = H
        out[shift] = float(np.sqrt(sum(np.sum(np.abs(H[k] - ref[k]) ** 2) for k in H) /
                                   sum(np.sum(np.abs(ref[k]) ** 2) for k in H)))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(DEFAULT_DATA))
    ap.add_argument("--subjects", default="all")
    ap.add_argument("--eyes", choices=("open", "closed", "both"), default="both")
    ap.add_argument("--quick", action="store_true", help="fewer iterations and candidates (a smoke run)")
    ap.add_argument("--no-discover", action="store_true")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--executor", choices=("local", "dask"), default="local")
    ap.add_argument("--scheduler")
    ap.add_argument("--height", type=float, default=1.70)
    ap.add_argument("--mass", type=float, default=68.0)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    try:
        return run(args)
    except InputError as e:
        print(f"freiburg_frf: error: {e}", file=sys.stderr)
        return 2


def run(args):
    from deccasadi.data.io import ensure_writable_dir
    from deccasadi.plots import bode, save
    from deccasadi.report import table, write_report, write_result
    from deccasadi.fit.runner import run_tasks

    out = ensure_writable_dir(args.out)
    data = load_freiburg(args.data)
    subjects = sorted({s for s, _ in data})
    if args.subjects != "all":
        want = [s.strip() for s in args.subjects.split(",") if s.strip()]
        bad = [s for s in want if s not in subjects]
        if bad:
            raise InputError(f"--subjects: unknown subject {bad[0]!r}; known: {', '.join(subjects)}")
        subjects = want
    eyes = ("open", "closed") if args.eyes == "both" else (args.eyes,)
    keys = [(s, e) for s in subjects for e in eyes if (s, e) in data]
    tasks = [(i, (s, e, data[(s, e)])) for i, (s, e) in enumerate(keys)]
    import os

    workers = args.workers or min(len(tasks), os.cpu_count() or 1)
    shared = {"threads": max(1, (os.cpu_count() or 1) // workers), "discover": not args.no_discover,
              "height": args.height, "mass": args.mass}
    if args.quick:
        shared.update(max_iter=15, n_refit=1, effects=("tilt_scale", "activation_lag", "torque_feedback"))
    t0 = time.perf_counter()
    recs = run_tasks(person_task, shared, tasks, workers=workers, run_dir=out, resume=args.resume, progress=True,
                     executor=args.executor, scheduler=args.scheduler, label="people", journal="people.jsonl")
    recs = sorted(recs, key=lambda r: r["index"])
    wall = time.perf_counter() - t0
    people = []
    for r in recs:
        people.append({"subject": r.get("subject"), "eyes": r.get("eyes"), "success": r.get("success"),
                       "frf_vaf_before": r.get("frf_vaf_before"), "frf_vaf_after": r.get("frf_vaf_after"),
                       "selected": r.get("selected"), "params": r.get("after_params"),
                       "params_before": r.get("params_before"), "intervals": r.get("intervals_after") or r.get("intervals_before"),
                       "identifiable": r.get("identifiable_before"), "ranking": r.get("ranking"),
                       "candidates": r.get("candidates"), "residual_before": r.get("residual_before"),
                       "residual_after": r.get("residual_after"), "reason": r.get("reason"), "wall_s": r.get("wall_s")})
    ok = [p for p in people if p["success"]]
    vb = np.array([p["frf_vaf_before"] for p in ok]) if ok else np.array([np.nan])
    va = np.array([p["frf_vaf_after"] for p in ok]) if ok else np.array([np.nan])
    counts = {}
    for p in ok:
        counts[p["selected"] or "none"] = counts.get(p["selected"] or "none", 0) + 1
    summary = {"n": len(people), "n_ok": len(ok), "median_frf_vaf_before": float(np.median(vb)),
               "iqr_frf_vaf_before": [float(np.percentile(vb, 25)), float(np.percentile(vb, 75))],
               "median_frf_vaf_after": float(np.median(va)),
               "iqr_frf_vaf_after": [float(np.percentile(va, 25)), float(np.percentile(va, 75))],
               "selected_counts": counts, "wall_s": wall,
               "body": {"height": args.height, "mass": args.mass}}
    # pooled residual per bin (relative), before and after
    pooled = {}
    for tag in ("residual_before", "residual_after"):
        acc = {}
        for r in recs:
            res = r.get(tag) or (r.get("residual_before") if tag == "residual_after" else None)
            for k, v in (res or {}).items():
                acc.setdefault(k, []).append(v["rel"])
        pooled[tag] = {k: np.median(np.array(v), axis=0).tolist() for k, v in acc.items()}
    summary["pooled_relative_residual_per_bin"] = pooled
    figs = []
    for e in eyes:
        sub = [r for r in recs if r.get("success") and r["eyes"] == e]
        if not sub:
            continue
        meas = {k: np.mean([data[(r["subject"], e)][k] for r in sub], axis=0) for k in data[(sub[0]["subject"], e)]}
        before = {k: np.mean([_H(r, "H_before")[k] for r in sub], axis=0) for k in meas}
        after = {k: np.mean([(_H(r, "H_after") or _H(r, "H_before"))[k] for r in sub], axis=0) for k in meas}
        summary[f"group_frf_vaf_before_{e}"] = frf_vaf(before, meas)
        summary[f"group_frf_vaf_after_{e}"] = frf_vaf(after, meas)
        figs.append(save(bode([("measured", meas, {"ls": "-", "marker": "o", "ms": 3}),
                               ("before", before, {"ls": "--"}), ("after", after, {"ls": ":"})],
                              title=f"Group mean tilt FRF, eyes {e} ({len(sub)} people): measured and model"),
                         out / f"bode_group_{e}.png"))
        for r in sub[:2]:
            m = data[(r["subject"], e)]
            curves = [("measured", m, {"ls": "-", "marker": "o", "ms": 3}), ("before", _H(r, "H_before"), {"ls": "--"})]
            if r.get("H_after"):
                curves.append((f"after (+{r['selected']})", _H(r, "H_after"), {"ls": ":"}))
            figs.append(save(bode(curves, title=f"{r['subject']}, eyes {e}: frf_vaf {r['frf_vaf_before']:.2f} -> "
                                               f"{r['frf_vaf_after']:.2f}"), out / f"bode_{r['subject']}_{e}.png"))
    # relative timing of tilt and translation: how much it matters
    if ok:
        med = {k: float(np.median([p["params_before"][k] for p in ok])) for k in ok[0]["params_before"]}
        from deccasadi.model.parameters import ParameterSet

        try:
            summary["translation_timing_effect"] = timing_study(ParameterSet.from_preset("start").replace(**med))
        except Exception as ex:  # reported, not fatal
            summary["translation_timing_effect"] = {"error": str(ex)}
    write_result(out, {"people": people, "summary": summary}, options=vars(args))
    rows = [[p["subject"], p["eyes"], p["frf_vaf_before"], p["frf_vaf_after"], p["selected"] or "-"] for p in people]
    write_report(out, "Freiburg tilt FRFs: fits and closing the loop", [
        ("Summary", f"{summary['n_ok']} of {summary['n']} person-eye fits succeeded in {wall:.0f} s. Median frf_vaf "
         f"{summary['median_frf_vaf_before']:.3f} (IQR {summary['iqr_frf_vaf_before'][0]:.3f}–"
         f"{summary['iqr_frf_vaf_before'][1]:.3f}) before, {summary['median_frf_vaf_after']:.3f} "
         f"(IQR {summary['iqr_frf_vaf_after'][0]:.3f}–{summary['iqr_frf_vaf_after'][1]:.3f}) after. "
         f"Selected effects: {counts}. Selection: fit on 0.5°, test on 1°.", [f.name for f in figs]),
        ("People", table(rows, ["subject", "eyes", "frf_vaf before", "frf_vaf after", "selected"]), []),
        ("Relative timing of tilt and translation", "Relative change of the model FRFs (median parameters) when the "
         "translation starts later than the tilt: " + json.dumps(summary.get("translation_timing_effect")), []),
    ])
    print(f"{summary['n_ok']}/{summary['n']} fitted in {wall:.0f} s; median frf_vaf {summary['median_frf_vaf_before']:.3f}"
          f" -> {summary['median_frf_vaf_after']:.3f}; selected {counts}")
    print(f"wrote {out / 'result.json'} and {out / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
