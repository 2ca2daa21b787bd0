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
(:func:`statistical_gains`). The cubic ankle stiffness, where it is on, gets the same
treatment: k3·φ³ → k3·κ·φ with κ = Σφ⁴/Σφ² of the recorded ankle angle (:func:`cubic_gain`;
``DESCRIBED`` lists the gain vector's entries). The Freiburg FRF fits use this model to search (milliseconds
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

__all__ = ["LinearizedLoop", "THRESHOLDS", "DESCRIBED", "DESCRIBED_BY", "SMALL_SIGNAL", "cubic_gain", "PRE_GAIN", "prts_gain", "recorded_gain", "statistical_gains"]

#: the dead zones of the model, first in the order of the gain vector
THRESHOLDS = tuple(DZ_INPUT)
#: the other static nonlinearities a describing gain replaces, with their small-signal gain (the
#: upright linearisation's, used where no gain is given): the cubic ankle stiffness
#: (``ankle_stiffness_cubic``) k3·φ³ → k3·κ·φ, κ = Σ φ⁴ / Σ φ² over the ankle angle φ
SMALL_SIGNAL = {"cubic_a": 0.0}
#: the effect each of them belongs to
DESCRIBED_BY = {"cubic_a": "ankle_stiffness_cubic"}
#: the gain vector's entries: the dead zones, then the other nonlinearities
DESCRIBED = THRESHOLDS + tuple(SMALL_SIGNAL)


def prts_gain(g, T, v, spec: ModelSpec, name: str = "t_fs"):
    """Describing gain of the dead zone ``name`` (threshold T) for the input g·x with |x| = v
    constant (a PRTS velocity): dz(g v)/(g v), smooth or sharp as the model (numpy or CasADi)."""
    x = g * v
    if spec.smooth:
        floor = REGISTRY[name].smooth_floor
        return dead_zone_smooth(x, T, smoothing_width(T, floor, spec.kappa)) / x
    lib = ca if isinstance(x, (ca.SX, ca.MX)) else np
    return lib.fmax(x - T, 0) / x if lib is ca else np.maximum(x - T, 0.0) / x


#: the gain that multiplies each dead zone's input (None: the fusion thresholds act on the
#: visual-scene estimate directly)
PRE_GAIN = {"t_f1": None, "t_f2": None, "t_ih": "g_ih", "t_gh": "g_gh", "t_eh": "g_eh", "t_ls": "g_ls",
            "t_ga": "g_ga", "t_ea": "g_ea", "t_fs": "g_fs"}


def recorded_gain(s, g, T, spec: ModelSpec, name: str):
    """Describing gain of dead zone ``name`` for the input x = g·s over recorded samples s:
    κ = Σ x·dz(x)/Σ x², and its derivatives (dκ/dg, dκ/dT). Exact for the signal shape s
    (for a PRTS velocity s = ±v it is :func:`prts_gain`); ``s`` may be (trials, samples),
    giving one κ per trial."""
    s = np.atleast_2d(np.asarray(s, float))
    x = g * s
    xx = np.sum(x * x, axis=1)
    if spec.smooth:
        fl, kap = REGISTRY[name].smooth_floor, spec.kappa
        w = kap * T + fl
        a = np.sqrt((x - T) ** 2 + w ** 2)
        b = np.sqrt((x + T) ** 2 + w ** 2)
        d = x + 0.5 * (a - b)
        dd_dx = 1 + 0.5 * ((x - T) / a - (x + T) / b)
        dd_dT = 0.5 * ((-(x - T) + w * kap) / a - ((x + T) + w * kap) / b)
    else:
        d = np.maximum(x - T, 0) + np.minimum(x + T, 0)
        dd_dx = (np.abs(x) > T).astype(float)
        dd_dT = -np.sign(x) * (np.abs(x) > T)
    xd = np.sum(x * d, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.where(xx > 0, xd / xx, 1.0)
        dxd_dg = np.sum(s * d + x * dd_dx * s, axis=1)
        dk_dg = np.where(xx > 0, (dxd_dg * xx - xd * 2 * np.sum(x * s, axis=1)) / xx ** 2, 0.0)
        dk_dT = np.where(xx > 0, np.sum(x * dd_dT, axis=1) / xx, 0.0)
    return k, dk_dg, dk_dT


def cubic_gain(phi) -> np.ndarray:
    """Describing gain of φ³ for the recorded signal φ: κ = Σ φ⁴ / Σ φ² (the gain minimising
    Σ (φ³ − κ φ)², statistical linearisation); ``phi`` may be (trials, samples), one κ per
    trial; 0 for a zero signal (the small-signal gain)."""
    phi = np.atleast_2d(np.asarray(phi, float))
    num, den = np.sum(phi ** 4, axis=1), np.sum(phi ** 2, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / den, 0.0)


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


def _not_integrators(A) -> np.ndarray:
    """Rows of the step matrix that are not a pure integrator of an input (x⁺ = x + input)."""
    return ~np.all(np.abs(A - np.eye(A.shape[0])) < 1e-14, axis=1)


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
        core = build_model(spec, gains=DESCRIBED)
        self.wrt = tuple(wrt)
        n, nT, nu = m.n_core, len(m.reads), len(INPUTS)
        xc, T, u = ca.SX.sym("xc", n), ca.SX.sym("T", nT), ca.SX.sym("u", nu)
        p, g = ca.SX.sym("p", m.np), ca.SX.sym("g", len(DESCRIBED))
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
        from ..sim.compile import BufferedFunction

        self._lin_buf = BufferedFunction(self._lin, {})  # numpy in and out without DM conversion
        self.n, self.nT = n, nT
        self._idx = idx
        self._mkey = None

    def matrices(self, p, gains, derivatives=True):
        """(J0, w[, dJ0, dw, dJ0/dgains]) at the parameter vector ``p`` and gains (mapping or vector)."""
        if isinstance(gains, dict):  # every dead zone's gain; the other nonlinearities' default to small signals
            g = np.array([gains[k] for k in THRESHOLDS] + [gains.get(k, v) for k, v in SMALL_SIGNAL.items()], float)
        else:
            g = np.asarray(gains, float)
        key = (np.asarray(p, float).tobytes(), g.tobytes())
        if key != self._mkey:
            self._mval = [np.array(v) for v in self._lin_buf({0: np.asarray(p, float), 1: g})]
            self._mkey = key
        return self._mval

    def _assemble(self, J0, w):
        """The full step matrix from the core's Jacobian blocks and the delay weights (bilinear)."""
        m, n, nT, D = self.model, self.n, self.nT, self.model.D
        Ax, AT = J0[:n, :n], J0[:n, n:n + nT]
        Gx, GT = J0[n + 2:, :n], J0[n + 2:, n:n + nT]
        N = n + 2 * D
        Wm = np.zeros((nT, N))  # T = Wm x
        for i, (ln, _) in enumerate(m.reads):
            c0 = n + (0 if ln == "h" else D)
            Wm[i, c0:c0 + D] = w[i * D:(i + 1) * D]
        A = np.zeros((N, N))
        A[:n, :n] = Ax
        A[:n] += AT @ Wm
        G = np.zeros((2, N))
        G[:, :n] = Gx
        G += GT @ Wm
        for k, c0 in ((0, n), (1, n + D)):
            A[c0] = G[k]
        return A

    def step_matrix(self, p, gains, J0=None, w=None) -> np.ndarray:
        """The full linearised step x⁺ = A x (core states and both delay lines)."""
        if J0 is None:
            J0, w = self.matrices(p, gains)[:2]
        A = self._assemble(J0, np.asarray(w).ravel())
        D, n = self.model.D, self.n
        for c0 in (n, n + D):  # the delay lines shift
            A[c0 + 1:c0 + D, c0:c0 + D - 1] = np.eye(D - 1)
        return A

    def stability(self, p, gains, rho_max: float = 0.9995, derivatives=False, dgains=None):
        """(excess, d excess/dp, ρ): the loop's instability as a number that is zero when stable.

        ``excess`` = Σ max(0, |λ| − ``rho_max``) over the eigenvalues λ of the linearised step,
        leaving out pure integrators of an input (x⁺ = x + input: the foot-space estimate) and
        eigenvalues at exactly 1 (a continuum of equilibria: a constant offset of the
        integrated leg-space estimate compensated by the posture); ``rho_max`` = 0.9995 at
        10 ms is a decay rate of 0.05 s⁻¹, slower than any mode the data can show and faster
        than the 0.01 Hz low-passes' own modes (0.9994). Its derivative w.r.t. the ``wrt``
        parameters is the first-order eigenvalue perturbation Re(λ̄/|λ| · uᴴ dA v / uᴴ v).
        ρ is the largest such |λ|."""
        res = self.matrices(p, gains, derivatives)
        J0, w = res[0], res[1].ravel()
        A = self.step_matrix(p, gains, J0, w)
        keep = _not_integrators(A)
        Ak = A[np.ix_(keep, keep)]
        lam = np.linalg.eigvals(Ak)
        live = np.abs(lam - 1.0) > 1e-7
        mag = np.abs(lam)
        rho = float(np.max(np.where(live, mag, 0.0)))
        active = np.flatnonzero(live & (mag > rho_max))
        excess = float(np.sum(mag[active] - rho_max))
        if not derivatives:
            return excess, None, rho
        npar = len(self._idx)
        dex = np.zeros(npar)
        if len(active) == 0:
            return excess, dex, rho
        lam, V = np.linalg.eig(Ak)  # the same eigenvalues, now with their vectors
        mag = np.abs(lam)
        active = np.flatnonzero((np.abs(lam - 1.0) > 1e-7) & (mag > rho_max))
        lamT, Ul = np.linalg.eig(Ak.T)
        dJ = res[2].reshape(J0.shape[0], J0.shape[1], npar, order="F")
        if dgains is not None:
            dJg = res[4].reshape(J0.shape[0], J0.shape[1], len(DESCRIBED), order="F")
            dJ = dJ + np.einsum("abg,gq->abq", dJg, np.asarray(dgains, float))
        dw = res[3]
        A0 = self._assemble(J0, np.zeros_like(w))
        # the assembly is linear in J0 plus a bilinear J0·w term:
        # dA = assemble(dJ0, w) + assemble(J0, dw) − assemble(J0, 0)
        dAs = [(self._assemble(dJ[:, :, q], w) + self._assemble(J0, dw[:, q]) - A0)[np.ix_(keep, keep)]
               for q in range(npar)]
        for i in active:
            j = int(np.argmin(np.abs(lamT - lam[i])))
            u, v = Ul[:, j], V[:, i]
            phase = np.conj(lam[i]) / abs(lam[i]) / (u @ v)
            for q in range(npar):
                dex[q] += float(np.real(phase * (u @ dAs[q] @ v)))
        return excess, dex, rho

    def live_eigenvalues(self, p, gains) -> np.ndarray:
        """The linearised step's eigenvalues without what :meth:`stability` leaves out (pure
        integrators of an input, eigenvalues at exactly 1)."""
        A = self.step_matrix(p, gains)
        keep = _not_integrators(A)
        lam = np.linalg.eigvals(A[np.ix_(keep, keep)])
        return lam[np.abs(lam - 1.0) > 1e-7]

    def spectral_radius(self, p, gains) -> float:
        """Largest |eigenvalue| of the linearised step (pure input integrators and the continuum
        of equilibria left out): below 1 iff the quasi-linear loop is stable."""
        return self.stability(p, gains)[2]

    def frf(self, p, gains, freqs, U, out=None, derivatives=False, dgains=None):
        """Frequency response of the outputs ``out`` (rows of a (k, 2) matrix on [LS, TS];
        default LS and TS) to the input direction ``U`` (callable z -> (n_inputs,) complex, or
        a fixed vector) at ``freqs`` (Hz). Returns H (len(freqs), k) complex and, with
        ``derivatives``, dH (len(freqs), k, len(wrt)) with respect to the ``wrt`` parameters;
        ``dgains`` (len(DESCRIBED), len(wrt)) carries gains that depend on them (κ_fs)."""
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
                dJg = res[4].reshape(J0.shape[0], J0.shape[1], len(DESCRIBED), order="F")
                dJ = dJ + np.einsum("abg,gq->abq", dJg, np.asarray(dgains, float))
            dwp = res[3]
        # all frequencies at once: leading axis f
        I_n, I_T = np.eye(n), np.eye(nT)
        nf = len(zs)
        Zj = zs[:, None] ** (-jpow[None, :])  # (f, D)
        Wsel = np.zeros((nf, nT, 2), complex)
        for i in range(nT):
            Wsel[:, i, lines[i]] = Zj @ w[i * D:(i + 1) * D]
        Uz = np.array([np.asarray(U(z) if callable(U) else U, complex).reshape(nu) for z in zs])  # (f, nu)
        P = I_T[None] - Wsel @ GT  # (f, nT, nT)
        M = np.linalg.solve(P, Wsel)  # (f, nT, 2)
        K = zs[:, None, None] * I_n[None] - Ax[None] - AT[None] @ M @ Gx[None]
        GuU = Uz @ Gu.T  # (f, 2)
        R = Uz @ Au.T + np.einsum("ij,fjk,fk->fi", AT, M, GuU)
        xc = np.linalg.solve(K, R[..., None])[..., 0]  # (f, n)
        GxU = xc @ Gx.T + GuU  # (f, 2)
        T = np.einsum("fij,fj->fi", M, GxU)
        y = xc @ Cx.T + T @ CT.T + Uz @ Cu.T
        H = y @ Mo.T
        if not derivatives:
            return H
        # derivatives by the adjoint of the solve for x_c (two outputs, many parameters): with
        # s = [x_c; T; U] (the columns of J0) and dX·s the parameter derivative of each block
        # applied to it, eliminating dx_c = K⁻¹(dR − dK x_c) and dM = P⁻¹(dW (I + G_T M) + W dG_T M)
        # leaves  dy = Λ (dA s) + dC s + Γ [dW (G s) + W (dG s)],
        # Λ = (C_x + C_T M G_x) K⁻¹,  Γ = (Λ A_T + C_T) P⁻¹  (docs/model.md, "Freiburg: the
        # quasi-linear search model", "Cost of a fit")
        dW = np.zeros((nf, nT, 2, npar), complex)
        for i in range(nT):
            dW[:, i, lines[i], :] = Zj @ dwp[i * D:(i + 1) * D, :]
        sv = np.concatenate([xc, T, Uz], axis=1)  # (f, n + nT + nu)
        X = np.ascontiguousarray(dJ.transpose(1, 0, 2)).reshape(dJ.shape[1], -1)  # (cols, rows·q), real
        dJs = (sv.real @ X + 1j * (sv.imag @ X)).reshape(nf, dJ.shape[0], npar)  # dJ·s: (f, rows, q)
        dAs, dCs, dGs = dJs[:, :n], dJs[:, n:n + 2], dJs[:, n + 2:]
        L = Cx[None] + CT[None] @ M @ Gx[None]  # (f, 2, n)
        Lam = np.swapaxes(np.linalg.solve(np.swapaxes(K, 1, 2), np.swapaxes(L, 1, 2)), 1, 2)  # (f, 2, n)
        B = Lam @ AT[None] + CT[None]  # (f, 2, nT)
        Gam = np.swapaxes(np.linalg.solve(np.swapaxes(P, 1, 2), np.swapaxes(B, 1, 2)), 1, 2)  # (f, 2, nT)
        gs = GxU + T @ GT.T  # G s: (f, 2)
        inner = np.einsum("fijq,fj->fiq", dW, gs) + Wsel @ dGs  # (f, nT, q)
        dy = Lam @ dAs + dCs + Gam @ inner  # (f, 2, q)
        dH = np.einsum("ki,fiq->fkq", Mo, dy)
        return H, dH
