"""Benchmarks reported by ``deccasadi bench`` (medians; compare within one run).

default     build_s (model build + compiling the trial Function from scratch; build_cached_s
            with the compiled library already cached), simulate_ms (median time to simulate
            3 conditions × 8 cycles at the default 10 ms grid)
--fit       the default method (IPOPT, multiple shooting) against its peers on the same
            noise-free 3-condition self-fit from the same start (subject1, every fitted
            parameter drawn in ±30 % of the truth, seed 0): single-shooting least squares
            with exact and finite-difference Jacobians, the thesis' procedure at i = k = 100
            and 1000; median of ``--repeats`` runs; the default once more with a cold cache
--discover  discovery on a 3-condition problem with an undeclared effect
--freiburg  the Freiburg FRF pipeline per person-eye, and its projection to all 98
"""
from __future__ import annotations

import time

import numpy as np

from .report import stage_times

__all__ = ["run_bench"]


def bench_simulate(repeats: int = 21) -> dict:
    from .sim.compile import cache_dir
    from .model.dec import ModelSpec
    from .model.parameters import ParameterSet
    from .sim.simulator import Simulator
    from .model.stimuli import condition

    import os
    import tempfile

    stims = [condition(c) for c in ("low", "med", "high")]
    # build from scratch: model + C compilation into an empty cache
    old = os.environ.get("DECCASADI_CACHE")
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["DECCASADI_CACHE"] = tmp
        try:
            t0 = time.perf_counter()
            Simulator(ModelSpec()).trial_function(stims[0].n)
            build_uncached = time.perf_counter() - t0
        finally:  # the user's cache setting back, whatever happened
            if old is None:
                os.environ.pop("DECCASADI_CACHE")
            else:
                os.environ["DECCASADI_CACHE"] = old
    t0 = time.perf_counter()
    sim = Simulator(ModelSpec())
    sim.trial_function(stims[0].n)
    build = time.perf_counter() - t0
    P = ParameterSet.from_preset("start")
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        sim.run_conditions(P, stims, 8)
        ts.append(time.perf_counter() - t)
    return {"build_s": round(build_uncached, 3), "build_cached_s": round(build, 3),
            "simulate_ms": round(1000 * float(np.median(ts)), 2),
            "simulate_ms_min": round(1000 * float(np.min(ts)), 2), "repeats": repeats,
            "steps_per_simulation": 3 * 8 * stims[0].n, "dt": sim.spec.dt,
            "note": f"build_s includes the C compilation; build_cached_s loads it from {cache_dir()}"}


def _self_fit_problem(preset="subject1"):
    from .fit.identify import IdentificationProblem
    from .model.parameters import ParameterSet
    from .sim.simulator import Simulator
    from .model.stimuli import condition
    from .data.condition import FitCondition

    sim = Simulator()
    truth = ParameterSet.from_preset(preset)
    conds = [FitCondition(c, st, sim.run(truth, st).average()) for c in ("low", "med", "high")
             for st in [condition(c)]]
    return IdentificationProblem(conds), truth


def _time_to_target(prob, history, target=0.999):
    """First (t, params) in ``history`` whose forward simulation has VAF >= target everywhere."""
    from .errors import FallError

    for t, params in history:
        try:
            v = prob.evaluate(params)["vaf"]
        except FallError:
            continue
        if min(min(d.values()) for d in v.values()) >= target:
            return t
    return None


#: the peers of the default method in ``bench --fit``: (name, method, options)
PEERS = (("lsq_exact", "lsq_exact", {}), ("lsq_fd", "lsq_fd", {}),
         ("thesis_small", "thesis", {"thesis": {"i": 100, "j": 1, "k": 100, "l": 5, "max_nfev": 200}}),
         ("thesis", "thesis", {"thesis": {"i": 1000, "j": 1, "k": 1000, "l": 5, "max_nfev": 200}}))


def machine() -> dict:
    """Cores, CPU model and platform of this machine."""
    import os
    import platform

    model = platform.processor() or ""
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cores": os.cpu_count(), "cpu": model, "platform": platform.platform(), "python": platform.python_version()}


def _run_method(ps, prob, truth, start, method, options, clock=time.perf_counter):
    """One run of a method from ``start``: wall time, time to target, accuracy."""
    from .fit.identify import run_start

    t0 = clock()
    rec = run_start(ps, 0, start, method, {"threads": 2, "seed": 0, **options})
    wall = clock() - t0
    err = {n: rec["params"][n] / truth[n] - 1 for n in prob.fitted} if rec.get("params") else {}
    return {"wall_s": wall, "time_to_target_s": _time_to_target(prob, rec.get("history", [])),
            "vaf": _min_vaf(rec), "within_1pct": sum(abs(e) < 0.01 for e in err.values()),
            "within_5pct": sum(abs(e) < 0.05 for e in err.values()), "max_param_error": _max_abs(err),
            "status": rec.get("status"), "converged": rec.get("converged", rec.get("success")),
            "simulations": rec.get("n_simulations"), "iterations": rec.get("iterations")}


def summarize_methods(runs: dict, default: str = "ipopt") -> dict:
    """Medians over the repeats of each method, and the speed ratios (time to target of a peer
    over the default's): ``time_to_target_<m>_s``, ``speedup_vs_<m>``, ``best_peer`` (the faster
    of the single-shooting peers), ``speedup_vs_best_peer``. A method that never reached the
    target counts with its wall time and its ratio is a lower bound (``..._is_lower_bound``)."""
    out = {}
    for m, rs in runs.items():
        tt = [r["time_to_target_s"] for r in rs if r["time_to_target_s"] is not None]
        reached = len(tt) == len(rs)
        t = float(np.median(tt)) if reached else float(np.median([r["wall_s"] for r in rs]))
        out[f"time_to_target_{m}_s"] = round(t, 3)
        out[f"reached_target_{m}"] = reached
        out[f"wall_{m}_s"] = round(float(np.median([r["wall_s"] for r in rs])), 2)
        out[f"vaf_{m}"] = rs[len(rs) // 2]["vaf"]
        for k in ("within_1pct", "within_5pct"):
            out[f"params_{k}_{m}"] = int(np.median([r[k] for r in rs]))
        out[f"max_param_error_{m}"] = float(np.median([r["max_param_error"] for r in rs if r["max_param_error"] is not None] or [np.nan]))
        out[f"runs_{m}"] = len(rs)
    base = out.get(f"time_to_target_{default}_s")
    for m in runs:
        if m == default or not base:
            continue
        out[f"speedup_vs_{m}"] = round(out[f"time_to_target_{m}_s"] / base, 2)
        out[f"speedup_vs_{m}_is_lower_bound"] = not out[f"reached_target_{m}"]
    peers = [m for m in ("lsq_exact", "lsq_fd") if m in runs]
    if peers and base:
        best = min(peers, key=lambda m: out[f"time_to_target_{m}_s"])
        out["best_peer"] = best
        out["speedup_vs_best_peer"] = out[f"speedup_vs_{best}"]
    return out


def bench_fit(quick: bool = False, repeats: int = 3, cold: bool = True) -> dict:
    """The default method and its peers on one noise-free 3-condition self-fit (subject 1,
    every fitted parameter drawn in ±30 % of the truth, seed 0), each ``repeats`` times (the
    thesis' i = k = 1000 procedure once: it takes minutes); with ``cold`` the default once more
    with an empty compile cache (its time includes the C compilation)."""
    import os
    import tempfile

    prob, truth = _self_fit_problem()
    start = prob.starts(1, seed=0, center={n: truth[n] for n in prob.fitted})[0]
    ps = prob.to_spec()
    runs = {"ipopt": []}
    peers = PEERS if not quick else tuple(p for p in PEERS if p[0] != "thesis")
    for _ in range(repeats):
        runs["ipopt"].append(_run_method(ps, prob, truth, start, "ipopt", {}))
    for name, method, opts in peers:
        n = 1 if name == "thesis" else repeats
        runs[name] = [_run_method(ps, prob, truth, start, method, opts) for _ in range(n)]
    out = summarize_methods(runs)
    out["fit_runs"] = runs
    if cold:
        old = os.environ.get("DECCASADI_CACHE")
        from .sim.compile import compile_wait_s

        with tempfile.TemporaryDirectory() as tmp:
            os.environ["DECCASADI_CACHE"] = tmp
            waited = compile_wait_s()
            try:
                r = _run_method(ps, prob, truth, start, "ipopt", {})
                out["compile_wait_s"] = round(compile_wait_s() - waited, 2)
            finally:
                if old is None:
                    os.environ.pop("DECCASADI_CACHE")
                else:
                    os.environ["DECCASADI_CACHE"] = old
        out["time_to_target_ipopt_cold_s"] = round(r["time_to_target_s"] or r["wall_s"], 3)
        out["fit_ipopt_cold_s"] = round(r["wall_s"], 2)
        out["compile_s"] = round(r["wall_s"] - out["wall_ipopt_s"], 2)
    return out


def _min_vaf(rec):
    v = rec.get("vaf") or {}
    return round(min(min(d.values()) for d in v.values()), 6) if v else None


def _max_abs(err):
    return round(max(abs(e) for e in err.values()), 6) if err else None


def bench_freiburg(people: int = 6) -> dict:
    """Time per person-eye of the Freiburg FRF pipeline (fit, held-out amplitudes, the loop),
    measured on ``people`` person-eye fits after the group fits, and the projection to all 98
    on two workers (said so: ``freiburg_all_s_projected``)."""
    import os
    import tempfile

    from .experiments.freiburg import load_freiburg
    from .experiments.frf_fit import frf_study

    data = load_freiburg()
    subj = sorted({s for s, _ in data})[:max(1, people // 2)]
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        res = frf_study(data, eyes=("closed", "open"), subjects=subj, run_dir=tmp, workers=2)
        wall = time.perf_counter() - t0
    per = [r["wall_s"] for r in res["people"] if r.get("success")]
    n_all = len(data)
    group_s = wall - sum(per) / 2
    return {"freiburg_person_s": round(float(np.median(per)), 2), "freiburg_people_measured": len(per),
            "freiburg_group_fits_s": round(group_s, 1),
            "freiburg_all_s_projected": round(group_s + float(np.mean(per)) * n_all / min(2, os.cpu_count() or 1), 0),
            "freiburg_projection": f"group fits + mean per person-eye × {n_all} / 2 workers"}


METHOD_WORDS = {
    "ipopt": "**multiple shooting + IPOPT** (default; exact sensitivities, Gauss–Newton)",
    "lsq_exact": "single shooting, `scipy.optimize.least_squares` (trf, `x_scale=\"jac\"`), exact Jacobian",
    "lsq_fd": "single shooting, `least_squares`, finite-difference Jacobian",
    "thesis_small": "thesis' procedure, i = k = 100",
    "thesis": "thesis' procedure, i = k = 1000",
}


def markdown_table(b: dict) -> str:
    """The README's bench table from a ``deccasadi bench --fit`` JSON: one row per method."""
    rows = ["| method | runs | time to VAF ≥ 99.9 % (median) | wall (median) | ratio to default | "
            "params within 1 % / 5 % (of 22) | status |", "|---|---|---|---|---|---|---|"]
    for m in ("ipopt", "lsq_exact", "lsq_fd", "thesis_small", "thesis"):
        if f"time_to_target_{m}_s" not in b:
            continue
        t = b[f"time_to_target_{m}_s"]
        reached = b.get(f"reached_target_{m}", True)
        ratio = "1" if m == "ipopt" else (("≥ " if b.get(f"speedup_vs_{m}_is_lower_bound") else "")
                                          + f"{b.get(f'speedup_vs_{m}', float('nan')):.1f}×")
        runs = [r for r in (b.get("fit_runs") or {}).get(m, [])]
        status = ", ".join(sorted({str(r.get("status")) for r in runs})) if runs else ""
        rows.append(f"| {METHOD_WORDS.get(m, m)} | {b.get(f'runs_{m}', '')} | "
                    f"{t:.1f} s{'' if reached else ' (not reached: wall time)'} | {b[f'wall_{m}_s']:.1f} s | {ratio} | "
                    f"{b.get(f'params_within_1pct_{m}', '')} / {b.get(f'params_within_5pct_{m}', '')} | {status} |")
    extra = []
    if "compile_s" in b:
        compile_words = (f"; the solve waited {b['compile_wait_s']:.1f} s for C compilation (cold wall − warm median: "
                         f"{b['compile_s']:.1f} s)" if "compile_wait_s" in b else
                         f", of which about {b['compile_s']:.1f} s C compilation")
        extra.append(f"Cold compile cache (first fit on a machine): time to target "
                     f"{b['time_to_target_ipopt_cold_s']:.1f} s{compile_words}.")
    if "simulate_ms" in b:
        extra.append(f"One simulation of 3 conditions × 8 cycles: {b['simulate_ms']:.1f} ms (median of {b.get('repeats', '')}).")
    if "discover_s" in b:
        st = b.get("discover_stages_s") or {}
        extra.append(f"Full-size discovery (3 conditions × 16-s cycles, 22 base parameters): {b['discover_s']:.0f} s, "
                     f"selected {b.get('discover_selected')}"
                     + (f" ({stage_times(st, 0)})" if st else "") + ".")
    if "freiburg_person_s" in b:
        extra.append(f"Freiburg FRFs: {b['freiburg_person_s']:.1f} s per person-eye (median of "
                     f"{b['freiburg_people_measured']}), all 98 projected {b['freiburg_all_s_projected']:.0f} s "
                     f"({b['freiburg_projection']}).")
    m = b.get("machine") or {}
    if m:
        extra.append(f"Machine: {m.get('cores')} cores, {m.get('cpu')}.")
    return "\n".join(rows) + ("\n\n" + " ".join(extra) if extra else "")


def run_bench(fit: bool = False, discover: bool = False, quick: bool = False, repeats: int = 3,
              freiburg: bool = False) -> dict:
    out = {"machine": machine(), **bench_simulate(7 if quick else 21)}
    if fit:
        out.update(bench_fit(quick, 1 if quick else repeats, cold=not quick))
    if discover:
        out.update(bench_discover(quick))
    if freiburg:
        out.update(bench_freiburg(2 if quick else 6))
    return out


def bench_discover(quick: bool = False) -> dict:
    """Discovery on a 3-condition problem with an undeclared effect (force_lag, noise 2e-4 rad)."""
    import tempfile

    from .sim.synthetic import simulate_trial
    from .model.body import Body
    from .data.io import Trial
    from .model.parameters import ParameterSet
    from .loop.discover import discover

    body = Body.winter()
    truth = ParameterSet.from_preset("subject2", body)
    trials = []
    for i, c in enumerate(("low", "med", "high")):
        t, data, meta = simulate_trial(truth, body, c, 8, 2e-4, 10 + i, ("force_lag",), {"tau_f": 0.08})
        trials.append(Trial(f"<{c}>", t, data, meta))
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        res = discover(trials, starts=1, seed=0, run_dir=tmp, n_refit=2 if quick else 3)
    return {"discover_s": round(time.perf_counter() - t0, 1), "discover_selected": res["selected"],
            "discover_truth": "force_lag", "discover_before": res["baseline"]["objective"],
            "discover_after": res["after"]["objective"], "discover_stages_s": res.get("timing_s")}
