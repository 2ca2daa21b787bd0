"""Profile-likelihood intervals, where the linearised interval cannot be trusted.

For a parameter θ_j the profile is the fit's cost (Σ r², the residual of the fit) with θ_j
held at a value and every other fitted parameter refitted. Its 95 % interval is where the
rise of the profile above the optimum stays below the threshold

    Δ_j = χ²₁(0.95) · C_jj / (JᵀJ)⁻¹_jj,

with C the sandwich covariance of :mod:`.identifiability` (temporally correlated noise
included). For white noise this is the classical χ²₁ · σ²; in general it is the threshold
that gives back the sandwich (Wald) interval exactly when the model is linear in θ, so the
two agree where the linearisation holds and the profile shows what the linearisation
misses where it does not: an interval that is asymmetric, that runs into a bound, or that is
open (the cost never rises by Δ_j within a factor of 100 of the fitted value).

Each side is found by a secant search on √(rise) (linear in the offset for a quadratic
cost), in log space for a positive parameter, each point a warm-started refit of the
others; a refit that does not converge ends that side with the reason. Cost: about
``max_refits`` fits per side and parameter, so the profile is computed on request (``deccasadi
fit --profile``) and by default only for the parameters the linearisation called
unreliable.
"""
from __future__ import annotations

import numpy as np

from .identifiability import CHI2_1

__all__ = ["profile_intervals"]


def _sub_problem(problem, params: dict, name: str, value: float):
    from .identify import IdentificationProblem

    others = tuple(n for n in problem.fitted if n != name)
    base = problem.params({**params, name: value})
    return IdentificationProblem(problem.conditions, base, others, problem.spec, problem.cycles, problem.skip,
                                 problem.weights, problem.relative, problem.hessian, problem.fit_every)


def _cost(problem, params: dict) -> float:
    """Σ r² at ``params``: the fit's residual from one forward simulation (no sensitivities)."""
    ms = problem.transcription()
    r = ms.residual(ms.theta_from_params({**dict(zip(ms.model.param_names, ms.p_base)), **params}))
    return float(r @ r)


def _refit(problem, params: dict, name: str, value: float):
    """(cost, refitted others, converged, reason) with ``name`` held at ``value``."""
    sub = _sub_problem(problem, params, name, value)
    if not sub.fitted:
        return _cost(sub, {}), {}, True, ""
    ms = sub.transcription(threads=1)
    start = {n: params[n] for n in sub.fitted}
    sol = ms.solve(params_start={**dict(zip(ms.model.param_names, ms.p_base)), **start})
    return _cost(sub, sol.params), dict(sol.params), bool(sol.converged), sol.reason


def profile_intervals(problem, params: dict, ident=None, names=None, level: float = 0.95, max_refits: int = 6,
                      max_factor: float = 100.0) -> dict:
    """Profile-likelihood intervals at a converged fit ``params`` of ``problem``.

    ``ident``: the fit's :class:`~deccasadi.fit.identifiability.Identifiability` (computed if
    not given); ``names``: the parameters to profile (default: the ones it calls
    ``unreliable``). Returns {name: {"ci": [lo, hi], "open": [bool, bool], "threshold",
    "points": [[value, rise], ...], "notes": [...]}}; an open side's end is the last value
    tried (a bound, or ``max_factor`` from the fitted value) and says so."""
    from ..errors import InputError
    from .identifiability import analyze

    if level not in CHI2_1:
        raise InputError(f"profile: level must be one of {sorted(CHI2_1)}, got {level!r}")
    if ident is None:
        ident = analyze(problem, params)
    names = list(ident.unreliable if names is None else names)
    for n in names:
        if n not in problem.fitted:
            raise InputError(f"profile: {n!r} is not a fitted parameter of this problem")
    cost0 = _cost(problem, params)
    bounds = problem.bounds()
    out = {}
    for n in names:
        j = ident.names.index(n)
        thr = CHI2_1[level] * float(ident.lr_scale[j])
        v0 = float(params[n])
        lo_b, hi_b = bounds[n]
        log = v0 > 0 and lo_b >= 0
        # offsets in log units (positive) or in the parameter's units; first step: the Wald half-width
        se = float(ident.std_errors[j])
        first = 1.96 * (se / v0 if log else se)
        if not np.isfinite(first) or first <= 0:
            first = 0.5 if log else max(abs(v0), 1e-3)
        first = min(first, np.log(max_factor) if log else 1e300)

        def value(d, sign):
            return v0 * np.exp(sign * d) if log else v0 + sign * d

        def clip(d, sign):
            edge = hi_b if sign > 0 else lo_b
            if log:
                dmax = np.log(max_factor) if (edge is None or not np.isfinite(edge) or edge <= 0) else \
                    min(np.log(max_factor), abs(np.log(edge / v0)))
            else:
                dmax = abs(edge - v0) if np.isfinite(edge) else 1e300
            return min(d, dmax), d >= dmax

        points, notes, ci, open_ = [[v0, 0.0]], [], [v0, v0], [False, False]
        for side, sign in enumerate((-1, +1)):
            d, seen = first, []
            end, closed, failed = v0, False, False
            for _ in range(max_refits):
                d, at_edge = clip(d, sign)
                v = value(d, sign)
                cost, _, conv, why = _refit(problem, params, n, v)
                rise = max(cost - cost0, 0.0)
                points.append([v, rise])
                if not conv:
                    notes.append(f"{'upper' if sign > 0 else 'lower'} side: the refit at {n} = {v:.4g} did not "
                                 f"converge ({why}); the side ends there")
                    failed = True
                    break
                seen.append((d, rise))
                end = v
                if abs(rise / thr - 1) < 0.1:
                    closed = True
                    break
                if rise < thr and at_edge:
                    break
                # secant on sqrt(rise), linear in d for a quadratic cost, bracketed when possible
                below = [(a, b) for a, b in seen if b < thr]
                above = [(a, b) for a, b in seen if b >= thr]
                if below and above:
                    (a1, b1), (a2, b2) = max(below), min(above)
                    s1, s2, st = np.sqrt(b1), np.sqrt(b2), np.sqrt(thr)
                    d = a1 + (a2 - a1) * (st - s1) / max(s2 - s1, 1e-300)
                elif rise > 0:
                    d = d * float(np.clip(np.sqrt(thr / rise), 0.2, 5.0))
                else:
                    d = d * 5.0
            if not closed and seen:
                above = [(a, b) for a, b in seen if b >= thr]
                if above:  # the last point overshot: take the secant crossing between the bracketing points
                    below = [(a, b) for a, b in seen if b < thr] or [(0.0, 0.0)]
                    (a1, b1), (a2, b2) = max(below), min(above)
                    s1, s2, st = np.sqrt(b1), np.sqrt(b2), np.sqrt(thr)
                    end = value(a1 + (a2 - a1) * (st - s1) / max(s2 - s1, 1e-300), sign)
                    closed = True
            ci[side] = float(end)
            open_[side] = not closed
            if not closed and not failed:
                notes.append(f"{'upper' if sign > 0 else 'lower'} side open: the cost rises by less than the "
                             f"threshold up to {n} = {end:.4g}")
        points.sort()
        out[n] = {"value": v0, "ci": ci, "open": open_, "threshold": thr, "level": level,
                  "points": points, "notes": notes, "log_space": bool(log)}
    return out
