"""Identification: the problem object, its result, multistart, and the thesis' procedure.

``IdentificationProblem`` holds the conditions, the body, the base parameters and
the settings; ``fit`` returns an ``IdentificationResult`` (a scipy
``OptimizeResult``). Two methods share the API:

``ipopt``   the multiple-shooting NLP (``transcription.py``) from K random starts
``thesis``  the thesis' own procedure as a baseline: i random points, k neighbours
            of the j best, l gradient searches (scipy ``least_squares`` with finite
            differences, ``max_nfev`` = 200 each), all on the same fast simulator

Starts: each fitted parameter uniform in [70 %, 130 %] of its start value, clipped
to the bounds, drawn from ``numpy.random.default_rng(seed)`` — the same seed gives
the same starts and the same answer. Starts run in worker processes; every start's
outcome is recorded, failures included, and appended to ``RUN_DIR/starts.jsonl``
as it finishes so that an interrupted run can be resumed.
"""
from __future__ import annotations

import numbers
import os
import time
import traceback
from dataclasses import dataclass

import numpy as np
from scipy.optimize import OptimizeResult

from ..model.dec import ModelSpec
from ..jsonio import jsonable
from ..errors import FallError, InputError, NotFittedError
from ..metrics import vaf
from ..model.parameters import REGISTRY, ParameterSet, check_fitted

__all__ = ["IdentificationProblem", "IdentificationResult", "draw_starts", "fit", "METHODS"]

#: the fitting methods: the multiple-shooting NLP (default), single-shooting least squares with
#: exact or finite-difference Jacobians (``peers.py``), and the thesis' procedure
METHODS = ("ipopt", "lsq_exact", "lsq_fd", "thesis")


def draw_starts(center: dict, names, k: int, seed: int, spread: float = 0.3, bounds=None) -> list:
    """K starts: each parameter uniform in [1 − spread, 1 + spread] × its center, clipped to bounds."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(k):
        s = {}
        for n in names:
            lo, hi = bounds[n] if bounds else (REGISTRY[n].lower, REGISTRY[n].upper)
            s[n] = float(np.clip(center[n] * rng.uniform(1 - spread, 1 + spread), lo, hi))
        out.append(s)
    return out


@dataclass
class ProblemSpec:
    """Everything needed to rebuild a problem in another process (plain, picklable data)."""

    conditions: list  # of (name, period, dt, channels dict, measured dict, cycles dict or None)
    body: dict
    base: dict  # explicit parameter overrides
    fitted: tuple
    spec: dict
    cycles: int
    skip: int
    weights: dict
    relative: bool
    hessian: str
    fit_every: int
    per_cycle: bool = False


class IdentificationProblem:
    """Fit one parameter set to several conditions at once.

    Parameters
    ----------
    conditions : list of :class:`~deccasadi.transcription.FitCondition`
    base : ParameterSet with every non-fitted value (default: the ``start`` preset)
    fitted : names of the fitted parameters (default: the 22 of Table AI)
    spec : ModelSpec (step, dead zones, effects); default ``ModelSpec()``
    cycles, skip : simulated cycles; cycles left out of the average (thesis: 8, 1)
    weights : factors of Eq. 3, e.g. {"LS": 2, "TS": 1}; default 1 (Eq. 6)
    relative : thesis' relative error (True) or plain least squares
    hessian : "gauss-newton" (default) or "exact"
    fit_every : residual samples every ``fit_every`` model steps in the NLP
                (default: 25 Hz); VAFs and reported errors use every step
    per_cycle : fit each measured cycle (the conditions' ``cycles``) against the same
                simulated cycle instead of the averages (``BalRoomObjective``; for data
                whose cycles are not a periodic steady state); the objective and the
                errors are then the per-cycle ones, the VAFs still the averages'
    """

    def __init__(self, conditions, base=None, fitted=None, spec=None, cycles=8, skip=1, weights=None, relative=True,
                 hessian="gauss-newton", fit_every=None, per_cycle=False):
        if not conditions:
            raise InputError("problem: no conditions")
        names = [c.name for c in conditions]
        if len(set(names)) != len(names):
            raise InputError(f"problem: condition {[n for n in names if names.count(n) > 1][0]!r} given twice")
        self.conditions = list(conditions)
        self.base = base if base is not None else ParameterSet.from_preset("start")
        self.fitted = check_fitted(fitted, "problem")
        self.spec = spec or ModelSpec()
        for n in self.fitted:
            eff = REGISTRY[n].effect
            if eff and eff not in self.spec.effects:
                raise InputError(f"problem: fitted parameter {n!r} belongs to the effect {eff!r}, which the model "
                                 f"spec does not switch on (effects: {', '.join(self.spec.effects) or 'none'})")
        for c in self.conditions:
            if abs(c.stimulus.dt - self.spec.dt) > 1e-12:
                raise InputError(f"problem: condition {c.name} is on a {c.stimulus.dt} s grid, the model on {self.spec.dt} s")
        self.cycles, self.skip = int(cycles), int(skip)
        if self.cycles <= self.skip:
            raise InputError(f"problem: {cycles} cycles leave nothing to average after skipping {skip}")
        for k, w in (weights or {}).items():
            if k not in ("LS", "TS"):
                raise InputError(f"problem: weights: {k!r} is not a measured signal (LS, TS)")
            if isinstance(w, bool) or not isinstance(w, numbers.Real) or not np.isfinite(w) or w < 0:
                raise InputError(f"problem: weights: {k} = {w!r} must be a finite number >= 0")
        self.weights = {"LS": 1.0, "TS": 1.0, **{k: float(w) for k, w in (weights or {}).items()}}
        self.relative = bool(relative)
        if hessian not in ("gauss-newton", "exact"):
            raise InputError(f"problem: hessian must be 'gauss-newton' or 'exact', got {hessian!r}")
        self.hessian = hessian
        self.fit_every = int(fit_every) if fit_every else max(1, int(round(0.04 / self.spec.dt)))
        self.per_cycle = bool(per_cycle)
        if self.per_cycle:
            for c in self.conditions:
                if c.cycles is None:
                    raise InputError(f"problem: condition {c.name} holds no individual cycles to fit cycle by cycle")
                if max(c.cycles["indices"]) >= self.cycles:
                    raise InputError(f"problem: condition {c.name} fits its cycle {max(c.cycles['indices']) + 1}, "
                                     f"but only {self.cycles} cycles are simulated")
        self._sim = None
        self._ms = None
        self.trials = None  # the trial objects the conditions were read from (``from_trials``)

    # --- plain data for workers ---------------------------------------------------------
    def to_spec(self) -> ProblemSpec:
        from dataclasses import asdict

        conds = [(c.name, c.stimulus.period, c.stimulus.dt, {k: np.asarray(v) for k, v in c.stimulus.channels.items()},
                  {k: np.asarray(v) for k, v in c.measured.items()}, c.cycles) for c in self.conditions]
        return ProblemSpec(conds, asdict(self.base.body), dict(self.base.overrides), self.fitted,
                           {"dt": self.spec.dt, "smooth": self.spec.smooth, "effects": list(self.spec.effects),
                            "td_max": self.spec.td_max, "vision": self.spec.vision, "kappa": self.spec.kappa,
                            "scheme": self.spec.scheme},
                           self.cycles, self.skip, self.weights, self.relative, self.hessian, self.fit_every,
                           self.per_cycle)

    @classmethod
    def from_spec(cls, ps: ProblemSpec) -> "IdentificationProblem":
        from ..model.body import Body
        from ..model.stimuli import Stimulus
        from ..data.condition import FitCondition

        conds = [FitCondition(n, Stimulus(n, per, dt, dict(ch)), dict(meas), cycles=cyc)
                 for n, per, dt, ch, meas, cyc in ps.conditions]
        base = ParameterSet(Body(**ps.body), ps.base)
        return cls(conds, base, ps.fitted, ModelSpec(**{**ps.spec, "effects": tuple(ps.spec["effects"])}), ps.cycles,
                   ps.skip, ps.weights, ps.relative, ps.hessian, ps.fit_every, ps.per_cycle)

    def averaged(self) -> "IdentificationProblem":
        """The same problem fitted on the cycle averages (``per_cycle`` off): every other
        setting, the base and the conditions are this problem's (a new problem, built anew)."""
        from dataclasses import replace

        out = IdentificationProblem.from_spec(replace(self.to_spec(), per_cycle=False))
        out.trials = self.trials
        return out

    def averages_ends(self, method: str, points, own: bool = True, **kw) -> list:
        """The ends of the averages' fit (``averaged()``) from the base's own fitted values
        (``own``) and ``points``, in start order: (from the own values?, start record with
        params) each. Cycle by cycle these are starts of the per-cycle fit — blind to the phase,
        the averages get the stimulus response, and which end then finds the phase is luck, so
        every end is one (docs/model.md, "Fitting the cycles themselves"). ``kw`` go to ``fit``."""
        first = [{k: float(self.base[k]) for k in self.fitted}] if own else []
        ra = self.averaged().fit(method, start_points=first + list(points), **kw)
        return [(own and r["index"] == 0, r) for r in sorted(ra.get("starts", []), key=lambda r: r["index"])
                if r.get("params")]

    @classmethod
    def from_trials(cls, paths, body=None, spec=None, **kw) -> "IdentificationProblem":
        """From trial files (``io.py``); the body comes from the files' headers if not given
        (they must agree). ``base``: the start (every value not fitted, and the centre of the
        random starts) as a ParameterSet, or a preset name or parameter JSON file read with that
        body (default the ``start`` preset). ``per_cycle="auto"``: fit cycle by cycle when the
        trials' cycles hold a lasting oscillation (``loop.oscillation.sustained_line``), as
        discovery does."""
        from ..data.io import read_trials, trials_body

        trials = read_trials(paths, unweighted=[k for k, w in (kw.get("weights") or {}).items() if w == 0])
        spec = spec or ModelSpec()
        if body is None:
            body = trials_body(trials)
        base = kw.pop("base", None)
        if base is None or isinstance(base, (str, os.PathLike)):
            base = ParameterSet.resolve(str(base or "start"), body)
        elif body is not None:
            base = base.with_body(body)
        conds = [tr.fit_condition(spec.dt, kw.get("skip", 1)) for tr in trials]
        if kw.get("per_cycle") == "auto":
            from ..loop.oscillation import sustained_line
            from ..loop.residuals import cycle_variation

            kw["per_cycle"] = sustained_line(trials, cycle_variation(trials, kw.get("skip", 1))) is not None
        cycles = {tr.cycles for tr in trials}
        kw.setdefault("cycles", cycles.pop())
        prob = cls(conds, base, spec=spec, **kw)
        prob.trials = trials  # run_fit checks their periodicity
        return prob

    # --- building blocks ----------------------------------------------------------------
    @property
    def simulator(self):
        if self._sim is None:
            from ..sim.simulator import Simulator

            self._sim = Simulator(self.spec)
        return self._sim

    def transcription(self, threads: int = 2, **kw):
        """The multiple-shooting NLP (built once; ``kw`` go to :class:`MultipleShooting` then,
        e.g. ``polish_ftol``)."""
        if self._ms is None:
            from .transcription import MultipleShooting

            self._ms = MultipleShooting(self.simulator, self.objective(), self.base, self.fitted,
                                        hessian=self.hessian, threads=threads, **kw)
        return self._ms

    def objective(self):
        """The NLP's objective (``transcription.BalRoomObjective``: Eqs. 2–7)."""
        from .transcription import BalRoomObjective

        return BalRoomObjective(self.conditions, self.cycles, self.skip, self.weights, self.relative, self.fit_every,
                                self.per_cycle)

    def error_vector(self, sim, cond) -> np.ndarray:
        """One condition's error vector at every step: of the averages (Eqs. 3–6), or of each
        cycle (``per_cycle``)."""
        from ..metrics import cycle_error_vector, error_vector

        if self.per_cycle:
            return cycle_error_vector(sim, cond, self.weights, self.relative)
        return error_vector(sim.average(self.skip), cond.measured, self.weights, self.relative)

    def params(self, fitted_values: dict) -> ParameterSet:
        return self.base.replace(**{k: float(v) for k, v in fitted_values.items()})

    def simulate(self, params) -> list:
        ps = params if isinstance(params, ParameterSet) else self.params(params)
        return [self.simulator.run(ps, c.stimulus, self.cycles) for c in self.conditions]

    def residuals(self, params) -> np.ndarray:
        """The concatenated error vector of Eq. 7 (Eqs. 3–6 with the norm reading; per cycle
        with ``per_cycle``)."""
        sims = self.simulate(params)
        return np.concatenate([self.error_vector(s, c) for s, c in zip(sims, self.conditions)])

    def evaluate(self, params) -> dict:
        """Objective E_tot and VAF per condition and signal, from a forward simulation."""
        sims = self.simulate(params)
        out = {"vaf": {}, "objective": 0.0}
        for s, c in zip(sims, self.conditions):
            avg = s.average(self.skip)
            out["vaf"][c.name] = {k: vaf(avg[k], c.measured[k]) for k in ("LS", "TS")}
            out["objective"] += float(np.sum(self.error_vector(s, c) ** 2))
        out["simulations"] = sims
        return out

    def bounds(self) -> dict:
        out = {}
        for n in self.fitted:
            lo, hi = REGISTRY[n].lower, REGISTRY[n].upper
            if n in ("td_h", "td_a"):
                lo, hi = max(lo, self.spec.td_min), min(hi, self.spec.td_max)
            out[n] = (lo, hi)
        return out

    def starts(self, k: int, seed: int = 0, spread: float = 0.3, center=None) -> list:
        center = center or {n: self.base[n] for n in self.fitted}
        return draw_starts(center, self.fitted, k, seed, spread, self.bounds())

    def fit(self, method: str = "ipopt", starts: int = 1, seed: int = 0, **kw) -> "IdentificationResult":
        return fit(self, method=method, starts=starts, seed=seed, **kw)


class IdentificationResult(OptimizeResult):
    """Result of a fit (a scipy ``OptimizeResult``).

    Keys: ``success``, ``status``, ``message``, ``params`` {name: value} of the best
    start, ``x`` (the fitted vector in ``fitted`` order), ``objective`` (E_tot),
    ``vaf`` {condition: {LS, TS}}, ``starts`` (one record each), ``wall_s``,
    ``method``, ``identifiability`` (filled by :func:`deccasadi.identifiability.analyze`),
    and ``problem``.
    """

    def to_json(self) -> dict:
        keys = ("success", "status", "message", "method", "params", "objective", "vaf", "wall_s", "starts", "seed",
                "identifiability", "n_failed", "failures", "not_run", "settings")
        return jsonable({k: self[k] for k in keys if k in self})

    def other_converged(self) -> list:
        """The fitted values of the converged starts other than the best (for
        :func:`~deccasadi.fit.identifiability.analyze`'s ``alternatives``)."""
        return [r["params"] for r in self.get("starts", [])
                if r.get("index") != self.get("best_index") and r.get("success") and r.get("params")]

    def check_fitted(self):
        if not self.get("params"):
            raise NotFittedError("no successful start: nothing fitted")


# --- one start (runs in a worker process) ------------------------------------------------
def run_start(ps: ProblemSpec, index: int, start: dict, method: str, options: dict) -> dict:
    """Fit from one start; never raises: failures come back as a record with a reason."""
    t0 = time.perf_counter()
    rec = {"index": index, "start": start, "method": method}
    try:
        prob = IdentificationProblem.from_spec(ps)
        if method == "ipopt":
            ms = prob.transcription(threads=options.get("threads", 2),
                                    **({"polish_ftol": options["polish_ftol"]} if "polish_ftol" in options else {}))
            sol = ms.solve(params_start={**dict(zip(ms.model.param_names, ms.p_base)), **start},
                           ipopt_options=options.get("ipopt"), verbose=options.get("verbose", False))
            params = sol.params
            off = ms._recorder.t_start - t0  # history times count from the start of this start's work
            rec.update(status=sol.status, iterations=sol.iterations, nlp_objective=sol.objective,
                       converged=sol.converged, polished=sol.polished, max_gap=sol.max_gap, max_gap_rel=sol.max_gap_rel,
                       inf_du=sol.inf_du, inf_pr=sol.inf_pr, predicted_decrease=sol.predicted_decrease,
                       resolved=sol.resolved, chi2_left=sol.chi2_left,
                       history=[(round(t + off, 4), dict(zip(prob.fitted, ms.par.values(th).tolist())))
                                for t, th, _ in sol.history],
                       nlp_objective_history=[f for _, _, f in sol.history])
            ok_status = sol.converged
            if not ok_status:
                rec["reason"] = f"not converged: {sol.reason}"
        elif method == "thesis":
            from .baseline import thesis_procedure

            off = time.perf_counter() - t0
            out = thesis_procedure(prob, start, seed=options.get("seed", 0) + index, **options.get("thesis", {}))
            params = out["params"]
            rec.update(status=out["status"], iterations=out["n_simulations"],
                       history=[(round(t + off, 4), p) for t, p in out["history"]],
                       n_simulations=out["n_simulations"], phases=out["phases"])
            ok_status = True
        elif method in ("lsq_exact", "lsq_fd"):
            from .peers import single_shooting
            from .solver import RESOLVED_CHI2, stationary_or_exact

            ms = prob.transcription(threads=options.get("threads", 2))
            off = time.perf_counter() - t0
            out = single_shooting(ms, start, jac="exact" if method == "lsq_exact" else "2-point",
                                  max_nfev=options.get("max_nfev", 100))
            params = out["params"]
            dec = ms.stationarity(out["theta"])
            left = ms.chi2_left(out["cost"], dec)
            stationary = stationary_or_exact(out["cost"], float(np.sum(np.asarray(ms.obj.d) ** 2)), dec)
            resolved = not stationary and left <= RESOLVED_CHI2  # solver.py: converged to resolution
            ok_status = stationary or resolved
            rec.update(status=out["status"], iterations=out["simulations"], n_simulations=out["simulations"],
                       converged=ok_status, predicted_decrease=dec, resolved=resolved, chi2_left=left,
                       history=[(round(t + off, 4), p) for t, p in out["history"]])
            if not ok_status:
                rec["reason"] = f"not converged: {out['status']} (a Gauss-Newton step would still lower the objective by {100 * dec:.2g} %)"
        else:
            raise InputError(f"unknown method {method!r}; use one of {', '.join(METHODS)}")
        # the reported error and VAFs come from a forward simulation at every model step
        ev = prob.evaluate(params)
        rec.update(params=params, objective=ev["objective"], vaf=ev["vaf"], success=bool(ok_status))
    except FallError as e:
        rec.update(success=False, reason=f"fall: {e}")
    except InputError as e:
        rec.update(success=False, reason=str(e))
    except Exception as e:  # a solver or evaluation failure: recorded, the run goes on
        rec.update(success=False, reason=f"{type(e).__name__}: {e}".splitlines()[0][:300],
                   traceback=traceback.format_exc()[-2000:])
    rec["wall_s"] = time.perf_counter() - t0
    return rec


def fit(problem: IdentificationProblem, method="ipopt", starts=1, seed=0, workers=None, run_dir=None, resume=False,
        progress=False, start_points=None, executor="local", scheduler=None, max_time=None, deadline=None,
        **options) -> IdentificationResult:
    """Fit ``problem`` from ``starts`` random starts (or the given ``start_points``).

    ``workers`` processes run the starts (default: one per core, at most ``starts``);
    ``run_dir`` receives ``starts.jsonl`` as starts finish, and ``resume`` skips the
    starts already recorded there. ``executor="dask"`` with ``scheduler`` sends the
    starts to a Dask cluster instead. ``max_time`` (s): no start begins after it (one begun
    runs to its end); the starts not run are listed in ``not_run`` and the message, and a
    resumed run does them. ``deadline`` (``time.time()``): that budget's end when it began
    earlier (one budget for several fits: ``deccasadi fit``'s averages' fit and its fit).
    """
    from .runner import deadline_after, run_tasks

    if method not in METHODS:
        raise InputError(f"unknown method {method!r}; use one of {', '.join(METHODS)}")
    if start_points is None:
        if not isinstance(starts, int) or starts < 1:
            raise InputError(f"--starts must be a positive integer, got {starts!r}")
        start_points = problem.starts(starts, seed)
    ps = problem.to_spec()
    ncpu = os.cpu_count() or 1
    workers = workers or max(1, min(len(start_points), ncpu))
    options = dict(options)
    options.setdefault("threads", max(1, ncpu // workers))
    options.setdefault("seed", seed)
    if deadline is None:
        deadline = deadline_after(max_time, "fit")
    t0 = time.perf_counter()
    tasks = [(i, s) for i, s in enumerate(start_points)]
    records = run_tasks(run_start, ps, tasks, method, options, workers=workers, run_dir=run_dir, resume=resume,
                        progress=progress, executor=executor, scheduler=scheduler, label=f"{method} starts",
                        identity=(ps, method, {k: v for k, v in options.items() if k != "threads"}),
                        deadline=deadline)
    not_run = sorted(set(range(len(tasks))) - {r["index"] for r in records})
    size = f" ({max_time:g} s)" if max_time is not None else ""  # (a deadline given: its budget began earlier)
    budget = (f"; {len(not_run)} of {len(tasks)} start(s) not run: the time budget{size} ran out "
              "(a resumed run does them)" if not_run else "")
    records = sorted(records, key=lambda r: r["index"])
    good = [r for r in records if r.get("success") and r.get("objective") is not None]
    # a start that hit the iteration limit still has a simulated objective: used if nothing converged
    usable = good or [r for r in records if r.get("objective") is not None]
    res = IdentificationResult(method=method, starts=records, seed=seed, problem=problem,
                               wall_s=time.perf_counter() - t0,
                               settings={"fitted": list(problem.fitted), "cycles": problem.cycles, "skip": problem.skip,
                                         "weights": problem.weights, "relative": problem.relative,
                                         "hessian": problem.hessian, "fit_every": problem.fit_every,
                                         "dt": problem.spec.dt, "effects": list(problem.spec.effects),
                                         "smooth": problem.spec.smooth})
    failed = [r for r in records if not r.get("success")]
    res["n_failed"] = len(failed)
    res["not_run"] = not_run
    res["failures"] = [{"index": r["index"], "reason": r.get("reason", "unknown")} for r in failed]
    if usable:
        best = min(usable, key=lambda r: r["objective"])
        res.update(success=bool(good), status=best.get("status"), params=best["params"],
                   x=np.array([best["params"][n] for n in problem.fitted]), objective=best["objective"],
                   vaf=best["vaf"], best_index=best["index"],
                   message=(f"best of {len(good)} converged start(s)" if good else
                            "no start converged; best of the unconverged ones")
                   + (f" (the best converged to resolution: a Gauss-Newton step would still lower the objective by "
                      f"{best['chi2_left']:.2g} χ² units at the 0.1 % noise floor)" if best.get("resolved") else "")
                   + f"; {len(failed)} failed"
                   + (" (" + "; ".join(sorted({r.get('reason', '?') for r in failed}))[:300] + ")" if failed else "")
                   + budget)
    else:
        res.update(success=False, status="all starts failed", params={}, objective=None, vaf={},
                   message=(f"all {len(records)} start(s) failed: " + "; ".join(sorted({r.get('reason', '?') for r in failed}))[:500]
                            if records else "no start ran") + budget)
    return res
