"""Discovery on inputs the zoo does not use: does it still name what is there?

    python problems/discovery_inputs.py [--quick] [--workers N] [--resume] --out RUN_DIR

The zoo (``discovery_zoo.py``) generates every case on the same inputs: three conditions of
8-s cycles, the visual scene and the pushes at their default sizes, white measurement noise.
A user's experiment differs. Here each case is a zoo case (a random base truth around a random
Table IIa subject, the effect at a random 0.3–2.5× its moderate magnitude, noise SD 1e-4–5e-4
rad, judged by the zoo's ``judge``) on other inputs:

* the BalRoom's own 16-s period (the zoo: 8 s);
* pushes and visual scene twice as large, or half as large and smaller;
* two conditions instead of three (the held-out condition is then the only other one);
* exponentially correlated measurement noise (time constant 20 or 50 ms: the cycle split's
  floor still holds, the white-noise BIC does not — a clean case must still claim nothing);
* not the BalRoom's design: a six-sine tilt of period 20 s, one 10-N hip push, no visual
  scene (``discovery_zoo.sine_sum_stimulus``; integral control and torque feedback, the
  pair that is one mechanism in a limit).

``--quick``: one case (force lag, two conditions of 4-s cycles, correlated noise, four base
parameters).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import discovery_zoo as zoo  # noqa: E402

from deccasadi.model.parameters import FITTED  # noqa: E402
from deccasadi.args import ArgumentParser, guarded, study_options  # noqa: E402

#: (name, effect, seed, inputs): every other input the zoo does not vary, one change or two per case
CASES = [
    ("16-s period", "force_lag", 101, {"period": 16.0}),
    ("correlated noise 50 ms, clean", None, 102, {"noise_corr_time": 0.05}),
    ("pushes and scene ×2", "integral_control", 103, {"peaks": {"VS": 0.1, "F_h": 20.0, "F_s": 10.0}}),
    ("two conditions (low, high)", "ankle_stiffness_cubic", 104, {"conditions": ("low", "high")}),
    ("correlated noise 20 ms", "tilt_scale", 105, {"noise_corr_time": 0.02}),
    ("pushes and scene ×0.4", "activation_lag", 106, {"peaks": {"VS": 0.02, "F_h": 5.0, "F_s": 2.0}}),
    # not the BalRoom's multisines at all (added after the first six: they keep their seeds)
    ("sine-sum tilt, 20-s period, one hip push", "integral_control", 107, {"tilt_sines": 20.0}),
    ("sine-sum tilt, 20-s period, one hip push", "torque_feedback", 108, {"tilt_sines": 20.0}),
]
QUICK = [("two 4-s conditions, correlated noise 20 ms", "force_lag", 7,
          {"conditions": ("low", "high"), "noise_corr_time": 0.02})]


def main(argv=None):
    ap = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    study_options(ap, "one case (force lag, two conditions of 4-s cycles, correlated noise, four base parameters)",
                  resume="keep the cases already in OUT/cases.jsonl")
    ap.add_argument("--cases", default=None, help="run only these case indices, e.g. 6,7 (add --resume to add them "
                                                   "to an existing run directory)")
    a = ap.parse_args(argv)
    from deccasadi.data.io import ensure_writable_dir
    from deccasadi.fit.runner import run_tasks
    from deccasadi.plots import confusion_matrix, save
    from deccasadi.report import table, write_report, write_result

    out = ensure_writable_dir(a.out)
    cases = QUICK if a.quick else CASES
    shared = ({"fitted": zoo.QUICK_FIT, "period": 4.0, "n_refit": 2} if a.quick
              else {"fitted": FITTED, "period": 8.0, "n_refit": 3})
    tasks = [(i, (effect, seed, inputs)) for i, (_, effect, seed, inputs) in enumerate(cases)]
    if a.cases:
        keep = zoo.case_indices(a.cases, len(cases))
        tasks = [t for t in tasks if t[0] in keep]
    t0 = time.perf_counter()
    recs = run_tasks(zoo.run_case, shared, tasks, str(out / "cases"), a.resume,
                     workers=a.workers or min(len(tasks), os.cpu_count() or 1), run_dir=out, resume=a.resume, progress=True, label="cases", journal="cases.jsonl")
    recs = sorted(recs, key=lambda r: r["index"])
    ok = [r for r in recs if r.get("success")]
    for r in ok:
        r["judged"] = zoo.judge(r)
        r["inputs"] = cases[r["index"]][0]
    right = [r["judged"]["right"] for r in ok]
    summary = {"cases": len(tasks), "failed": len(recs) - len(ok), "right": float(np.mean(right)) if right else None,
               "wall_s": time.perf_counter() - t0}
    fig = save(confusion_matrix(ok), out / "confusion.png")
    write_result(out, {"summary": summary, "cases": recs}, options=vars(a))
    rows = [[r["inputs"], *zoo.case_row(r)] for r in ok]
    write_report(out, "Discovery on other inputs", [
        ("Summary", f"{len(ok)} of {len(tasks)} cases ran; right by the zoo's judge: {sum(right)} of {len(ok)}.",
         [fig.name]),
        ("Cases", table(rows, ["inputs", *zoo.CASE_HEADERS]), []),
    ])
    print(f"{summary}\nwrote {out / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(guarded(main, Path(__file__).name))
