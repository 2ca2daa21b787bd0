"""The thesis' sensitivity analysis (Fig. 12): each biomechanical parameter ±10 %.

    python problems/sensitivity.py [--quick] [--preset subject1] [--noise SD] --out RUN_DIR

The "experimental" data are a noisy simulation with the preset; VAF_O is that of the
unperturbed model, VAF_p that with one biomechanical parameter changed by ±10 % (all else
the same, no refit), ΔVAF = VAF_p − VAF_O averaged over the three conditions, per segment.
Derived quantities (m_b, h_b, J_t,h, J_b,a) change only the controller's internal model
(docs/model.md, "Table AIII").
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

# the repository's package before anything installed (a stale install would run other code), then _common
sys.path[:0] = [str(Path(__file__).resolve().parents[1]), str(Path(__file__).resolve().parent)]
from deccasadi.args import ArgumentParser, at_least, guarded, study_options  # noqa: E402
from _common import FULL, QUICK, synthetic_conditions  # noqa: E402

from deccasadi.metrics import vaf  # noqa: E402
from deccasadi.model.parameters import BIOMECHANICAL, ParameterSet  # noqa: E402
from deccasadi.sim.simulator import Simulator  # noqa: E402


def main(argv=None):
    ap = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    study_options(ap, "8-s cycles, 4 cycles", workers=False)
    ap.add_argument("--preset", default="subject1", help="the parameter set (a preset)")
    ap.add_argument("--noise", type=at_least(0.0, float), default=5e-4, help="measurement noise SD (rad)")
    a = ap.parse_args(argv)
    from deccasadi.data.io import ensure_writable_dir
    from deccasadi.plots import delta_vaf_bars, save
    from deccasadi.report import table, write_report, write_result

    out = ensure_writable_dir(a.out)
    st = QUICK if a.quick else FULL
    sim = Simulator()
    P = ParameterSet.from_preset(a.preset)
    conds = synthetic_conditions(P, a.noise, 0, st["period"], st["cycles"], sim=sim)

    def mean_vaf(ps):
        v = {"LS": [], "TS": []}
        for c, _ in conds:
            avg = sim.run(ps, c.stimulus, st["cycles"]).average()
            for k in v:
                v[k].append(vaf(avg[k], c.measured[k]))
        return {k: 100 * float(np.mean(x)) for k, x in v.items()}

    v0 = mean_vaf(P)
    dv = {}
    for n in BIOMECHANICAL:
        dv[n] = {}
        for tag, f in (("-10%", 0.9), ("+10%", 1.1)):
            vp = mean_vaf(P.replace(**{n: P[n] * f}))
            dv[n][tag] = {k: vp[k] - v0[k] for k in vp}
        print(f"{n}: ΔVAF LS {dv[n]['-10%']['LS']:+.3f}/{dv[n]['+10%']['LS']:+.3f}  "
              f"TS {dv[n]['-10%']['TS']:+.3f}/{dv[n]['+10%']['TS']:+.3f}")
    fig = save(delta_vaf_bars(dv), out / "delta_vaf.png")
    write_result(out, {"vaf_original": v0, "delta_vaf": dv}, options=vars(a))
    rows = [[n, dv[n]["-10%"]["LS"], dv[n]["+10%"]["LS"], dv[n]["-10%"]["TS"], dv[n]["+10%"]["TS"]] for n in BIOMECHANICAL]
    write_report(out, "Sensitivity to the biomechanical parameters (like Fig. 12)", [
        ("ΔVAF (percentage points)", f"VAF_O: LS {v0['LS']:.2f} %, TS {v0['TS']:.2f} %.\n\n" +
         table(rows, ["parameter", "LS −10 %", "LS +10 %", "TS −10 %", "TS +10 %"]), [fig.name])])
    return 0


if __name__ == "__main__":
    sys.exit(guarded(main, Path(__file__).name))
