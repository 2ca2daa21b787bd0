"""Does "each person against the other people" find a deviation that is there, and only that?

    python problems/freiburg_planted.py --study STUDY_DIR [--data DIR] [--eyes closed|open|both]
        [--templates 8] [--controls 3] [--factors 0.5,0.7,1.4,2] [--params g_ls,td_a,...]
        [--seed 0] [--workers N] [--quick] [--resume] --out RUN_DIR

STUDY_DIR is a run of ``problems/freiburg_frf.py`` (or ``deccasadi fit-frf``) with its first
pass (``prior.jsonl``: every person's maximum-likelihood fit). Synthetic people with a known
answer: a random real person's fitted parameters (the template), one parameter times a factor
(a "patient") or none (a control, ``--controls`` noise replicates per template), simulated in
time with the lab's estimator, noise of the template's own level added, then fitted and
compared with the *other* real people exactly as a person of the study is
(``frf_fit.planted_task``, docs/model.md "Freiburg: a person against the others"). The templates
are people typical of the others (every |z| < 2 in their own comparison), so that a control is a
typical person and the planted deviation the one atypical thing. Reports how
often the planted parameter is called atypical (per parameter and factor), how often anything
else is, and how often a control has any parameter called atypical — against the 2.4 % a normal
population would give. The synthetic people fit the model exactly (no model error) and their
noise is white: a best case for the screen's sensitivity, a fair one for its false alarms only
as far as the real people's spread is a population's. Writes RUN_DIR/result.json and
report.md; ``--resume`` continues the journal. Data: ../shared/data/freiburg (see its README).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from deccasadi.errors import InputError, read_json  # noqa: E402
from deccasadi.fit.runner import read_journal  # noqa: E402
from deccasadi.metrics import robust_sd  # noqa: E402
from deccasadi.experiments.freiburg import default_data_dir, load_freiburg  # noqa: E402
from deccasadi.args import ArgumentParser, at_least, guarded, study_options  # noqa: E402

#: a template (a real person the synthetic ones are made from) has every |z| below this
TYPICAL_Z = 2.0


def main(argv=None):
    ap = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--study", required=True, help="a freiburg_frf.py / fit-frf run directory (with prior.jsonl)")
    ap.add_argument("--data", default=str(default_data_dir()), help="the Freiburg data folder (see its README)")
    ap.add_argument("--eyes", choices=("open", "closed", "both"), default="both", help="eye conditions to plant in")
    ap.add_argument("--templates", type=at_least(1), default=8, help="real people used as templates, per eye condition")
    ap.add_argument("--controls", type=at_least(0), default=3, help="noise replicates without a change, per template")
    ap.add_argument("--factors", default="0.5,0.7,1.4,2", help="comma-separated factors on the planted parameter")
    ap.add_argument("--params", default=None, help="comma-separated parameters to plant (default: the fitted set)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the choice of templates and of each synthetic person's noise")
    study_options(ap, "one template, one control, g_ls halved and doubled, eyes closed",
                  resume="keep the fits already in the run directory's journal")
    return run(ap.parse_args(argv))


def _factors(text: str) -> list:
    try:
        f = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise InputError(f"--factors: {text!r} is not a comma-separated list of numbers") from None
    if not f or any(not (x > 0) or x == 1 for x in f):
        raise InputError(f"--factors: {text!r}: every factor must be positive and not 1")
    return f


def _study(path: Path):
    f = path / "result.json"
    if not f.exists():
        raise InputError(f"{f}: no such file (--study must be a freiburg_frf.py run directory)")
    res = read_json(f)
    for field in ("group", "summary"):
        if field not in res:
            raise InputError(f"{f}: field {field!r} missing (not a freiburg_frf run)")
    pj = path / "prior.jsonl"
    if not pj.exists():
        raise InputError(f"{pj}: no such file (the study ran without its first pass: --no-prior)")
    return res, read_journal(pj)  # a last line cut off by a kill is ignored, as a resumed study does


def run(args):
    import os

    import numpy as np

    from deccasadi.data.io import ensure_writable_dir
    from deccasadi.experiments.frf_fit import ATYPICAL_Z, comparison_fits, planted_task, population_comparison
    from deccasadi.fit.runner import run_tasks
    from deccasadi.model.parameters import ParameterSet
    from deccasadi.plots import save
    from deccasadi.report import write_report, write_result

    out = ensure_writable_dir(args.out)
    factors = [0.5, 2.0] if args.quick and args.factors == "0.5,0.7,1.4,2" else _factors(args.factors)
    study, first = _study(Path(args.study))
    data = load_freiburg(path=Path(args.data) / "freiburg_np_frf.csv")
    eyes = ["closed"] if args.quick else (["open", "closed"] if args.eyes == "both" else [args.eyes])
    eyes = [e for e in eyes if e in study["group"]]
    if not eyes:
        raise InputError(f"{Path(args.study) / 'result.json'}: no group fit for the requested eye condition")
    fitted = study["summary"]["fitted"]
    refs, tasks = {}, []
    rng = np.random.default_rng(args.seed)
    for e in eyes:
        refs[e] = {s: f for s, f in comparison_fits(first, data, e).items() if f["se"] is not None}
        if len(refs[e]) < 8:
            raise InputError(f"{Path(args.study) / 'prior.jsonl'}: {len(refs[e])} first-pass fits with a Gauss–Newton "
                             f"matrix for eyes {e}; need 8 (rerun the study with this version)")
        names = fitted[e]
        params = names if not args.params else [p.strip() for p in args.params.split(",") if p.strip()]
        if args.quick and not args.params:
            params = ["g_ls"] if "g_ls" in names else names[:1]
        bad = [p for p in params if p not in names]
        if bad:
            raise InputError(f"--params: {bad[0]!r} is not fitted per person for eyes {e} ({', '.join(names)})")
        # templates: people typical of the others (every |z| below TYPICAL_Z in their own comparison),
        # so that a control is a typical person and a planted deviation the only atypical thing
        typical = sorted(s for s in refs[e] if max(abs(v["z"]) for v in
                                                  population_comparison(refs[e], s, names).values()) < TYPICAL_Z)
        if not typical:
            raise InputError(f"eyes {e}: no first-pass person has every |z| < {TYPICAL_Z:g} (no typical template)")
        n_t = 1 if args.quick else min(args.templates, len(typical))
        templates = sorted(rng.choice(typical, n_t, replace=False).tolist())
        for t in templates:
            for c in range(1 if args.quick else args.controls):
                tasks.append((len(tasks), (t, e, None, 1.0, int(rng.integers(2 ** 31)))))
            for p in params:
                for f in factors:
                    tasks.append((len(tasks), (t, e, p, f, int(rng.integers(2 ** 31)))))
    shared = {"data": data, "refs": refs, "fitted": fitted, "base": ParameterSet.from_preset("start"),
              "group": {e: study["group"][e]["params"] for e in eyes}, "max_iter": 15 if args.quick else 40}
    workers = args.workers or max(1, min(2, os.cpu_count() or 1))
    t0 = time.perf_counter()
    recs = run_tasks(planted_task, shared, tasks, workers=workers, run_dir=out, resume=args.resume, progress=True,
                     label="synthetic people", journal="planted.jsonl", persistent=True,
                     identity={k: v for k, v in shared.items() if k not in ("data", "cache")})
    wall = time.perf_counter() - t0
    summary = summarise(recs, ATYPICAL_Z)
    write_result(out, {"summary": summary, "people": recs, "wall_s": wall}, options=vars(args))
    fig = save(_figure(recs, ATYPICAL_Z), out / "planted.png")
    write_report(out, "Each person against the other people: planted deviations",
                 [("Result", _section(summary), [fig.name])])
    print(_verdict(summary))
    print(f"wrote {out / 'result.json'} and {out / 'report.md'} ({wall:.0f} s)")
    return 0


def summarise(recs: list, threshold: float) -> dict:
    """Controls: how many have any parameter called atypical; patients, per (eyes, parameter,
    factor): how many have the planted one called atypical (in the right direction), the
    median z of it, how many have another one called atypical; falls counted apart."""
    import numpy as np

    from deccasadi.experiments.frf_fit import chance_any_atypical

    ok = [r for r in recs if r.get("success") and r.get("comparison")]
    ctrl = [r for r in ok if r["param"] is None]
    k = len(ctrl[0]["comparison"]) if ctrl else (len(ok[0]["comparison"]) if ok else 0)
    out = {"controls": {"n": len(ctrl), "n_any": int(sum(bool(r["flagged"]) for r in ctrl)),
                        "expected_any_normal": chance_any_atypical(k, threshold) if k else None,
                        "z_sd": float(np.std([v["z"] for r in ctrl for v in r["comparison"].values()])) if ctrl else None},
           "infeasible": int(sum(bool(r.get("infeasible")) for r in recs)),
           "falls": int(sum(bool(r.get("fall")) for r in recs)),
           "failed": int(sum(not r.get("success") and not r.get("infeasible") for r in recs)),
           "planted": [], "null": []}
    # every parameter not planted, in every synthetic person, is a null case (its truth is the
    # typical template's): how often it is called atypical, per parameter, against the nominal
    # rate; and the SE checked against the known truth, (θ̃_fit − θ̃_true)/SE (N(0, 1) if it holds)
    nominal = chance_any_atypical(1, threshold)
    for e in sorted({r["eyes"] for r in ok}):
        names = list(next(r for r in ok if r["eyes"] == e)["comparison"])
        for n in names:
            nul = [r for r in ok if r["eyes"] == e and r["param"] != n]
            err = np.array([r["error_in_se"][n] for r in nul if "error_in_se" in r])
            out["null"].append({
                "eyes": e, "param": n, "n": len(nul), "n_flagged": int(sum(r["comparison"][n]["atypical"] for r in nul)),
                "nominal_rate": nominal,
                "error_mad": float(robust_sd(err)) if len(err) else None,
                "error_tail": float(np.mean(np.abs(err) >= threshold)) if len(err) else None})
    groups = {}
    for r in ok:
        if r["param"] is not None:
            groups.setdefault((r["eyes"], r["param"], r["factor"]), []).append(r)
    for (e, p, f), rs in sorted(groups.items()):
        z = np.array([r["comparison"][p]["z"] for r in rs])
        right = [(zz >= threshold) if f > 1 else (zz <= -threshold) for zz in z]
        out["planted"].append({"eyes": e, "param": p, "factor": f, "n": len(rs), "n_found": int(sum(right)),
                               "median_z": float(np.median(z)), "shift_theta": float(np.log(f)),
                               "n_other_flagged": int(sum(bool(set(r["flagged"]) - {p}) for r in rs))})
    found = sum(x["n_found"] for x in out["planted"])
    total = sum(x["n"] for x in out["planted"])
    out["found"] = {"n": total, "n_found": found,
                    "n_other_flagged": int(sum(x["n_other_flagged"] for x in out["planted"]))}
    return out


def _verdict(S) -> str:
    c, f = S["controls"], S["found"]
    exp = f"{100 * c['expected_any_normal']:.1f} %" if c.get("expected_any_normal") is not None else "–"
    return (f"controls: {c['n_any']} of {c['n']} with a parameter called atypical (a normal population: {exp}); "
            f"planted: {f['n_found']} of {f['n']} found, {f['n_other_flagged']} with another parameter flagged; "
            f"{S.get('infeasible', 0)} truths infeasible (outside the bounds or falling), {S['falls']} fits fell")


def _section(S) -> str:
    from deccasadi.report import table

    rows = [[x["eyes"], x["param"], f"×{x['factor']:g}", x["n"], f"{x['n_found']}/{x['n']}", f"{x['median_z']:+.1f}",
             x["n_other_flagged"]] for x in S["planted"]]
    text = f"**{_verdict(S)}.**"
    if S["controls"].get("z_sd") is not None:
        text += (f"\n\nControls' z: SD {S['controls']['z_sd']:.2f} over every parameter (1 for a calibrated screen).")
    if S.get("null"):
        nr = [[x["eyes"], x["param"], x["n"], f"{x['n_flagged']} ({100 * x['n_flagged'] / max(x['n'], 1):.1f} %)",
               f"{100 * x['nominal_rate']:.2f} %", _f(x["error_mad"], "{:.2f}"), _f(x["error_tail"], "{:.1%}")]
              for x in S["null"]]
        text += ("\n\n**False alarms and the SE, per parameter** (every synthetic person's parameters that were not "
                 "planted: their truth is a typical person's). *Called atypical* against the nominal rate of a "
                 "calibrated z; the fit's error against the truth in units of its SE, (θ̃ − θ̃_true)/SE: its robust SD "
                 "(1.4826 × MAD; 1 if the SE holds in the bulk) and how often it reaches the threshold (the nominal "
                 "rate if it holds in the tails).\n\n"
                 + table(nr, ["eyes", "parameter", "null cases", "called atypical", "nominal",
                              "error/SE robust SD", "|error/SE| ≥ threshold"]))
    if rows:
        text += "\n\n**Planted deviations.**\n\n" + table(rows, ["eyes", "planted parameter", "factor", "people",
                                                              "called atypical (right direction)", "median z",
                                                              "another parameter flagged"])
    return text


def _f(v, fmt):
    return "–" if v is None else fmt.format(v)


def _figure(recs, threshold):
    """The planted parameter's z against the factor, one line per parameter (median over the
    templates), the controls' z of every parameter at factor 1; ±threshold dotted."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    ok = [r for r in recs if r.get("success") and r.get("comparison")]
    eyes = sorted({r["eyes"] for r in ok}) or ["closed"]
    fig, axes = plt.subplots(1, len(eyes), figsize=(5.6 * len(eyes), 4.4), squeeze=False)
    for ax, e in zip(axes[0], eyes):
        sub = [r for r in ok if r["eyes"] == e]
        ctrl = [v["z"] for r in sub if r["param"] is None for v in r["comparison"].values()]
        ax.plot(np.ones(len(ctrl)), np.clip(ctrl, -10, 10), "k.", ms=3, alpha=0.5, label="controls (every parameter)")
        for i, p in enumerate(sorted({r["param"] for r in sub if r["param"] is not None})):
            pts = sorted((r["factor"], r["comparison"][p]["z"]) for r in sub if r["param"] == p)
            f = np.array([x for x, _ in pts])
            z = np.clip([y for _, y in pts], -10, 10)
            ax.plot(f, z, "o", ms=3, alpha=0.5, color=f"C{i % 10}")
            fs = sorted(set(f))
            ax.plot(fs, [np.median(z[f == x]) for x in fs], "-", color=f"C{i % 10}", label=p)
        for y in (-threshold, threshold):
            ax.axhline(y, color="k", ls=":", lw=0.8)
        ax.set_xscale("log")
        ticks = sorted({r["factor"] for r in sub} | {1.0})
        ax.set_xticks(ticks, [f"{t:g}" for t in ticks])
        ax.minorticks_off()
        ax.set_xlabel("factor planted on the parameter")
        ax.set_ylabel("z of the planted parameter (clipped at ±10)")
        ax.set_title(f"eyes {e}: synthetic people against the real ones", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    return fig


if __name__ == "__main__":
    sys.exit(guarded(main, Path(__file__).name))
