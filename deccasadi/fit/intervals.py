"""One shooting interval as CasADi Functions: its outputs, and their exact Jacobian.

An interval of ``L`` model steps maps (start state x, inputs U, θ̃) to (end state, the
L output samples [LS, TS]). ``phi`` evaluates it; ``phi_jac`` also returns the Jacobian
with respect to (x, θ̃), by structured forward sensitivities (:func:`structured_jacobian`)
or by plain AD (``sensitivities="ad"``, for checking). Both are compiled to C; the base
parameter values and the scales are *inputs* of the compiled code (``pb``, ``sc``), so one
library serves every start, every person and every problem of the same fitted set.
"""
from __future__ import annotations

import dataclasses

import casadi as ca

from ..errors import InputError
from ..model.dec import INPUTS
from ..sim.compile import compiled, prefetch

__all__ = ["IntervalFunctions", "structured_jacobian"]


class IntervalFunctions:
    """The per-interval Functions of a problem.

    Attributes
    ----------
    phi_core, phi_jac_core : ``(x, U, th, pb, sc) -> out`` / ``-> (out, J)``, compiled
    phi, phi_jac : the same with this problem's ``pb`` and ``sc`` bound: ``(x, U, th)``
    phi_symbolic : ``phi`` as an expression graph (for the exact-Hessian NLP)
    n_out : nx + 2 L (end state, then LS, TS of every step interleaved)
    """

    def __init__(self, model, par, L: int, sensitivities: str = "structured", compile: bool = True,
                 jacobian: bool = True):
        if sensitivities not in ("structured", "ad"):
            raise InputError(f"fit: sensitivities must be 'structured' or 'ad', got {sensitivities!r}")
        self.model, self.par, self.L = model, par, int(L)
        self.n_out = model.nx + 2 * self.L
        self._compile, self._phi_sens = compile, None
        phi = self.symbolic()
        self.phi_symbolic = self.bind(phi, "ms_phi_sym")
        self._phi_fn, self._phi_core, self._phi = phi, None, None  # compiled on first use
        self._jacobian, self._sensitivities = jacobian, sensitivities
        self._phi_jac_core = self._phi_jac = None
        self._jac_fn = self._sens_fn = None  # (Function, cache key), built before compiling

    def _jac_function(self):
        """(Function, cache key) of the multiple-shooting sensitivities (built once)."""
        if self._jac_fn is None:
            model, par = self.model, self.par
            if self._sensitivities == "ad":
                phi = self.symbolic()
                x, U, th, pb, sc = (ca.MX.sym(n, *phi.size_in(i)) for i, n in enumerate(("x", "U", "th", "pb", "sc")))
                out = phi(x, U, th, pb, sc)
                jac = ca.Function("ms_phi_jac", [x, U, th, pb, sc],
                                  [out, ca.densify(ca.jacobian(out, ca.vertcat(x, th)))])
            else:
                jac = structured_jacobian(model, par, self.L)
            # everything the Function is built from (base values and scales are its inputs)
            block = SENS_BLOCK if self._sensitivities == "structured" else None
            key = repr(("ms_phi_jac", self._sensitivities, block, self.L, par.key(), dataclasses.astuple(model.spec)))
            self._jac_fn = (jac, key)
        return self._jac_fn

    def _sens_function(self):
        """(Function, cache key) of the single-shooting (θ̃-only) sensitivities (built once)."""
        if self._sens_fn is None:
            f = structured_jacobian(self.model, self.par, self.L, state_columns=False)
            key = repr(("ss_phi_sens", SENS_BLOCK, self.L, self.par.key(), dataclasses.astuple(self.model.spec)))
            self._sens_fn = (f, key)
        return self._sens_fn

    @property
    def phi_core(self) -> ca.Function:
        """``(x, U, th, pb, sc) -> out``: one interval's outputs, compiled on first use."""
        if self._phi_core is None:
            self._phi_core = compiled(self._phi_fn) if self._compile else self._phi_fn
        return self._phi_core

    @property
    def phi(self) -> ca.Function:
        """``phi_core`` with this problem's base values and scales bound: ``(x, U, th)``."""
        if self._phi is None:
            self._phi = self.bind(self.phi_core, "ms_phi_bound")
        return self._phi

    def prefetch(self):
        """Start compiling the sensitivity Functions a fit will ask for (``phi_jac`` for the NLP,
        ``phi_sens`` for the convergence test) in the background, the NLP's first: on a cold
        cache the multiple-shooting sensitivities (the longest build) compile while the interval
        Function ``phi_core`` is compiled and used, and ``phi_sens``, needed only at the end,
        starts after ``phi_core`` so that the first two do not share the cores with it. A first
        use waits for its own build only."""
        if not self._compile:
            return
        if self._jacobian and self._phi_jac_core is None:
            jac, key = self._jac_function()
            prefetch(jac, key=key)
        self.phi_core  # noqa: B018 — compiled now, beside the sensitivities' build
        if self._phi_sens is None:
            f, key = self._sens_function()
            prefetch(f, key=key)

    @property
    def phi_jac_core(self):
        """``(x, U, th, pb, sc) -> (out, J)`` with J w.r.t. (x, θ̃): the multiple-shooting
        sensitivities, compiled on first use (single shooting and the score tests never need
        them: ``phi_sens``)."""
        if self._phi_jac_core is None and self._jacobian:
            jac, key = self._jac_function()
            self._phi_jac_core = compiled(jac, key=key) if self._compile else jac
            self._jac_fn = None
        return self._phi_jac_core

    @property
    def phi_jac(self):
        """``phi_jac_core`` with this problem's base values and scales bound: ``(x, U, th)``."""
        if self._phi_jac is None and self.phi_jac_core is not None:
            self._phi_jac = self.bind(self.phi_jac_core, "ms_phi_jac_bound")
        return self._phi_jac

    @property
    def phi_sens(self) -> ca.Function:
        """(x, S0, U, th) -> (out, J): the interval's outputs and their sensitivities to θ̃ only,
        from the initial sensitivity S0 (single shooting: chained along a trial from S0 = 0),
        compiled on first use."""
        if self._phi_sens is None:
            f, key = self._sens_function()
            core = compiled(f, key=key) if self._compile else f
            self._sens_fn = None
            x = ca.MX.sym("x", self.model.nx)
            S0 = ca.MX.sym("S0", self.model.nx, self.par.n)
            U = ca.MX.sym("U", len(INPUTS), self.L)
            th = ca.MX.sym("th", self.par.n)
            self._phi_sens = ca.Function("ss_phi_sens_bound", [x, S0, U, th],
                                         list(core(x, S0, U, th, ca.DM(self.par.p_base), ca.DM(self.par.scale))))
        return self._phi_sens

    def symbolic(self) -> ca.Function:
        m, L = self.model, self.L
        x = ca.MX.sym("x", m.nx)
        U = ca.MX.sym("U", len(INPUTS), L)
        th = ca.MX.sym("th", self.par.n)
        pb, sc = ca.MX.sym("pb", m.np), ca.MX.sym("sc", self.par.n)
        pfull = self.par.full(th, pb, sc)
        X, Y = m.step.mapaccum("interval_acc", L)(x, U, pfull, m.weights(pfull))
        return ca.Function("ms_phi", [x, U, th, pb, sc], [ca.vertcat(X[:, -1], ca.vec(Y))])

    def bind(self, core, name) -> ca.Function:
        """``core(x, U, th, pb, sc)`` with this problem's base values and scales bound."""
        x = ca.MX.sym("x", self.model.nx)
        U = ca.MX.sym("U", len(INPUTS), self.L)
        th = ca.MX.sym("th", self.par.n)
        outs = core(x, U, th, ca.DM(self.par.p_base), ca.DM(self.par.scale))
        outs = outs if isinstance(outs, (list, tuple)) else [outs]
        return ca.Function(name, [x, U, th], list(outs))


def structured_jacobian(model, par, L: int, state_columns: bool = True) -> ca.Function:
    """Interval outputs and their exact Jacobian w.r.t. (start state, θ̃) by forward
    sensitivities that exploit the model's structure: the delay lines only shift, and
    they reach the core only through the delayed torques it reads (weighted sums of a
    line each), so S_next = [G_xc S_c + G_T dT + G_θ ; command rows ; shifted line rows]
    with dT = wᵀ S_line + lineᵀ ∂w/∂θ̃. Same numbers as AD of the whole interval
    (``sensitivities="ad"``; the tests compare them), a third of the work.

    The columns of S propagate independently given the core's Jacobians, so one step is
    the core's Jacobian (a small SX function) and then a loop over blocks of
    :data:`SENS_BLOCK` columns, each unrolled with the sparsity of G_xc and G_T: the
    generated C is a third of the fully unrolled step's and compiles in 1.5 s instead of
    ≈ 11 s, for 12 % more run time (measured, docs/model.md "Compiled code").

    ``state_columns=False``: the sensitivities to θ̃ only, propagated from an initial
    sensitivity ``S0`` (an input: nx × nθ, zero at a trial's start) — single shooting needs
    nθ columns where multiple shooting needs nx + nθ. Signature then (x, S0, U, th, pb, sc)
    -> (out, J) with J's rows x_end, then the outputs of every step.
    """
    m, nth = model, par.n
    nx, nw = m.nx, m.nw
    ncx = nx if state_columns else 0  # the state columns of S
    ncol = ncx + nth
    sens_step = _sensitivity_step(m, par, ncx)
    # two levels so that the per-step history of the accumulator stays small
    B = max(b for b in range(1, 65) if L % b == 0)
    accm = ca.MX.sym("acc", sens_step.size1_in(0))
    Ub = ca.MX.sym("Ub", len(INPUTS), B)
    thm, wm, dwm = ca.MX.sym("th", nth), ca.MX.sym("w", nw), ca.MX.sym("dw", nw, ncol)
    pbm, scm = ca.MX.sym("pb", m.np), ca.MX.sym("sc", nth)
    A, Yb = sens_step.mapaccum("ms_sens_block_acc", B)(accm, Ub, thm, wm, dwm, pbm, scm)
    block = ca.Function("ms_sens_block", [accm, Ub, thm, wm, dwm, pbm, scm], [A[:, -1], Yb])
    x = ca.MX.sym("x", nx)
    U = ca.MX.sym("U", len(INPUTS), L)
    th = ca.MX.sym("th", nth)
    pb, sc = ca.MX.sym("pb", m.np), ca.MX.sym("sc", nth)
    pfull = par.full(th, pb, sc)
    w = m.weights(pfull)
    dw = ca.densify(ca.jacobian(w, th))
    if state_columns:  # the state columns' ∂w/∂θ̃ are zero
        S0 = None
        dw = ca.horzcat(ca.MX.zeros(nw, ncx), dw)
        acc0 = ca.vertcat(x, ca.vec(ca.horzcat(ca.MX.eye(nx), ca.MX.zeros(nx, nth))))
    else:
        S0 = ca.MX.sym("S0", nx, nth)
        acc0 = ca.vertcat(x, ca.vec(S0))
    Aend, Yall = block.mapaccum("ms_sens_acc", L // B)(acc0, U, th, w, dw, pb, sc)
    a_end = Aend[:, -1]
    x_end = a_end[:nx]
    S_end = ca.reshape(a_end[nx:], nx, ncol)
    out = ca.vertcat(x_end, ca.vec(Yall[0:2, :]))
    # Jacobian rows: x_end, then for each step l the two outputs (LS, TS)
    J = ca.vertcat(S_end, _stack_blocks(Yall[2:, :], L, ncol))
    if state_columns:
        return ca.Function("ms_phi_jac", [x, U, th, pb, sc], [out, J])
    return ca.Function("ss_phi_sens", [x, S0, U, th, pb, sc], [out, J])


SENS_BLOCK = 3
"""Columns of the sensitivity propagated by one unrolled call. Measured (subject 1, 22 fitted,
L = 100, gcc -O1, median of 200 calls, one run): the fully unrolled step 3.46 ms per interval and
1.8 MB of C (≈ 11 s to compile idle); blocks of 3: 3.86 ms, 0.56 MB, 1.5 s; of 6: 3.77 ms, 2.5 s;
of 10: 4.84 ms (register pressure); 1 column per call is 1.4× slower (an earlier, loaded run)."""


def _sensitivity_step(m, par, ncx) -> ca.Function:
    """(acc = [x; vec S], u, th, w, dw, pb, sc) -> (acc_next, [y; vec S[0:2, :]]): one model
    step and its sensitivities (nx × (ncx + nθ); ``dw`` = ∂w/∂θ̃ with ncx zero columns first)."""
    nth = par.n
    nx, nc_core, D, nw = m.nx, m.n_core, m.D, m.nw
    ncol = ncx + nth
    rows = {"h": slice(nc_core, nc_core + D), "a": slice(nc_core + D, nx)}
    # the core and its Jacobians w.r.t. its state, the delayed torques and θ̃ (SX, small)
    xcs, Ts = ca.SX.sym("xc", nc_core), ca.SX.sym("T", len(m.reads))
    us, ths = ca.SX.sym("u", len(INPUTS)), ca.SX.sym("th", nth)
    pbs, scs = ca.SX.sym("pb", m.np), ca.SX.sym("sc", nth)
    c_out = m.core(xcs, Ts, us, par.full(ths, pbs, scs))
    oc = ca.vertcat(c_out[0], c_out[2], c_out[3])
    G = ca.Function("ms_core_jac", [xcs, Ts, us, ths, pbs, scs],
                    [*c_out, ca.jacobian(oc, xcs), ca.jacobian(oc, Ts), ca.jacobian(oc, ths)])

    def columns(k):
        """k columns of S one step on, unrolled with the sparsity of G_xc and G_T."""
        Sc, dwc = ca.SX.sym("S", nx, k), ca.SX.sym("dw", nw, k)
        gth = ca.SX.sym("G_th", nc_core + 2, k)
        Gx, GT = ca.SX.sym("G_x", G.sparsity_out(4)), ca.SX.sym("G_T", G.sparsity_out(5))
        wv, xv = ca.SX.sym("w", nw), ca.SX.sym("x", nx)
        dT = ca.vertcat(*[ca.mtimes(wv[i * D:(i + 1) * D].T, Sc[rows[ln], :])
                          + ca.mtimes(xv[rows[ln]].T, dwc[i * D:(i + 1) * D, :]) for i, (ln, _) in enumerate(m.reads)])
        dout = ca.mtimes(Gx, Sc[:nc_core, :]) + ca.mtimes(GT, dT) + gth
        Sn = ca.vertcat(dout[:nc_core, :], dout[nc_core, :], Sc[nc_core:nc_core + D - 1, :],
                        dout[nc_core + 1, :], Sc[nc_core + D:nx - 1, :])
        return ca.Function(f"ms_sens_columns{k}", [Sc, dwc, gth, Gx, GT, wv, xv], [Sn])

    acc = ca.MX.sym("acc", nx + nx * ncol)
    u, th = ca.MX.sym("u", len(INPUTS)), ca.MX.sym("th", nth)
    w, dw = ca.MX.sym("w", nw), ca.MX.sym("dw", nw, ncol)
    pb, sc = ca.MX.sym("pb", m.np), ca.MX.sym("sc", nth)
    xs, S = acc[:nx], ca.reshape(acc[nx:], nx, ncol)
    T = ca.vertcat(*[ca.dot(w[i * D:(i + 1) * D], xs[rows[ln]]) for i, (ln, _) in enumerate(m.reads)])
    xcn, y, uh, ua, Gx, GT, Gth = G(xs[:nc_core], T, u, th, pb, sc)
    if ncx:
        Gth = ca.horzcat(ca.MX.zeros(nc_core + 2, ncx), Gth)
    k = min(SENS_BLOCK, ncol)
    nb, rem = divmod(ncol, k)
    # the columns in nb blocks of k (a loop in the generated code), then the rest; whole
    # matrices when k divides ncol (a slice, even a whole one, is a copy in the generated code)
    blocks = columns(k).map("ms_sens_blocks", "serial", nb, [3, 4, 5, 6], [])
    if rem:
        head = [M[:, :nb * k] for M in (S, dw, Gth)]
        tail = [M[:, nb * k:] for M in (S, dw, Gth)]
        Sn = ca.horzcat(blocks(*head, Gx, GT, w, xs), columns(rem)(*tail, Gx, GT, w, xs))
    else:
        Sn = blocks(S, dw, Gth, Gx, GT, w, xs)
    bh, ba = xs[rows["h"]], xs[rows["a"]]
    xn = ca.vertcat(xcn, uh, bh[:-1], ua, ba[:-1])
    # y = [LS, TS] is the first two states: its sensitivity is the first two rows of S
    return ca.Function("ms_sens_step", [acc, u, th, w, dw, pb, sc],
                       [ca.vertcat(xn, ca.vec(Sn)), ca.vertcat(y, ca.vec(S[0:2, :]))])


def _stack_blocks(SY, L, ncol):
    """Column l of ``SY`` (2·ncol x L) is vec of the 2 x ncol output Jacobian of step l;
    return them stacked as rows 2l + s of a (2L x ncol) matrix. By strided slices and
    transposes, not one gather: a gather's index list (2·ncol·L entries) was most of the
    generated C (4.4 of 4.8 MB) and a second of gcc on a cold cache."""
    rows = [ca.reshape(SY[s::2, :].T, 1, L * ncol) for s in (0, 1)]  # (s, l + L c)
    return ca.reshape(ca.vertcat(*rows), 2 * L, ncol)  # s + 2l + 2L c
