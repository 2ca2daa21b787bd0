"""IPOPT for the multiple-shooting NLP: options, the per-iteration recorder, the result,
and what "converged" means.

Convergence is judged on the problem, not on the solver's exit code: a start has
*converged* when its last iterate is a simulation (every continuity gap below
``GAP_TOL`` relative to the state's typical size) and it is a stationary point of the
fit, i.e. the Gauss–Newton model at that point predicts that no step within the bounds
lowers the objective by more than ``STATIONARY_TOL`` of its value — or the objective is
at the level of rounding (a noise-free self-fit). A solve whose end game ends short of that
test is still converged *to resolution* when what the Gauss–Newton step still promises is
below ``RESOLVED_CHI2`` χ² units at the noise floor no data go below (``REL_NOISE_FLOOR``,
0.1 % of each signal's RMS): the optimum is then within a tenth of a standard error at that
noise of the point (:func:`chi2_left`; a near-exact fit of noise-free data). IPOPT's own
verdict, its final dual and primal infeasibility and the iteration count are reported next
to it. A fit that stops
for any other reason ("Maximum_Iterations_Exceeded", "Restoration_Failed", a stall that is
not stationary) is reported as not converged (docs/model.md, "Convergence").
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

__all__ = ["NLPSolution", "IterationRecorder", "NumericFunction", "ipopt_options", "predicted_decrease", "GAP_TOL", "STATIONARY_TOL",
           "EXACT_FIT", "stationary_or_exact", "REL_NOISE_FLOOR", "RESOLVED_CHI2", "chi2_left"]

#: largest relative continuity gap of a converged solution
GAP_TOL = 1e-6
#: largest relative objective decrease a Gauss-Newton step may still promise at a converged point
STATIONARY_TOL = 1e-4
#: an objective below this fraction of the data's own sum of squares is an exact fit
EXACT_FIT = 1e-12
#: the smallest noise any data are taken to have, relative to each signal's RMS (the
#: identifiability report's floor)
REL_NOISE_FLOOR = 1e-3
#: a Gauss–Newton step promising less than this many χ² units at ``REL_NOISE_FLOOR`` is below
#: any data's resolution: for a near-exact fit the promise is the squared Mahalanobis distance to
#: the optimum at that noise, so the optimum lies within √0.01 = 0.1 standard errors
RESOLVED_CHI2 = 0.01
#: IPOPT exits that are solutions by IPOPT's own tests
IPOPT_SOLVED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


@dataclass
class NLPSolution:
    """The outcome of one solve.

    ``success`` is ``converged`` (see the module docstring); ``status`` is IPOPT's exit
    (or "Stationary": stopped by the recorder at a stationary point along a flat valley);
    ``inf_du`` and ``inf_pr`` are IPOPT's final (scaled) dual and primal infeasibility;
    ``predicted_decrease`` the relative decrease a Gauss–Newton step could still make.
    """

    theta: np.ndarray
    params: dict
    objective: float
    status: str
    success: bool
    iterations: int
    wall_s: float
    history: list = field(default_factory=list)  # (t_s, theta, f) after every iteration
    x_nodes: np.ndarray | None = None
    max_gap: float = float("nan")  # largest continuity gap, in the states' own units
    max_gap_rel: float = float("nan")  # ... relative to each state's typical magnitude
    converged: bool = False
    inf_du: float = float("nan")
    inf_pr: float = float("nan")
    predicted_decrease: float = float("nan")
    reason: str = ""
    polished: bool = False  # finished by the single-shooting end game (transcription.MultipleShooting._polish)
    resolved: bool = False  # converged to resolution only (chi2_left below RESOLVED_CHI2), not by the stationarity test
    chi2_left: float = float("nan")  # what a Gauss-Newton step still promises, in χ² units at the noise floor


def ipopt_options(verbose=False) -> dict:
    """The IPOPT settings of every fit (docs/model.md, "IPOPT settings")."""
    # constr_mult_init_max 0: start from λ = 0 instead of a least-squares estimate (one linear
    # solve less, 1 s on the lifted bench KKT; its iterates agreed to 1e-6)
    return {"print_time": False, "calc_lam_p": False, "show_eval_warnings": False, "ipopt.sb": "yes",
            "ipopt.constr_mult_init_max": 0.0,
            "ipopt.print_level": 5 if verbose else 0, "ipopt.linear_solver": "mumps", "ipopt.tol": 1e-10,
            "ipopt.acceptable_tol": 1e-7, "ipopt.acceptable_iter": 5, "ipopt.max_iter": 100,
            "ipopt.mu_strategy": "monotone", "ipopt.mu_init": 1e-6, "ipopt.bound_push": 1e-6,
            "ipopt.bound_frac": 1e-6}


def stationary_or_exact(cost: float, reference: float, dec: float, tol: float = STATIONARY_TOL) -> bool:
    """The package's convergence test (module docstring): an exact fit (``cost`` at most
    ``EXACT_FIT`` of ``reference``) or a Gauss–Newton model promising less than ``tol``
    relative decrease (``dec``, nan where it could not be computed: not stationary)."""
    return bool(cost <= EXACT_FIT * reference or (np.isfinite(dec) and dec < tol))


def chi2_left(cost: float, reference: float, dec: float, n: int) -> float:
    """What a Gauss–Newton step still promises (``dec``·``cost``, ``dec`` the relative
    :func:`predicted_decrease`), in χ² units at the noise floor: one unit is the variance of
    a residual sample at ``REL_NOISE_FLOOR`` of its signal's RMS, REL_NOISE_FLOOR²·``reference``/``n``
    for ``n`` residual samples whose data have the sum of squares ``reference``. nan where the
    decrease could not be computed. Below ``RESOLVED_CHI2`` the point is converged to resolution."""
    if not (np.isfinite(dec) and reference > 0 and n > 0):
        return float("nan")
    return float(dec * cost / (REL_NOISE_FLOOR**2 * reference / n))


def predicted_decrease(r, J, lower, upper, theta) -> float:
    """Relative objective decrease the Gauss–Newton model promises: (‖r‖² − min ‖r + J δ‖²)/‖r‖²
    over steps δ that keep θ̃ + δ within [lower, upper] (bounded linear least squares on the
    column-scaled J). Zero at a stationary point of the bounded least-squares problem."""
    from scipy.optimize import lsq_linear

    r = np.asarray(r, float)
    f = float(r @ r)
    if f <= 0:
        return 0.0
    cs = np.linalg.norm(J, axis=0)
    live = cs > 0
    if not live.any():
        return 0.0
    Js = J[:, live] / cs[live]
    lo = (np.asarray(lower, float) - theta)[live] * cs[live]
    hi = (np.asarray(upper, float) - theta)[live] * cs[live]
    lo, hi = np.minimum(lo, 0.0), np.maximum(hi, 0.0)
    sol = lsq_linear(Js, -r, bounds=(lo, hi), method="bvls")
    return float(max(f - float(np.sum((r + Js @ sol.x) ** 2)), 0.0) / f)


class IterationRecorder(ca.Callback):
    """Records (wall time, θ̃, f) after every IPOPT iteration, and stops a solve that has
    stalled at a stationary point.

    Stall: the objective fell by less than ``stall_tol``·f over the last ``stall_iter``
    iterations on a feasible point. Then ``check(theta)`` (the problem's stationarity
    test) decides: stationary → stop ("Stationary", converged); not stationary → with
    ``handover`` stop too (``handed_over``: the caller finishes with its end game, e.g. the
    single-shooting polish of ``MultipleShooting.solve``), else go on (the next check after
    another ``stall_iter`` iterations), until IPOPT's own tests or its iteration limit end
    the solve.

    Stuck (with ``stuck_iter`` > 0): the lowest objective seen improved by less than
    ``stuck_tol``·f over the last ``stuck_iter`` iterations — the line search finds no descent
    (e.g. at a kink of a penalty the Gauss–Newton model does not see, where IPOPT backtracks
    to steps of 1e-17 and its watchdog's trial steps come back): stop (``stuck``), whatever
    the stationarity test says; the caller takes the best iterate (``history``)."""

    def __init__(self, nv, ng, nth, stall_tol=0.01, stall_iter=5, check=None, tol=STATIONARY_TOL, handover=False,
                 stuck_iter=0, stuck_tol=1e-6):
        ca.Callback.__init__(self)
        self.nv, self.ng, self.nth, self.tol = nv, ng, nth, float(tol)
        self.handover = bool(handover)
        self.stuck_iter, self.stuck_tol = int(stuck_iter), float(stuck_tol)
        self.stall_tol, self.stall_iter, self.check = float(stall_tol), int(stall_iter), check
        self.reset()
        self.construct("iter_cb", {})

    def reset(self):
        self.history, self.t_start, self.stationary, self._next_check = [], None, None, 0
        self.handed_over = self.stuck = False

    def get_n_in(self):
        return ca.nlpsol_n_out()

    def get_n_out(self):
        return 1

    def get_name_in(self, i):
        return ca.nlpsol_out(i)

    def get_name_out(self, i):
        return "ret"

    def get_sparsity_in(self, i):
        name = ca.nlpsol_out(i)
        if name == "f":
            return ca.Sparsity.scalar()
        if name in ("x", "lam_x"):
            return ca.Sparsity.dense(self.nv)
        if name in ("g", "lam_g"):
            return ca.Sparsity.dense(self.ng)
        return ca.Sparsity(0, 0)

    def eval(self, arg):
        x = np.asarray(arg[0]).ravel()
        f = float(arg[1])
        t = time.perf_counter() - (self.t_start or time.perf_counter())
        h = self.history
        h.append((t, x[:self.nth].copy(), f))
        s = self.stuck_iter
        if s > 0 and len(h) > s:
            best_before = min(e[2] for e in h[:-s])
            best = min(best_before, min(e[2] for e in h[-s:]))
            if best_before - best < self.stuck_tol * abs(best):
                self.stuck = True
                return [1]
        k = self.stall_iter
        if len(h) > k and self.stall_tol > 0 and len(h) >= self._next_check:
            f_old = h[-1 - k][2]
            g = np.asarray(arg[2]).ravel()
            feasible = not g.size or np.max(np.abs(g)) < 1e-3
            if feasible and f_old - f < self.stall_tol * f:
                if self.check is None:
                    self.stationary = None
                    return [1]
                dec = self.check(x[:self.nth])
                if dec is not None and dec < self.tol:
                    self.stationary = dec
                    return [1]
                if self.handover and dec is not None and np.isfinite(dec):
                    self.handed_over = True
                    return [1]
                self._next_check = len(h) + k
        return [0]


class NumericFunction(ca.Callback):
    """A CasADi Function evaluated in Python (numpy in, DM out), with fixed sparsities."""

    def __init__(self, name, ins, outs, fun):
        ca.Callback.__init__(self)
        self._ins, self._outs, self._fun = ins, outs, fun
        self.construct(name, {})

    def get_n_in(self):
        return len(self._ins)

    def get_n_out(self):
        return len(self._outs)

    def get_name_in(self, i):
        return self._ins[i][0]

    def get_name_out(self, i):
        return self._outs[i][0]

    def get_sparsity_in(self, i):
        return self._ins[i][1]

    def get_sparsity_out(self, i):
        return self._outs[i][1]

    def eval(self, arg):
        args = [np.asarray(a.full() if a.nnz() else np.zeros(a.shape)).ravel() for a in arg]
        return [ca.DM(v) if not isinstance(v, ca.DM) else v for v in self._fun(*args)]
