"""Small bounded nonlinear least squares with IPOPT: min ‖r(θ)‖² subject to lo ≤ θ ≤ hi.

For problems whose residual and exact Jacobian come from numeric code (the Freiburg FRFs
through the quasi-linear loop, a single-shooting residual): IPOPT gets f = ‖r‖², ∇f = 2Jᵀr
and the Gauss–Newton Hessian 2JᵀJ + λI (Levenberg–Marquardt damping λ = λ₀ + λ_rel·f, as
in the multiple-shooting NLP) through CasADi callbacks. Convergence is judged as
everywhere in the package (``solver.py``): the Gauss–Newton model's predicted relative
decrease within the bounds, not IPOPT's exit.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from .solver import STATIONARY_TOL, IterationRecorder, NumericFunction, predicted_decrease, stationary_or_exact

__all__ = ["LeastSquaresResult", "ipopt_least_squares"]


@dataclass
class LeastSquaresResult:
    theta: np.ndarray
    cost: float  # ‖r‖²
    converged: bool
    status: str
    iterations: int
    evaluations: int
    wall_s: float
    predicted_decrease: float
    history: list = field(default_factory=list)  # (t_s, theta, f) per iteration


class _Cache:
    """r (and J) at the last point: IPOPT asks for f, ∇f and the Hessian at the same point, and
    for f alone at line-search trial points. ``fun(θ, jac)`` computes J only when asked."""

    def __init__(self, fun):
        self.fun, self.key, self.n, self.J = fun, None, 0, None

    def __call__(self, th, jac=True):
        k = th.tobytes()
        if k != self.key or (jac and self.J is None):
            r, J = self.fun(th, jac)
            self.r = np.asarray(r, float)
            self.J = None if J is None else np.asarray(J, float)
            self.key = k
            self.n += 1
        return self.r, self.J


def ipopt_least_squares(fun, theta0, lower, upper, max_iter: int = 100, damping: float = 1e-10,
                        damping_rel: float = 1e-3, tol: float = STATIONARY_TOL, verbose: bool = False,
                        stall_iter: int = 5, stuck_iter: int = 10) -> LeastSquaresResult:
    """Solve min ‖r(θ)‖² within [lower, upper]; ``fun(θ, jac=True) -> (r, J or None)`` (numpy;
    J is asked for only where IPOPT needs derivatives).

    Stops at a stationary point (predicted relative decrease < ``tol``, checked whenever the
    objective fell by less than 1e-4 relative over ``stall_iter`` iterations), when stuck (the
    lowest objective improved by less than 1e-6 relative over ``stuck_iter`` iterations: the
    line search finds no descent; 0 turns it off) or by IPOPT's own tests or iteration limit.
    The result is the iterate with the lowest objective (IPOPT's last one can be a watchdog
    trial step, far worse)."""
    theta0 = np.clip(np.asarray(theta0, float), lower, upper)
    n = len(theta0)
    cache = _Cache(fun)
    dense = ca.Sparsity.dense
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    iu, ju = np.triu_indices(n)
    hs = ca.Sparsity.upper(n)

    def f_(x):
        r, _ = cache(x, jac=False)
        return [float(r @ r)]

    def grad(x, p):
        r, J = cache(x)
        return [float(r @ r), 2.0 * J.T @ r]

    def hess(x, p, lf, lg):
        r, J = cache(x)
        H = 2.0 * J.T @ J + (damping + damping_rel * float(r @ r)) * np.eye(n)
        return [ca.DM(hs, (float(lf[0]) * H)[iu, ju][np.lexsort((iu, ju))].tolist())]

    fns = {
        "f": NumericFunction("ls_f", [("x", dense(n))], [("f", dense(1))], f_),
        "grad_f": NumericFunction("ls_grad_f", [("x", dense(n)), ("p", dense(0))],
                                  [("f", dense(1)), ("grad_f_x", dense(n))], grad),
        "hess": NumericFunction("ls_hess", [("x", dense(n)), ("p", dense(0)), ("lam_f", dense(1)),
                                            ("lam_g", dense(0))], [("hess_gamma_x_x", hs)], hess),
    }
    t0 = time.perf_counter()
    rec = IterationRecorder(n, 0, n, stall_tol=1e-4, stall_iter=stall_iter, tol=tol, stuck_iter=stuck_iter,
                            check=lambda x: predicted_decrease(*cache(x), lower, upper, x))
    rec.t_start = t0
    X = ca.MX.sym("x", n)
    opts = {"print_time": False, "ipopt.sb": "yes", "ipopt.print_level": 5 if verbose else 0,
            "ipopt.max_iter": int(max_iter), "ipopt.tol": 1e-12, "ipopt.acceptable_tol": 1e-9,
            "ipopt.mu_strategy": "monotone", "ipopt.mu_init": 1e-6, "ipopt.bound_push": 1e-8,
            "ipopt.bound_frac": 1e-8, "ipopt.linear_solver": "mumps", "grad_f": fns["grad_f"],
            "hess_lag": fns["hess"], "no_nlp_grad": True, "iteration_callback": rec,
            "show_eval_warnings": False}
    solver = ca.nlpsol("ls", "ipopt", {"x": X, "f": fns["f"](X)}, opts)
    sol = solver(x0=theta0, lbx=lower, ubx=upper)
    st = solver.stats()
    th = np.clip(np.asarray(sol["x"]).ravel(), lower, upper)
    r, J = cache(th)
    if rec.history:  # the best iterate, where IPOPT's last is worse
        _, th_b, f_b = min(rec.history, key=lambda e: e[2])
        if f_b < float(r @ r):
            th = np.clip(th_b, lower, upper)
            r, J = cache(th)
    dec = rec.stationary if rec.stationary is not None else predicted_decrease(r, J, lower, upper, th)
    status = ("Stationary" if rec.stationary is not None else "Stuck" if rec.stuck
              else str(st.get("return_status")))
    cost = float(r @ r)
    cost0 = float(np.sum(cache(theta0, jac=False)[0] ** 2))
    # exact: at rounding level of where it started
    return LeastSquaresResult(th, cost, stationary_or_exact(cost, cost0, dec, tol), status, int(st.get("iter_count", -1)),
                              cache.n, time.perf_counter() - t0, float(dec), rec.history)
