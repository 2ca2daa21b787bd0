"""Exact Hessian against Gauss-Newton: build and solve time as the horizon grows.

    python problems/hessian_study.py [--quick] --out RUN_DIR

A self-fit of four parameters on one condition (4-s cycles) with 2, 3, 4, 6 cycles. The
Gauss-Newton build uses the compiled structured sensitivities (lifted or condensed,
whichever ``formulation="auto"`` picks for the size; the report names it); the exact build lets CasADi differentiate the symbolic intervals twice. Both
start from the same point; reported: build time, solve time, iterations, objective.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from deccasadi.model.parameters import ParameterSet  # noqa: E402
from deccasadi.sim.simulator import Simulator  # noqa: E402
from deccasadi.model.stimuli import condition  # noqa: E402
from deccasadi.fit.transcription import BalRoomObjective, FitCondition, MultipleShooting  # noqa: E402
from deccasadi.args import ArgumentParser, guarded, study_options  # noqa: E402

FIT = ("g_fs", "g_ls", "g_ga", "td_a")


def main(argv=None):
    ap = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    study_options(ap, "2 and 3 cycles only", workers=False)
    a = ap.parse_args(argv)
    from deccasadi.data.io import ensure_writable_dir
    from deccasadi.plots import save
    from deccasadi.report import table, write_report, write_result

    out = ensure_writable_dir(a.out)
    sim = Simulator()
    truth = ParameterSet.from_preset("subject3")
    start = {k: truth[k] * f for k, f in zip(FIT, (1.2, 0.85, 1.1, 0.9))}
    rows, res = [], []
    for cycles in ((2, 3) if a.quick else (2, 3, 4, 6)):
        st = condition("high", period=4.0)
        cond = FitCondition("high", st, sim.run(truth, st, cycles).average())
        for hess in ("gauss-newton", "exact"):
            t0 = time.perf_counter()
            ms = MultipleShooting(sim, BalRoomObjective([cond], cycles), truth, FIT, hessian=hess, interval=400)
            ms.build_solver()
            build = time.perf_counter() - t0
            sol = ms.solve(params_start={**dict(zip(ms.model.param_names, ms.p_base)), **start})
            form = "lifted" if ms.lifted else "condensed"
            r = {"cycles": cycles, "intervals": ms.Q, "hessian": hess, "formulation": form, "build_s": round(build, 2),
                 "solve_s": round(sol.wall_s, 2), "iterations": sol.iterations, "objective": sol.objective,
                 "status": sol.status}
            res.append(r)
            rows.append([cycles, ms.Q, hess, form, r["build_s"], r["solve_s"], r["iterations"], f"{sol.objective:.2e}"])
            print(r)
    fig = save(_figure(res), out / "hessian_study.png")
    write_result(out, {"runs": res}, options=vars(a))
    write_report(out, "Exact Hessian against Gauss-Newton", [
        ("Build and solve time", table(rows, ["cycles", "intervals", "Hessian", "formulation", "build s", "solve s", "iterations",
                                              "objective"]), [fig.name])])
    return 0


def _figure(res):
    """Build and solve time against the horizon, per Hessian."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.6, 4.0))
    for hess, mk in (("gauss-newton", "o"), ("exact", "s")):
        rs = [r for r in res if r["hessian"] == hess]
        ax.semilogy([r["cycles"] for r in rs], [r["solve_s"] for r in rs], marker=mk, label=f"{hess}: solve")
        ax.semilogy([r["cycles"] for r in rs], [r["build_s"] for r in rs], marker=mk, ls=":", label=f"{hess}: build")
    ax.set_xlabel("cycles in the horizon")
    ax.set_ylabel("time (s)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title("Exact Hessian against Gauss-Newton", fontsize=10)
    fig.tight_layout()
    return fig


if __name__ == "__main__":
    sys.exit(guarded(main, Path(__file__).name))
