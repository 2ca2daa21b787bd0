"""Does the amplitude dependence the group scan located hold person by person?

    python problems/freiburg_amplitude_law.py --study STUDY_DIR [--scan SCAN_DIR]
        [--candidates "closed:kd_a,kpas_a;open:g_ls"] [--data DIR] [--workers N] [--quick]
        [--resume] --out RUN_DIR

STUDY_DIR is a run of ``problems/freiburg_frf.py`` (or ``deccasadi fit-frf``): its people's
fits on one amplitude alone, the group fits and the baselines. The candidates are the
parameters tried, per eye condition: by default the ones ``problems/freiburg_amplitude_scan.py``
named in SCAN_DIR (the best split and those the data cannot tell from it), or given with
``--candidates``. For each, every person's held-out amplitude is predicted from the fit on the
other with the parameter times the *other* people's median factor (``amplitude_law``,
docs/model.md, "Freiburg: the amplitude law on the people"), against the fit unchanged: the
loop's error before and after, per person, on data the person's fit never saw. Writes
RUN_DIR/result.json, report.md and amplitude_law.png; ``--resume`` continues the journals.
``--quick`` (the tests): the candidates g_ls (or the given ones) and two other people enough.
Data: ../shared/data/freiburg (see its README).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from deccasadi.errors import InputError  # noqa: E402
from deccasadi.experiments.freiburg import default_data_dir, load_freiburg  # noqa: E402
from deccasadi.args import ArgumentParser, guarded, study_options  # noqa: E402


def main(argv=None):
    ap = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--study", required=True, help="a freiburg_frf.py / fit-frf run directory")
    ap.add_argument("--scan", help="a freiburg_amplitude_scan.py run directory (its named parameters)")
    ap.add_argument("--candidates", help='per eyes: "closed:kd_a,kpas_a;open:g_ls" (or one list for both)')
    ap.add_argument("--data", default=str(default_data_dir()), help="the Freiburg data folder (see its README)")
    study_options(ap, "the candidates g_ls (or the given ones), two other people enough",
                  resume="keep the fits already in the run directory's journal")
    args = ap.parse_args(argv)
    return run(args)


def _read(path: Path, what: str) -> dict:
    import json

    f = path / "result.json"
    if not f.exists():
        raise InputError(f"{f}: no such file (--{what} must be a run directory with result.json)")
    try:
        return json.loads(f.read_text())
    except json.JSONDecodeError as e:
        raise InputError(f"{f}: not valid JSON ({e.msg}, line {e.lineno})") from None


def _candidates(args, eyes) -> dict:
    if args.candidates:
        out = {}
        for part in args.candidates.split(";"):
            if ":" in part:
                e, names = part.split(":", 1)
                out[e.strip()] = [n.strip() for n in names.split(",") if n.strip()]
            else:
                for e in eyes:
                    out[e] = [n.strip() for n in part.split(",") if n.strip()]
        unknown = [e for e in out if e not in eyes]
        if unknown:
            raise InputError(f"--candidates: eye condition {unknown[0]!r} is not in the study ({', '.join(eyes)})")
        return out
    if args.scan:
        scans = _read(Path(args.scan), "scan").get("scans")
        if not isinstance(scans, dict):
            raise InputError(f"{Path(args.scan) / 'result.json'}: field 'scans' missing (not an amplitude scan run)")
        return {e: list(s.get("indistinguishable") or []) for e, s in scans.items() if e in eyes}
    if args.quick:
        return {e: ["g_ls"] for e in eyes}
    raise InputError("give --scan SCAN_DIR or --candidates (the parameters to try)")


def run(args):
    import os

    from deccasadi.data.io import ensure_writable_dir
    from deccasadi.experiments.frf_amplitude import amplitude_law
    from deccasadi.plots import save
    from deccasadi.report import write_report, write_result

    out = ensure_writable_dir(args.out)
    study = _read(Path(args.study), "study")
    for field in ("people", "group"):
        if field not in study:
            raise InputError(f"{Path(args.study) / 'result.json'}: field {field!r} missing (not a freiburg_frf run)")
    data = load_freiburg(path=Path(args.data) / "freiburg_np_frf.csv")
    eyes = sorted(study["group"])
    cands = _candidates(args, eyes)
    bad = [e for e, g in study["group"].items() if not isinstance(g, dict) or "params" not in g]
    if bad:
        raise InputError(f"{Path(args.study) / 'result.json'}: field 'group.{bad[0]}.params' missing")
    group = {e: g["params"] for e, g in study["group"].items()}
    workers = args.workers or max(1, min(2, os.cpu_count() or 1))
    t0 = time.perf_counter()
    res = amplitude_law(data, study["people"], group, cands, min_people=2 if args.quick else 6, workers=workers,
                        run_dir=out, resume=args.resume, progress=True)
    wall = time.perf_counter() - t0
    fig = save(_figure(res), out / "amplitude_law.png")
    write_result(out, {"law": res, "candidates": cands, "wall_s": wall}, options=vars(args))
    write_report(out, "The amplitude law on the people", [(f"Eyes {e}", _section(e, r), [fig.name] if i == len(res) - 1 else [])
                                                          for i, (e, r) in enumerate(res.items())])
    for e, r in res.items():
        print(_verdict(e, r))
    print(f"wrote {out / 'result.json'} and {out / 'report.md'} ({wall:.0f} s)")
    return 0


def _verdict(e, r) -> str:
    if not r:
        return f"eyes {e}: no candidate"
    sup = [n for n, v in r.items() if v["supported"]]
    best = max(r, key=lambda n: r[n]["median_heldout_gain"] if r[n]["median_heldout_gain"] is not None else -1e9)
    v = r[best]
    if v["median_heldout_gain"] is None:
        return f"eyes {e}: nobody tested"
    f = "; ".join(f"{d} ×{s['median']:.3g}" for d, s in v["factors"].items() if s.get("n"))
    head = (f"eyes {e}: {best} ({f}) lowers the median person's held-out error by "
            f"{100 * v['median_heldout_gain']:.1f} % ({v['n_better']}/{v['n']} people better, Wilcoxon p "
            f"{v['p_adjusted']:.2g} Bonferroni; held-out frf_vaf per person a median "
            f"{v['heldout_frf_vaf_change'].get('median', float('nan')):+.4f})")
    return head + (f"; supported: {', '.join(sup)}" if sup else "; no candidate supported")


def _section(e, r) -> str:
    from deccasadi.report import table

    def med(s):
        return f"{s['median']:.3f}" if s.get("n") else "–"

    rows = []
    for n, v in sorted(r.items(), key=lambda kv: -(kv[1]["median_heldout_gain"] or -1e9)):
        rows.append([n, "; ".join(f"{d} {s['median']:.3g} ({s['iqr'][0]:.2g}–{s['iqr'][1]:.2g})"
                                  for d, s in v["factors"].items() if s.get("n")),
                     f"{v['reciprocity']:.3f}" if v["reciprocity"] is not None else "–", v["n"],
                     f"{100 * v['median_heldout_gain']:.1f} %" if v["median_heldout_gain"] is not None else "–",
                     f"{v['n_better']}/{v['n']}", f"{v['p_adjusted']:.2g}",
                     med(v["heldout_frf_vaf_before"]), med(v["heldout_frf_vaf_after"]),
                     f"{v['heldout_frf_vaf_change']['median']:+.4f}" if v["heldout_frf_vaf_change"].get("n") else "–",
                     f"{100 * v['beats_loo_before']:.0f} % → {100 * v['beats_loo_after']:.0f} %"
                     if v["beats_loo_before"] is not None else "–", "yes" if v["supported"] else "no"])
    txt = table(rows, ["parameter", "factor per direction: median (IQR) over people", "product of the two",
                       "people", "median held-out gain", "better", "p (Wilcoxon, Bonferroni)",
                       "held-out frf_vaf before", "after", "change per person (median)",
                       "held-out beats LOO group mean", "supported"])
    return (f"**{_verdict(e, r)}.**\n\n" + txt +
            "\n\nEach person's held-out amplitude is predicted from the fit on the other amplitude alone with the "
            "parameter times the median factor of the *other* people (each fitted on their own held-out amplitude); "
            "the gain is the relative drop of that prediction's Σ|ΔH|² (time domain), averaged over the two "
            "directions. Supported: Wilcoxon p < 0.05 after Bonferroni over the candidates and a median gain above "
            "5 %. A product of the two directions' factors near 1 is what an amplitude law gives; a correction of the "
            "one-amplitude fits unrelated to amplitude would not invert. Before and after are medians over people "
            "(not of the same person); the change is each person's own, its median.")


def _figure(res):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    n = max(1, len(res))
    fig, axes = plt.subplots(2, n, figsize=(5.2 * n, 9.5), squeeze=False, gridspec_kw={"height_ratios": (1.6, 1)})
    for j, (e, r) in enumerate(res.items()):
        ax = axes[0, j]
        names = sorted((k for k in r if r[k]["n"]), key=lambda k: -r[k]["median_heldout_gain"])
        clip = 40.0  # % (a few people's predictions get far worse; drawn at the edge)
        for i, k in enumerate(names):
            g = np.array([100 * p["gain"] for p in r[k]["people"].values()])
            y = i + 0.08 * np.random.default_rng(i).standard_normal(len(g))
            c = "C3" if r[k]["supported"] else "C0"
            inside = np.abs(g) <= clip
            ax.plot(g[inside], y[inside], "o", ms=3, alpha=0.6, color=c)
            ax.plot(np.clip(g[~inside], -clip, clip), y[~inside], "<", ms=4, color=c)
            ax.plot([np.median(g)] * 2, [i - 0.3, i + 0.3], "k-", lw=2)
        ax.axvline(0, color="0.5", lw=0.8)
        ax.set_xlim(-clip * 1.05, clip * 1.05)
        ax.set_yticks(range(len(names)))
        ax.set_yticklabels(names, fontsize=8)
        ax.invert_yaxis()
        ax.set_xlabel(f"held-out error removed per person (%; beyond ±{clip:.0f} % at the edge)")
        ax.set_title(f"eyes {e}: the others' factor applied to each person\n(red: supported; bar: median)", fontsize=9)
        ax.grid(alpha=0.3, axis="x")
        ax = axes[1, j]
        if names:
            best = max(names, key=lambda k: r[k]["median_heldout_gain"])
            pp = [p for p in r[best]["people"].values() if p["after"] is not None]  # not the falls
            b = np.array([p["before"] for p in pp])
            a = np.array([p["after"] for p in pp])
            ax.plot(b, a, "o", ms=4, color="C3" if r[best]["supported"] else "C0")
            lo = float(min(b.min(), a.min())) if len(b) else 0.0
            ax.plot([lo, 1], [lo, 1], "k:", lw=0.8)
            ax.set_title(f"{best}: held-out frf_vaf per person", fontsize=9)
        ax.set_xlabel("held-out frf_vaf, fit on the other amplitude")
        ax.set_ylabel("with the others' factor")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


if __name__ == "__main__":
    sys.exit(guarded(main, Path(__file__).name))
