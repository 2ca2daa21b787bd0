"""Where the Freiburg tilt FRFs' amplitude dependence enters the DEC: each fitted parameter (and
each passive stiffness and damping) in turn free per amplitude, on the group mean FRFs.

    python problems/freiburg_amplitude_scan.py [--data DIR] [--eyes open|closed|both]
                                               [--candidates a,b,...] [--quick] [--workers N]
                                               [--resume] --out RUN_DIR

The measured 0.5° FRFs are more than the DEC's dead zones make them larger than the 1° ones
(hip below 0.4 Hz: 1.24× measured eyes closed, 1.11× the group fit). Per eye condition: the
group fit (``frf_study``'s), the shared model refitted from it, and for each candidate X the
model with X free per amplitude fitted from there (``experiments.frf_amplitude``). Ranked by
the share of the shared fit's error the split removes; an F test (Bonferroni) says whether it
is more than a parameter's worth of fitting, Vuong's z which of the significant splits the
data cannot tell from the best. Writes RUN_DIR/result.json, report.md, amplitude_scan.png, the
group fits and one journal per eye condition and stage (``--resume`` continues an interrupted
run). Data:
../shared/data/freiburg (see its README). ``--quick``: eyes closed, three candidates, few
iterations (a smoke run for the tests).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from deccasadi.experiments.freiburg import default_data_dir, load_freiburg  # noqa: E402
from deccasadi.args import ArgumentParser, guarded, study_options  # noqa: E402

QUICK_CANDIDATES = ("g_fs", "g_ls", "kp_a")
#: the search model's 15 fitted parameters and the passive ankle and hip stiffness and damping
#: (the entry point "passive torque"; muscle short-range stiffness depends on the movement's
#: size), which the shared fit then fits as well
PASSIVE = ("kpas_a", "bpas_a", "kpas_h", "bpas_h")


def main(argv=None):
    ap = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(default_data_dir()), help="the Freiburg data folder (see its README)")
    ap.add_argument("--eyes", choices=("open", "closed", "both"), default="both", help="eye conditions to scan")
    ap.add_argument("--candidates", default=None, help="comma-separated parameters (default: the 15 fitted ones and the 4 passive ones)")
    study_options(ap, "eyes closed, three candidates, few iterations",
                  resume="keep the fits already in the run directory's journal")
    args = ap.parse_args(argv)
    return run(args)


def run(args):
    import os

    from deccasadi.data.io import ensure_writable_dir
    from deccasadi.experiments.frf_amplitude import amplitude_scan
    from deccasadi.experiments.frf_fit import fit_group
    from deccasadi.jsonio import read_json, write_json_atomic
    from deccasadi.model.parameters import ParameterSet
    from deccasadi.plots import save
    from deccasadi.report import write_report, write_result

    out = ensure_writable_dir(args.out)
    data = load_freiburg(path=Path(args.data) / "freiburg_np_frf.csv")
    eyes = ("closed", "open") if args.eyes == "both" else (args.eyes,)
    if args.quick and args.eyes == "both":
        eyes = ("closed",)
    from deccasadi.experiments.frf_fit import FRF_SEARCH_FITTED

    cands = (QUICK_CANDIDATES if args.quick else FRF_SEARCH_FITTED + PASSIVE) if args.candidates is None else \
        tuple(c.strip() for c in args.candidates.split(",") if c.strip())
    max_iter = 10 if args.quick else 80
    workers = args.workers or max(1, min(2, os.cpu_count() or 1))
    base = ParameterSet.from_preset("start")
    t0 = time.perf_counter()
    scans = {}
    for e in eyes:
        gpath = out / f"group_{e}.json"  # the group fit is kept: --resume does not redo it
        if args.resume and gpath.exists():
            group = read_json(gpath)
        else:
            g = fit_group(data, e, base, max_iter=2 * max_iter)
            group = {"params": g["params"], "frf_vaf": g["frf_vaf"]}
            write_json_atomic(gpath, group)
        scans[e] = amplitude_scan(data, e, base=base, group=group, candidates=cands, max_iter=max_iter,
                                  workers=workers, run_dir=out, resume=args.resume)
        scans[e]["group_frf_vaf"] = group["frf_vaf"]
        print(_verdict(scans[e]))
    wall = time.perf_counter() - t0
    data_for_fig = {e: _curves(s, data) for e, s in scans.items()}
    fig = save(_figure(scans, data_for_fig), out / "amplitude_scan.png")
    slim = {e: {**s, "candidates": [{k: v for k, v in c.items() if k != "H"} for c in s["candidates"]]}
            for e, s in scans.items()}
    write_result(out, {"scans": slim, "wall_s": wall}, options=vars(args))
    write_report(out, "Where the amplitude dependence enters", [(
        f"Eyes {e}", _section(s), [fig.name] if e == eyes[-1] else []) for e, s in scans.items()])
    print(f"wrote {out / 'result.json'} and {out / 'report.md'} ({wall:.0f} s)")
    return 0


def _verdict(s) -> str:
    e, sig = s["eyes"], s["significant"]
    if not sig:
        return f"eyes {e}: no parameter free per amplitude removes more than fitting noise"
    best = s["candidates"][0]
    a = sorted(best["values"], key=float)
    tie = [p for p in s["indistinguishable"] if p != best["parameter"]]
    return (f"eyes {e}: {best['parameter']} at {a[0]}° = {best['ratio']:.3g} × its {a[-1]}° value removes "
            f"{100 * best['reduction']:.0f} % of the shared fit's error (frf_vaf {s['shared']['frf_vaf']:.4f} -> "
            f"{best['frf_vaf']:.4f})" + (f"; not told apart on these data from {', '.join(tie)}" if tie else ""))


def _section(s) -> str:
    from deccasadi.report import table

    mg, sg = s["measured_gain_ratio"], s["shared"]["gain_ratio"]
    head = (f"{s['n_people']} people; group mean FRFs at {', '.join(f'{a:g}°' for a in s['amplitudes'])}. "
            f"Group fit frf_vaf {s['group_frf_vaf']:.4f}, the shared model ({s['shared']['n_parameters']} parameters) "
            f"refitted {s['stages'][0]['frf_vaf']:.4f} "
            f"({'converged' if s['shared_converged'] else 'not converged'})"
            + "".join(f"; better shared fit {st['frf_vaf']:.4f} from the {st['from']}, the splits again from there"
                      for st in s["stages"][1:])
            + f". Gain ratio |H(0.5°)|/|H(1°)| below 0.4 Hz: "
            f"hip {mg['hip']:.3f} measured, {sg['hip']:.3f} shared model; shoulder {mg['shoulder']:.3f}, {sg['shoulder']:.3f}.\n\n"
            f"**{_verdict(s)}.**\n\n")
    a = sorted(s["amplitudes"])
    rows = []
    for c in s["candidates"]:
        br = c["band_reduction"]
        rows.append([c["parameter"], c["values"][f"{a[0]:g}"], c["values"][f"{a[-1]:g}"], c["ratio"],
                     f"{100 * c['reduction']:.1f} %",
                     *(f"{100 * br[b]:.0f} %" if br[b] is not None else "–"
                       for b in ("hip below 0.3 Hz", "hip 0.3-1 Hz", "hip above 1 Hz", "shoulder below 0.3 Hz")),
                     c["gain_ratio"]["hip"], f"{c['p_adjusted']:.2g}",
                     f"{c['vuong_z']:.2f}" if "vuong_z" in c else "–"])
    txt = table(rows, ["free per amplitude", f"value {a[0]:g}°", f"value {a[-1]:g}°", "ratio", "error removed",
                       "hip <0.3 Hz", "hip 0.3–1 Hz", "hip >1 Hz", "shoulder <0.3 Hz", "hip gain ratio <0.4 Hz",
                       "p (Bonferroni)", "Vuong z vs best"])
    note = ("\n\nThe error removed is the share of the shared model's Σ|ΔH|² (time-domain FRFs, both amplitudes and "
            "segments) that one more parameter removes; the F test counts the shared model's remaining misfit as noise, "
            "so with a misspecified model most splits come out 'significant' — read the ranking and the size. Vuong z "
            "< 1.96: the data cannot tell that split from the best.")
    return head + txt + note


def _curves(s, data):
    """The hip gain ratio per bin: measured, shared model, best split."""
    import numpy as np

    from deccasadi.data.frf import F_BINS
    from deccasadi.experiments.frf_fit import as_complex, group_mean

    G = group_mean(data, s["eyes"])
    A, B = min(s["amplitudes"]), max(s["amplitudes"])
    Hs = s["shared"]["H"]
    out = {"f": F_BINS, "measured": np.abs(G[("hip", A)]) / np.abs(G[("hip", B)]),
           "shared": np.abs(as_complex(Hs[f"hip_{A:g}"])) / np.abs(as_complex(Hs[f"hip_{B:g}"]))}
    if s["candidates"]:
        H = s["candidates"][0]["H"]
        out["best"] = np.abs(as_complex(H[f"hip_{A:g}"])) / np.abs(as_complex(H[f"hip_{B:g}"]))
        out["best_name"] = s["candidates"][0]["parameter"]
    return out


def _figure(scans, curves):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(scans)
    fig, axes = plt.subplots(2, n, figsize=(5.2 * n, 7.0), squeeze=False)
    for j, (e, s) in enumerate(scans.items()):
        ax = axes[0, j]
        cs = s["candidates"]
        y = range(len(cs))
        colors = ["C3" if c["parameter"] in s["indistinguishable"] else ("C0" if c["parameter"] in s["significant"] else "0.6")
                  for c in cs]
        ax.barh(list(y), [100 * max(c["reduction"], 0.0) for c in cs], color=colors)
        ax.set_yticks(list(y))
        ax.set_yticklabels([c["parameter"] for c in cs], fontsize=8)
        ax.invert_yaxis()
        ax.set_xlabel("share of the shared fit's error removed (%)")
        ax.set_title(f"eyes {e}: one parameter free per amplitude\n(red: best and those not told from it; "
                     "blue: significant)", fontsize=9)
        ax.grid(alpha=0.3, axis="x")
        cv = curves[e]
        ax = axes[1, j]
        ax.semilogx(cv["f"], cv["measured"], "ko-", label="measured (group mean)")
        ax.semilogx(cv["f"], cv["shared"], "C0^:", label="model, every parameter shared")
        if "best" in cv:
            ax.semilogx(cv["f"], cv["best"], "C3s--", label=f"{cv['best_name']} free per amplitude")
        ax.axhline(1.0, color="0.5", lw=0.8)
        ax.set_xlabel("frequency (Hz)")
        ax.set_ylabel("hip |H(0.5°)| / |H(1°)|")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


if __name__ == "__main__":
    sys.exit(guarded(main, Path(__file__).name))
