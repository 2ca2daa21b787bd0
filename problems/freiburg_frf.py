"""Fit the DEC model to the Freiburg tilt FRFs of 49 people and close the loop on them.

    python problems/freiburg_frf.py [--data DIR] [--subjects XX,YY|all] [--eyes open|closed|both]
                                    [--no-discover] [--no-prior] [--quick] [--workers N] [--resume]
                                    [--executor dask --scheduler ADDR] --out RUN_DIR

The same pipeline as ``deccasadi fit-frf`` on ``DIR/freiburg_np_frf.csv``: group fits per eye
condition, the per-person fitted set decided by the identifiability at the group fit, one
fit per person and eye condition (both amplitudes and segments, absolute complex error =
the reported frf_vaf), each amplitude predicted from the other, the effects tried on the
held-out amplitude with a population-level test, the noise ceiling and the leave-one-out
group mean as baselines. Writes RUN_DIR/result.json, people.jsonl (``--resume`` continues),
figures and report.md. Data: ../shared/data/freiburg (see its README). ``--quick``: three
people, eyes closed, fewer iterations, the prior from ten people (a smoke run for the tests).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from deccasadi.experiments.freiburg import default_data_dir, load_freiburg  # noqa: E402
from deccasadi.args import ArgumentParser, guarded, study_options  # noqa: E402


def main(argv=None):
    ap = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(default_data_dir()), help="the Freiburg data folder (see its README)")
    ap.add_argument("--subjects", default="all", help="comma-separated people (the data's codes) or all")
    ap.add_argument("--eyes", choices=("open", "closed", "both"), default="both", help="eye conditions to fit")
    study_options(ap, "three people, eyes closed, fewer iterations, the prior from ten people",
                  resume="keep the people already in OUT/people.jsonl")
    ap.add_argument("--no-discover", action="store_true", help="no closing the loop (fits and baselines only)")
    ap.add_argument("--no-prior", action="store_true", help="maximum-likelihood person fits, no population prior")
    ap.add_argument("--executor", choices=("local", "dask"), default="local", help="local processes or a Dask cluster")
    ap.add_argument("--scheduler", help="Dask scheduler address (with --executor dask)")
    args = ap.parse_args(argv)
    return run(args)


def run(args):
    from deccasadi.runs import run_fit_frf

    path = Path(args.data) / "freiburg_np_frf.csv"
    data = load_freiburg(path=path)
    subjects = sorted({s for s, _ in data})
    eyes = ("open", "closed") if args.eyes == "both" else (args.eyes,)
    if args.quick:
        eyes = ("closed",) if args.eyes == "both" else eyes
        want = subjects[:3] if args.subjects == "all" else [s.strip() for s in args.subjects.split(",")]
    else:
        want = None if args.subjects == "all" else [s.strip() for s in args.subjects.split(",") if s.strip()]
    res = run_fit_frf(path, args.out, eyes=eyes, discover=not args.no_discover, subjects=want, workers=args.workers,
                      resume=args.resume, executor=args.executor, scheduler=args.scheduler,
                      max_iter=15 if args.quick else 40, options={"quick": args.quick},
                      prior=not args.no_prior, prior_people=10 if args.quick else None)
    S = res["summary"]
    a = S["all"]
    print(f"{S['n_ok']}/{S['n']} fitted in {S['wall_s']:.0f} s; median frf_vaf {a['frf_vaf_before'].get('median', float('nan')):.3f}"
          f" -> {a['frf_vaf_after'].get('median', float('nan')):.3f}, held-out {a['heldout_frf_vaf'].get('median', float('nan')):.3f}, "
          f"ceiling {a['ceiling'].get('median', float('nan')):.3f}, leave-one-out group mean "
          f"{a['loo_group_mean'].get('median', float('nan')):.3f}; selected {a['selected']}")
    print(f"wrote {Path(args.out) / 'result.json'} and {Path(args.out) / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(guarded(main, Path(__file__).name))
