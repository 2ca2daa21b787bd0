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
                    xtol: float = 1e-10, gtol: float = 1e-10, time_budget: float | None = None) -> dict:
    """Fit the problem of the transcription ``ms`` by single-shooting least squares.

    ``jac``: "exact" (chained interval sensitivities) or "2-point" (finite differences).
    Returns {"params", "theta", "cost", "status", "simulations", "history": [(t, params)] at every
    improvement, "history_cost" (the objective there), "wall_s"}."""
    t0 = time.perf_counter()
    par = ms.par
    th0 = par.theta({**dict(zip(ms.model.param_names, ms.p_base)), **start})
    lo, hi = par.theta_lower, par.theta_upper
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

    def fun(th):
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

    def jacf(th):
        nsim["n"] += 1
        r, J = ms.residual_jacobian(th, unscaled=False)
        record(th, r)
        return J

    status = "completed"
    try:
        sol = least_squares(fun, th0, jac=jacf if jac == "exact" else "2-point", bounds=(lo, hi), method="trf",
                            x_scale="jac", max_nfev=max_nfev, ftol=ftol, xtol=xtol, gtol=gtol)
        status = sol.message
        th = sol.x
    except TimeoutError:
        status = "time budget exhausted"
        th = best.get("th", th0)
    th = best.get("th", th)
    return {"params": ms.fitted_values(th), "theta": th, "cost": best["f"], "status": status,
            "simulations": nsim["n"], "history": history, "history_cost": history_cost,
            "wall_s": time.perf_counter() - t0}
