"""Command line: ``deccasadi {demo,simulate,params,fit,discover,bench} …``.

Bad input is refused with one line naming the file, field and problem, and exit
status 2; ``--debug`` shows the traceback instead.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from .args import ArgumentParser, at_least, guarded
from .errors import InputError
from .sim.synthetic import simulate_trial

__all__ = ["main"]


def _params_and_body(args):
    from .model.body import Body
    from .model.parameters import ParameterSet

    body = Body.from_file(args.body) if getattr(args, "body", None) else Body.winter()
    return ParameterSet.resolve(args.params, body), body


def cmd_params(args):
    from .model.parameters import FITTED, ParameterSet

    ps = ParameterSet.resolve(args.source)
    names = FITTED + tuple(n for n in ps.overrides if n not in FITTED) if args.all is False else tuple(ps.values)
    print(json.dumps({n: ps[n] for n in names}, indent=2))
    return 0


def _names(value):
    """A comma-separated option → its names (None stays None)."""
    return None if value is None else [x.strip() for x in value.split(",") if x.strip()]


def _explicit_effects(items) -> dict:
    """--effect items → {effect: {parameter: value given}} (a bare name gives none: the caller
    decides where its values start)."""
    from .model.effects import parse_effect_arg

    out = {}
    for it in items or []:
        n, given = parse_effect_arg(it, defaults=False)
        if n in out:
            raise InputError(f"--effect {n} given twice")
        out[n] = given
    return out


def _effects_from_args(items):
    """--effect items → (names, {parameter: value}), a parameter not given at its moderate magnitude."""
    from .model.effects import EFFECTS

    given = _explicit_effects(items)
    return tuple(given), {k: v for n, g in given.items() for k, v in {**EFFECTS[n].moderate, **g}.items()}


def cmd_simulate(args):
    from .data.io import write_trial

    params, body = _params_and_body(args)
    effects, evals = _effects_from_args(args.effect)
    t, data, meta = simulate_trial(params, body, args.condition, args.cycles, args.noise, args.seed, effects, evals,
                                   args.dt)
    meta["params"] = args.params
    from .data.io import DEGREE_SUSPICION, looks_like_degrees

    deg = looks_like_degrees(data)
    if deg:  # the trial reader would refuse the file it writes
        raise InputError(f"{args.out}: the simulated {deg[0]} reaches {deg[1]:.3g} rad (noise SD {args.noise:g} rad), "
                         f"which a trial file refuses as looking like degrees (above {DEGREE_SUSPICION} rad); nothing written")
    p = write_trial(args.out, t, data, meta)
    print(f"wrote {p} ({len(t)} samples, {args.cycles} cycles of {meta['period']:g} s, condition {args.condition})")
    return 0


def _start_option(parser, what):
    parser.add_argument("--start", default="start", metavar="PRESET|FILE",
                        help=f"a preset (start, subject1 … subject6) or a parameter JSON file (`deccasadi params` "
                             f"prints one; a fit's result.json is read as its params): {what} (default: start)")


def _fit_options(args):
    opts = {"verbose": bool(getattr(args, "verbose", False))}
    if args.method == "thesis":
        opts["thesis"] = {"i": args.thesis_i, "j": args.thesis_j, "k": args.thesis_k, "l": args.thesis_l}
    if getattr(args, "max_time", None) is not None:
        opts["max_time"] = args.max_time
    return opts


def _run_dir(args):
    """--out, or the directory given to --resume; one of them is needed."""
    if isinstance(args.resume, str):
        if args.out and Path(args.out) != Path(args.resume):
            raise InputError(f"--resume {args.resume} and --out {args.out} name different run directories")
        args.out = args.resume
    if not args.out:
        raise InputError("give --out RUN_DIR (or --resume RUN_DIR)")
    if args.resume and not Path(args.out).is_dir():  # a typo would otherwise start a new run silently
        raise InputError(f"{args.out}: no run directory to resume (start a run with --out {args.out})")
    return bool(args.resume)


def _profile_arg(value):
    if value is None:
        return None
    return True if value == "unreliable" else _names(value)


def cmd_fit(args):
    from .runs import run_fit

    from .model.body import Body

    args.resume = _run_dir(args)

    body = Body.from_file(args.body) if args.body else None
    res, result = run_fit(args.trials, args.out, args.starts, args.seed, args.method, args.workers, args.resume,
                          not args.quiet, args.executor, args.scheduler, body, _fit_options(args),
                          profile=_profile_arg(args.profile), start=args.start,
                          fitted=_names(args.fitted),
                          effects=_explicit_effects(args.effect))
    print(f"{res['message']}")
    if res.get("vaf"):
        for c, v in res["vaf"].items():
            print(f"  {c}: VAF LS {100 * v['LS']:.2f} %  TS {100 * v['TS']:.2f} %")
    from .loop.oscillation import sentence
    from .loop.residuals import periodicity_caveat

    caveat = periodicity_caveat(result.get("periodicity"), result.get("compared") == "each cycle")
    if caveat:
        print(f"caveat: {caveat}")
    osc = sentence(result.get("oscillation"))
    if osc:
        print(f"oscillation: {osc}")
    print(f"wrote {Path(args.out) / 'result.json'}")
    return 0 if res.get("params") else 1


def cmd_demo(args):
    """Quick start: simulate a BalRoom-like experiment with a known subject and fit it."""
    from .model.body import Body
    from .data.io import ensure_writable_dir, write_trial
    from .model.parameters import ParameterSet

    out = ensure_writable_dir(args.out)
    body = Body.winter()
    truth = ParameterSet.from_preset(args.subject, body)
    trials = []
    for i, c in enumerate(("low", "med", "high")):
        t, data, meta = simulate_trial(truth, body, c, 8, args.noise, args.seed + i)
        meta["params"] = args.subject
        trials.append(write_trial(out / f"trial_{c}.csv", t, data, meta))
    print(f"simulated 3 conditions with preset {args.subject} (noise {args.noise} rad); fitting from the start preset ...")
    from .runs import run_fit

    res, result = run_fit(trials, out, args.starts, args.seed, "ipopt", progress=not args.quiet)
    print(res["message"])
    for c, v in (res.get("vaf") or {}).items():
        print(f"  {c}: VAF LS {100 * v['LS']:.2f} %  TS {100 * v['TS']:.2f} %")
    if res.get("params"):
        errs = {k: res["params"][k] / truth[k] - 1 for k in res["params"]}
        within = sum(abs(e) < 0.05 for e in errs.values())
        print(f"  {within} of {len(errs)} parameters within 5 % of the truth")
    print(f"wrote {out / 'fit.png'}, {out / 'result.json'}, {out / 'report.md'}")
    return 0


def cmd_bench(args):
    from .bench import markdown_table, run_bench

    if args.table:
        from .errors import InputError, read_json

        b = read_json(args.table)
        if not isinstance(b, dict) or not any(k.startswith("time_to_target_") for k in b):
            raise InputError(f"{args.table}: not a 'deccasadi bench --fit' JSON (no time_to_target_* keys)")
        print(markdown_table(b))
        return 0
    out = run_bench(fit=args.fit, discover=args.discover, quick=args.quick, repeats=args.repeats,
                    freiburg=args.freiburg)
    from .jsonio import jsonable

    out = jsonable(out)
    show = {k: v for k, v in out.items() if k != "fit_runs"}
    print(json.dumps(show, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


def cmd_discover(args):
    from .runs import run_discover

    args.resume = _run_dir(args)

    kw = {}
    if args.body:
        from .model.body import Body

        kw["body"] = Body.from_file(args.body)
    if args.max_time is not None:
        kw["max_time"] = args.max_time
    for opt, key in (("fitted", "fitted"), ("candidates", "effects")):
        if getattr(args, opt) is not None:
            kw[key] = _names(getattr(args, opt))
    res = run_discover(args.trials, args.out, starts=args.starts, seed=args.seed, progress=not args.quiet,
                       resume=args.resume, executor=args.executor, scheduler=args.scheduler, start=args.start, **kw)
    print(f"selected: {res['selected']}")
    fin = res.get("final") or {}
    if res.get("selected") and fin.get("params"):  # its estimate on all the data, with the 95 % intervals
        iv = fin.get("intervals") or {}
        print("  " + "; ".join(f"{pn} = {v:.4g}" + (f" (95 % {iv[pn][0]:.4g} … {iv[pn][1]:.4g})"
                                                     if isinstance(iv.get(pn), list) else " (no interval)")
                               for pn, v in fin["params"].items()))
    print(f"  {res['verdict']}")  # why (and every caveat), as in report.md
    print(f"wrote {Path(args.out) / 'result.json'} and {Path(args.out) / 'report.md'}")
    return 0


def cmd_fit_frf(args):
    from .runs import run_fit_frf

    args.resume = _run_dir(args)
    eyes = ("closed", "open") if args.eyes == "both" else (args.eyes,)
    subjects = _names(args.subjects) if args.subjects else None
    fitted = None
    if args.fitted is not None:
        from .model.parameters import check_fitted

        fitted = check_fitted(_names(args.fitted), "--fitted")
    res = run_fit_frf(args.frfs, args.out, eyes=eyes, discover=args.discover, subjects=subjects, workers=args.workers,
                      resume=args.resume, progress=not args.quiet, executor=args.executor, scheduler=args.scheduler,
                      fitted=fitted, prior=not args.no_prior, max_time=args.max_time)
    S = res["summary"]

    def med(key):  # a median, or "none" when no person has the figure (e.g. no other person: no baseline)
        m = (S["all"].get(key) or {}).get("median")
        return f"{m:.3f}" if m is not None and np.isfinite(m) else "none"
    print(f"{S['n_ok']}/{S['n']} person-eye fits; median frf_vaf {med('frf_vaf_before')} -> {med('frf_vaf_after')} "
          f"(ceiling {med('ceiling')}, leave-one-out group mean {med('loo_group_mean')})")
    from .runs import budget_sentence, failed_fits

    failed = failed_fits(res)
    for r in failed[:3]:  # why, on the console too (every reason is in result.json)
        print(f"  failed: {r.get('subject')} eyes {r.get('eyes')}: {r.get('reason')}")
    if len(failed) > 3:
        print(f"  ... and {len(failed) - 3} more failed (reasons in result.json)")
    cut = budget_sentence(S.get("budget"))
    if cut:
        print(f"  {cut}")
    print(f"wrote {Path(args.out) / 'result.json'} and {Path(args.out) / 'report.md'}")
    return 0 if S["n_ok"] or cut else 1  # nothing fitted because the budget ran out is not a failure


def _run_options(p, finished: str):
    """The options of a command that writes a run directory: where, resuming, where it runs."""
    p.add_argument("--resume", nargs="?", const=True, default=False, metavar="RUN_DIR",
                   help=f"continue an interrupted run (in RUN_DIR, or in --out): finished {finished} are not redone")
    p.add_argument("--executor", choices=("local", "dask"), default="local", help="local processes or a Dask cluster")
    p.add_argument("--scheduler", help="Dask scheduler address (with --executor dask)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--out", help="run directory (required unless --resume RUN_DIR)")


def _max_time_option(p, what: str, said: str):
    p.add_argument("--max-time", type=at_least(0.0, float, strict=True), metavar="SECONDS",
                   help=f"time budget: no {what} begins after it (one begun runs to its end); {said}, and --resume "
                        "goes on from the fits done")


def build_parser():
    p = ArgumentParser(prog="deccasadi", description="Multisegmental DEC model of human balance in CasADi")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = p.add_subparsers(dest="cmd", required=True)

    d = sub.add_parser("demo", help="simulate a BalRoom-like experiment and fit it (the quick start)")
    d.add_argument("--out", default="runs/demo", help="run directory (default: runs/demo)")
    d.add_argument("--subject", default="subject1", help="preset that generates the data (default: subject1)")
    d.add_argument("--noise", type=at_least(0.0, float), default=2e-4, help="measurement noise SD (rad)")
    d.add_argument("--starts", type=at_least(1), default=1, help="random starts within ±30 %% of the start preset (multistart)")
    d.add_argument("--seed", type=int, default=0, help="seed of the noise and the random starts")
    d.add_argument("--quiet", action="store_true", help="no progress bar")
    d.set_defaults(fn=cmd_demo)

    s = sub.add_parser("simulate", help="simulate one condition and write a trial CSV")
    s.add_argument("--params", default="start",
                   help="preset name (start, subject1..subject6; default: start) or {name: value} JSON file")
    s.add_argument("--body", help="body JSON ({height, mass} or segment values)")
    s.add_argument("--condition", required=True, choices=("low", "med", "high"),
                   help="the BalRoom-like condition: support-surface tilt 0.02, 0.03 or 0.04 rad peak")
    s.add_argument("--cycles", type=at_least(2), default=8, help="at least 2 (the first is dropped when averaging)")
    s.add_argument("--noise", type=at_least(0.0, float), default=0.0, help="measurement noise SD on LS and TS (rad)")
    s.add_argument("--seed", type=int, default=0, help="seed of the noise")
    s.add_argument("--effect", action="append", help="NAME or NAME:PARAM=VALUE (repeatable)")
    s.add_argument("--dt", type=float, default=0.01, help="model step and output sampling (s)")
    s.add_argument("--out", required=True, help="trial CSV to write")
    s.set_defaults(fn=cmd_simulate)

    pa = sub.add_parser("params", help="print the fitted parameters of a preset or file as JSON")
    pa.add_argument("source", help="preset name (start, subject1..subject6) or a parameter JSON file")
    pa.add_argument("--all", action="store_true", help="all 49 (+ effect) parameters")
    pa.set_defaults(fn=cmd_params)

    f = sub.add_parser("fit", help="fit trial files")
    f.add_argument("trials", nargs="+", help="trial CSVs (deccasadi simulate writes them), one per condition")
    f.add_argument("--starts", type=at_least(1), default=1,
                   help="random starts, each parameter within ±30 %% of --start (multistart; the best is reported)")
    _start_option(f, "the values not fitted and the centre of the random starts")
    f.add_argument("--effect", action="append", metavar="NAME[:PARAM=VALUE,...]",
                   help="switch a library effect on in the fitted model (repeatable; e.g. the one discover named); "
                        "its parameters are fitted from the values given, else the --start file's, else its moderate "
                        "magnitude")
    f.add_argument("--fitted", metavar="NAMES",
                   help="comma-separated parameters to fit (default: the 22 of Table AI and the --effect parameters); "
                        "the others keep their --start values")
    f.add_argument("--seed", type=int, default=0, help="seed of the random starts")
    f.add_argument("--method", choices=("ipopt", "lsq_exact", "lsq_fd", "thesis"), default="ipopt",
                   help="multiple-shooting NLP (default), single-shooting least squares, or the thesis' procedure")
    f.add_argument("--workers", type=at_least(1), help="worker processes (default: one per core, at most one per start)")
    f.add_argument("--body", help="body JSON for all trials (default: the trials' headers, or Winter's 1.70 m, 68 kg)")
    f.add_argument("--verbose", action="store_true", help="show IPOPT's output")
    f.add_argument("--profile", nargs="?", const="unreliable", metavar="NAMES",
                   help="profile-likelihood intervals for the parameters whose linearised interval is unreliable "
                        "(or for the comma-separated NAMES); a few refits each")
    f.add_argument("--thesis-i", type=at_least(1), default=1000, help="--method thesis: random initial points i")
    f.add_argument("--thesis-j", type=at_least(1), default=1, help="--method thesis: best points explored j")
    f.add_argument("--thesis-k", type=at_least(0), default=1000, help="--method thesis: neighbours k of each explored point")
    f.add_argument("--thesis-l", type=at_least(0), default=5, help="--method thesis: gradient searches l from the best points")
    _max_time_option(f, "start", "the message names the starts not run")
    _run_options(f, "starts")
    f.set_defaults(fn=cmd_fit)

    di = sub.add_parser("discover", help="fit, trace the residual to a missing effect, add it")
    di.add_argument("trials", nargs="+", help="trial CSVs of at least two conditions, 8 cycles or more each")
    di.add_argument("--starts", type=at_least(1), default=1, help="starts of the base fit (multistart)")
    _start_option(di, "the centre of the base fit's random starts and every value not fitted")
    di.add_argument("--fitted", metavar="NAMES",
                    help="comma-separated base parameters to fit (default: the 22 of Table AI)")
    di.add_argument("--candidates", metavar="EFFECTS",
                    help="comma-separated library effects to try (default: the library); the augmentations are tried "
                         "when none explains the residual")
    di.add_argument("--seed", type=int, default=0, help="seed of the random starts")
    di.add_argument("--body", help="body JSON for all trials (default: the trials' headers, or Winter's 1.70 m, 68 kg)")
    _max_time_option(di, "refit", "the verdict names what was not evaluated")
    _run_options(di, "fits")
    di.set_defaults(fn=cmd_discover)

    fr = sub.add_parser("fit-frf", help="fit tilt FRFs (the schema of freiburg_np_frf.csv), with baselines and the loop")
    fr.add_argument("frfs", help="FRF CSV: subject, eyes, segment, tilt_pp_deg, freq_hz, frf_re, frf_im")
    fr.add_argument("--eyes", choices=("open", "closed", "both"), default="both", help="eye conditions to fit")
    fr.add_argument("--subjects", help="comma-separated subset (the group fits and baselines use everybody)")
    fr.add_argument("--discover", action="store_true", help="try the effects on held-out amplitudes")
    fr.add_argument("--fitted", help="comma-separated parameters to fit per person (default: decided by the data)")
    fr.add_argument("--no-prior", action="store_true",
                    help="maximum-likelihood person fits (default: MAP under a population prior from everybody's fits)")
    fr.add_argument("--workers", type=at_least(1), help="worker processes (default: one per core)")
    _max_time_option(fr, "person fit", "the report names the fits not run")
    _run_options(fr, "people")
    fr.set_defaults(fn=cmd_fit_frf)

    b = sub.add_parser("bench", help="benchmarks (build and simulation time; --fit; --discover)")
    b.add_argument("--fit", action="store_true", help="time to target of every fitting method against the thesis' procedure")
    b.add_argument("--discover", action="store_true", help="one full-size discovery (3 conditions, 16-s cycles, 22 parameters)")
    b.add_argument("--freiburg", action="store_true", help="the Freiburg FRF pipeline's time per person")
    b.add_argument("--repeats", type=at_least(1), default=3, help="runs of each fitting method (the median is reported)")
    b.add_argument("--quick", action="store_true", help="smaller settings (for a smoke run)")
    b.add_argument("--json", help="also write the figures to this JSON file")
    b.add_argument("--table", metavar="BENCH_JSON", help="print the README's table from a bench JSON and exit")
    b.set_defaults(fn=cmd_bench)
    return p


def main(argv=None):
    args = build_parser().parse_args(argv)
    return guarded(lambda: args.fn(args), "deccasadi", debug=args.debug or None, debug_hint="rerun with --debug")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
