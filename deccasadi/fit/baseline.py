"""The thesis' fitting procedure (Section II.C, Fig. 8) as a baseline method.

1. Initialisation: ``i`` random points, each parameter uniform in 70–130 % of the
   start value; a point whose simulation falls is discarded.
2. Exploring: ``k`` neighbours (again 70–130 %) of each of the ``j`` best points.
3. Optimisation: ``l`` gradient searches from the ``l`` best points, with scipy's
   ``least_squares`` (trust-region reflective, 2-point finite differences,
   ``max_nfev`` evaluations each: scipy does not count the finite-difference
   simulations in ``max_nfev``; MATLAB's ``lsqnonlin`` in the thesis did; the
   number of simulations actually run is reported) on the error vector of Eq. 7.
The best point overall is the result. Defaults are the thesis' fits to
experimental data: i = 1000, j = 1, k = 1000, l = 5, 200 evaluations. It runs on
the package's own fast simulator, so the comparison with IPOPT is of methods,
not of simulators.
"""
from __future__ import annotations

import time

import numpy as np
from scipy.optimize import least_squares

from ..errors import FallError

__all__ = ["thesis_procedure"]


def thesis_procedure(problem, start: dict, seed: int = 0, i: int = 1000, j: int = 1, k: int = 1000, l: int = 5,
                     max_nfev: int = 200, spread: float = 0.3, time_budget: float | None = None) -> dict:
    rng = np.random.default_rng(seed)
    names = problem.fitted
    bounds = problem.bounds()
    lo = np.array([bounds[n][0] for n in names])
    hi = np.array([bounds[n][1] for n in names])
    t0 = time.perf_counter()
    state = {"n": 0, "best": np.inf, "best_x": None}
    history = []  # (t, params) whenever a new best is found

    def residual(x):
        state["n"] += 1
        try:
            r = problem.residuals(dict(zip(names, x)))
        except FallError:
            return None
        e = float(np.sum(r**2))
        if e < state["best"]:
            state["best"], state["best_x"] = e, np.array(x)
            history.append((round(time.perf_counter() - t0, 4), dict(zip(names, map(float, x)))))
        return r

    def score(x):
        r = residual(x)
        return np.inf if r is None else float(np.sum(r**2))

    def random_around(center, n):
        pts = center[None, :] * rng.uniform(1 - spread, 1 + spread, (n, len(names)))
        return np.clip(pts, lo, hi)

    def over_budget():
        return time_budget is not None and time.perf_counter() - t0 > time_budget

    def problem_size():
        return sum(2 * c.stimulus.n for c in problem.conditions)

    x0 = np.array([start[n] for n in names])
    phases = {}
    # 1. initialisation
    pts = random_around(x0, i)
    scores = []
    for p in pts:
        scores.append(score(p))
        if over_budget():
            break
    pts = pts[:len(scores)]
    order = np.argsort(scores)
    phases["initialisation"] = {"points": len(scores), "best": float(np.min(scores)) if scores else None}
    # 2. exploring the neighbourhood of the j best
    cand = [(scores[o], pts[o]) for o in order[:j] if np.isfinite(scores[o])]
    explored = list(cand)
    for _, c in cand:
        for p in random_around(c, k):
            if over_budget():
                break
            explored.append((score(p), p))
    explored.sort(key=lambda t: t[0])
    phases["exploring"] = {"points": len(explored) - len(cand), "best": float(explored[0][0]) if explored else None}
    # 3. gradient searches from the l best
    results = []
    for s, p in explored[:l]:
        if over_budget() or not np.isfinite(s):
            break

        def fun(x):
            r = residual(x)
            if r is None:  # a fall: a large, finite residual keeps least_squares going
                return np.full(problem_size(), 10.0)
            return r

        try:
            sol = least_squares(fun, p, jac="2-point", bounds=(lo, hi), max_nfev=max_nfev, method="trf")
            results.append((float(2 * sol.cost), sol.x, sol.status))
        except Exception as e:  # recorded, the procedure goes on
            results.append((np.inf, p, f"failed: {e}"))
    phases["optimisation"] = {"searches": len(results), "costs": [r[0] for r in results]}

    best_x = state["best_x"] if state["best_x"] is not None else x0
    return {"params": dict(zip(names, map(float, best_x))), "objective": float(state["best"]),
            "n_simulations": state["n"], "history": history, "phases": phases, "status": "completed",
            "wall_s": time.perf_counter() - t0}
