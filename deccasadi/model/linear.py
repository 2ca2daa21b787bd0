"""The quasi-linear closed loop: frequency responses with describing-function gains.

Around upright and at rest the DEC loop is linear except for its dead zones. Replacing
each dead zone dz(x, T) by a gain κ·x (its describing function for the signal that passes
it) gives a linear, time-invariant discrete-time system — the same step Function as the
simulator (``dec.build_model(spec, gains=...)``), linearised by CasADi at zero. Its
frequency response at z = e^{iω dt} follows in closed form once the delay lines are
eliminated: a read of a delay line is T_i = W_i(z)·u_cmd with W_i(z) = Σ_j w_ij z^{−j}
(Keys' weights of that read), so per frequency only the core's n_core states remain:

    (zI − A_x − A_T M G_x) x_c = (A_u + A_T M G_u) U,    M = (I − W G_T)⁻¹ W,
    y = C_x x_c + C_T T + C_u U,                            T = M (G_x x_c + G_u U).

Used where the stimulus makes the describing functions exact or nearly so: a PRTS tilt has
one velocity magnitude v, so the foot-space tilt dead zone acts on g·FS_dot = ±g·v and
κ_fs = dz(g v)/(g v) exactly (ANCHORS.md: "a velocity dead zone of width T acts as an
exact gain 1 − T/v"); the other dead zones' gains come from a time-domain simulation by
statistical linearisation, κ = Σ x·dz(x) / Σ x² over the signal x that reaches them
(:func:`statistical_gains`). The Freiburg FRF fits use this model to search (milliseconds
per evaluation with exact derivatives) and the time-domain simulation with the lab's
estimator to report (``experiments/freiburg.py``; docs/model.md, "Freiburg: the
quasi-linear search model").
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from .blocks import dead_zone_smooth, smoothing_width
from .dec import INPUTS, ModelSpec, build_model
from .dec.context import DZ_INPUT
from .parameters import REGISTRY

__all__ = ["LinearizedLoop", "THRESHOLDS", "prts_gain", "statistical_gains"]

#: the dead zones of the model, in the order of the gain vector
THRESHOLDS = tuple(DZ_INPUT)


def prts_gain(g, T, v, spec: ModelSpec, name: str = "t_fs"):
    """Describing gain of the dead zone ``name`` (threshold T) for the input g·x with |x| = v
    constant (a PRTS velocity): dz(g v)/(g v), smooth or sharp as the model (numpy or CasADi)."""
    x = g * v
    if spec.smooth:
        floor = REGISTRY[name].smooth_floor
        return dead_zone_smooth(x, T, smoothing_width(T, floor, spec.kappa)) / x
    lib = ca if isinstance(x, (ca.SX, ca.MX)) else np
    return lib.fmax(x - T, 0) / x if lib is ca else np.maximum(x - T, 0.0) / x


def statistical_gains(sim_result, params, spec: ModelSpec, window=None) -> dict:
    """κ = Σ x·dz(x)/Σ x² of every dead zone over a simulated trial (``signals=True`` or the
    names of :data:`DZ_INPUT` recorded), optionally over the samples ``window`` (a slice);
    a dead zone whose input is zero gets κ = 1 (it passes nothing either way)."""
    from .blocks import dead_zone_sharp

    out = {}
    for name, sig in DZ_INPUT.items():
        x = np.asarray(sim_result.signals[sig], float)
        if window is not None:
            x = x[window]
        T = float(params[name])
        if spec.smooth:
            d = dead_zone_smooth(x, T, smoothing_width(T, REGISTRY[name].smooth_floor, spec.kappa))
        else:
            d = dead_zone_sharp(x, T)
        den = float(x @ x)
        out[name] = float(x @ d / den) if den > 0 else 1.0
    return out


class LinearizedLoop:
    """The describing-function linearisation of a model and its frequency responses.

    Parameters
    ----------
    spec : the :class:`~deccasadi.model.dec.ModelSpec` (effects, vision, step, scheme)
    wrt : names of parameters for which :meth:`frf` also returns derivatives
    """

    def __init__(self, spec: ModelSpec, wrt=()):
        self.spec = spec
        self.model = m = build_model(spec)
        core = build_model(spec, gains=THRESHOLDS)
        self.wrt = tuple(wrt)
        n, nT, nu = m.n_core, len(m.reads), len(INPUTS)
        xc, T, u = ca.SX.sym("xc", n), ca.SX.sym("T", nT), ca.SX.sym("u", nu)
        p, g = ca.SX.sym("p", m.np), ca.SX.sym("g", len(THRESHOLDS))
        xn, y, uh, ua = core(xc, T, u, p, g)
        out = ca.vertcat(xn, y, uh, ua)
        J = ca.jacobian(out, ca.vertcat(xc, T, u))
        J0 = ca.substitute(J, ca.vertcat(xc, T, u), ca.DM.zeros(n + nT + nu))
        w = m.weights(p)
        idx = [m.param_names.index(k) for k in self.wrt]
        outs = [ca.densify(J0), w]
        if idx:
            psel = ca.vertcat(*[p[i] for i in idx])
            # derivatives w.r.t. the selected entries of p (the others held) and w.r.t. the gains
            outs += [ca.densify(ca.jacobian(ca.vec(J0), psel)), ca.densify(ca.jacobian(w, psel)),
                     ca.densify(ca.jacobian(ca.vec(J0), g))]
        self._lin = ca.Function("lin", [p, g], outs)
        self.n, self.nT = n, nT
        self._idx = idx

    def matrices(self, p, gains):
        """(J0, w[, dJ0, dw]) at the parameter vector ``p`` and gains (mapping or vector)."""
        g = np.array([gains[k] for k in THRESHOLDS], float) if isinstance(gains, dict) else np.asarray(gains, float)
        return [np.asarray(v) for v in self._lin(p, g)]

    def frf(self, p, gains, freqs, U, out=None, derivatives=False, dgains=None):
        """Frequency response of the outputs ``out`` (rows of a (k, 2) matrix on [LS, TS];
        default LS and TS) to the input direction ``U`` (callable z -> (n_inputs,) complex, or
        a fixed vector) at ``freqs`` (Hz). Returns H (len(freqs), k) complex and, with
        ``derivatives``, dH (len(freqs), k, len(wrt)) with respect to the ``wrt`` parameters;
        ``dgains`` (len(THRESHOLDS), len(wrt)) carries gains that depend on them (κ_fs)."""
        m, n, nT = self.model, self.n, self.nT
        res = self.matrices(p, gains)
        J0, w = res[0], res[1].ravel()
        nu = len(INPUTS)
        Ax, AT, Au = J0[:n, :n], J0[:n, n:n + nT], J0[:n, n + nT:]
        Cx, CT, Cu = J0[n:n + 2, :n], J0[n:n + 2, n:n + nT], J0[n:n + 2, n + nT:]
        Gx, GT, Gu = J0[n + 2:, :n], J0[n + 2:, n:n + nT], J0[n + 2:, n + nT:]
        D = m.D
        lines = [0 if ln == "h" else 1 for ln, _ in m.reads]
        Mo = np.eye(2) if out is None else np.asarray(out, float)
        freqs = np.asarray(freqs, float)
        zs = np.exp(2j * np.pi * freqs * self.spec.dt)
        jpow = np.arange(1, D + 1)
        H = np.zeros((len(freqs), Mo.shape[0]), complex)
        npar = len(self._idx)
        dH = np.zeros((len(freqs), Mo.shape[0], npar), complex) if derivatives else None
        if derivatives:
            dJ = res[2].reshape(J0.shape[0], J0.shape[1], npar, order="F")
            if dgains is not None:
                dJg = res[4].reshape(J0.shape[0], J0.shape[1], len(THRESHOLDS), order="F")
                dJ = dJ + np.einsum("abg,gq->abq", dJg, np.asarray(dgains, float))
            dwp = res[3]
            dAx, dAT, dAu = dJ[:n, :n], dJ[:n, n:n + nT], dJ[:n, n + nT:]
            dCx, dCT, dCu = dJ[n:n + 2, :n], dJ[n:n + 2, n:n + nT], dJ[n:n + 2, n + nT:]
            dGx, dGT, dGu = dJ[n + 2:, :n], dJ[n + 2:, n:n + nT], dJ[n + 2:, n + nT:]
        I_n, I_T = np.eye(n), np.eye(nT)
        for k, z in enumerate(zs):
            zj = z ** (-jpow)
            Wsel = np.zeros((nT, 2), complex)
            for i in range(nT):
                Wsel[i, lines[i]] = w[i * D:(i + 1) * D] @ zj
            Uz = np.asarray(U(z) if callable(U) else U, complex).reshape(nu)
            P = I_T - Wsel @ GT
            M = np.linalg.solve(P, Wsel)
            K = z * I_n - Ax - AT @ M @ Gx
            R = Au @ Uz + AT @ (M @ (Gu @ Uz))
            xc = np.linalg.solve(K, R)
            GxU = Gx @ xc + Gu @ Uz
            T = M @ GxU
            y = Cx @ xc + CT @ T + Cu @ Uz
            H[k] = Mo @ y
            if derivatives:  # forward derivatives of every step above, all parameters at once
                dW = np.zeros((nT, 2, npar), complex)
                for i in range(nT):
                    dW[i, lines[i], :] = zj @ dwp[i * D:(i + 1) * D, :]
                dP = -(np.einsum("ijq,jk->ikq", dW, GT) + np.einsum("ij,jkq->ikq", Wsel, dGT))
                dM = np.linalg.solve(P, (dW - np.einsum("ijq,jk->ikq", dP, M)).reshape(nT, -1)).reshape(nT, 2, npar)
                MGx, MGuU = M @ Gx, M @ (Gu @ Uz)
                dK = -(dAx + np.einsum("ijq,jk->ikq", dAT, MGx) + np.einsum("ij,jkq,kl->ilq", AT, dM, Gx)
                       + np.einsum("ij,jkq->ikq", AT @ M, dGx))
                dR = (np.einsum("ijq,j->iq", dAu, Uz) + np.einsum("ijq,j->iq", dAT, MGuU)
                      + AT @ np.einsum("ijq,j->iq", dM, Gu @ Uz) + (AT @ M) @ np.einsum("ijq,j->iq", dGu, Uz))
                dxc = np.linalg.solve(K, dR - np.einsum("ijq,j->iq", dK, xc))
                dT = (np.einsum("ijq,j->iq", dM, GxU)
                      + M @ (np.einsum("ijq,j->iq", dGx, xc) + Gx @ dxc + np.einsum("ijq,j->iq", dGu, Uz)))
                dy = (np.einsum("ijq,j->iq", dCx, xc) + Cx @ dxc + np.einsum("ijq,j->iq", dCT, T) + CT @ dT
                      + np.einsum("ijq,j->iq", dCu, Uz))
                dH[k] = Mo @ dy
        return (H, dH) if derivatives else H
