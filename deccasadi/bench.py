"""Benchmarks reported by ``deccasadi bench`` (medians; compare within one run).

default     build_s (model build + compiling the trial Function from scratch; build_cached_s
            with the compiled library already cached), simulate_ms (median time to simulate
            3 conditions × 8 cycles at the default 10 ms grid)
--fit       one IPOPT multiple-shooting start against the thesis' procedure on the
            same noise-free 3-condition self-fit, from the same start (subject1,
            every fitted parameter drawn in ±30 % of the truth, seed 0)
--discover  discovery on a 3-condition problem with an undeclared effect
"""
from __future__ import annotations

import time

import numpy as np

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


def bench_fit(quick: bool = False) -> dict:
    from .fit.identify import run_start

    prob, truth = _self_fit_problem()
    start = prob.starts(1, seed=0, center={n: truth[n] for n in prob.fitted})[0]
    ps = prob.to_spec()
    out = {}
    # (a) one IPOPT start, in this process
    t0 = time.perf_counter()
    rec = run_start(ps, 0, start, "ipopt", {"threads": 2})
    wall = time.perf_counter() - t0
    tt_ipopt = _time_to_target(prob, rec.get("history", []))
    err = {n: rec["params"][n] / truth[n] - 1 for n in prob.fitted} if rec.get("params") else {}
    out.update(fit_ipopt_s=round(wall, 2), vaf_ipopt=_min_vaf(rec), time_to_target_ipopt_s=tt_ipopt,
               max_param_error_ipopt=_max_abs(err), ipopt_status=rec.get("status"),
               ipopt_iterations=rec.get("iterations"))
    # (b) the thesis' procedure from the same start, same simulator
    settings = {"i": 100, "j": 1, "k": 100, "l": 2, "max_nfev": 50} if quick else {}
    t0 = time.perf_counter()
    rec_t = run_start(ps, 0, start, "thesis", {"seed": 0, "thesis": settings})
    wall_t = time.perf_counter() - t0
    tt_thesis = _time_to_target(prob, rec_t.get("history", []))
    err_t = {n: rec_t["params"][n] / truth[n] - 1 for n in prob.fitted} if rec_t.get("params") else {}
    out.update(fit_thesis_s=round(wall_t, 2), vaf_thesis=_min_vaf(rec_t), time_to_target_thesis_s=tt_thesis,
               thesis_reached_target=tt_thesis is not None, max_param_error_thesis=_max_abs(err_t),
               thesis_simulations=rec_t.get("n_simulations"), thesis_settings=settings or "i=1000 j=1 k=1000 l=5 nfev=200")
    base = tt_thesis if tt_thesis is not None else wall_t
    out["speedup"] = round(base / tt_ipopt, 2) if tt_ipopt else None
    out["speedup_is_lower_bound"] = tt_thesis is None
    out["params_within_1pct_ipopt"] = sum(abs(e) < 0.01 for e in err.values())
    out["params_within_5pct_ipopt"] = sum(abs(e) < 0.05 for e in err.values())
    out["params_within_5pct_thesis"] = sum(abs(e) < 0.05 for e in err_t.values())
    return out


def _min_vaf(rec):
    v = rec.get("vaf") or {}
    return round(min(min(d.values()) for d in v.values()), 6) if v else None


def _max_abs(err):
    return round(max(abs(e) for e in err.values()), 6) if err else None


def run_bench(fit: bool = False, discover: bool = False, quick: bool = False) -> dict:
    out = bench_simulate(7 if quick else 21)
    if fit:
        out.update(bench_fit(quick))
    if discover:
        out.update(bench_discover(quick))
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
            "discover_after": res["after"]["objective"]}
