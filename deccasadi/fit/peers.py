"""The methods a user could pick instead of the multiple-shooting NLP, on the same problem.

``lsq_exact``  single shooting: scipy's ``least_squares`` (trust-region reflective,
               ``x_scale="jac"``) on the objective's residual from a forward simulation, with
               the exact Jacobian from the package's own chained forward sensitivities
               (``MultipleShooting.residual_jacobian``) — what an engineer with this fast
               simulator and its sensitivities would write first
``lsq_fd``     the same with finite-difference Jacobians (2-point, one simulation per
               parameter)
``thesis``     the thesis' random search + ``least_squares`` (``baseline.py``)

All work in the same scaled, log-space variables θ̃ with the same bounds as the NLP, from the
same start, and record (wall time, θ̃) at every accepted point so that their time to a target
VAF can be measured like IPOPT's.
"""
from __future__ import annotations

import time

import numpy as np
from scipy.optimize import least_squares

from ..errors import FallError

__all__ = ["single_shooting"]


def single_shooting(ms, start: dict, jac: str = "exact", max_nfev: int = 100, ftol: float = 1e-10,
                    xtol: float = 1e-10, gtol: float = 1e-10, time_budget: float | None = None,
                    space: str = "theta", method: str = "trf") -> dict:
    """Fit the problem of the transcription ``ms`` by single-shooting least squares.

    ``jac``: "exact" (chained interval sensitivities) or "2-point" (finite differences).
    ``space``: the variables the trust region works in — "theta" (the NLP's θ̃, log for the
    positive kinds) or "natural" (every parameter as p/s, linear; the bounds of a log
    parameter are its floor and its upper bound). Near a solution the natural space is the
    better one where an effect is linear in a parameter close to zero (a small threshold or
    gain: r ∝ p, so one Gauss–Newton step, where log space shrinks p by a factor e per step);
    it is the end game's (``MultipleShooting._polish``).
    ``method``: scipy's "trf" (default; bounded), "dogbox", or "lm" (MINPACK
    Levenberg–Marquardt; unbounded, the residual taken at the point projected into the bounds).
    Returns {"params", "theta", "cost", "status", "simulations", "history": [(t, params)] at every
    improvement, "history_cost" (the objective there), "wall_s"}."""
    t0 = time.perf_counter()
    par = ms.par
    th_start = par.theta({**dict(zip(ms.model.param_names, ms.p_base)), **start})
    if method not in ("trf", "lm", "dogbox"):
        raise ValueError(f"single_shooting: method must be 'trf', 'lm' or 'dogbox', got {method!r}")
    if space not in ("theta", "natural"):
        raise ValueError(f"single_shooting: space must be 'theta' or 'natural', got {space!r}")
    if space == "natural":  # z = p / s (Parametrization.natural)
        to_theta, lo, hi = par.theta_of_natural, par.natural_lower, par.natural_upper
        z0, dth = par.natural(th_start), par.dtheta_dnatural
    else:  # θ̃ itself, projected into its bounds
        lo, hi = par.theta_lower, par.theta_upper
        z0 = np.clip(th_start, lo, hi)

        def to_theta(z):
            return np.clip(np.asarray(z, float), lo, hi)

        def dth(z):
            return 1.0
    n_res = len(ms.obj.d)
    best = {"f": np.inf}
    history, history_cost = [], []
    nsim = {"n": 0}

    def record(th, r):
        f = float(r @ r)
        if f < best["f"]:
            best.update(f=f, th=np.array(th))
            history.append((round(time.perf_counter() - t0, 4), ms.fitted_values(th)))
            history_cost.append(f)

    def fun(z):
        th = to_theta(z)
        nsim["n"] += 1
        if time_budget is not None and time.perf_counter() - t0 > time_budget:
            raise TimeoutError
        try:
            r = ms.residual(th)
        except FallError:
            return np.full(n_res, 10.0)
        if not np.all(np.isfinite(r)):
            return np.full(n_res, 10.0)
        record(th, r)
        return r

    def jacf(z):
        th = to_theta(z)
        nsim["n"] += 1
        r, J = ms.residual_jacobian(th, unscaled=False)
        record(th, r)
        return J * dth(z)  # chain rule: dr/dz = dr/dθ̃ · dθ̃/dz (diagonal)

    status = "completed"
    try:
        if method == "lm":  # MINPACK: unbounded; the residual is taken at the point projected into the bounds
            sol = least_squares(fun, z0, jac=jacf if jac == "exact" else "2-point", method="lm",
                                x_scale="jac", max_nfev=max_nfev, ftol=ftol, xtol=xtol, gtol=gtol)
        else:
            sol = least_squares(fun, z0, jac=jacf if jac == "exact" else "2-point", bounds=(lo, hi), method=method,
                                x_scale="jac", max_nfev=max_nfev, ftol=ftol, xtol=xtol, gtol=gtol)
        status = sol.message
        th = to_theta(sol.x)
    except TimeoutError:
        status = "time budget exhausted"
        th = best.get("th", th_start)
    th = best.get("th", th)
    return {"params": ms.fitted_values(th), "theta": th, "cost": best["f"], "status": status,
            "simulations": nsim["n"], "history": history, "history_cost": history_cost,
            "wall_s": time.perf_counter() - t0}
