"""The multiple-shooting NLP: all trials, one parameter set (Eq. 7).

Decision variables
------------------
θ̃   the fitted parameters, scaled (and in log space where they span decades;
     ``parametrization.py``)
X̃   the model state at every shooting node but the first of each trial (a trial
     starts at rest), divided by per-state scales
ã    the *lifted outputs* (lifted formulation only): linear functionals of the
     simulated output samples that the objective compares with data — the cycle
     averages of LS and TS (BalRoom, Eqs. 2–7) or the lab's FRF bins (Freiburg)
μ    extra free variables of the objective (one offset per signal and condition
     for the zero-mean BalRoom comparison)

Every interval (``interval`` steps) is integrated by the model's own step function,
compiled to C (``intervals.py``), so a converged solution *is* a simulation.
Constraints: continuity at the nodes, and (lifted) ã = A·z(Y). Objective: ‖C [ã; μ] − d‖².

The pieces, each readable alone:

``parametrization.py``  θ̃ ↔ physical values, bounds, log/linear
``intervals.py``        one interval's outputs and exact Jacobian (structured sensitivities)
``layout.py``           intervals, nodes, gaps, variable offsets
``lifted.py``           the lifted formulation: output transform, ã, Jacobian assembly
``condensed.py``        the condensed Gauss–Newton formulation (ã eliminated)
``solver.py``           IPOPT options, the iteration recorder, convergence

``formulation="auto"`` chooses lifted or condensed by size (docs/model.md, "The NLP");
``hessian="exact"`` builds the lifted NLP from the symbolic intervals and lets CasADi
form the exact Hessian of the Lagrangian (small horizons only).
"""
from __future__ import annotations

import time

import casadi as ca
import numpy as np
import scipy.sparse as sp

from ..data.condition import FitCondition  # noqa: F401  (re-exported: the objective takes them)
from ..errors import InputError
from .intervals import IntervalFunctions
from .layout import NLPLayout, dm_sparse
from .lifted import LiftedMaps
from .objective import BalRoomObjective, Objective
from .parametrization import Parametrization
from .solver import (GAP_TOL, IPOPT_SOLVED, RESOLVED_CHI2, IterationRecorder, NLPSolution, chi2_left, ipopt_options,
                     predicted_decrease, stationary_or_exact)

__all__ = ["FitCondition", "MultipleShooting", "NLPSolution", "Objective", "BalRoomObjective"]


class MultipleShooting:
    """Build and solve the identification NLP.

    Parameters
    ----------
    simulator : :class:`~deccasadi.sim.simulator.Simulator` (provides the model)
    objective : an :class:`Objective` (or a list of FitCondition for the BalRoom one)
    base : :class:`~deccasadi.model.parameters.ParameterSet` holding every non-fitted value
    fitted : names of the fitted parameters (default: the 22 of Table AI)
    interval : steps per shooting interval (default: the objective's, e.g. one cycle)
    hessian : "gauss-newton" (default) or "exact"
    damping, damping_rel : Levenberg–Marquardt damping on θ̃: damping + damping_rel·f
    stall_tol, stall_iter : a stall (f fell by less than stall_tol·f over stall_iter
        iterations) triggers the stationarity test; a stationary point ends the solve
    polish : the end game (default on): a solve that stalls at a point that is not
        stationary, or that IPOPT ends unconverged, is finished by single-shooting
        Gauss–Newton from its parameters (``peers.single_shooting``, exact sensitivities:
        Levenberg–Marquardt, then trust-region in natural variables, at most ``polish_nfev``
        evaluations each; :attr:`POLISH_STAGES`); docs/model.md, "Convergence"
    polish_ftol : a polish stage ends when a step lowers the objective by less than this
        fraction of it (default 1e-10; discovery's candidate refits, which start at a
        converged base fit and are judged by BIC and held-out errors, use 1e-6)
    formulation : "auto" (default), "lifted" or "condensed" (Gauss–Newton only)
    log : which fitted parameters live in log space ("auto": the positive gains,
        thresholds, delays, time constants; see ``parametrization.py``)
    """

    def __init__(self, simulator, objective, base, fitted=None, cycles=8, skip=1, interval=None, weights=None,
                 relative=True, hessian="gauss-newton", threads=2, damping=1e-8, damping_rel=1e-1,
                 sensitivities="structured", fit_every=1, stall_tol=0.01, stall_iter=5, formulation="auto",
                 log="auto", polish=True, polish_nfev=150, polish_ftol=1e-10):
        from ..model.parameters import check_fitted

        if not isinstance(objective, Objective):
            if not objective:
                raise InputError("fit: no conditions given")
            objective = BalRoomObjective(objective, cycles, skip, weights, relative, fit_every)
        if hessian not in ("gauss-newton", "exact"):
            raise InputError(f"fit: hessian must be 'gauss-newton' or 'exact', got {hessian!r}")
        if formulation not in ("auto", "lifted", "condensed"):
            raise InputError(f"fit: formulation must be 'auto', 'lifted' or 'condensed', got {formulation!r}")
        if formulation == "condensed" and hessian == "exact":
            raise InputError("fit: the condensed formulation is Gauss-Newton only (hessian='exact' needs 'lifted')")
        self.obj, self.sim, self.model, self.base = objective, simulator, simulator.model, base
        self.hessian, self.formulation, self.sensitivities = hessian, formulation, sensitivities
        self.damping, self.damping_rel = float(damping), float(damping_rel)
        self.stall_tol, self.stall_iter = float(stall_tol), int(stall_iter)
        self.polish, self.polish_nfev, self.polish_ftol = bool(polish), int(polish_nfev), float(polish_ftol)
        self.threads = threads
        t0 = time.perf_counter()
        self.par = Parametrization(self.model, base, check_fitted(fitted, "fit"), log)
        self.fitted = self.par.names
        lengths = [U.shape[1] for _, U in objective.trials]
        self.L = int(interval or objective.default_interval or np.gcd.reduce(lengths))
        self.layout = NLPLayout(objective, self.L, self.model.nx, self.par.n)
        self.intervals = IntervalFunctions(self.model, self.par, self.L, sensitivities, simulator.compile,
                                           jacobian=(hessian != "exact"))
        self.maps = LiftedMaps(self.layout, objective)
        self._residual_groups = None  # condensed formulation only (condensed.residual_groups)
        if hessian == "exact" or formulation == "lifted":
            lifted = True
        elif formulation == "condensed":
            lifted = False
        else:
            from .condensed import prefer_condensed, residual_groups

            self._residual_groups = residual_groups(self)
            lifted = not prefer_condensed(self._residual_groups)
        self.layout.set_formulation(lifted)
        self.xscale = np.ones(self.model.nx)
        self._map_built = False  # state scales and the Jacobian assembly are built on first use
        self._rj_funs = None
        self.build_s = time.perf_counter() - t0
        self._solver = None

    # --- the pieces' names, for the modules that work on a problem -------------------------
    lifted = property(lambda self: self.layout.lifted)
    nv = property(lambda self: self.layout.nv)
    ng = property(lambda self: self.layout.ng)
    off = property(lambda self: self.layout.off)
    Q = property(lambda self: self.layout.Q)
    U_all = property(lambda self: self.layout.U_all)
    p_base = property(lambda self: self.par.p_base)
    scale = property(lambda self: self.par.scale)
    lower = property(lambda self: self.par.lower)
    upper = property(lambda self: self.par.upper)
    phi = property(lambda self: self.intervals.phi)
    phi_jac = property(lambda self: self.intervals.phi_jac)
    n_out = property(lambda self: self.intervals.n_out)

    @property
    def conditions(self):
        """The BalRoom conditions (used by the identifiability analysis and reports)."""
        return getattr(self.obj, "conditions", [])

    def marker_function(self) -> ca.Function:
        return self.maps.marker_function()

    # --- parameters -----------------------------------------------------------------------
    def params_from_theta(self, theta_s) -> dict:
        """Every model parameter by name, the fitted ones from θ̃."""
        vals = dict(zip(self.model.param_names, self.p_base))
        vals.update(zip(self.fitted, map(float, self.par.values(theta_s))))
        return vals

    def theta_from_params(self, values) -> np.ndarray:
        return self.par.theta(values)

    def fitted_values(self, theta_s) -> dict:
        """The fitted parameters by name from θ̃."""
        return dict(zip(self.fitted, map(float, self.par.values(theta_s))))

    # --- structure built on first use ----------------------------------------------------
    def _ensure_map(self):
        """State scales from a simulation at the base values, then the Jacobian assembly
        (once). Sensitivity-only uses (``residual_jacobian``) never need either."""
        if not self._map_built:
            m = self.model
            self._simulate_outputs(self.theta_from_params(dict(zip(m.param_names, self.p_base))), set_scales=True)
            if self.lifted:
                self.maps.build_jacobian_map(self.xscale)
                self.jac_sparsity = self.maps.jac_sparsity
            else:
                from .condensed import CondensedGN

                self._cond = CondensedGN(self, self.threads)
                self.jac_sparsity = self._cond.jac_sparsity
            self._map_built = True

    def jacobian_nonzeros(self, outs, JJ):
        """Nonzeros of the lifted NLP's constraint Jacobian from the stacked interval Jacobians."""
        self._ensure_map()
        return self.maps.jacobian_nonzeros(outs, JJ)

    # --- IPOPT ---------------------------------------------------------------------------
    def build_solver(self, ipopt_options_=None, verbose=False):
        self._ensure_map()
        lay = self.layout
        V = ca.MX.sym("V", lay.nv)
        P = ca.MX.sym("P", 0)
        th, Xf, _, _ = lay.split(V)
        starts = lay.starts(Xf, self.xscale)
        nthr = max(1, int(self.threads))
        U = ca.DM(lay.U_all)
        opts = ipopt_options(verbose)
        f = self.maps.objective(V) if self.lifted else None
        if self.hessian == "exact":
            outs = self.intervals.phi_symbolic.map(lay.Q)(starts, U, th)
            g = self.maps.g(V, outs, self.xscale)
        elif not self.lifted:
            fns = self._cond.functions(self.damping, self.damping_rel)
            f, g = fns["nlp_fg"](V)
            opts.update(grad_f=fns["nlp_grad_f"], jac_g=fns["nlp_jac_g"], hess_lag=fns["nlp_hess_l"],
                        no_nlp_grad=True)
            self.hess_sparsity = self._cond.hess_sparsity
        else:
            # map the compiled cores directly (base values and scales as broadcast inputs)
            pb, sc = ca.DM(self.p_base), ca.DM(self.scale)
            outs = self.intervals.phi_core.map(lay.Q, "thread", nthr)(starts, U, th, pb, sc)
            g = self.maps.g(V, outs, self.xscale)
            outs_j, JJ = self.intervals.phi_jac_core.map(lay.Q, "thread", nthr)(starts, U, th, pb, sc)
            J = ca.MX(self.jac_sparsity, self.maps.jacobian_nonzeros(outs_j, JJ))
            opts["jac_g"] = ca.Function("nlp_jac_g", [V, P], [self.maps.g(V, outs_j, self.xscale), J], ["x", "p"],
                                        ["g", "jac_g_x"])
            lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", lay.ng)
            nth = self.par.n
            # Levenberg-Marquardt damping on θ̃ proportional to the objective: it vanishes as a
            # zero-residual fit converges, so identifiable directions converge quadratically
            lm = self.damping + self.damping_rel * f
            H = lam_f * (ca.MX(dm_sparse(self.maps.gn_hessian()))
                         + ca.diagcat(lm * ca.MX.eye(nth), ca.MX(lay.nv - nth, lay.nv - nth)))
            opts["hess_lag"] = ca.Function("nlp_hess_l", [V, P, lam_f, lam_g], [ca.triu(H)],
                                           ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])
            self.hess_sparsity = opts["hess_lag"].sparsity_out(0)
            opts["grad_f"] = ca.Function("nlp_grad_f", [V, P], [f, ca.gradient(f, V)], ["x", "p"], ["f", "grad_f_x"])
            opts["no_nlp_grad"] = True
        for k, v in (ipopt_options_ or {}).items():
            opts[k if k.startswith("ipopt.") or k in ("print_time",) else "ipopt." + k] = v
        check = self.stationarity
        self._recorder = IterationRecorder(lay.nv, lay.ng, self.par.n, self.stall_tol, self.stall_iter, check,
                                           handover=self.polish)
        opts["iteration_callback"] = self._recorder
        t0 = time.perf_counter()
        self._solver = ca.nlpsol("dec_ms", "ipopt", {"x": V, "f": f, "g": g}, opts)
        self.solver_build_s = time.perf_counter() - t0
        self._g_fun = ca.Function("g", [V], [g]) if self.lifted else (lambda v: self._cond.fg(v)[1])
        return self._solver

    # --- initial guess and solving -----------------------------------------------------
    def _simulate_outputs(self, theta_s, set_scales=False):
        """Outputs of every interval and the start states, from a simulation at ``theta_s``."""
        lay, nx = self.layout, self.model.nx
        outs = np.zeros((self.n_out, lay.Q))
        starts = np.zeros((nx, lay.Q))
        x = np.zeros(nx)
        for q in range(lay.Q):
            if q in lay.trial_first:
                x = np.zeros(nx)
            starts[:, q] = x
            o = np.asarray(self.phi(x, lay.U_all[:, q * self.L:(q + 1) * self.L], theta_s)).ravel()
            outs[:, q] = o
            x = o[:nx]
        if set_scales:
            # typical magnitude of each state along the trajectory (scaling needs no precision)
            mag = np.max(np.abs(starts), axis=1)
            s = np.maximum(mag, 1e-3 * max(mag.max(), 1e-9))
            self.xscale = np.where(s > 0, s, 1.0)
        return outs, starts

    def lifted_values(self, outs) -> np.ndarray:
        """Numeric A·z(Y) from interval outputs (n_out x Q)."""
        o = ca.MX.sym("o", self.n_out, self.layout.Q)
        return np.asarray(ca.Function("lifted", [o], [self.maps.lifted(o)])(outs)).ravel()

    def initial_guess(self, theta_s) -> np.ndarray:
        """Node states, lifted outputs and μ from a simulation at ``theta_s`` (zero gaps)."""
        lay, nth = self.layout, self.par.n
        self._ensure_map()
        outs, starts = self._simulate_outputs(theta_s)
        V = np.zeros(lay.nv)
        V[:nth] = theta_s
        V[lay.off["X"]:lay.off["a"]] = (starts[:, lay.free_nodes] / self.xscale[:, None]).ravel(order="F")
        a = self.lifted_values(outs)
        if self.lifted:
            V[lay.off["a"]:lay.off["mu"]] = a / self.obj.a_scale
        V[lay.off["mu"]:] = self.obj.mu_start(a)
        return V

    def solve(self, theta_start: np.ndarray | None = None, params_start: dict | None = None, ipopt_options=None,
              verbose=False, V0=None) -> NLPSolution:
        """Solve from a start (scaled ``theta_start`` or a {name: value} mapping); the result
        says whether the start converged (``solver.py``)."""
        self.intervals.prefetch()  # a cold cache: both sensitivity libraries compile side by side
        lay, nth = self.layout, self.par.n
        if theta_start is None:
            src = params_start if params_start is not None else dict(zip(self.model.param_names, self.p_base))
            theta_start = self.theta_from_params(src)
        theta_start = self.par.clip(theta_start)
        t0 = time.perf_counter()
        if V0 is None:
            V0 = self.initial_guess(theta_start)
        if self._solver is None or ipopt_options or verbose:
            self.build_solver(ipopt_options, verbose)
        lbx, ubx = np.full(lay.nv, -np.inf), np.full(lay.nv, np.inf)
        lbx[:nth], ubx[:nth] = self.par.theta_lower, self.par.theta_upper
        rec = self._recorder
        rec.reset()
        rec.t_start = time.perf_counter()
        r = self._solver(x0=V0, lbx=lbx, ubx=ubx, lbg=0, ubg=0)
        st = self._solver.stats()
        V = np.asarray(r["x"]).ravel()
        gv = np.asarray(self._g_fun(V)).ravel()
        # IPOPT relaxes bounds by ~1e-8 (bound_relax_factor): report values inside the bounds
        theta = self.par.clip(V[:nth])
        status = str(st.get("return_status", "unknown"))
        if rec.stationary is not None:
            status = "Stationary"  # stopped by the recorder: a stationary point along a flat valley
        gap = gv[:lay.ng_gap]
        gap_rel = float(np.max(np.abs(gap))) if len(gap) else 0.0
        it = st.get("iterations") or {}
        sol = NLPSolution(
            theta=theta, params=self.fitted_values(theta), objective=float(r["f"]), status=status, success=False,
            iterations=int(st.get("iter_count", -1)), wall_s=0.0, history=list(rec.history),
            x_nodes=V[lay.off["X"]:lay.off["a"]],
            max_gap=float(np.max(np.abs(gap * np.tile(self.xscale, len(lay.gap_q))))) if len(gap) else 0.0,
            max_gap_rel=gap_rel, inf_du=float(it["inf_du"][-1]) if it.get("inf_du") else float("nan"),
            inf_pr=float(it["inf_pr"][-1]) if it.get("inf_pr") else float("nan"))
        if rec.handed_over:
            sol.status = "Stalled"
        self._judge(sol, status in IPOPT_SOLVED)
        if self.polish and not sol.converged:
            self._polish(sol)
        if not sol.converged:
            self._judge_resolution(sol)
        sol.wall_s = time.perf_counter() - t0
        return sol

    #: the end game's stages, tried in turn until the point is stationary: MINPACK's
    #: Levenberg–Marquardt in θ̃ (log space; unbounded, the residual at the point projected into
    #: the bounds), then trust-region reflective in the natural variables (bounded). Measured on
    #: the recovery truths that did not converge (docs/model.md, "Convergence"): LM follows the
    #: sloppy valleys that trf in θ̃ crawled along (1 − VAF 1.7e-10 → 1e-15, an exact fit;
    #: 1.1e-7 → a stationary local minimum in 125 evaluations where trf ended 0.3 % short after 100);
    #: trf in natural variables puts a parameter whose effect is linear near zero on its bound
    #: in one step where log-space steps shrink it by a factor e each (6 evaluations).
    POLISH_STAGES = (("lm", "theta"), ("trf", "natural"))

    def _polish(self, sol):
        """The end game of an unconverged solve: single-shooting Gauss–Newton (exact
        sensitivities) from its parameters, in the stages of :attr:`POLISH_STAGES` until the
        point is stationary, each at most ``polish_nfev`` evaluations. A stage's result is kept
        if it lowers the simulated objective; the solution is then judged again as a simulation
        (no gaps)."""
        from .peers import single_shooting

        rec = self._recorder
        try:
            f_best = float(np.sum(self.residual(sol.theta) ** 2))
        except Exception:  # noqa: BLE001 - its simulation fails (a fall): the polish starts from nothing usable
            return
        base = dict(zip(self.model.param_names, self.p_base))
        for method, space in self.POLISH_STAGES:
            t_stage = time.perf_counter() - (rec.t_start or time.perf_counter())
            try:
                out = single_shooting(self, sol.params, jac="exact", max_nfev=self.polish_nfev, method=method,
                                      space=space, ftol=self.polish_ftol)
            except Exception as e:  # noqa: BLE001 - the polish is optional: what stands, stands
                sol.reason += f"; polish ({method}) failed ({type(e).__name__})"
                continue
            sol.iterations += int(out["simulations"])
            if not np.isfinite(out["cost"]) or out["cost"] >= f_best:
                continue
            for (t, params), f in zip(out["history"], out["history_cost"]):
                if f < f_best:
                    sol.history.append((t_stage + t, self.theta_from_params({**base, **params}), f))
            th = self.par.clip(np.asarray(out["theta"], float))
            f_best = float(out["cost"])
            sol.theta, sol.params, sol.objective = th, self.fitted_values(th), f_best
            if not sol.polished:
                sol.status = f"{sol.status} + polished"
            sol.max_gap = sol.max_gap_rel = 0.0  # a forward simulation: no gaps
            sol.inf_pr = 0.0
            sol.reason = ""
            self._recorder.stationary = None
            sol.polished = True
            self._judge(sol, False)
            if sol.converged:
                break

    def _judge(self, sol, ipopt_solved: bool):
        """Set ``converged``/``success`` and ``reason`` of a solution (``solver.py``)."""
        if rec := self._recorder.stationary:
            sol.predicted_decrease = rec
        else:
            sol.predicted_decrease = self.stationarity(sol.theta)
        dec = sol.predicted_decrease
        d2 = float(np.sum(np.asarray(self.obj.d) ** 2))
        if sol.max_gap_rel > GAP_TOL:
            sol.reason = f"continuity gaps open (largest {sol.max_gap_rel:.2g} relative)"
        elif stationary_or_exact(sol.objective, d2, dec) or (ipopt_solved and not np.isfinite(dec)):
            sol.converged = True
        else:
            sol.reason = (f"{sol.status}: not a stationary point (a Gauss-Newton step would still lower the "
                          f"objective by {100 * dec:.2g} %)" if np.isfinite(dec) else sol.status)
        sol.success = sol.converged

    def _judge_resolution(self, sol):
        """The last verdict of a solve its end game left short of the stationarity test:
        converged *to resolution* when what a Gauss–Newton step still promises is below
        ``RESOLVED_CHI2`` χ² units at the noise floor (``solver.chi2_left``; a near-exact fit of
        noise-free data, whose relative test asks for a decrease below rounding). Judged only
        after the end game, so where a fit goes is unchanged."""
        sol.chi2_left = self.chi2_left(sol.objective, sol.predicted_decrease)
        if sol.max_gap_rel <= GAP_TOL and sol.chi2_left <= RESOLVED_CHI2:
            sol.converged = sol.success = sol.resolved = True
            sol.reason = ""

    def chi2_left(self, cost: float, dec: float) -> float:
        """``solver.chi2_left`` for this problem's data: what a Gauss–Newton step promising the
        relative decrease ``dec`` of ``cost`` still gains, in χ² units at the noise floor."""
        d = np.asarray(self.obj.d)
        return chi2_left(cost, float(d @ d), dec, d.size)

    def stationarity(self, theta_s) -> float:
        """Relative objective decrease a Gauss–Newton step within the bounds still promises
        at ``theta_s`` (forward simulation from rest, exact sensitivities); nan if the
        simulation fails."""
        try:
            r, J = self.residual_jacobian(theta_s, unscaled=False)
        except Exception:  # noqa: BLE001 - a point whose simulation fails is not judged stationary
            return float("nan")
        if not (np.all(np.isfinite(r)) and np.all(np.isfinite(J))):
            return float("nan")
        return predicted_decrease(r, J, self.par.theta_lower, self.par.theta_upper, np.asarray(theta_s, float))

    # --- single-shooting residual and Jacobian (identifiability, stationarity, peers) -----------
    def residual(self, theta_s) -> np.ndarray:
        """The objective's residual vector at ``theta_s`` from a forward simulation from rest
        (μ at its optimum): ‖residual‖² is the NLP's objective at the simulated trajectory."""
        outs, _ = self._simulate_outputs(np.asarray(theta_s, float))
        a = self.lifted_values(outs) if self.obj.transform is not None else self._lift_plain(outs)
        C = sp.csr_matrix(self.obj.C)
        lay = self.layout
        mu = self.obj.mu_start(a)
        return C[:, :lay.na] @ a + (C[:, lay.na:] @ mu if lay.nmu else 0) - self.obj.d

    def _lift_plain(self, outs) -> np.ndarray:
        """A·Y summed over the intervals, numerically (no output transform)."""
        lay = self.layout
        a = np.zeros(lay.na)
        for q in range(lay.Q):
            if len(lay.A_rows[q]):
                a[lay.A_rows[q]] += lay.A_blocks[q][lay.A_rows[q], :] @ outs[lay.nx:, q]
        return a

    def residual_jacobian(self, theta_s, unscaled: bool = True):
        """(r, J): the objective's residual vector at ``theta_s`` (μ at its optimum) and its
        exact Jacobian w.r.t. the fitted parameters (physical units; θ̃ with ``unscaled=False``),
        by chaining the interval sensitivities along each trial from rest."""
        lay, nx, nth = self.layout, self.model.nx, self.par.n
        if self._rj_funs is None:  # the per-interval output maps, built once
            o = ca.MX.sym("o", self.n_out)
            Jq = ca.MX.sym("J", self.n_out, nx + nth)
            zfun = ca.Function("z", [o], [self.maps.z(o[nx:])[0]]) if self.obj.transform is not None else None
            Pf = {q: ca.Function("P", [o, Jq], [self.maps.P(q, o, Jq)]) if self.obj.transform is not None else None
                  for q in range(lay.Q) if lay.A_dm[q] is not None}
            Ad = {q: lay.A_blocks[q][lay.A_rows[q], :] for q in Pf}
            self._rj_funs = (zfun, Pf, Ad)
        zfun, Pf, Ad = self._rj_funs
        a = np.zeros(lay.na)
        Ja = np.zeros((lay.na, nth))
        S = np.zeros((nx, nth))
        x = np.zeros(nx)
        for q in range(lay.Q):
            if q in lay.trial_first:
                x, S = np.zeros(nx), np.zeros((nx, nth))
            # θ̃-only sensitivities chained from the previous interval's end (S = 0 at rest)
            out, Jchain = self.intervals.phi_sens(x, S, lay.U_all[:, q * self.L:(q + 1) * self.L], theta_s)
            out, Jchain = np.asarray(out).ravel(), np.asarray(Jchain)
            if q in Pf:
                rq = lay.A_rows[q]
                if zfun is None:  # plain outputs: A_q applied to the samples and their sensitivities
                    a[rq] += Ad[q] @ out[nx:]
                    Ja[rq] += Ad[q] @ Jchain[nx:]
                else:
                    z = np.asarray(zfun(out)).ravel()
                    a[rq] += Ad[q] @ z
                    # P with the chained (θ-only) Jacobian: pad to the x+θ layout the map expects
                    Jfull = np.hstack([np.zeros((self.n_out, nx)), Jchain])
                    Ja[rq] += np.asarray(Pf[q](out, Jfull))[:, nx:]
            S = Jchain[:nx]
            x = out[:nx]
        Cfull = sp.csr_matrix(self.obj.C)
        Ca, Cm = Cfull[:, :lay.na], Cfull[:, lay.na:]
        mu = self.obj.mu_start(a)
        r = Ca @ a + (Cm @ mu if lay.nmu else 0) - self.obj.d
        Jr = Ca @ Ja
        if lay.nmu:  # μ is re-optimised: project its directions out of the sensitivity
            Q_, _ = np.linalg.qr(Cm.toarray())
            Jr = Jr - Q_ @ (Q_.T @ Jr)
        if unscaled:
            Jr = Jr / self.par.dvalues(theta_s)[None, :]
        return r, Jr
