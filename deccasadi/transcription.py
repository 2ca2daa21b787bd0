"""The multiple-shooting NLP: all trials, one parameter set (Eq. 7).

Decision variables
------------------
θ̃   the fitted parameters divided by their scales (start values)
X̃   the model state at every shooting node but the first of each trial (a trial
     starts at rest), divided by per-state scales
ã    the *lifted outputs*: linear functionals of the simulated output samples
     that the objective compares with data — the cycle averages of LS and TS
     (BalRoom, Eqs. 2–7) or the lab's FRF bins (Freiburg, ``frf.py``)
μ    extra free variables of the objective (one offset per signal and condition
     for the zero-mean BalRoom comparison)

Every interval (``interval`` steps) is integrated by the model's own step
function, compiled to C, so a converged solution *is* a simulation. Constraints:
continuity at the nodes, and ã = A·z(Y) with A a fixed sparse matrix and z an
optional pointwise transform of the outputs (the lab's marker angles).
Objective: ‖C [ã; μ] − d‖², linear least squares in the lifted variables.

Derivatives are exact (structured forward sensitivities of each interval, see
``_structured_jacobian``; compared with plain AD in the tests). The constraint
Jacobian is assembled from the per-interval Jacobians by one sparse linear map,
so its cost grows linearly with the horizon. Lifting makes the Gauss–Newton
Hessian of the Lagrangian constant (the objective is quadratic in ã, μ).
With many residual samples per node (the BalRoom fit) the *condensed* formulation
(``condensed.py``: ã eliminated, Gauss–Newton Hessian 2 JᵀJ) is faster and is
chosen by ``formulation="auto"``; docs/model.md, "The NLP", has the measurements.
``hessian="exact"`` instead builds the NLP from the symbolic (uncompiled)
intervals and lets CasADi form the exact Hessian of the Lagrangian — feasible
for small horizons only (its build time grows steeply; see ``problems/``).
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import scipy.sparse as sp

from .compile import compiled
from .dec import INPUTS
from .errors import InputError
from .parameters import REGISTRY

__all__ = ["FitCondition", "MultipleShooting", "NLPSolution", "Objective", "BalRoomObjective"]


@dataclass
class FitCondition:
    """One condition to fit: its stimulus (on the model grid) and the measured
    cycle-averaged, zero-mean LS and TS (one cycle, on the same grid)."""

    name: str
    stimulus: object
    measured: dict

    def __post_init__(self):
        n = self.stimulus.n
        for k in ("LS", "TS"):
            y = np.asarray(self.measured[k], float)
            if y.shape != (n,):
                raise InputError(f"condition {self.name}: measured {k} has {y.shape} samples, expected ({n},)")
            if not np.all(np.isfinite(y)):
                raise InputError(f"condition {self.name}: measured {k} has non-finite values")
            self.measured[k] = y - y.mean()


@dataclass
class NLPSolution:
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


class Objective:
    """What the NLP compares with data. Subclasses fill in:

    trials   list of (name, U) with U the (n_inputs, N) input of each trial
    A        scipy sparse (n_a, Σ 2 N): ã-rows from the output samples z, whose
             index for trial t, step k, channel c (0 LS, 1 TS) is offset_t + 2k + c
    C, d     the residual r = C [a; μ] − d (C sparse (n_r, n_a + n_mu))
    n_mu     number of extra free variables
    a_scale  (n_a,) typical size of each lifted output (variable scaling)
    transform None, or ("markers", l_l, h_hip, h_shoulder): z = the lab's marker angles
    """

    trials: list
    A: sp.spmatrix
    C: sp.spmatrix
    d: np.ndarray
    n_mu: int = 0
    a_scale: np.ndarray
    transform = None
    default_interval: int | None = None
    fit_samples: int | None = None

    def mu_start(self, a) -> np.ndarray:
        """Least-squares values of μ for given a."""
        if self.n_mu == 0:
            return np.zeros(0)
        Ca = self.C[:, :len(a)]
        Cm = self.C[:, len(a):].toarray()
        rhs = self.d - Ca @ a
        return np.linalg.lstsq(Cm, rhs, rcond=None)[0]


class BalRoomObjective(Objective):
    """Cycle averages (cycles after ``skip``) of LS and TS at every ``fit_every``-th step,
    compared zero-mean with the measured averages (the thesis' Eqs. 2–7, norm reading)."""

    def __init__(self, conditions, cycles=8, skip=1, weights=None, relative=True, fit_every=1):
        self.conditions = list(conditions)
        ns = {c.stimulus.n for c in self.conditions}
        if len(ns) != 1:
            raise InputError("fit: all conditions must have the same cycle length on the model grid")
        self.n = n = ns.pop()
        self.cycles, self.skip = int(cycles), int(skip)
        if self.cycles <= self.skip:
            raise InputError(f"fit: {cycles} cycles leave nothing to average after skipping {skip}")
        if not (isinstance(fit_every, int) and 1 <= fit_every <= n):
            raise InputError(f"fit: fit_every must be an integer in [1, {n}], got {fit_every!r}")
        self.samples = np.arange(0, n, fit_every)
        self.weights = {"LS": 1.0, "TS": 1.0, **(weights or {})}
        self.relative = relative
        ns_, C, K = len(self.samples), len(self.conditions), self.cycles - self.skip
        self.trials = [(c.name, c.stimulus.inputs(self.cycles)) for c in self.conditions]
        self.default_interval = n  # one interval per cycle (docs/model.md, "The NLP")
        N = self.cycles * n
        rows, cols = [], []
        for ci in range(C):
            for s in range(2):
                for kk in range(self.skip, self.cycles):
                    rows.append((2 * ci + s) * ns_ + np.arange(ns_))
                    cols.append(ci * 2 * N + 2 * (kk * n + self.samples) + s)
        rows, cols = np.concatenate(rows), np.concatenate(cols)
        self.A = sp.csr_matrix((np.full(len(rows), 1.0 / K), (rows, cols)), shape=(2 * ns_ * C, 2 * N * C))
        self.n_mu = 2 * C
        # r = w/‖y‖ · (a − μ − y), per signal and condition
        rr, rc, rv, d = [], [], [], []
        na = 2 * ns_ * C
        asc = []
        for ci, c in enumerate(self.conditions):
            for s, key in enumerate(("LS", "TS")):
                y = c.measured[key][self.samples]
                nrm = float(np.linalg.norm(y)) if self.relative else 1.0
                w = self.weights[key] / max(nrm, 1e-300)
                k0 = (2 * ci + s) * ns_
                idx = k0 + np.arange(ns_)
                rr += list(idx); rc += list(idx); rv += [w] * ns_
                rr += list(idx); rc += [na + 2 * ci + s] * ns_; rv += [-w] * ns_
                d.append(w * y)
                asc.append(np.full(ns_, max(float(np.sqrt(np.mean(c.measured[key] ** 2))), 1e-6)))
        self.C = sp.csr_matrix((rv, (rr, rc)), shape=(na, na + self.n_mu))
        self.d = np.concatenate(d)
        self.a_scale = np.concatenate(asc)
        self.fit_samples = ns_


class MultipleShooting:
    """Build and solve the identification NLP.

    Parameters
    ----------
    simulator : :class:`~deccasadi.simulate.Simulator` (provides the model)
    objective : an :class:`Objective` (or a list of FitCondition for the BalRoom one)
    base : :class:`~deccasadi.parameters.ParameterSet` holding every non-fitted value
    fitted : names of the fitted parameters (default: the 22 of Table AI)
    interval : steps per shooting interval (default: the objective's, e.g. one cycle)
    hessian : "gauss-newton" (default) or "exact"
    damping, damping_rel : Levenberg–Marquardt damping on θ̃: damping + damping_rel·f
    stall_tol, stall_iter : stop when f fell by less than stall_tol·f over stall_iter iterations
    formulation : "auto" (default), "lifted" or "condensed" (Gauss–Newton only): keep the
        lifted outputs ã as variables, or eliminate them (``condensed.py``); "auto"
        condenses when the lifted rows outnumber the columns they couple
    """

    def __init__(self, simulator, objective, base, fitted=None, cycles=8, skip=1, interval=None, weights=None,
                 relative=True, hessian="gauss-newton", threads=2, damping=1e-8, damping_rel=1e-1,
                 sensitivities="structured", fit_every=1, stall_tol=0.01, stall_iter=5, formulation="auto"):
        from .parameters import FITTED

        if not isinstance(objective, Objective):
            if not objective:
                raise InputError("fit: no conditions given")
            objective = BalRoomObjective(objective, cycles, skip, weights, relative, fit_every)
        self.obj = objective
        self.sim = simulator
        self.model = m = simulator.model
        self.base = base
        self.fitted = tuple(fitted or FITTED)
        for nme in self.fitted:
            if nme not in m.param_names:
                raise InputError(f"fit: parameter {nme!r} is not in the model (effects switched on: {m.spec.effects})")
        if hessian not in ("gauss-newton", "exact"):
            raise InputError(f"fit: hessian must be 'gauss-newton' or 'exact', got {hessian!r}")
        self.hessian = hessian
        if sensitivities not in ("structured", "ad"):
            raise InputError(f"fit: sensitivities must be 'structured' or 'ad', got {sensitivities!r}")
        self.sensitivities = sensitivities
        if formulation not in ("auto", "lifted", "condensed"):
            raise InputError(f"fit: formulation must be 'auto', 'lifted' or 'condensed', got {formulation!r}")
        if formulation == "condensed" and hessian == "exact":
            raise InputError("fit: the condensed formulation is Gauss-Newton only (hessian='exact' needs 'lifted')")
        self.formulation = formulation
        self.damping, self.damping_rel = float(damping), float(damping_rel)
        self.stall_tol, self.stall_iter = float(stall_tol), int(stall_iter)
        self.threads = threads
        lengths = [U.shape[1] for _, U in objective.trials]
        L = interval or objective.default_interval or int(np.gcd.reduce(lengths))
        for (nm, U) in objective.trials:
            if U.shape[0] != len(INPUTS):
                raise InputError(f"fit: trial {nm} has {U.shape[0]} input channels, expected {len(INPUTS)}")
            if U.shape[1] % L:
                raise InputError(f"fit: interval of {L} steps does not divide trial {nm} ({U.shape[1]} steps)")
        self.L = L
        t0 = time.perf_counter()
        self._setup_parameters()
        self._build_functions()
        self._build_structure()
        self.build_s = time.perf_counter() - t0
        self._solver = None
        self._marker_fn = None

    # BalRoom conveniences used by the identifiability analysis and reports
    @property
    def conditions(self):
        return getattr(self.obj, "conditions", [])

    # --- parameters -----------------------------------------------------------------
    def _setup_parameters(self):
        m = self.model
        self.p_base = m.param_vector(self.base)
        self.pidx = np.array([m.param_names.index(nme) for nme in self.fitted])
        start = self.p_base[self.pidx]
        lo, hi = [], []
        for nme in self.fitted:
            reg = REGISTRY[nme]
            l, h = reg.lower, reg.upper
            if nme in ("td_h", "td_a"):
                l, h = max(l, 2 * m.spec.dt), min(h, m.spec.td_max)
            lo.append(l)
            hi.append(h)
        self.lower, self.upper = np.array(lo), np.array(hi)
        # scale by the start value; parameters starting at zero by a tenth of their range
        self.scale = np.where(np.abs(start) > 1e-12, np.abs(start), 0.1 * (self.upper - self.lower))

    def params_from_theta(self, theta_s) -> dict:
        vals = dict(zip(self.model.param_names, self.p_base))
        for i, nme in enumerate(self.fitted):
            vals[nme] = float(theta_s[i] * self.scale[i])
        return vals

    def theta_from_params(self, values) -> np.ndarray:
        return np.array([values[nme] for nme in self.fitted]) / self.scale

    def _pfull(self, th, pb=None, sc=None):
        """Full parameter vector from the scaled fitted ones (affine). With ``pb`` and ``sc``
        symbolic, the base values and the scales are inputs rather than constants, so the
        compiled code does not depend on them (one library serves every start and person)."""
        m, nth = self.model, len(self.fitted)
        pb = ca.DM(self.p_base) if pb is None else pb
        sc = ca.DM(self.scale) if sc is None else sc
        sel = ca.DM.zeros(m.np, nth)
        for i, j in enumerate(self.pidx):
            sel[int(j), i] = 1.0
        mask = np.ones(m.np)
        mask[self.pidx] = 0
        return ca.DM(mask) * pb + ca.mtimes(sel, sc * th)

    def _bind(self, core, name):
        """``core(x, U, th, pb, sc)`` with this problem's base values and scales bound."""
        x = ca.MX.sym("x", self.model.nx)
        U = ca.MX.sym("U", len(INPUTS), self.L)
        th = ca.MX.sym("th", len(self.fitted))
        outs = core(x, U, th, ca.DM(self.p_base), ca.DM(self.scale))
        outs = outs if isinstance(outs, (list, tuple)) else [outs]
        return ca.Function(name, [x, U, th], list(outs))

    # --- per-interval Functions -----------------------------------------------------------
    def _symbolic_interval(self):
        m, L, nth = self.model, self.L, len(self.fitted)
        x = ca.MX.sym("x", m.nx)
        U = ca.MX.sym("U", len(INPUTS), L)
        th = ca.MX.sym("th", nth)
        pb, sc = ca.MX.sym("pb", m.np), ca.MX.sym("sc", nth)
        pfull = self._pfull(th, pb, sc)
        X, Y = m.step.mapaccum("interval_acc", L)(x, U, pfull, m.weights(pfull))
        out = ca.vertcat(X[:, -1], ca.vec(Y))
        return ca.Function("ms_phi", [x, U, th, pb, sc], [out])

    def _build_functions(self):
        m, L = self.model, self.L
        self.n_out = m.nx + 2 * L
        phi = self._symbolic_interval()
        self.phi_symbolic = self._bind(phi, "ms_phi_sym")
        self._phi_core = compiled(phi) if self.sim.compile else phi
        self.phi = self._bind(self._phi_core, "ms_phi_bound")
        if self.hessian == "exact":
            self.phi_jac = None
            return
        if self.sensitivities == "ad":
            x, U, th, pb, sc = (ca.MX.sym(n, *phi.size_in(i)) for i, n in enumerate(("x", "U", "th", "pb", "sc")))
            out = phi(x, U, th, pb, sc)
            jac = ca.Function("ms_phi_jac", [x, U, th, pb, sc],
                              [out, ca.densify(ca.jacobian(out, ca.vertcat(x, th)))])
        else:
            jac = self._structured_jacobian()
        # everything the Function is built from (base values and scales are its inputs)
        key = repr(("ms_phi_jac", self.sensitivities, self.L, self.fitted, dataclasses.astuple(self.model.spec)))
        self._phi_jac_core = compiled(jac, key=key) if self.sim.compile else jac
        self.phi_jac = self._bind(self._phi_jac_core, "ms_phi_jac_bound")

    def _structured_jacobian(self) -> ca.Function:
        """Interval outputs and their exact Jacobian w.r.t. (start state, θ̃) by forward
        sensitivities that exploit the model's structure: the delay lines only shift, and
        they reach the core only through the two delayed torques (a weighted sum), so
        S_next = [G_xc S_c + G_T dT + G_θ ; command rows ; shifted line rows] with
        dT = wᵀ S_line + lineᵀ ∂w/∂θ̃. Same numbers as AD of the whole interval
        (``sensitivities="ad"``; the tests compare them), a third of the work.
        """
        m, L, nth = self.model, self.L, len(self.fitted)
        nx, nc_core, D = m.nx, m.n_core, m.D
        ncol = nx + nth
        xs = ca.SX.sym("x", nx)
        S = ca.SX.sym("S", nx, ncol)
        us = ca.SX.sym("u", len(INPUTS))
        ths = ca.SX.sym("th", nth)
        ws = ca.SX.sym("w", 2 * D)
        dws = ca.SX.sym("dw", 2 * D, nth)
        pbs, scs = ca.SX.sym("pb", m.np), ca.SX.sym("sc", nth)
        p = self._pfull(ths, pbs, scs)
        xc, bh, ba = xs[:nc_core], xs[nc_core:nc_core + D], xs[nc_core + D:]
        Th = ca.dot(ws[:D], bh)
        Ta = ca.dot(ws[D:], ba)
        # sensitivities of the delayed torques
        dTh = ca.mtimes(ws[:D].T, S[nc_core:nc_core + D, :])
        dTa = ca.mtimes(ws[D:].T, S[nc_core + D:, :])
        dTh = dTh + ca.horzcat(ca.SX.zeros(1, nx), ca.mtimes(bh.T, dws[:D, :]))
        dTa = dTa + ca.horzcat(ca.SX.zeros(1, nx), ca.mtimes(ba.T, dws[D:, :]))
        # the core and its Jacobian w.r.t. its state, the two delayed torques and θ̃
        xcs, Ths, Tas = ca.SX.sym("xc", nc_core), ca.SX.sym("Th"), ca.SX.sym("Ta")
        c_out = m.core(xcs, Ths, Tas, us, p)
        oc = ca.vertcat(c_out[0], c_out[2], c_out[3])
        G = ca.Function("ms_core_jac", [xcs, Ths, Tas, us, ths, pbs, scs],
                        [*c_out, ca.jacobian(oc, xcs), ca.jacobian(oc, ca.vertcat(Ths, Tas)), ca.jacobian(oc, ths)])
        xcn, y, uh, ua, Gx, GT, Gth = G(xc, Th, Ta, us, ths, pbs, scs)
        outc = ca.vertcat(xcn, uh, ua)
        dout = ca.mtimes(Gx, S[:nc_core, :]) + ca.mtimes(GT, ca.vertcat(dTh, dTa))
        dout = dout + ca.horzcat(ca.SX.zeros(outc.shape[0], nx), Gth)
        dxcn, duh, dua = dout[:nc_core, :], dout[nc_core, :], dout[nc_core + 1, :]
        xn = ca.vertcat(xcn, uh, bh[:-1], ua, ba[:-1])
        Sn = ca.vertcat(dxcn, duh, S[nc_core:nc_core + D - 1, :], dua, S[nc_core + D:nx - 1, :])
        acc = ca.vertcat(xs, ca.vec(S))
        acc_next = ca.vertcat(xn, ca.vec(Sn))
        # y = [LS, TS] is the first two states: its sensitivity is the first two rows of S
        ystep = ca.vertcat(y, ca.vec(S[0:2, :]))
        sens_step = ca.Function("ms_sens_step", [acc, us, ths, ws, dws, pbs, scs], [acc_next, ystep])
        # two levels so that the per-step history of the accumulator stays small
        B = max(b for b in range(1, 65) if L % b == 0)
        accm = ca.MX.sym("acc", acc.shape[0])
        Ub = ca.MX.sym("Ub", len(INPUTS), B)
        thm, wm, dwm = ca.MX.sym("th", nth), ca.MX.sym("w", 2 * D), ca.MX.sym("dw", 2 * D, nth)
        pbm, scm = ca.MX.sym("pb", m.np), ca.MX.sym("sc", nth)
        A, Yb = sens_step.mapaccum("ms_sens_block_acc", B)(accm, Ub, thm, wm, dwm, pbm, scm)
        block = ca.Function("ms_sens_block", [accm, Ub, thm, wm, dwm, pbm, scm], [A[:, -1], Yb])
        x = ca.MX.sym("x", nx)
        U = ca.MX.sym("U", len(INPUTS), L)
        th = ca.MX.sym("th", nth)
        pb, sc = ca.MX.sym("pb", m.np), ca.MX.sym("sc", nth)
        pfull = self._pfull(th, pb, sc)
        w = m.weights(pfull)
        dw = ca.jacobian(w, th)
        acc0 = ca.vertcat(x, ca.vec(ca.horzcat(ca.MX.eye(nx), ca.MX.zeros(nx, nth))))
        Aend, Yall = block.mapaccum("ms_sens_acc", L // B)(acc0, U, th, w, ca.densify(dw), pb, sc)
        a_end = Aend[:, -1]
        x_end = a_end[:nx]
        S_end = ca.reshape(a_end[nx:], nx, ncol)
        out = ca.vertcat(x_end, ca.vec(Yall[0:2, :]))
        # Jacobian rows: x_end, then for each step l the two outputs (LS, TS)
        J = ca.vertcat(S_end, _stack_blocks(Yall[2:, :], L, ncol))
        return ca.Function("ms_phi_jac", [x, U, th, pb, sc], [out, J])

    # --- structure of the NLP -------------------------------------------------------------
    def _build_structure(self):
        obj, m, L = self.obj, self.model, self.L
        nx, nth = m.nx, len(self.fitted)
        ncol = nx + nth
        # intervals: (trial, first step); the input of each, concatenated
        self.intervals, Ucols, self.trial_first = [], [], []
        zoff, self.trial_zoff = 0, []
        for ti, (_, U) in enumerate(obj.trials):
            self.trial_first.append(len(self.intervals))
            self.trial_zoff.append(zoff)
            for k0 in range(0, U.shape[1], L):
                self.intervals.append((ti, k0))
                Ucols.append(U[:, k0:k0 + L])
            zoff += 2 * U.shape[1]
        self.Q = Q = len(self.intervals)
        self.U_all = np.hstack(Ucols)
        first = set(self.trial_first)
        self.free_nodes = [q for q in range(Q) if q not in first]
        node_of = {q: i for i, q in enumerate(self.free_nodes)}
        self.node_of = node_of
        last = {self.trial_first[t + 1] - 1 for t in range(len(obj.trials) - 1)} | {Q - 1}
        self.gap_q = [q for q in range(Q) if q not in last]
        nfree = len(self.free_nodes)
        na = obj.A.shape[0]
        self.na, self.nmu = na, obj.n_mu
        self.ng_gap = nx * len(self.gap_q)
        # per-interval blocks of A (rows of ã touched by the outputs of interval q)
        A = sp.csc_matrix(obj.A)
        self.A_blocks = []
        for q, (ti, k0) in enumerate(self.intervals):
            c0 = self.trial_zoff[ti] + 2 * k0
            Aq = A[:, c0:c0 + 2 * L].tocsr()
            Aq.eliminate_zeros()
            self.A_blocks.append(Aq)
        self.A_rows = [np.unique(Aq.nonzero()[0]) for Aq in self.A_blocks]
        self.xscale = np.ones(nx)
        self._A_dm = [_dm_sparse(Aq[self.A_rows[q], :]) if len(self.A_rows[q]) else None
                      for q, Aq in enumerate(self.A_blocks)]
        self._residual_groups = None  # condensed formulation only (condensed.residual_groups)
        if self.hessian == "exact" or self.formulation == "lifted":
            self.lifted = True
        elif self.formulation == "condensed":
            self.lifted = False
        else:
            from .condensed import prefer_condensed, residual_groups

            self._residual_groups = residual_groups(self)
            self.lifted = not prefer_condensed(self._residual_groups)
        self._layout(self.lifted)
        self._map_built = False  # the NLP's Jacobian map is built on first use (_ensure_map)

    def _layout(self, lifted):
        """Variable offsets: [θ̃, X̃, ã (lifted only), μ]; constraints: gaps, then ã rows (lifted)."""
        nth, nx, nfree = len(self.fitted), self.model.nx, len(self.free_nodes)
        na = self.na if lifted else 0
        self.off = {"X": nth, "a": nth + nx * nfree, "mu": nth + nx * nfree + na}
        self.nv = self.off["mu"] + self.nmu
        self.ng = self.ng_gap + na

    def _ensure_map(self):
        """State scales from a simulation at the base values, then the Jacobian map (once).
        Sensitivity-only uses (``residual_jacobian``) never need either."""
        if not self._map_built:
            m = self.model
            self._simulate_outputs(self.theta_from_params(dict(zip(m.param_names, self.p_base))), set_scales=True)
            if self.lifted:
                self._build_jacobian_map()
            else:
                from .condensed import CondensedGN

                self._cond = CondensedGN(self, self.threads)
                self.jac_sparsity = self._cond.jac_sparsity
            self._map_built = True

    def _build_jacobian_map(self):
        """One sparse linear map from the sources — the per-interval Jacobians' x_end rows
        and the per-interval products P_q = A_q J_z,q (nonzero rows of A_q only) — to the
        nonzeros of the NLP constraint Jacobian, with all variable and row scales folded in."""
        nx, nth = self.model.nx, len(self.fitted)
        ncol = nx + nth
        xs, asc = self.xscale, self.obj.a_scale
        rows, cols, src, coef = [], [], [], []
        n_src = 0
        # sources 1: vec of JJ_x (nx x ncol·Q) column-major
        self._src_gap_offset = 0
        rr = np.tile(np.arange(nx), ncol)
        cc = np.repeat(np.arange(ncol), nx)
        for gi, q in enumerate(self.gap_q):
            base = q * ncol * nx
            row = gi * nx + rr
            # θ columns
            m_t = cc >= nx
            rows.append(row[m_t]); cols.append(cc[m_t] - nx); src.append(base + np.flatnonzero(m_t))
            coef.append(1.0 / xs[rr[m_t]])
            if q in self.node_of:
                m_x = ~m_t
                rows.append(row[m_x]); cols.append(self.off["X"] + self.node_of[q] * nx + cc[m_x])
                src.append(base + np.flatnonzero(m_x)); coef.append(xs[cc[m_x]] / xs[rr[m_x]])
        n_src = ncol * nx * self.Q
        # sources 2: vec of each P_q (len(A_rows[q]) x ncol) column-major, in q order
        self._P_offsets = []
        for q in range(self.Q):
            rq = self.A_rows[q]
            nr = len(rq)
            self._P_offsets.append(n_src)
            if nr == 0:
                continue
            ri = np.tile(np.arange(nr), ncol)
            ci = np.repeat(np.arange(ncol), nr)
            row = self.ng_gap + rq[ri]
            base = n_src
            m_t = ci >= nx
            rows.append(row[m_t]); cols.append(ci[m_t] - nx); src.append(base + np.flatnonzero(m_t))
            coef.append(-1.0 / asc[rq[ri[m_t]]])
            if q in self.node_of:
                m_x = ~m_t
                rows.append(row[m_x]); cols.append(self.off["X"] + self.node_of[q] * nx + ci[m_x])
                src.append(base + np.flatnonzero(m_x)); coef.append(-xs[ci[m_x]] / asc[rq[ri[m_x]]])
            n_src += nr * ncol
        rows, cols, src, coef = map(np.concatenate, (rows, cols, src, coef))
        # constants: -1 for the next node in gap rows, +1 for ã in its own row
        crow, ccol, cval = [], [], []
        for gi, q in enumerate(self.gap_q):
            crow.append(gi * nx + np.arange(nx))
            ccol.append(self.off["X"] + self.node_of[q + 1] * nx + np.arange(nx))
            cval.append(-np.ones(nx))
        crow.append(self.ng_gap + np.arange(self.na)); ccol.append(self.off["a"] + np.arange(self.na))
        cval.append(np.ones(self.na))
        crow, ccol, cval = map(np.concatenate, (crow, ccol, cval))
        allr, allc = np.concatenate([rows, crow]), np.concatenate([cols, ccol])
        key = allc.astype(np.int64) * self.ng + allr
        uniq, inv = np.unique(key, return_inverse=True)
        ur, uc = (uniq % self.ng).astype(np.int64), (uniq // self.ng).astype(np.int64)
        nvp = len(rows)
        used, src_c = np.unique(src, return_inverse=True)
        self._used_src = used
        S = sp.csc_matrix((coef, (inv[:nvp], src_c)), shape=(len(uniq), len(used)))
        const = np.zeros(len(uniq))
        np.add.at(const, inv[nvp:], cval)
        colind = np.searchsorted(uc, np.arange(self.nv + 1))  # uniq is sorted by (column, row)
        self.jac_sparsity = ca.Sparsity(self.ng, self.nv, colind.tolist(), ur.tolist())
        self._S = _dm_sparse(S)
        self._const = ca.DM(const)

    # --- outputs and their transform ---------------------------------------------------
    def _z(self, Yvec):
        """Pointwise transform of the interleaved outputs (LS, TS per step) and, for the
        Jacobian, the 2x2 derivative blocks as four (L,) vectors."""
        if self.obj.transform is None:
            return Yvec, None
        Y = ca.reshape(Yvec, 2, self.L)
        zm = self.marker_function().map(self.L)(Y[0, :], Y[1, :])
        Z = ca.vec(ca.vertcat(zm[0], zm[1]))
        return Z, zm[2:]

    def marker_function(self) -> ca.Function:
        """(LS, TS) → (z0, z1, ∂z0/∂LS, ∂z0/∂TS, ∂z1/∂LS, ∂z1/∂TS): the objective's pointwise
        transform (the lab's marker angles) and its 2x2 derivative, for one sample."""
        if self._marker_fn is None:
            from .frf import marker_angles

            _, l_l, h1, h2 = self.obj.transform
            ls, ts = ca.SX.sym("ls"), ca.SX.sym("ts")
            z0, z1 = marker_angles(ls, ts, l_l, h1, h2, lib=ca)
            self._marker_fn = ca.Function("markers", [ls, ts],
                                          [z0, z1, *[ca.jacobian(z, v) for z in (z0, z1) for v in (ls, ts)]])
        return self._marker_fn

    def _P(self, q, outs_q, JJ_q):
        """P_q = A_q · dz/d(x, θ̃) for interval q (only the nonzero rows of A_q)."""
        nx = self.model.nx
        JY = JJ_q[nx:, :]
        if self.obj.transform is not None:
            _, D = self._z(outs_q[nx:])
            JLS, JTS = JY[0::2, :], JY[1::2, :]
            ncol = JY.shape[1]
            rep = lambda v: ca.repmat(v.T, 1, ncol)  # noqa: E731  (L,1) -> (L, ncol)
            J0 = rep(D[0]) * JLS + rep(D[1]) * JTS
            J1 = rep(D[2]) * JLS + rep(D[3]) * JTS
            JY = _interleave(J0, J1)
        return ca.mtimes(self._A_dm[q], JY)

    def jacobian_nonzeros(self, outs, JJ):
        """Nonzeros of the NLP constraint Jacobian from the stacked per-interval Jacobians."""
        self._ensure_map()
        nx, nth = self.model.nx, len(self.fitted)
        ncol = nx + nth
        parts = [ca.vec(JJ[:nx, :])]
        for q in range(self.Q):
            if self._A_dm[q] is None:
                continue
            parts.append(ca.vec(self._P(q, outs[:, q], JJ[:, q * ncol:(q + 1) * ncol])))
        src = ca.vertcat(*parts)
        return ca.mtimes(self._S, src[self._used_src.tolist()]) + self._const

    # --- NLP assembly ------------------------------------------------------------------
    def _split(self, V):
        nth, nx = len(self.fitted), self.model.nx
        th = V[:nth]
        Xf = ca.reshape(V[self.off["X"]:self.off["a"]], nx, len(self.free_nodes))
        return th, Xf, V[self.off["a"]:self.off["mu"]], V[self.off["mu"]:]

    def _starts(self, Xf):
        """Start state of every interval (x0 = 0 for each trial's first), unscaled."""
        nx = self.model.nx
        xs = ca.DM(self.xscale)
        cols = [ca.MX.zeros(nx, 1) if q not in self.node_of else Xf[:, self.node_of[q]] * xs for q in range(self.Q)]
        return ca.horzcat(*cols)

    def _lifted(self, outs):
        """A·z(Y) summed over the intervals."""
        tot = 0
        for q in range(self.Q):
            if self._A_dm[q] is None:
                continue
            z, _ = self._z(outs[self.model.nx:, q])
            rq = self.A_rows[q]
            tot = tot + _scatter(ca.mtimes(self._A_dm[q], z), rq, self.na)
        return tot

    def _g_expr(self, V, outs):
        nx = self.model.nx
        _, Xf, a, _ = self._split(V)
        XE = outs[:nx, :]
        xs = ca.DM(self.xscale)
        gaps = [(XE[:, q] - Xf[:, self.node_of[q + 1]] * xs) / xs for q in self.gap_q]
        asc = ca.DM(self.obj.a_scale)
        return ca.vertcat(*gaps, (a * asc - self._lifted(outs)) / asc)

    def _objective(self, V):
        _, _, a, mu = self._split(V)
        z = ca.vertcat(a * ca.DM(self.obj.a_scale), mu)
        r = ca.mtimes(_dm_sparse(self.obj.C), z) - ca.DM(self.obj.d)
        return ca.sumsqr(r)

    def _gn_hessian(self):
        """Constant Hessian of the objective (quadratic in ã, μ), 2 Cᵀ C with the ã scales."""
        sc = np.concatenate([self.obj.a_scale, np.ones(self.nmu)])
        Cs = sp.csr_matrix(self.obj.C) @ sp.diags(sc)
        H = sp.coo_matrix(2 * (Cs.T @ Cs))
        o = self.off["a"]
        return sp.csc_matrix((H.data, (H.row + o, H.col + o)), shape=(self.nv, self.nv))

    def build_solver(self, ipopt_options=None, verbose=False):
        self._ensure_map()
        V = ca.MX.sym("V", self.nv)
        P = ca.MX.sym("P", 0)
        th, Xf, a, mu = self._split(V)
        starts = self._starts(Xf)
        nthr = max(1, int(self.threads))
        U = ca.DM(self.U_all)
        f = self._objective(V) if self.lifted else None
        # constr_mult_init_max 0: start from λ = 0 instead of a least-squares estimate (one
        # linear solve less, 1 s on the lifted bench KKT; its iterates agreed to 1e-6)
        opts = {"print_time": False, "calc_lam_p": False, "show_eval_warnings": False, "ipopt.sb": "yes",
                "ipopt.constr_mult_init_max": 0.0,
                "ipopt.print_level": 5 if verbose else 0, "ipopt.linear_solver": "mumps", "ipopt.tol": 1e-10,
                "ipopt.acceptable_tol": 1e-7, "ipopt.acceptable_iter": 5, "ipopt.max_iter": 100,
                "ipopt.mu_strategy": "monotone", "ipopt.mu_init": 1e-6, "ipopt.bound_push": 1e-6,
                "ipopt.bound_frac": 1e-6}
        if self.hessian == "exact":
            outs = self.phi_symbolic.map(self.Q)(starts, U, th)
            g = self._g_expr(V, outs)
        elif not self.lifted:
            fns = self._cond.functions(self.damping, self.damping_rel)
            f, g = fns["nlp_fg"](V)
            opts.update(grad_f=fns["nlp_grad_f"], jac_g=fns["nlp_jac_g"], hess_lag=fns["nlp_hess_l"],
                        no_nlp_grad=True)
            self.hess_sparsity = self._cond.hess_sparsity
        else:
            # map the compiled cores directly (base values and scales as broadcast inputs)
            pb, sc = ca.DM(self.p_base), ca.DM(self.scale)
            outs = self._phi_core.map(self.Q, "thread", nthr)(starts, U, th, pb, sc)
            g = self._g_expr(V, outs)
            outs_j, JJ = self._phi_jac_core.map(self.Q, "thread", nthr)(starts, U, th, pb, sc)
            J = ca.MX(self.jac_sparsity, self.jacobian_nonzeros(outs_j, JJ))
            opts["jac_g"] = ca.Function("nlp_jac_g", [V, P], [self._g_expr(V, outs_j), J], ["x", "p"],
                                        ["g", "jac_g_x"])
            lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", self.ng)
            nth = len(self.fitted)
            # Levenberg-Marquardt damping on θ̃ proportional to the objective: it vanishes as a
            # zero-residual fit converges, so identifiable directions converge quadratically
            lm = self.damping + self.damping_rel * f
            H = lam_f * (ca.MX(_dm_sparse(self._gn_hessian()))
                         + ca.diagcat(lm * ca.MX.eye(nth), ca.MX(self.nv - nth, self.nv - nth)))
            opts["hess_lag"] = ca.Function("nlp_hess_l", [V, P, lam_f, lam_g], [ca.triu(H)],
                                           ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])
            self.hess_sparsity = opts["hess_lag"].sparsity_out(0)
            opts["grad_f"] = ca.Function("nlp_grad_f", [V, P], [f, ca.gradient(f, V)], ["x", "p"], ["f", "grad_f_x"])
            opts["no_nlp_grad"] = True
        for k, v in (ipopt_options or {}).items():
            opts[k if k.startswith("ipopt.") or k in ("print_time",) else "ipopt." + k] = v
        self._history = []
        self._t_start = None
        self._cb = _IterCallback(self)
        opts["iteration_callback"] = self._cb
        t0 = time.perf_counter()
        self._solver = ca.nlpsol("dec_ms", "ipopt", {"x": V, "f": f, "g": g}, opts)
        self.solver_build_s = time.perf_counter() - t0
        self._g_fun = ca.Function("g", [V], [g]) if self.lifted else (lambda v: self._cond.fg(v)[1])
        return self._solver

    # --- initial guess and solving -----------------------------------------------------
    def _simulate_outputs(self, theta_s, set_scales=False):
        """Outputs of every interval and the start states, from a simulation at ``theta_s``."""
        nx = self.model.nx
        outs = np.zeros((self.n_out, self.Q))
        starts = np.zeros((nx, self.Q))
        x = np.zeros(nx)
        for q in range(self.Q):
            if q in self.trial_first:
                x = np.zeros(nx)
            starts[:, q] = x
            o = np.asarray(self.phi(x, self.U_all[:, q * self.L:(q + 1) * self.L], theta_s)).ravel()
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
        o = ca.MX.sym("o", self.n_out, self.Q)
        f = ca.Function("lifted", [o], [self._lifted(o)])
        return np.asarray(f(outs)).ravel()

    def initial_guess(self, theta_s) -> np.ndarray:
        """Node states, lifted outputs and μ from a simulation at ``theta_s`` (zero gaps)."""
        nth = len(self.fitted)
        self._ensure_map()
        outs, starts = self._simulate_outputs(theta_s)
        V = np.zeros(self.nv)
        V[:nth] = theta_s
        V[self.off["X"]:self.off["a"]] = (starts[:, self.free_nodes] / self.xscale[:, None]).ravel(order="F")
        a = self.lifted_values(outs)
        if self.lifted:
            V[self.off["a"]:self.off["mu"]] = a / self.obj.a_scale
        V[self.off["mu"]:] = self.obj.mu_start(a)
        return V

    def solve(self, theta_start: np.ndarray | None = None, params_start: dict | None = None, ipopt_options=None,
              verbose=False, V0=None) -> NLPSolution:
        """Solve from a start (scaled ``theta_start`` or a {name: value} mapping)."""
        if theta_start is None:
            src = params_start if params_start is not None else dict(zip(self.model.param_names, self.p_base))
            theta_start = self.theta_from_params(src)
        theta_start = np.clip(np.asarray(theta_start, float), self.lower / self.scale, self.upper / self.scale)
        t0 = time.perf_counter()
        if V0 is None:
            V0 = self.initial_guess(theta_start)
        if self._solver is None or ipopt_options or verbose:
            self.build_solver(ipopt_options, verbose)
        lbx, ubx = np.full(self.nv, -np.inf), np.full(self.nv, np.inf)
        nth = len(self.fitted)
        lbx[:nth], ubx[:nth] = self.lower / self.scale, self.upper / self.scale
        self._history = []
        self._stalled = False
        self._t_start = time.perf_counter()
        r = self._solver(x0=V0, lbx=lbx, ubx=ubx, lbg=0, ubg=0)
        wall = time.perf_counter() - t0
        st = self._solver.stats()
        V = np.asarray(r["x"]).ravel()
        gv = np.asarray(self._g_fun(V)).ravel()
        # IPOPT relaxes bounds by ~1e-8 (bound_relax_factor): report values inside the bounds
        theta = np.clip(V[:nth], self.lower / self.scale, self.upper / self.scale)
        status = str(st.get("return_status", "unknown"))
        success = bool(st.get("success", False))
        if self._stalled:
            status = "Stalled"  # see _IterCallback: a local minimum reached along a flat valley
            success = True
        gap = gv[:self.ng_gap]
        return NLPSolution(
            theta=theta,
            params={nme: float(theta[i] * self.scale[i]) for i, nme in enumerate(self.fitted)},
            objective=float(r["f"]), status=status, success=success, iterations=int(st.get("iter_count", -1)),
            wall_s=wall, history=list(self._history), x_nodes=V[self.off["X"]:self.off["a"]],
            max_gap=float(np.max(np.abs(gap * np.tile(self.xscale, len(self.gap_q))))) if len(gap) else 0.0,
            max_gap_rel=float(np.max(np.abs(gap))) if len(gap) else 0.0,
        )

    # --- single-shooting residual Jacobian (identifiability) ------------------------------
    def residual_jacobian(self, theta_s):
        """(r, J): the objective's residual vector at ``theta_s`` (μ at its optimum) and its
        exact Jacobian w.r.t. the fitted parameters (unscaled units), by chaining the
        interval sensitivities along each trial from rest."""
        nx, nth = self.model.nx, len(self.fitted)
        if self.phi_jac is None:
            raise InputError("residual_jacobian needs the Gauss-Newton build (hessian='gauss-newton')")
        o = ca.MX.sym("o", self.n_out)
        Jq = ca.MX.sym("J", self.n_out, nx + nth)
        zfun = ca.Function("z", [o], [self._z(o[nx:])[0]])
        Pfuns = {}
        a = np.zeros(self.na)
        Ja = np.zeros((self.na, nth))
        S = np.zeros((nx, nth))
        x = np.zeros(nx)
        for q in range(self.Q):
            if q in self.trial_first:
                x, S = np.zeros(nx), np.zeros((nx, nth))
            out, J = self.phi_jac(x, self.U_all[:, q * self.L:(q + 1) * self.L], theta_s)
            out, J = np.asarray(out).ravel(), np.asarray(J)
            Jchain = np.vstack([J[:nx, :nx] @ S + J[:nx, nx:], J[nx:, :nx] @ S + J[nx:, nx:]])
            if self._A_dm[q] is not None:
                if q not in Pfuns:
                    Pfuns[q] = ca.Function("P", [o, Jq], [self._P(q, o, Jq)])
                rq = self.A_rows[q]
                z = np.asarray(zfun(out)).ravel()
                a[rq] += np.asarray(ca.mtimes(self._A_dm[q], ca.DM(z))).ravel()
                # P with the chained (θ-only) Jacobian: pad to the x+θ layout the map expects
                Jfull = np.hstack([np.zeros((self.n_out, nx)), Jchain])
                Ja[rq] += np.asarray(Pfuns[q](out, Jfull))[:, nx:]
            S = Jchain[:nx]
            x = out[:nx]
        Cfull = sp.csr_matrix(self.obj.C)
        Ca, Cm = Cfull[:, :self.na], Cfull[:, self.na:]
        mu = self.obj.mu_start(a)
        r = Ca @ a + (Cm @ mu if self.nmu else 0) - self.obj.d
        Jr = Ca @ Ja
        if self.nmu:  # μ is re-optimised: project its directions out of the sensitivity
            Cmd = Cm.toarray()
            Q_, _ = np.linalg.qr(Cmd)
            Jr = Jr - Q_ @ (Q_.T @ Jr)
        return r, Jr / self.scale[None, :]


def _interleave(J0, J1):
    """Rows of J0 and J1 interleaved: row 2l is J0[l], row 2l+1 is J1[l]."""
    L, ncol = J0.shape
    idx = np.empty(2 * L * ncol, dtype=np.int64)
    c = np.arange(ncol)
    for l in range(L):
        idx[c * 2 * L + 2 * l] = c * L + l
        idx[c * 2 * L + 2 * l + 1] = L * ncol + c * L + l
    both = ca.vertcat(ca.vec(J0), ca.vec(J1))
    return ca.reshape(both[idx.tolist()], 2 * L, ncol)


def _scatter(v, rows, n):
    """An (n, 1) MX with ``v`` at ``rows`` (zeros elsewhere)."""
    M = sp.csc_matrix((np.ones(len(rows)), (rows, np.arange(len(rows)))), shape=(n, len(rows)))
    return ca.mtimes(_dm_sparse(M), v)


def _stack_blocks(SY, L, ncol):
    """Column l of ``SY`` (2·ncol x L) is vec of the 2 x ncol output Jacobian of step l;
    return them stacked as rows 2l + s of a (2L x ncol) matrix (one gather)."""
    l, c, s = np.meshgrid(np.arange(L), np.arange(ncol), np.arange(2), indexing="ij")
    dst = (c * (2 * L) + 2 * l + s).ravel()
    src = (l * 2 * ncol + 2 * c + s).ravel()
    idx = np.empty(2 * ncol * L, dtype=np.int64)
    idx[dst] = src
    return ca.reshape(ca.vec(SY)[idx.tolist()], 2 * L, ncol)


def _dm_sparse(S) -> ca.DM:
    S = sp.csc_matrix(S)
    S.sort_indices()
    spc = ca.Sparsity(S.shape[0], S.shape[1], S.indptr.tolist(), S.indices.tolist())
    return ca.DM(spc, S.data.tolist())


class _IterCallback(ca.Callback):
    """Records (wall time, θ̃, f) after every IPOPT iteration, and stops a stalled solve."""

    def __init__(self, ms):
        ca.Callback.__init__(self)
        self.ms = ms
        self.nv, self.ng = ms.nv, ms.ng
        self.construct("iter_cb", {})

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
        nth = len(self.ms.fitted)
        x = np.asarray(arg[0]).ravel()
        f = float(arg[1])
        t = time.perf_counter() - (self.ms._t_start or time.perf_counter())
        h = self.ms._history
        h.append((t, x[:nth].copy(), f))
        # stop when the objective has stalled on a feasible point: a relative decrease of
        # less than stall_tol over the last stall_iter iterations (a local minimum reached
        # slowly along a flat valley); converging fits decrease by orders of magnitude
        k = self.ms.stall_iter
        if len(h) > k and self.ms.stall_tol > 0:
            f_old = h[-1 - k][2]
            g = np.asarray(arg[2]).ravel()
            if g.size and np.max(np.abs(g)) < 1e-3 and f_old - f < self.ms.stall_tol * f:
                self.ms._stalled = True
                return [1]
        return [0]
