"""Fitting the DEC model to tilt FRFs: the quasi-linear search model, baselines, held-out
amplitudes and the loop.

Search model (docs/model.md, "Freiburg: the quasi-linear search model")
----------------------------------------------------------------------
:class:`FRFModel` computes the lab's bin FRFs of the DEC under the Freiburg experiment from
the describing-function linearisation of the same step Function the simulator runs
(``model/linear.py``): the PRTS tilt velocity has one magnitude v, so the foot-space tilt
dead zone is an exact gain κ_fs = dz(g_fs v)/(g_fs v) (which carries the DEC's amplitude
dependence), and the other dead zones' gains come from a time-domain simulation of the six
trials by statistical linearisation, refreshed between fits (and, with the cubic ankle
stiffness on, its describing gain Σφ⁴/Σφ² of the recorded ankle angle). A bin's FRF is the average of
the line FRFs weighted by the stimulus power at those lines (the lab's H1 on a periodic
steady state), and a pooled FRF the mean over its trials (the lab's complex pooling). An
evaluation with exact derivatives takes milliseconds, so each person gets several starts.
Every reported number — in-sample, held-out and after — comes from the time-domain
simulation of the experiment with the lab's estimator (``FreiburgProblem.model_frf``).

Objective = reported metric: the residual is H_model − H_meas (real and imaginary parts)
at every measured bin, unweighted, so ‖r‖² = Σ|ΔH|² and frf_vaf = 1 − ‖r‖²/Σ|H|².

Baselines (:func:`noise_ceiling`, :func:`loo_group_mean`, :func:`other_amplitude`) are documented with their
assumptions in docs/model.md, "Freiburg: baselines".
"""
from __future__ import annotations

import numpy as np

from ..data.frf import BINS, F_BINS, HIP_MARKER, SHOULDER_MARKER, dft_lines
from ..errors import FallError, InputError
from ..metrics import nanmean_stack, robust_sd
from ..fit.parametrization import Parametrization
from ..model.dec import INPUTS, ModelSpec
from ..model.effects import EFFECTS
from ..model.linear import DESCRIBED, DESCRIBED_BY, PRE_GAIN, SMALL_SIGNAL, THRESHOLDS, LinearizedLoop, cubic_gain, recorded_gain
from ..model.stimuli import freiburg_tilt
from .freiburg import SEGMENTS, TRANSLATIONS, FreiburgProblem, frf_vaf

__all__ = ["FRFModel", "FRF_SEARCH_FITTED", "fit_frf", "noise_ceiling", "loo_group_mean", "other_amplitude", "FRF_EFFECTS",
           "FRF_POPULATION_EFFECTS", "held_out_amplitudes", "population_effect_tests", "population_comparison",
           "theta_se", "atypical_words", "ATYPICAL_Z"]

#: the second start of the group fits: the foot-space tilt pathway open at both amplitudes
GROUP_OPEN_START = {"g_fs": 1.5, "t_fs": 0.004}
#: the parameters a tilt FRF determines, fitted per person (docs/model.md, "Freiburg: the fitted
#: set"); the others keep their Table I / Table IIa "Start" values
FRF_SEARCH_FITTED = ("g_ih", "g_gh", "g_ls", "t_ls", "g_ga", "g_pa", "g_ea", "g_fs", "t_fs", "td_h", "td_a",
                     "kp_a", "kd_a", "kp_h", "kd_h")
#: effects a tilt FRF can show (no rod forces, no scene motion; a lean leaves the quasi-linear
#: loop unchanged; the cubic ankle stiffness enters through its describing gain, an amplitude
#: dependence: docs/model.md, "Freiburg: closing the loop")
FRF_EFFECTS = ("activation_lag", "torque_feedback", "integral_control", "tilt_scale", "ankle_stiffness_cubic")
#: effects whose parameters one amplitude cannot tell from the base's (an amplitude dependence:
#: at one amplitude the cubic stiffness is one more linear stiffness), so the loop also tests
#: them at the population level: the value from the *other* people's fits on both amplitudes,
#: held fixed, must predict a person's held-out amplitude (:func:`population_effect_task`)
FRF_POPULATION_EFFECTS = ("ankle_stiffness_cubic",)
LINES = np.arange(1, 50, 2)  # the odd harmonics of 0.05 Hz the bins use
TILT_SPEED = 0.444  # deg/s per deg peak-to-peak: the PRTS velocity magnitude (25 samples per state)


def _line_weights(amp: float) -> np.ndarray:
    """(11, 25): each bin's FRF as the |X|²-weighted mean of its lines (the lab's H1 on a
    periodic steady state), for the PRTS at ``amp`` deg peak-to-peak."""
    X = dft_lines(freiburg_tilt(amp)[0])
    W = np.zeros((len(BINS), len(LINES)))
    for b, lines in enumerate(BINS):
        idx = np.array(lines)
        w = np.abs(X[idx - 1]) ** 2
        W[b, (idx - 1) // 2] = w / w.sum()
    return W


def _marker_matrix(l_l: float) -> np.ndarray:
    """The lab's marker angles (hip, shoulder−hip) linearised at upright, as rows on [LS, TS]."""

    def at(h):
        return np.array([1.0, 0.0]) if h <= l_l else np.array([l_l, h - l_l]) / h

    hip = at(HIP_MARKER)
    sh = (at(SHOULDER_MARKER) * SHOULDER_MARKER - hip * HIP_MARKER) / (SHOULDER_MARKER - HIP_MARKER)
    return np.vstack([hip, sh])


class FRFModel:
    """The Freiburg experiment's pooled bin FRFs from the quasi-linear loop, with exact
    derivatives with respect to the fitted parameters (scaled θ̃ of ``par``).

    Parameters
    ----------
    eyes : "open" or "closed"
    fitted : names of the fitted parameters (base and effect parameters)
    base : ParameterSet with every other value
    effects : effects switched on
    amplitudes, translations : the trials pooled into each amplitude's FRF (the lab's)
    """

    def __init__(self, eyes, fitted, base, effects=(), amplitudes=(0.5, 1.0), translations=TRANSLATIONS,
                 log="auto"):
        if eyes not in ("open", "closed"):
            raise InputError(f"eyes must be 'open' or 'closed', got {eyes!r}")
        self.eyes, self.effects = eyes, tuple(effects)
        self.spec = ModelSpec(vision=(eyes == "open"), effects=self.effects)
        self.base = base.replace(**{k: v for e in self.effects for k, v in EFFECTS[e].null().items()
                                    if k not in base.overrides})
        self.lin = LinearizedLoop(self.spec, wrt=fitted)
        #: nonlinearities other than the dead zones that are on, described by a recorded gain
        self.described = tuple(k for k, e in DESCRIBED_BY.items() if e in self.effects)
        #: defect-correction rounds of a fit: an odd nonlinearity's distortion falls on the PRTS's
        #: own (odd) lines, so its quasi-linear image is coarser and the rounds converge slower
        self.rounds = 8 if self.described else 3
        self.model = self.lin.model
        self.par = Parametrization(self.model, self.base, fitted, log)
        self.fitted = self.par.names
        self.amplitudes = tuple(sorted(set(float(a) for a in amplitudes)))
        self.translations = tuple(translations)
        self.W = {a: _line_weights(a) for a in self.amplitudes}
        self.Mo = _marker_matrix(self.base["l_l"])
        #: the input signal of every dead zone divided by its preceding gain, per trial, over the
        #: lab's windows (recorded by :meth:`update_signals`; the describing gains follow from it)
        self.signals = None
        self.signals_theta = None
        self._forget_gains()
        dt = self.spec.dt

        def U(z):
            u = np.zeros(len(INPUTS), complex)
            u[INPUTS.index("FS")] = 1.0
            u[INPUTS.index("FS_dot")] = (z - 1.0) / dt  # the experiment's forward-difference rate
            return u

        self._U = U
        self._td = None

    @property
    def time_domain(self) -> FreiburgProblem:
        """The same experiment simulated in time (built once)."""
        if self._td is None:
            self._td = FreiburgProblem({}, self.eyes, base=self.base, fitted=self.fitted, effects=self.effects,
                                       amplitudes=self.amplitudes, translations=self.translations)
        return self._td

    # --- values -------------------------------------------------------------------------
    def params(self, theta) -> dict:
        return dict(zip(self.fitted, map(float, self.par.values(theta))))

    def full(self, theta) -> np.ndarray:
        p = self.par.p_base.copy()
        p[self.par.pidx] = self.par.values(theta)
        return p

    def pooled_gains(self, p, amp, derivatives=False):
        """Describing gains of every dead zone at the parameter vector p, averaged over
        amplitude ``amp``'s translation trials (the lab pools their FRFs; at the pooled gains
        the model's FRF equals the mean of the trials' FRFs to first order in the gains'
        spread), from the recorded input signals, and (with ``derivatives``) their derivatives
        w.r.t. the fitted parameters (physical units), (len(DESCRIBED), n). A dead zone whose
        gain and threshold are both fixed has a constant gain (computed once per recording).
        With the cubic ankle stiffness on, its describing gain κ = Σφ⁴/Σφ² of the recorded
        ankle angle φ (held between recordings like the dead zones' input signals: no
        derivative). The last result per amplitude is kept: a fit asks for the same gains
        twice at each point (its FRFs and its stability)."""
        if self.signals is None:
            raise InputError("FRFModel: no recorded signals yet (call update_signals)")
        p = np.asarray(p, float)
        key = p.tobytes()
        last = self._pooled.get(amp)
        if last is not None and last[0] == key and (last[2] is not None or not derivatives):
            return last[1], (last[2] if derivatives else None)
        names = self.model.param_names
        sig, const = self._stacked[amp], self._const_gains.setdefault(amp, {})
        g, dg = {}, np.zeros((len(DESCRIBED), len(self.fitted))) if derivatives else None
        for j, thr in enumerate(THRESHOLDS):
            pre = PRE_GAIN[thr]
            varies = pre in self.fitted or thr in self.fitted
            if not varies and thr in const:
                g[thr] = const[thr]
                continue
            gv = p[names.index(pre)] if pre else 1.0
            k, kg, kT = recorded_gain(sig[thr], gv, p[names.index(thr)], self.spec, thr)
            g[thr] = float(np.mean(k))
            if not varies:
                const[thr] = g[thr]
            elif derivatives:
                if pre in self.fitted:
                    dg[j, self.fitted.index(pre)] = np.mean(kg)
                if thr in self.fitted:
                    dg[j, self.fitted.index(thr)] = np.mean(kT)
        for k, v in SMALL_SIGNAL.items():
            if k not in const:
                const[k] = float(np.mean(cubic_gain(sig[k]))) if k in sig else v
            g[k] = const[k]
        self._pooled[amp] = (key, g, dg)
        return g, dg

    def H(self, theta, derivatives=False, amplitudes=None):
        """{(segment, amp): complex (11,)} and, with ``derivatives``, {(segment, amp): (11, n)}
        with respect to θ̃."""
        p = self.full(theta)
        dvals = self.par.dvalues(theta)
        out, dout = {}, {}
        freqs = LINES * 0.05
        for amp in (amplitudes or self.amplitudes):
            g, dg = self.pooled_gains(p, amp, derivatives)
            res = self.lin.frf(p, g, freqs, self._U, self.Mo, derivatives=derivatives, dgains=dg)
            Hl, dHl = res if derivatives else (res, None)
            for si, seg in enumerate(SEGMENTS):
                out[(seg, amp)] = self.W[amp] @ Hl[:, si]
                if derivatives:
                    dout[(seg, amp)] = (self.W[amp] @ dHl[:, si, :]) * dvals[None, :]
        return (out, dout) if derivatives else out

    def stability(self, theta, derivatives=False):
        """(excess, d excess/dθ̃): the quasi-linear loop's instability at each amplitude's
        describing gains and with every dead zone fully open (the large-signal limit: a loop
        that is stable only because a pathway is nearly closed at these amplitudes would run
        away once it opens); zero when all are stable (``LinearizedLoop.stability``)."""
        p = self.full(theta)
        ex, dex = 0.0, np.zeros(self.par.n)
        cases = [self.pooled_gains(p, amp, derivatives) for amp in self.amplitudes]
        # large signals: every dead zone open; the cubic stiffness at small signals (inert), so
        # that a loop stable only through it at these amplitudes counts as unstable
        cases.append(({**{k: 1.0 for k in THRESHOLDS}, **SMALL_SIGNAL},
                      np.zeros((len(DESCRIBED), self.par.n)) if derivatives else None))
        for g, dg in cases:
            e, de, _ = self.lin.stability(p, g, derivatives=derivatives, dgains=dg)
            ex += e
            if derivatives:
                dex += de
        return (ex, dex * self.par.dvalues(theta)) if derivatives else (ex, None)

    def simulate(self, theta):
        """The experiment simulated in time at ``theta``: (the lab's FRFs {(segment, amp): H},
        the input of every dead zone divided by its preceding gain per trial over the lab's
        windows, decimated by 2). Raises FallError if a trial falls."""
        from ..data.frf import lab_frf, marker_angles
        from ..model.dec.context import DZ_INPUT

        prob = self.time_domain
        ps = prob.params(self.params(theta))
        sim = prob.simulator
        m = sim.model
        p = m.param_vector(ps)
        w = np.asarray(m.weights(p)).ravel()
        win = slice(2196, 6196, 2)  # the lab's windows 2 and 3 (frf.window_starts of the 62-s trial)
        names = tuple(n for n in m.signal_names if n in DZ_INPUT.values())  # in the model's order
        rows = [2 + names.index(sname) for sname in DZ_INPUT.values()]
        H, sig = {}, {}
        for nm, amp, tr, U in prob.exp.trials:
            if tr not in self.translations:
                continue
            f = sim._buffered(U.shape[1], names)
            Y = f({0: m.x0(), 1: U, 2: p, 3: w})[0]
            if not np.all(np.isfinite(Y[:2])) or np.max(np.abs(Y[:2])) > 0.3:
                raise FallError(f"fall in Freiburg trial {nm}", condition=nm)
            rec = {}
            for (thr, _), r in zip(DZ_INPUT.items(), rows):
                pre = PRE_GAIN[thr]
                gv = ps[pre] if pre else 1.0
                rec[thr] = Y[r, win] / gv if gv != 0 else np.zeros(len(range(2196, 6196, 2)))
            if "cubic_a" in self.described:  # the ankle angle φ = LS − FS its cubic term sees
                rec["cubic_a"] = (Y[0] - U[INPUTS.index("FS")])[win]
            sig[(amp, tr)] = rec
            ls, ts = marker_angles(Y[0], Y[1], ps["l_l"])
            x = prob.exp.stimulus_deg(amp)
            for seg, z in (("hip", ls), ("shoulder", ts)):
                H.setdefault((seg, amp), []).append(lab_frf(x, np.degrees(z))["H"])
        return {k: np.mean(v, axis=0) for k, v in H.items()}, sig

    def update_signals(self, theta) -> dict:
        """Record the dead zones' input signals at ``theta`` (:meth:`simulate`); returns the
        time-domain FRFs of that simulation."""
        H, self.signals = self.simulate(theta)
        self.signals_theta = np.array(theta, float)
        self._forget_gains()
        return H

    def _forget_gains(self):
        """A new recording: the constant gains and the last pooled gains are the old one's; the
        translation trials' signals are stacked per amplitude, (trials, samples) per signal, so
        that each dead zone's gain is one call (:meth:`pooled_gains`)."""
        self._const_gains, self._pooled = {}, {}
        sig, trs = self.signals or {}, self.translations
        self._stacked = {a: {k: np.vstack([sig[(a, tr)][k] for tr in trs]) for k in sig[(a, trs[0])]}
                         for a in {a for a, _ in sig}}


#: a loop that is unstable by this much (Σ |λ| − 0.9995 over the eigenvalues beyond it)
#: costs as much as the whole measured FRF's sum of squares
STABILITY_SCALE = 1e-3


def _residual(model: FRFModel, measured: dict, keys, stable: bool = True, prior=None):
    """fun(θ̃, jac) -> (r, J or None) on the measured (finite) bins of ``keys``: r = [Re ΔH; Im ΔH]
    and, with ``stable``, one more row that is zero while the quasi-linear loop is stable and
    grows with its instability (an FRF of an unstable loop describes no steady state).

    ``prior`` (optional): (θ̃₀, w), rows w ⊙ (θ̃ − θ̃₀) appended last: a Gaussian prior on the
    scaled parameters with standard deviation σ/w, σ the per-residual noise SD (see
    :func:`population_prior`)."""
    masks = {k: np.isfinite(measured[k]) for k in keys}
    amps = tuple(sorted({a for _, a in keys}))
    c = np.sqrt(sum(float(np.sum(np.abs(measured[k][masks[k]]) ** 2)) for k in keys)) / STABILITY_SCALE

    def fun(theta, jac=True):
        res = model.H(theta, derivatives=jac, amplitudes=amps)
        H, dH = res if jac else (res, None)
        d = np.concatenate([(H[k] - measured[k])[masks[k]] for k in keys])
        r = np.concatenate([d.real, d.imag])
        Jr = None
        if jac:
            J = np.concatenate([dH[k][masks[k]] for k in keys])
            Jr = np.vstack([J.real, J.imag])
        if stable:
            ex, dex = model.stability(theta, derivatives=jac)
            r = np.r_[r, c * ex]
            if jac:
                Jr = np.vstack([Jr, c * dex])
        if prior is not None:
            th0, w = prior
            r = np.r_[r, w * (np.asarray(theta) - th0)]
            if jac:
                Jr = np.vstack([Jr, np.diag(w)])
        return r, Jr

    fun.n_data = 2 * sum(int(m.sum()) for m in masks.values())
    return fun


def _cost(fun, theta):
    r, _ = fun(theta, jac=False)
    return float(r @ r)


def fit_frf(model: FRFModel, measured: dict, keys=None, starts=(), rng=None, n_random: int = 1,
            spread: float = 0.5, max_iter: int = 40, rounds: int | None = None, tol: float = 1e-6, prior=None,
            correct_start: bool = False, trust: float | None = None, fixed: dict | None = None) -> dict:
    """Fit ``model`` to the measured FRFs of ``keys`` (default all of ``measured``); every
    candidate is judged by its time-domain simulation.

    Starts: the given θ̃ ``starts`` (e.g. the group fit) and ``n_random`` more, each θ̃ moved by
    N(0, ``spread``²) around the first (log space), clipped to the bounds; each is fitted on the
    quasi-linear model and the best one is simulated in time. Then up to ``rounds`` times (default
    ``model.rounds``: 3, or 8 with a described nonlinearity other than the dead zones)
    (defect correction): the dead zones' recorded signals are refreshed from that simulation,
    the search model's remaining error there, D = H_time − H_search, is subtracted from the
    data, and the fit continues on measured − D — so that at convergence the *time-domain*
    model fits the data, not its quasi-linear image. Rounds stop when D is below ``tol``
    (relative to the data's power) or the time-domain objective no longer improves. The result
    is the candidate with the lowest time-domain objective — Σ|ΔH|² of the simulation, plus the
    prior's rows with a ``prior`` (the MAP objective the fit minimises: judged by Σ|ΔH|² alone,
    a start at the person's maximum-likelihood fit always beat the MAP optimum and was
    reported as the MAP estimate) — among the rounds and the first start itself (a round
    whose simulation falls is skipped). Returns θ̃, params, the time-domain FRFs and frf_vaf, the search model's, and
    the convergence of the final fit.

    ``correct_start``: the first fit already on measured − D of the first start (its
    simulation against its search model) instead of on the measured FRFs. For a start that is
    itself a good time-domain fit (a refit, a nested model started at the simpler one's fit):
    an uncorrected first fit heads for the search model's optimum, which can be worse in time
    than the start, and the rounds then stop at once. ``trust``: every θ̃ kept within ± trust
    of the first start (a trust region for the search model, whose defect correction is exact
    only at the point it was taken). ``fixed``: {index: θ̃} held at that value (a profile of the
    objective, :func:`profile_check`)."""
    from ..fit.least_squares import ipopt_least_squares

    rounds = model.rounds if rounds is None else rounds
    keys = [k for k in (keys or measured) if k in measured]
    rng = rng or np.random.default_rng(0)
    lo, hi = model.par.theta_lower.copy(), model.par.theta_upper.copy()
    for i, v in (fixed or {}).items():  # a band of ±1e-9 (IPOPT's iteration check wants lower < upper)
        c = float(np.clip(v, lo[i] + 1e-9, hi[i] - 1e-9))
        lo[i], hi[i] = c - 1e-9, c + 1e-9
    starts = [np.clip(model.par.clip(np.asarray(s, float)), lo, hi) for s in starts] or [np.clip(np.zeros(model.par.n), lo, hi)]
    if trust is not None:
        lo, hi = np.maximum(lo, starts[0] - trust), np.minimum(hi, starts[0] + trust)
    pts = list(starts) + [np.clip(starts[0] + rng.normal(0, spread, model.par.n), lo, hi) for _ in range(n_random)]
    # the search model's signals come from the first start that stands (a start may fall)
    H0 = None
    if model.signals is None or not np.array_equal(model.signals_theta, starts[0]):
        for i, s0 in enumerate(starts):
            try:
                H0 = model.update_signals(s0)
                starts = [s0] + starts[:i] + starts[i + 1:]
                break
            except FallError:
                continue
        else:
            raise FallError("FRF fit: every start falls in the time-domain simulation")
    if prior is not None:  # a prior on the first parameters (the base's); effect parameters go free
        th0, w = (np.asarray(v, float) for v in prior)
        pad = model.par.n - len(w)
        prior = (np.r_[th0, np.zeros(pad)], np.r_[w, np.zeros(pad)])
    if correct_start:
        if H0 is None:
            H0 = model.update_signals(starts[0])
        Hs0 = model.H(starts[0], amplitudes=tuple(sorted({a for _, a in keys})))
        fun = _residual(model, {**measured, **{k: measured[k] - (H0[k] - Hs0[k]) for k in keys}}, keys, prior=prior)
    else:
        fun = _residual(model, measured, keys, prior=prior)
    def objective(theta, H):
        """The time-domain objective: Σ|ΔH|² of the simulation, plus the prior's rows."""
        pen = 0.0 if prior is None else float(np.sum((prior[1] * (np.asarray(theta, float) - prior[0])) ** 2))
        return _sse(H, measured, keys) + pen

    done, recs = [], []
    for s in pts:
        try:
            res = ipopt_least_squares(fun, s, lo, hi, max_iter=max_iter)
        except Exception as e:  # noqa: BLE001 - a start that fails is recorded, the others go on
            recs.append({"success": False, "reason": f"{type(e).__name__}: {e}"[:200]})
            continue
        recs.append({"cost": res.cost, "converged": res.converged, "status": res.status, "iterations": res.iterations})
        done.append(res)
    if not done:
        raise InputError("FRF fit: every start failed (" + "; ".join(r.get("reason", "") for r in recs)[:300] + ")")
    chosen, trail = None, []
    if H0 is not None:  # the first start itself is a candidate (its simulation is already known)
        chosen = {"theta": starts[0], "H": H0, "frf_vaf": frf_vaf(H0, measured, keys), "fit": None, "round": -1,
                  "objective": objective(starts[0], H0)}
    # the starts' optima by their search-model cost; the first whose time-domain simulation stands
    # begins the rounds (the best one can fall where the quasi-linear model is stable: a dead zone
    # or the nonlinear pendulum runs away, e.g. with a segment unconstrained by the data)
    fit, H_first = None, None
    for cand in sorted(done, key=lambda r: r.cost):
        try:
            H_first = model.update_signals(cand.theta)
            fit = cand
            break
        except FallError as e:
            trail.append({"round": 0, "fall": str(e), "search_cost": float(cand.cost)})
    if fit is None and chosen is None:  # every optimum falls: the first start, if it stands, is the answer
        try:
            H0 = model.update_signals(starts[0])
            chosen = {"theta": starts[0], "H": H0, "frf_vaf": frf_vaf(H0, measured, keys), "fit": None, "round": -1,
                      "objective": objective(starts[0], H0)}
        except FallError as e:
            trail.append({"round": -1, "fall": str(e)})
    power = sum(float(np.nansum(np.abs(measured[k]) ** 2)) for k in keys)
    amps = tuple(sorted({a for _, a in keys}))
    for rnd in range(rounds if fit is not None else 0):
        try:
            H = H_first if rnd == 0 else model.update_signals(fit.theta)
        except FallError as e:
            trail.append({"round": rnd, "fall": str(e)})
            break
        v_time, J_time = frf_vaf(H, measured, keys), objective(fit.theta, H)
        Hs = model.H(fit.theta, amplitudes=amps)
        D = {k: H[k] - Hs[k] for k in keys}
        gap = sum(float(np.nansum(np.abs(D[k][np.isfinite(measured[k])]) ** 2)) for k in keys) / power
        trail.append({"round": rnd, "frf_vaf": v_time, "objective": J_time, "search_gap": gap, "status": fit.status})
        improved = chosen is None or J_time < chosen["objective"] - 1e-6 * power
        if chosen is None or J_time < chosen["objective"]:
            chosen = {"theta": fit.theta, "H": H, "frf_vaf": v_time, "fit": fit, "round": rnd, "objective": J_time}
        if gap < tol or not improved or rnd == rounds - 1:
            break
        fun = _residual(model, {**measured, **{k: measured[k] - D[k] for k in keys}}, keys, prior=prior)
        fit = ipopt_least_squares(fun, fit.theta, lo, hi, max_iter=max_iter)
    if chosen is None:
        raise FallError("FRF fit: every candidate falls in the time-domain simulation")
    f = chosen["fit"]
    return {"theta": chosen["theta"], "params": model.params(chosen["theta"]), "H": chosen["H"],
            "frf_vaf": chosen["frf_vaf"], "objective": chosen["objective"], "cost": f.cost if f else None,
            "converged": bool(f and f.converged),
            "status": f.status if f else "start", "iterations": f.iterations if f else 0,
            "predicted_decrease": f.predicted_decrease if f else None, "starts": recs, "rounds": trail}


def time_domain_frf(model: FRFModel, params: dict, amplitudes=None, translations=None) -> dict:
    """The reported FRFs: the experiment simulated in time, the lab's estimator."""
    return model.time_domain.model_frf(params, amplitudes)


def held_out_amplitudes(model_factory, measured: dict, start_theta=None, **kw) -> dict:
    """Fit on each amplitude alone and predict the others (time-domain): {amp fitted: frf_vaf
    in sample and on the other amplitudes}, and the mean held-out frf_vaf."""
    amps = sorted({a for _, a in measured})
    out = {}
    for a in amps:
        keys = [k for k in measured if k[1] == a]
        other = [k for k in measured if k[1] != a]
        if not other:
            continue
        mdl = model_factory()
        res = fit_frf(mdl, measured, keys, starts=[start_theta] if start_theta is not None else (), **kw)
        H = res["H"]
        out[a] = {"fit": frf_vaf(H, measured, keys), "heldout": frf_vaf(H, measured, other), "params": res["params"]}
    if out:
        out["mean_heldout"] = float(np.mean([v["heldout"] for v in out.values()]))
    return out


# --- baselines ------------------------------------------------------------------------------
def _others_mean(data: dict, subject: str, eyes: str):
    """The complex mean FRF of the *other* people with eye condition ``eyes``, for every signal
    ``subject`` has (bins missing for some are averaged over those who have them), or None if
    there is nobody else."""
    others = [v for (s, e), v in data.items() if e == eyes and s != subject]
    if not others:
        return None
    return {k: nanmean_stack([o[k] for o in others if k in o]) for k in data[(subject, eyes)]}


def loo_group_mean(data: dict, subject: str, eyes: str) -> float:
    """frf_vaf of the complex mean FRF of the *other* people (same eye condition) as the
    prediction of this person's FRFs: the predictor with no per-person parameter."""
    pred = _others_mean(data, subject, eyes)
    return float("nan") if pred is None else frf_vaf(pred, data[(subject, eyes)])


def other_amplitude(data: dict, subject: str, eyes: str) -> float:
    """frf_vaf of the naive prediction of each amplitude from the person's own FRF at the other
    one, times the *other* people's complex ratio G_A/G_B (same eye condition), averaged over
    the two directions: the baseline of the held-out amplitude (:func:`person_fit`'s
    ``heldout_frf_vaf``) that uses the person's own data and nothing of a model."""
    me = data[(subject, eyes)]
    amps = sorted({a for _, a in me})
    G = _others_mean(data, subject, eyes)
    if len(amps) < 2 or G is None:
        return float("nan")
    out = []
    for tgt, src in ((amps[0], amps[-1]), (amps[-1], amps[0])):
        pred = {(seg, tgt): G[(seg, tgt)] / G[(seg, src)] * me[(seg, src)]
                for seg in SEGMENTS if (seg, tgt) in me and (seg, src) in me}
        if pred:
            out.append(frf_vaf(pred, me, list(pred)))
    return float(np.mean(out)) if out else float("nan")


def noise_ceiling(data: dict, subject: str, eyes: str, remnant: str = "constant") -> float:
    """The frf_vaf a perfect model could reach on this person's data, estimated from the
    amplitude replicate (docs/model.md, "Freiburg: baselines").

    Per segment, the person's FRF at the smaller amplitude A is predicted from the one at the
    larger amplitude B times the group's ratio R(f) = G_A(f)/G_B(f) (the other people, same
    eyes) and one complex scale c fitted by least squares; what c·R·H_B cannot explain is
    noise of both estimates (and any person-specific amplitude effect, so the ceiling is
    conservative). With E|e|² = σ_A² + |cR|²σ_B² per bin, σ_B = σ_A·A/B ("constant": remnant
    sway independent of the tilt amplitude, so the FRF noise scales as 1/amplitude) or
    σ_B = σ_A ("equal"), and the degrees of freedom n/(n − 1) of one complex scale out of n
    bins, the expected residual of a perfect model over both amplitudes and segments is
    Σ (σ_A² + σ_B²); the ceiling is 1 minus that over Σ|H|²."""
    me = data[(subject, eyes)]
    amps = sorted({a for _, a in me})
    if len(amps) < 2:
        return float("nan")
    A, B = amps[0], amps[-1]
    G = _others_mean(data, subject, eyes)
    noise, total = 0.0, 0.0
    rho = (B / A) if remnant == "constant" else 1.0
    for seg in SEGMENTS:
        if (seg, A) not in me or (seg, B) not in me:
            continue
        ha, hb = me[(seg, A)], me[(seg, B)]
        ok = np.isfinite(ha) & np.isfinite(hb)
        R = G[(seg, A)] / G[(seg, B)] if G is not None else np.ones(len(ha))
        x = (R * hb)[ok]
        y = ha[ok]
        n = len(y)
        if n < 2:
            continue
        c = np.vdot(x, y) / np.vdot(x, x)
        e = y - c * x
        E = float(np.sum(np.abs(e) ** 2)) * n / (n - 1)
        q = float(np.mean(np.abs(c * x / np.where(np.abs(hb[ok]) > 0, hb[ok], 1)) ** 2)) / rho ** 2
        s_a = E / (1 + q)  # Σ σ_A² over the bins
        noise += s_a * (1 + 1 / rho ** 2)
        total += float(np.sum(np.abs(ha[ok]) ** 2) + np.sum(np.abs(hb[ok]) ** 2))
    return 1.0 - noise / total if total > 0 else float("nan")


# --- one person: fit, held-out amplitudes, the loop ---------------------------------------------
def as_complex(x) -> np.ndarray:
    """A complex array from itself or from its JSON form ([re, im] pairs, None for NaN)."""
    a = np.asarray(x) if not isinstance(x, list) else None
    if a is not None and np.iscomplexobj(a):
        return a
    return np.array([complex(np.nan, np.nan) if (v is None or v[0] is None) else complex(v[0], v[1]) for v in x])

def _sse(H, measured, keys) -> float:
    """Σ|ΔH|² over the measured bins of ``keys`` (the metric everything here is judged by)."""
    tot = 0.0
    for k in keys:
        ok = np.isfinite(measured[k])
        tot += float(np.sum(np.abs(H[k][ok] - measured[k][ok]) ** 2))
    return tot


def _score_effect(model_e: FRFModel, measured, keys, theta_base, n_base):
    """Score test of the effect in ``model_e`` (its parameters at their null) at the base fit
    ``theta_base``: (score dict, θ̃ start along the step chosen by the search model's error)."""
    from ..loop.discover import STEP_FRACTIONS, lm_score

    e = EFFECTS[model_e.effects[0]]
    th0 = np.r_[theta_base, model_e.par.theta({**model_e.params(np.zeros(model_e.par.n)), **e.null()})[n_base:]]
    model_e.update_signals(th0)
    fun = _residual(model_e, measured, keys, stable=False)
    r, J = fun(th0)
    # the score parameters' columns in physical units (their null is 0 or 1: linear θ̃)
    cols = [model_e.fitted.index(pn) for pn in e.score]
    Jb = J[:, :n_base]
    Je = J[:, cols] / model_e.par.dvalues(th0)[cols][None, :]
    sc = lm_score(r, np.hstack([Jb, Je]), n_base, e)
    # start: the step (clipped into the bounds), then the fraction with the smallest search error
    fun_s = _residual(model_e, measured, keys)
    best, best_c = th0, _cost(fun_s, th0)
    for a in STEP_FRACTIONS:
        th = th0.copy()
        vals = model_e.params(th)
        for pn in e.score:
            vals[pn] = e.null()[pn] + a * sc["step"][pn]
        th = model_e.par.theta({**vals})
        th[:n_base] = theta_base
        try:
            c = _cost(fun_s, th)
        except Exception:  # noqa: BLE001 - a start whose loop cannot be evaluated is skipped
            continue
        if np.isfinite(c) and c < best_c:
            best, best_c = th, c
    return {k: sc[k] for k in ("score", "p_value", "step")}, best


def person_fit(measured: dict, eyes: str, base, group_params: dict, fitted=FRF_SEARCH_FITTED, effects=FRF_EFFECTS,
               discover: bool = True, seed: int = 0, n_random: int = 1, max_iter: int = 40,
               heldout_gain: float = 0.05, cache=None, prior=None, start=None) -> dict:
    """Fit one person and eye condition, predict each amplitude from the other, and try the
    effects (docs/model.md, "Freiburg: closing the loop").

    ``prior``: (θ̃₀, w) on the scaled base parameters (:func:`population_prior`), used by every
    fit of this person (the base parameters' MAP estimate; effect parameters go free); the
    held-out fits start from θ̃₀, never from a fit that saw the held-out amplitude. ``start``:
    θ̃ of a first fit on both amplitudes (default the group fit, θ̃ = 0).

    Returns a record: in-sample frf_vaf (time-domain), per-amplitude held-out frf_vaf, the
    fitted parameters, the residual per bin, and per candidate effect its score test, its
    held-out error against the base's (both directions) and whether it is selected (held-out
    error lower by more than ``heldout_gain`` in both directions and the in-sample error
    lower). Everything is judged by Σ|ΔH|², the quantity frf_vaf reports."""
    rng = np.random.default_rng(seed)
    keys = [k for k in measured]
    amps = sorted({a for _, a in keys})
    gbase = base.replace(**group_params)

    models = {} if cache is None else cache

    def model(effs=()):
        """One search model per effect set, reused by every fit of this person (and, through
        ``cache``, by the worker's next people of the same group fit)."""
        key = (eyes, tuple(fitted), effs, tuple(amps), tuple(sorted(group_params.items())))
        if key not in models:
            models[key] = FRFModel(eyes, fitted + tuple(pn for e in effs for pn in EFFECTS[e].param_names), gbase,
                                   effs, amplitudes=amps)
        return models[key]

    m0 = model()
    th_g = np.zeros(m0.par.n)  # the group fit: gbase holds its values, θ̃ = 0 is the start
    th_p = th_g if prior is None else np.asarray(prior[0], float)  # the prior's centre
    rec = {"eyes": eyes, "prior": None if prior is None else
           {"centre": m0.params(th_p), "sd_scaled": (float(prior[2]) / np.asarray(prior[1])).tolist(),
            "noise_sd": float(prior[2])}}
    prior = None if prior is None else tuple(prior[:2])
    starts = [th_g] if start is None else [np.asarray(start, float), th_g]
    # started at the person's maximum-likelihood fit (the first pass), a good time-domain fit: the
    # first fit is corrected there, or it heads for the search model's optimum, worse in time than
    # the start, and the rounds stop at once with the ML fit as the "MAP" estimate (88 of 98 people)
    full = fit_frf(m0, measured, keys, starts=starts, rng=rng, n_random=n_random, max_iter=max_iter, prior=prior,
                   correct_start=start is not None)
    rec.update(frf_vaf=full["frf_vaf"], params=full["params"], status=full["status"], converged=full["converged"],
               rounds=full["rounds"], H={f"{k[0]}_{k[1]}": full["H"][k] for k in full["H"]},
               residual={f"{k[0]}_{k[1]}": (measured[k] - full["H"][k]) for k in keys})
    # held-out amplitudes: fit one, predict the other(s)
    ho, ho_theta = {}, {}
    for a in amps:
        fk = [k for k in keys if k[1] == a]
        ok = [k for k in keys if k[1] != a]
        if not ok:
            continue
        mh = model()
        res = fit_frf(mh, measured, fk, starts=[th_p], rng=rng, n_random=0, max_iter=max_iter, prior=prior)
        H = mh.time_domain.model_frf(res["params"])
        ho[a] = {"fit_frf_vaf": frf_vaf(H, measured, fk), "heldout_frf_vaf": frf_vaf(H, measured, ok),
                 "heldout_sse": _sse(H, measured, ok), "params": res["params"],
                 "H": {f"{k[0]}_{k[1]}": H[k] for k in ok}}  # the prediction itself (systematic_heldout)
        ho_theta[a] = res["theta"]
    rec["heldout"] = ho
    rec["heldout_frf_vaf"] = float(np.mean([v["heldout_frf_vaf"] for v in ho.values()])) if ho else None
    rec["selected"], rec["candidates"] = None, []
    rec["frf_vaf_after"], rec["params_after"], rec["H_after"] = rec["frf_vaf"], rec["params"], None
    if not discover or not ho:
        return rec
    n0 = m0.par.n
    cands = []
    for name in effects:
        c = {"effect": name}
        try:
            me = model((name,))
            score, th_start = _score_effect(me, measured, keys, full["theta"], n0)
            c.update(score)
            ho_e = {}
            for a in ho:
                fk = [k for k in keys if k[1] == a]
                ok = [k for k in keys if k[1] != a]
                mh = model((name,))
                st = th_start.copy()
                st[:n0] = ho_theta[a]
                res = fit_frf(mh, measured, fk, starts=[st], rng=rng, n_random=0, max_iter=max_iter, prior=prior)
                H = mh.time_domain.model_frf(res["params"])
                ho_e[a] = {"heldout_sse": _sse(H, measured, ok), "heldout_frf_vaf": frf_vaf(H, measured, ok),
                           "effect_params": {pn: res["params"][pn] for pn in EFFECTS[name].param_names}}
            c["heldout"] = ho_e
            gains = {a: (ho[a]["heldout_sse"] - ho_e[a]["heldout_sse"]) / ho[a]["heldout_sse"] for a in ho_e}
            c["heldout_gain"] = gains
            c["heldout_gain_mean"] = float(np.mean(list(gains.values())))
            c["passes"] = bool(all(g > heldout_gain for g in gains.values()))
        except (FallError, InputError) as ex:
            c.update(passes=False, reason=str(ex)[:200])
        cands.append(c)
    rec["candidates"] = cands
    passing = [c for c in cands if c.get("passes")]
    if passing:
        # the effect with the fewest parameters among those within the spread of the best
        best = max(passing, key=lambda c: c["heldout_gain_mean"])
        me = model((best["effect"],))
        st = np.r_[full["theta"], me.par.theta({**me.params(np.zeros(me.par.n)),
                                                **{pn: np.mean([v["effect_params"][pn] for v in best["heldout"].values()])
                                                   for pn in EFFECTS[best["effect"]].param_names}})[n0:]]
        try:
            res = fit_frf(me, measured, keys, starts=[st, np.r_[full["theta"], st[n0:] * 0.5]], rng=rng, n_random=0,
                          max_iter=max_iter, prior=prior)
        except FallError as ex:
            res = {"frf_vaf": -np.inf}
            rec["note"] = f"the fit with {best['effect']} on both amplitudes fell ({ex}); kept without it"
        if res["frf_vaf"] > rec["frf_vaf"]:
            rec.update(selected=best["effect"], frf_vaf_after=res["frf_vaf"], params_after=res["params"],
                       H_after={f"{k[0]}_{k[1]}": res["H"][k] for k in res["H"]})
    return rec


def systematic_heldout(records: list, data: dict, min_people: int | None = None) -> dict:
    """How much of the held-out amplitude's error is common to the population: the bound on what
    any mechanism shared by the people (an amplitude dependence the model lacks, a filter, a
    scale) could add to the held-out prediction.

    Per eye condition, per held-out signal (segment, amplitude) and bin, the complex factor K that
    best maps the *other* people's held-out predictions P onto their measurements M (least
    squares, K = Σ conj(P)·M / Σ|P|², leave-one-out) multiplies the person's own prediction; the
    person's held-out frf_vaf with it (averaged over the directions, as ``heldout_frf_vaf``)
    against without. A gain near 0 says the held-out error is the person's own (noise, their
    parameters); a large one says the population shares a misprediction, and K (all people,
    ``factor``: gain and phase per bin) says at which amplitude, segment and frequency."""
    def _pred(r):
        out = {}
        for a, v in (r.get("heldout") or {}).items():
            for key, h in (v.get("H") or {}).items():
                seg, amp = key.rsplit("_", 1)
                out[(seg, float(amp))] = as_complex(h)
        return out

    def _ratio(n, d):  # K per bin; 1 where no other person measured the bin
        n, d = np.asarray(n, complex), np.asarray(d, float)
        return np.where(d > 0, n / np.where(d > 0, d, 1.0), 1.0)

    min_people = PRIOR_MIN_PEOPLE if min_people is None else min_people
    out = {}
    for eyes in sorted({r["eyes"] for r in records}):
        pred = {r["subject"]: _pred(r) for r in records if r["eyes"] == eyes and r.get("success")}
        pred = {s: p for s, p in pred.items() if p}
        if len(pred) <= min_people:
            continue
        keys = sorted({k for p in pred.values() for k in p})
        num = {k: {s: np.where(np.isfinite(data[(s, eyes)][k]), np.conj(p[k]) * data[(s, eyes)][k], 0)
                   for s, p in pred.items() if k in p} for k in keys}
        den = {k: {s: np.where(np.isfinite(data[(s, eyes)][k]), np.abs(p[k]) ** 2, 0)
                   for s, p in pred.items() if k in p} for k in keys}
        num_all = {k: sum(v.values()) for k, v in num.items()}
        den_all = {k: sum(v.values()) for k, v in den.items()}
        before, after = [], []
        for s, p in pred.items():
            me = data[(s, eyes)]
            K = {k: _ratio(num_all[k] - num[k][s], den_all[k] - den[k][s]) for k in p}  # the others' sums
            by_amp = sorted({a for _, a in p})
            before.append(float(np.mean([frf_vaf(p, me, [k for k in p if k[1] == a]) for a in by_amp])))
            after.append(float(np.mean([frf_vaf({k: K[k] * p[k] for k in p}, me, [k for k in p if k[1] == a])
                                        for a in by_amp])))
        b, a_ = np.array(before), np.array(after)
        factor = {f"{k[0]}_{k[1]}": _ratio(num_all[k], den_all[k]) for k in keys}
        out[eyes] = {"n": len(b), "heldout_frf_vaf": _summary_stats(b), "corrected": _summary_stats(a_),
                     "median_gain": float(np.median(a_ - b)), "n_better": int(np.sum(a_ > b)),
                     "factor": {k: {"gain": np.abs(v).tolist(), "phase_deg": np.degrees(np.angle(v)).tolist()}
                                for k, v in factor.items()}}
    return out


def population_tests(records: list, effects=FRF_EFFECTS) -> dict:
    """Per effect, across people: the paired Wilcoxon signed-rank test of the held-out error with
    against without the effect (each direction's relative gain averaged per person), its
    median gain, and for how many people the effect passes and is selected."""
    from scipy.stats import wilcoxon

    out = {}
    for name in effects:
        gains, n_pass, n_sel = [], 0, 0
        for r in records:
            for c in r.get("candidates") or []:
                if c["effect"] == name and "heldout_gain_mean" in c:
                    gains.append(c["heldout_gain_mean"])
                    n_pass += bool(c.get("passes"))
            n_sel += r.get("selected") == name
        g = np.array(gains)
        p = float(wilcoxon(g, alternative="greater").pvalue) if len(g) >= 6 and np.any(g != 0) else float("nan")
        out[name] = {"n": len(g), "median_heldout_gain": float(np.median(g)) if len(g) else None,
                     "n_passing": n_pass, "n_selected": n_sel, "wilcoxon_p": p}
    return out


# --- the fitted set, decided by the data -----------------------------------------------------
#: every parameter a tilt FRF might determine: Table AI's and Table I's (the body is fixed)
FRF_CANDIDATES = ("g_ih", "t_ih", "g_gh", "t_gh", "g_ph", "g_eh", "t_eh", "g_ls", "t_ls", "g_ga", "t_ga", "g_pa",
                  "g_ea", "t_ea", "g_fs", "t_fs", "td_h", "td_a", "kp_a", "kd_a", "kp_h", "kd_h", "kpas_a",
                  "bpas_a", "kpas_h", "bpas_h", "fc_ih", "fc_eh", "fc_ea", "fc_ph", "fc_pa")
#: a parameter is fitted per person when one person's data determine it to this relative SE
FRF_IDENTIFIABLE_SE = 0.5


def choose_fitted(eyes, base, group_params, noise_var: float, candidates=FRF_CANDIDATES,
                  max_rel_se: float = FRF_IDENTIFIABLE_SE) -> dict:
    """Which parameters one person's tilt FRFs determine, at the group fit.

    The exact sensitivity of the bin FRFs (both amplitudes and segments) to every candidate,
    in relative units (∂H/∂log p), and the Fisher information with the per-residual noise
    variance ``noise_var`` of one person's data (from the amplitude-replicate estimate).
    Backward elimination: while some parameter's relative standard error (jointly with the
    others still in the set) exceeds ``max_rel_se``, the worst one is fixed (at its group
    value) and the rest re-assessed. Returns {"fitted": the remaining names, "rel_se": each
    candidate's relative SE when it was fixed or at the end, "order": the elimination order}."""
    mdl = FRFModel(eyes, candidates, base.replace(**group_params))
    th = np.zeros(mdl.par.n)  # the group fit (its values are in the base)
    mdl.update_signals(th)
    H, dH = mdl.H(th, derivatives=True)
    J = np.concatenate([dH[k] for k in H])
    J = np.vstack([J.real, J.imag])
    vals = mdl.par.values(th)
    Jrel = J / mdl.par.dvalues(th)[None, :] * vals[None, :]
    names = list(mdl.fitted)
    live = [i for i in range(len(names)) if np.linalg.norm(Jrel[:, i]) > 1e-9 * np.linalg.norm(Jrel)]
    rel, order = {n: float("inf") for n in names}, [names[i] for i in range(len(names)) if i not in live]
    while live:
        Jl = Jrel[:, live]
        C = np.linalg.pinv(Jl.T @ Jl / noise_var, rcond=1e-15)
        se = np.sqrt(np.maximum(np.diag(C), 0))
        worst = int(np.argmax(se))
        if se[worst] < max_rel_se:
            for i, v in zip(live, se):
                rel[names[i]] = float(v)
            break
        rel[names[live[worst]]] = float(se[worst])
        order.append(names[live[worst]])
        live.pop(worst)
    return {"fitted": tuple(names[i] for i in sorted(live)), "rel_se": rel, "eliminated": order,
            "noise_var": float(noise_var)}


def noise_variance(data: dict, eyes: str, remnant: str = "constant") -> float:
    """Median over people of the per-residual noise variance of one person's FRFs (the
    amplitude-replicate estimate of :func:`noise_ceiling`, per real residual)."""
    out = []
    for (s, e), me in data.items():
        if e != eyes:
            continue
        c = noise_ceiling(data, s, e, remnant)
        tot = sum(float(np.nansum(np.abs(v) ** 2)) for v in me.values())
        n = sum(2 * int(np.sum(np.isfinite(v))) for v in me.values())
        if np.isfinite(c) and n:
            out.append((1 - c) * tot / n)
    return float(np.median(out)) if out else float("nan")


# --- the population prior ---------------------------------------------------------------------
#: fewer other people than this and a person's fits go without a population prior
PRIOR_MIN_PEOPLE = 6
#: the smallest prior SD in scaled (log) units: a parameter every person fits alike is still free
PRIOR_MIN_SD = 0.05


def population_prior(theta_ml: dict, subject: str, noise_sd: float, min_people: int = PRIOR_MIN_PEOPLE):
    """The empirical-Bayes prior for one person's fits, from the maximum-likelihood fits of the
    *other* people (same eye condition): centre the median of their scaled parameters θ̃
    (log units for positive parameters), SD 1.4826 × the median absolute deviation (floored
    at :data:`PRIOR_MIN_SD`). The SD of the ML estimates includes their estimation noise, so
    the prior is a little wider than the population's (errs towards the data).

    ``theta_ml``: {subject: θ̃}; ``noise_sd``: this person's per-residual noise SD (the
    amplitude-replicate estimate), which turns the prior into residual rows w ⊙ (θ̃ − θ̃₀),
    w = noise_sd / SD. Returns (θ̃₀, w, noise_sd), or None with fewer than ``min_people``."""
    others = np.array([t for s, t in theta_ml.items() if s != subject and t is not None])
    if len(others) < min_people or not np.isfinite(noise_sd) or noise_sd <= 0:
        return None
    med = np.median(others, axis=0)
    sd = np.maximum(robust_sd(others, axis=0), PRIOR_MIN_SD)
    return med, noise_sd / sd, float(noise_sd)


#: a person's parameter is called atypical of the other people when its z (below) is at least this
#: in size: 0.27 % of a normal population per parameter, about 2.4 % of people over nine parameters
ATYPICAL_Z = 3.0


def theta_se(jtj, noise_sd: float) -> np.ndarray:
    """The standard errors of θ̃ from a fit's Gauss–Newton matrix JᵀJ and the per-residual noise
    SD: σ·sqrt(diag((JᵀJ)⁻¹)), its eigenvalues floored at 1e-12 of the largest (a direction the
    data do not determine gets a huge error, never a small one as a pseudo-inverse would give)."""
    A = np.asarray(jtj, float)
    lam, V = np.linalg.eigh(0.5 * (A + A.T))
    lam = np.maximum(lam, max(float(lam.max()), 1e-300) * 1e-12)
    return float(noise_sd) * np.sqrt((V ** 2) @ (1.0 / lam))


def population_comparison(fits: dict, subject: str, names, min_people: int = PRIOR_MIN_PEOPLE):
    """Where one person's maximum-likelihood fit falls among the *other* people's (one eye
    condition), parameter by parameter — what a clinician asks of a fit: which of this person's
    parameters lie outside what healthy people have?

    ``fits``: {subject: {"theta": θ̃, "se": its standard errors or None, "params": natural
    values}}. Per parameter: the others' median and robust SD (1.4826 × MAD) of θ̃, the SD of
    their true values τ = sqrt(max(SD² − median(SE²), 0)) (the spread of ML estimates holds their
    estimation noise), and z = (θ̃ − median) / sqrt(τ² + SE²) with the person's own SE (a
    parameter the person's data do not determine is never atypical), floored at
    :data:`PRIOR_MIN_SD`; the percentile of the person's value among the others'; ``atypical``
    when |z| ≥ :data:`ATYPICAL_Z`. Returns {name: {...}} or None with fewer than ``min_people``
    others or without the person's fit."""
    me = fits.get(subject)
    others = [f for s, f in fits.items() if s != subject and f is not None and f.get("theta") is not None]
    if me is None or me.get("theta") is None or len(others) < min_people:
        return None
    th = np.array([f["theta"] for f in others], float)
    med = np.median(th, axis=0)
    sd = robust_sd(th, axis=0)
    se_o = np.array([f["se"] if f.get("se") is not None else np.full(th.shape[1], np.nan) for f in others], float)
    noise2 = np.array([np.median(c[np.isfinite(c)] ** 2) if np.any(np.isfinite(c)) else 0.0 for c in se_o.T])
    tau2 = np.maximum(sd ** 2 - noise2, 0.0)
    x = np.asarray(me["theta"], float)
    se = np.asarray(me["se"], float) if me.get("se") is not None else np.full(len(x), np.nan)
    den = np.sqrt(tau2 + np.where(np.isfinite(se), se ** 2, sd ** 2 - tau2))
    z = (x - med) / np.maximum(den, PRIOR_MIN_SD)
    out = {}
    for i, n in enumerate(names):
        pv = [f["params"][n] for f in others if n in (f.get("params") or {})]
        out[n] = {"value": (me.get("params") or {}).get(n), "others_median": float(np.median(pv)) if pv else None,
                  "z": float(z[i]), "se_theta": float(se[i]) if np.isfinite(se[i]) else None,
                  "theta": float(x[i]), "others_median_theta": float(med[i]), "tau_theta": float(np.sqrt(tau2[i])),
                  "percentile": float(100 * (np.mean(th[:, i] < x[i]) + 0.5 * np.mean(th[:, i] == x[i]))),
                  "n_others": len(others), "atypical": bool(abs(z[i]) >= ATYPICAL_Z)}
    return out


def chance_any_atypical(k: int, threshold: float = ATYPICAL_Z) -> float:
    """The chance that a person of a normal population (every z standard normal) has any of
    ``k`` parameters with |z| ≥ ``threshold``: 1 − (1 − p)^k, p the two-sided tail (k = 1: the
    nominal rate per parameter)."""
    from scipy.stats import norm

    return float(1 - (1 - 2 * norm.sf(threshold)) ** k)


def atypical_words(comparison: dict | None) -> list:
    """The atypical parameters of :func:`population_comparison`, in words, largest |z| first."""
    if not comparison:
        return []
    bad = sorted(((v["z"], n, v) for n, v in comparison.items() if v["atypical"]), key=lambda t: -abs(t[0]))
    return [f"{n} {v['value']:.4g} {'above' if z > 0 else 'below'} the others' median {v['others_median']:.4g} "
            f"(z = {z:+.1f}; {'higher' if z > 0 else 'lower'} than "
            f"{round((v['percentile'] if z > 0 else 100 - v['percentile']) * v['n_others'] / 100)} of {v['n_others']})"
            for z, n, v in bad]


def profile_check(model: FRFModel, measured: dict, theta, comparison: dict | None, noise_sd: float,
                  max_iter: int = 40, objective: float | None = None) -> dict | None:
    """Confirm each atypical parameter of :func:`population_comparison` by the profile of the
    fit's objective instead of its curvature at the fit (updates ``comparison`` in place).

    The standard error σ·sqrt(diag((JᵀJ)⁻¹)) is the curvature at the optimum; where the
    objective has a second valley (a delay trades against a gain, a resonance's phase wraps),
    an optimum can be sharp and far from where the parameter could also lie, and z is then
    far too large (``problems/freiburg_planted.py`` measured it: typical synthetic people's
    eyes-open hip delays called atypical in 18 % of them, 0.27 % nominal; 3 % with the check). For an atypical parameter: the fit
    again with it held at the others' median (the rest free, from the fit), the deviance
    d = (C_held − C_fit)/σ² of the time-domain objectives, and the SE a quadratic objective
    would need for that deviance, |θ̃ − median|/sqrt(d) (equal to the curvature's SE where the
    objective is quadratic; infinite where holding it costs nothing). z is recomputed with the
    larger of the two SEs; ``z_local`` keeps the first, ``deviance_at_median`` and
    ``se_profile`` the check. A held fit that falls leaves the parameter as it was
    (``profile``: "fell"). ``objective``: the fit's time-domain objective (:func:`fit_frf`'s),
    if known; else it is simulated at ``theta``."""
    if not comparison:
        return comparison
    theta = np.asarray(theta, float)
    c_fit = objective
    for i, n in enumerate(model.fitted):
        v = comparison.get(n)
        if not v or not v["atypical"] or v.get("others_median_theta") is None:
            continue
        try:
            if c_fit is None:
                c_fit = _sse(model.update_signals(theta), measured, list(measured))
            med = v["others_median_theta"]
            st = theta.copy()
            st[i] = med
            r = fit_frf(model, measured, starts=[st], n_random=0, max_iter=max_iter, fixed={i: med})
        except FallError:
            v["profile"] = "fell"
            continue
        d = (r["objective"] - c_fit) / float(noise_sd) ** 2
        dist = abs(v["theta"] - med)
        se_p = dist / np.sqrt(d) if d > 0 else np.inf
        se = max(v["se_theta"] if v.get("se_theta") is not None else 0.0, se_p)
        z = (v["theta"] - med) / max(np.sqrt(v["tau_theta"] ** 2 + se ** 2), PRIOR_MIN_SD)
        v.update(z_local=v["z"], deviance_at_median=float(d), se_profile=float(se_p) if np.isfinite(se_p) else None,
                 z=float(z), atypical=bool(abs(z) >= ATYPICAL_Z), profile="checked")
    return comparison


def person_noise_sd(data: dict, subject: str, eyes: str, fallback: float) -> float:
    """This person's per-residual noise SD from their amplitude replicate (:func:`noise_ceiling`),
    or ``fallback`` where it cannot be estimated."""
    me = data[(subject, eyes)]
    c = noise_ceiling(data, subject, eyes)
    tot = sum(float(np.nansum(np.abs(v) ** 2)) for v in me.values())
    n = sum(2 * int(np.sum(np.isfinite(v))) for v in me.values())
    if not (np.isfinite(c) and n):
        return float(fallback)
    return float(np.sqrt(max(1.0 - c, 0.02) * tot / n))


def person_model(shared, eyes, amplitudes, cache: dict) -> FRFModel:
    """The per-person search model of ``eyes`` (the fitted set and the group fit of ``shared``)
    for the amplitudes ``amplitudes``, kept in ``cache`` (a worker's ``shared["cache"]``)."""
    key = ("person", eyes, tuple(sorted(float(a) for a in amplitudes)))
    if key not in cache:
        cache[key] = FRFModel(eyes, shared["fitted"][eyes], shared["base"].replace(**shared["group"][eyes]),
                              amplitudes=key[2])
    return cache[key]


def gauss_newton(model: FRFModel, measured: dict, theta) -> np.ndarray:
    """JᵀJ of the FRF residual (search model, every key of ``measured``, no stability row) at
    ``theta``: with the person's noise SD, the fit's standard errors (:func:`theta_se`)."""
    _, J = _residual(model, measured, list(measured), stable=False)(theta, jac=True)
    return J.T @ J


def comparison_fits(records, data: dict, eyes: str) -> dict:
    """The successful first-pass (maximum-likelihood, :func:`ml_task`) records of ``eyes`` whose
    person is in ``data``, as :func:`population_comparison` takes them: {subject: {"theta",
    "params", "se"}}, se from the record's Gauss–Newton matrix and the person's noise SD (None
    for a journal of an older run, which has no matrix)."""
    fb = float(np.sqrt(noise_variance(data, eyes)))
    return {r["subject"]: {"theta": np.asarray(r["theta"], float), "params": r.get("params"),
                           "se": theta_se(r["jtj"], person_noise_sd(data, r["subject"], eyes, fb)) if r.get("jtj") else None}
            for r in records if r.get("success") and r["eyes"] == eyes and (r["subject"], eyes) in data}


def ml_task(shared, index, payload) -> dict:
    """First pass of the population: one person's maximum-likelihood fit on both amplitudes
    (the data of the empirical-Bayes prior), and one with each population effect (the data of
    the other people's population test, :func:`population_effect_task`); never raises."""
    subject, eyes, measured = payload
    rec = {"index": index, "subject": subject, "eyes": eyes}
    try:
        amps = sorted({a for _, a in measured})
        m = person_model(shared, eyes, amps, shared.setdefault("cache", {}))
        r = fit_frf(m, measured, starts=[np.zeros(m.par.n)], n_random=0, max_iter=shared.get("max_iter", 40))
        # the Gauss–Newton matrix at the fit: the fit's standard errors with the person's noise SD,
        # for the comparison with the other people
        rec.update(success=True, theta=r["theta"].tolist(), frf_vaf=r["frf_vaf"], objective=r["objective"],
                   population_fits={}, jtj=gauss_newton(m, measured, r["theta"]).tolist(),
                   params={n: float(r["params"][n]) for n in m.fitted})
        for name in shared.get("population_effects", ()):  # their values feed the other people's test
            try:
                me = FRFModel(eyes, tuple(shared["fitted"][eyes]) + EFFECTS[name].param_names,
                              shared["base"].replace(**shared["group"][eyes]), (name,), amplitudes=amps)
                st = np.r_[r["theta"], me.par.theta({**me.params(np.zeros(me.par.n)), **EFFECTS[name].null()})[m.par.n:]]
                re = fit_frf(me, measured, starts=[st], n_random=0, max_iter=shared.get("max_iter", 40))
                rec["population_fits"][name] = {"params": {pn: re["params"][pn] for pn in EFFECTS[name].param_names},
                                                "frf_vaf": re["frf_vaf"]}
            except (FallError, InputError) as ex:
                rec["population_fits"][name] = {"reason": str(ex)[:200]}
    except Exception as e:  # noqa: BLE001 - recorded; the person gets no prior contribution
        rec.update(success=False, reason=f"{type(e).__name__}: {e}"[:300])
    return rec


def planted_task(shared, index, payload) -> dict:
    """One synthetic person for checking :func:`population_comparison` against a known answer
    (``problems/freiburg_planted.py``): a real person's maximum-likelihood parameters (the
    template), one of them times ``factor`` (or none: a control), simulated in time with the
    lab's estimator, complex noise of the template's own level added (per residual SD σ at the
    larger amplitude scaled as 1/amplitude: the constant remnant of :func:`noise_ceiling`), then
    fitted and compared exactly as a person of the study is — σ re-estimated from the synthetic
    amplitude replicate, the reference the *other* real people (the template left out). Also
    records each parameter's error against the truth in units of its SE (``error_in_se``). A
    truth outside the bounds or one whose simulation falls is ``infeasible`` (no such person
    stands). Never raises."""
    template, eyes, param, factor, seed = payload
    rec = {"index": index, "template": template, "eyes": eyes, "param": param, "factor": factor, "seed": seed}
    try:
        data, refs = shared["data"], shared["refs"][eyes]
        me = data[(template, eyes)]
        amps = sorted({a for _, a in me})
        m = person_model(shared, eyes, amps, shared.setdefault("cache", {}))
        truth = dict(refs[template]["params"])
        if param is not None:
            truth[param] = truth[param] * factor
        rec["truth"] = truth
        try:  # a truth outside the bounds or one that falls is no person: infeasible, not a failure
            H = m.time_domain.model_frf({**m.params(np.zeros(m.par.n)), **truth})
        except (FallError, InputError) as e:
            rec.update(success=False, infeasible=True, reason=str(e)[:200])
            return rec
        fb = float(np.sqrt(noise_variance(data, eyes)))
        sigma = person_noise_sd(data, template, eyes, fb)
        scale = sigma / np.sqrt(np.mean([(amps[-1] / a) ** 2 for a in amps]))
        rng = np.random.default_rng(seed)
        syn = {k: H[k] + scale * amps[-1] / k[1] * (rng.normal(size=len(H[k])) + 1j * rng.normal(size=len(H[k])))
               for k in me if k in H}
        key = "__planted__"
        data2 = {kk: v for kk, v in data.items() if kk[0] != template}
        data2[(key, eyes)] = syn
        r = fit_frf(m, syn, starts=[np.zeros(m.par.n)], n_random=0, max_iter=shared.get("max_iter", 40))
        sd = person_noise_sd(data2, key, eyes, fb)
        se = theta_se(gauss_newton(m, syn, r["theta"]), sd)
        fits = {s: f for s, f in refs.items() if s != template}
        fits[key] = {"theta": np.asarray(r["theta"], float), "se": se, "params": {n: float(r["params"][n]) for n in m.fitted}}
        c = profile_check(m, syn, r["theta"], population_comparison(fits, key, m.fitted), sd,
                          max_iter=shared.get("max_iter", 40), objective=r["objective"])
        # the fit's error in θ̃ against the known truth, in units of its standard error (a check
        # of the SE itself: N(0, 1) if the linearisation holds)
        err = (np.asarray(r["theta"], float) - m.par.theta(truth)) / se
        rec.update(success=True, comparison=c, frf_vaf=r["frf_vaf"],
                   error_in_se={n: float(v) for n, v in zip(m.fitted, err)},
                   flagged=[n for n, v in (c or {}).items() if v["atypical"]])
    except FallError as e:
        rec.update(success=False, fall=True, reason=str(e)[:200])
    except Exception as e:  # noqa: BLE001 - recorded; the study goes on
        rec.update(success=False, reason=f"{type(e).__name__}: {e}"[:300])
    return rec


# --- the population ---------------------------------------------------------------------------
def person_task(shared, index, payload) -> dict:
    """One person and eye condition (runs in a worker; ``shared["cache"]`` keeps the worker's
    search models between its tasks): :func:`person_fit`, never raises."""
    import time
    import traceback

    subject, eyes, measured = payload
    t0 = time.perf_counter()
    rec = {"index": index, "subject": subject, "eyes": eyes}
    try:
        pr = shared.get("priors", {}).get((subject, eyes))
        st = shared.get("ml", {}).get((subject, eyes))
        r = person_fit(measured, eyes, shared["base"], shared["group"][eyes], fitted=shared["fitted"][eyes],
                       effects=shared.get("effects", FRF_EFFECTS), discover=shared.get("discover", True),
                       seed=index, max_iter=shared.get("max_iter", 40), cache=shared.setdefault("cache", {}),
                       prior=pr, start=st)
        rec.update(r)
        rec["success"] = True
    except Exception as e:  # noqa: BLE001 - recorded; the population run goes on
        rec.update(success=False, reason=f"{type(e).__name__}: {e}"[:300], traceback=traceback.format_exc()[-1500:])
    rec["wall_s"] = time.perf_counter() - t0
    return rec


def population_values(fits: dict, subject: str, eyes: str, min_people: int = PRIOR_MIN_PEOPLE):
    """The value of a population effect's parameters for ``subject``: per parameter the median
    of the *other* people's fits with the same eye condition (``fits``: {(subject, eyes):
    {name: value}}), or None with fewer than ``min_people`` of them."""
    others = [v for (s, e), v in fits.items() if e == eyes and s != subject]
    if len(others) < min_people:
        return None
    return {pn: float(np.median([v[pn] for v in others])) for pn in others[0]}


def population_effect_task(shared, index, payload) -> dict:
    """Third pass of the loop, one person and one population effect: the effect's parameters
    fixed at the median of the *other* people's fits on both amplitudes (same eye condition),
    the base fitted on each amplitude alone under the person's prior (as the base's held-out
    fits), the other amplitude predicted in time; never raises."""
    subject, eyes, measured, name, values = payload
    rec = {"index": index, "subject": subject, "eyes": eyes, "effect": name, "values": values}
    try:
        gbase = shared["base"].replace(**shared["group"][eyes]).replace(**values)
        amps = sorted({a for _, a in measured})
        mh = FRFModel(eyes, shared["fitted"][eyes], gbase, (name,), amplitudes=amps)
        pr = shared.get("priors", {}).get((subject, eyes))
        th_p = np.zeros(mh.par.n) if pr is None else np.asarray(pr[0], float)
        prior = None if pr is None else tuple(pr[:2])
        keys = list(measured)
        ho = {}
        for a in amps:
            fk = [k for k in keys if k[1] == a]
            ok = [k for k in keys if k[1] != a]
            res = fit_frf(mh, measured, fk, starts=[th_p], n_random=0, max_iter=shared.get("max_iter", 40), prior=prior)
            H = mh.time_domain.model_frf(res["params"])
            ho[str(a)] = {"heldout_sse": _sse(H, measured, ok), "heldout_frf_vaf": frf_vaf(H, measured, ok)}
        rec.update(success=True, heldout=ho)
    except Exception as e:  # noqa: BLE001 - recorded; the population run goes on
        rec.update(success=False, reason=f"{type(e).__name__}: {e}"[:300])
    return rec


def population_effect_tests(records: list, prec: list, at_null: dict | None = None) -> dict:
    """Per population effect: each person's held-out gain (Σ|ΔH|² of the base's held-out
    prediction against the one with the effect at the others' value, relative, averaged over
    the two directions), its median, how many people it helps, the one-sided Wilcoxon test that
    it helps, and the median held-out frf_vaf with and without it. ``at_null``: {effect: the
    people whose value was the null, not tested}, counted as ``n_at_null``."""
    from scipy.stats import wilcoxon

    at_null = at_null or {}
    base = {(r["subject"], r["eyes"]): r for r in records if r.get("success") and r.get("heldout")}
    out = {}
    for name in sorted({p["effect"] for p in prec} | set(at_null)):
        gains, v_with, v_without, vals = [], [], [], []
        for p in prec:
            r = base.get((p["subject"], p["eyes"]))
            if p["effect"] != name or not p.get("success") or r is None:
                continue
            b = {str(k): v for k, v in r["heldout"].items()}
            common = [a for a in p["heldout"] if a in b]
            if not common:
                continue
            gains.append(float(np.mean([(b[a]["heldout_sse"] - p["heldout"][a]["heldout_sse"]) / b[a]["heldout_sse"]
                                        for a in common])))
            v_with.append(float(np.mean([p["heldout"][a]["heldout_frf_vaf"] for a in common])))
            v_without.append(float(np.mean([b[a]["heldout_frf_vaf"] for a in common])))
            vals.append(p["values"])
        g = np.array(gains)
        pv = float(wilcoxon(g, alternative="greater").pvalue) if len(g) >= 6 and np.any(g != 0) else float("nan")
        pnames = sorted({k for v in vals for k in v})
        out[name] = {"n": len(g), "median_heldout_gain": float(np.median(g)) if len(g) else None,
                     "n_better": int(np.sum(g > 0)), "wilcoxon_p": pv,
                     "heldout_frf_vaf_with": _summary_stats(v_with), "heldout_frf_vaf_without": _summary_stats(v_without),
                     "values": {pn: _summary_stats(v[pn] for v in vals) for pn in pnames}}
        if name in at_null:
            out[name]["n_at_null"] = len(at_null[name])
            if not vals:  # nobody tested: the value every counted person had
                out[name]["values"] = {pn: {"n": len(at_null[name]), "median": v} for pn, v in EFFECTS[name].null().items()}
    return out


def group_mean(data: dict, eyes: str) -> dict:
    """The complex mean FRF of every person with eye condition ``eyes`` (bins missing for some
    people are averaged over those who have them)."""
    sub = [v for (s, e), v in data.items() if e == eyes]
    keys = sorted({k for v in sub for k in v})
    return {k: nanmean_stack([v[k] for v in sub if k in v]) for k in keys}


def fit_group(data: dict, eyes: str, base, fitted=FRF_SEARCH_FITTED, max_iter: int = 160, n_random: int = 0,
              seed: int = 0) -> dict:
    """The fit of ``fitted`` to the group mean FRFs of eye condition ``eyes`` (:func:`group_mean`)
    from two starts: ``base`` (the thesis' Start set), and the same with the foot-space tilt
    pathway open (:data:`GROUP_OPEN_START`: the Start set's T_fs = 0.099 rad/s is 25× the PRTS
    tilt speed, so κ_fs ≈ 0 and there is no gradient); the better one by time-domain frf_vaf.
    Returns params (the open start's values included where it won), frf_vaf, H, measured,
    status, converged. Raises FallError if both fall."""
    G = group_mean(data, eyes)
    amps = sorted({a for _, a in G})
    g = None
    for over in ({}, GROUP_OPEN_START):
        gm = FRFModel(eyes, fitted, base.replace(**over), amplitudes=amps)
        try:
            gi = fit_frf(gm, G, n_random=n_random, max_iter=max_iter, rng=np.random.default_rng(seed))
        except FallError:
            continue
        gi["params"] = {**over, **gi["params"]}
        if g is None or gi["frf_vaf"] > g["frf_vaf"]:
            g = gi
    if g is None:
        raise FallError(f"FRF study: every group fit for eyes {eyes} falls")
    return {"params": g["params"], "frf_vaf": g["frf_vaf"], "H": g["H"], "measured": G,
            "status": g["status"], "converged": g["converged"]}


def group_task(shared, index, payload) -> dict:
    """One eye condition's group fit (:func:`fit_group`) as a task of the study (journalled, so
    a resumed study reads it back; the two eye conditions run side by side); never raises: a
    fall is recorded and raised by the study."""
    (eyes,) = payload
    rec = {"index": index, "eyes": eyes}
    try:
        g = fit_group(shared["data"], eyes, shared["base"], max_iter=shared["max_iter"], n_random=shared["n_random"],
                      seed=shared["seed"])
        rec.update(success=True, params=g["params"], frf_vaf=g["frf_vaf"], status=g["status"],
                   converged=g["converged"], H={f"{k[0]}_{k[1]:g}": v for k, v in g["H"].items()})
    except FallError as e:
        rec.update(success=False, reason=str(e))
    return rec


def _group_from_record(rec: dict, data: dict) -> dict:
    """:func:`fit_group`'s result from its task's record (live or read back from the journal)."""
    G = group_mean(data, rec["eyes"])
    H = {(k.rsplit("_", 1)[0], float(k.rsplit("_", 1)[1])): as_complex(v) for k, v in rec["H"].items()}
    return {"params": dict(rec["params"]), "frf_vaf": rec["frf_vaf"], "H": H, "measured": G,
            "status": rec["status"], "converged": rec["converged"]}


def _summary_stats(x) -> dict:
    x = np.array([v for v in x if v is not None and np.isfinite(v)], float)
    if not len(x):
        return {"n": 0}
    return {"n": int(len(x)), "median": float(np.median(x)), "iqr": [float(np.percentile(x, 25)),
                                                                    float(np.percentile(x, 75))]}


def _atypical_summary(records) -> dict:
    """How many of ``records`` were compared with the other people, how many have an atypical
    parameter (and how many a normal population would: 1 − (1 − p)^k, p the two-sided normal
    tail beyond :data:`ATYPICAL_Z`, k the parameters compared), the count per parameter, and how
    many parameters the profile check (:func:`profile_check`) found typical after all."""
    comp = [r["population_comparison"] for r in records if r.get("population_comparison")]
    if not comp:
        return {"n": 0}
    k = len(comp[0])
    by = {n: int(sum(c[n]["atypical"] for c in comp if n in c)) for n in comp[0]}
    return {"n": len(comp), "n_any": int(sum(any(v["atypical"] for v in c.values()) for c in comp)),
            "expected_any_normal": len(comp) * chance_any_atypical(k),
            "by_parameter": {n: c for n, c in by.items() if c},
            "withdrawn_by_profile": int(sum(v.get("profile") == "checked" and not v["atypical"]
                                            for c in comp for v in c.values()))}


def _share_above(records, key, baseline):
    """The fraction of ``records`` whose ``key`` exceeds their ``baseline``, over those where
    both are numbers (a single-amplitude person has no held-out figure); None if none has both."""
    pairs = [(r.get(key), r.get(baseline)) for r in records]
    pairs = [(a, b) for a, b in pairs if a is not None and b is not None and np.isfinite(a) and np.isfinite(b)]
    return float(np.mean([a > b for a, b in pairs])) if pairs else None


def _identity(shared: dict) -> dict:
    """What a study's tasks depend on: ``shared`` without the workers' cache of search models
    (run in this process, the tasks add it to ``shared`` itself, and a resumed run that read
    every first-pass fit back would fingerprint otherwise than the run that made them)."""
    return {k: v for k, v in shared.items() if k != "cache"}


# A bin a person (or everybody) lacks is NaN and is masked by ``isfinite`` wherever it is used;
# numpy's complex division of NaNs warns "invalid value" on the way. Quiet for the study only (a
# file with a subset of the bins is valid input), not for other floating-point errors.
@np.errstate(invalid="ignore")
def frf_study(data: dict, eyes=("closed", "open"), base=None, fitted=None, effects=FRF_EFFECTS, discover=True,
              workers=None, run_dir=None, resume=False, progress=False, executor="local", scheduler=None,
              max_iter: int = 40, group_starts: int = 2, seed: int = 0, subjects=None, prior: bool = True,
              prior_people=None, population_effects=FRF_POPULATION_EFFECTS, where="FRF study", max_time=None) -> dict:
    """The whole FRF analysis of a data set (``load_freiburg`` form): group fits, the fitted set
    decided by the data, per-person fits with held-out amplitudes and the loop, baselines and
    population tests. ``subjects`` limits the per-person fits (the group fits and the
    baselines use everybody). With ``prior`` every person's fits are MAP estimates under the
    empirical-Bayes population prior (:func:`population_prior`) from a first pass of
    maximum-likelihood fits of everybody (or of the first ``prior_people`` people per eye
    condition, plus the ones fitted). Returns plain data (``people``, ``group``, ``summary``);
    figures and the report are written by the application layer (``runs.run_fit_frf``).
    ``where`` begins the one-line errors (the application layer names the data file).
    ``max_time`` (s): a time budget, checked between fits (the group fits always run; a fit
    begun runs to its end). What it leaves unrun is named in ``summary["budget"]``: a cut first
    pass runs no person fit (the prior needs every first-pass fit), a cut person pass reports
    the people fitted, and the population tests are then not made; ``resume`` goes on from the
    journals."""
    import os
    import time

    from ..fit.runner import deadline_after, labelled, past_deadline, run_tasks
    from ..model.effects import check_effect_name
    from ..model.parameters import ParameterSet, check_fitted

    t0 = time.perf_counter()
    deadline = deadline_after(max_time, where)
    not_run = []  # what the time budget left unrun (words)
    base = base or ParameterSet.from_preset("start")
    eyes = (eyes,) if isinstance(eyes, str) else tuple(eyes)
    bad = [e for e in eyes if e not in ("open", "closed")]
    if bad:
        raise InputError(f"{where}: eyes {bad[0]!r} is not 'open' or 'closed'")
    eyes = [e for e in eyes if any(k[1] == e for k in data)]
    if not eyes:
        raise InputError(f"{where}: no person has the requested eye condition")
    if subjects is not None:
        subjects = [subjects] if isinstance(subjects, str) else list(subjects)
        unknown = [s for s in subjects if not any(k[0] == s for k in data)]
        if unknown:
            raise InputError(f"{where}: no subject {unknown[0]!r} (known: {', '.join(sorted({k[0] for k in data}))})")
    if fitted is not None:
        fitted = check_fitted(fitted, where)
    for name in (*effects, *population_effects):
        check_effect_name(name, where)
    nvar = {e: noise_variance(data, e) for e in eyes}
    for e in eyes:  # before the group fit: the noise estimate needs the amplitude replicate
        if not np.isfinite(nvar[e]):
            raise InputError(f"{where}, eyes {e}: no person has one segment's FRF at two tilt amplitudes (the noise "
                             "estimate, the noise ceiling and the held-out amplitude need the replicate; --eyes leaves a condition out)")
    group, fitted_by_eyes, ident = {}, {}, {}
    gshared = {"data": data, "base": base, "max_iter": 4 * max_iter, "n_random": group_starts - 2, "seed": seed}
    grecs = run_tasks(group_task, gshared, [(i, (e,)) for i, e in enumerate(eyes)], run_dir=run_dir, resume=resume,
                      workers=min(len(eyes), workers or os.cpu_count() or 1), executor=executor, scheduler=scheduler,
                      label="group fits", journal="group.jsonl")
    for r in sorted(grecs, key=lambda r: r["index"]):
        if not r.get("success"):
            raise FallError(r.get("reason") or f"FRF study: the group fit for eyes {eyes[r['index']]} failed")
        group[r["eyes"]] = _group_from_record(r, data)
    for e in eyes:
        g = group[e]
        if fitted is not None:
            fitted_by_eyes[e] = fitted
        else:
            ch = choose_fitted(e, base, g["params"], nvar[e])
            ident[e] = ch
            fitted_by_eyes[e] = ch["fitted"]
    keys = sorted(k for k in data if k[1] in eyes and (subjects is None or k[0] in subjects))
    tasks = [(i, (s, e, data[(s, e)])) for i, (s, e) in enumerate(keys)]
    workers = workers or max(1, min(len(tasks), os.cpu_count() or 1))
    population_effects = tuple(population_effects) if discover else ()
    shared = {"base": base, "group": {e: group[e]["params"] for e in eyes}, "fitted": fitted_by_eyes,
              "effects": tuple(effects), "discover": discover, "max_iter": max_iter,
              "population_effects": population_effects}
    priors, ml, ml_vaf, n_prior, ml_rec, comparisons = {}, {}, {}, {}, {}, {}
    if prior:
        pkeys = []
        for e in eyes:
            everyone = sorted(k for k in data if k[1] == e)
            pool = everyone if prior_people is None else everyone[:prior_people]
            pkeys += sorted(set(pool) | {k for k in keys if k[1] == e})
        mtasks = [(i, (s, e, data[(s, e)])) for i, (s, e) in enumerate(pkeys)]
        mrecs = run_tasks(ml_task, shared, mtasks, workers=workers, run_dir=run_dir, resume=resume, progress=progress,
                          executor=executor, scheduler=scheduler, label="prior fits", journal="prior.jsonl",
                          persistent=True, deadline=deadline,
                          identity=_identity(shared))
        missing = len(mtasks) - len({r["index"] for r in mrecs})
        if missing:
            not_run.append(f"{missing} of {len(mtasks)} first-pass (maximum-likelihood) fits and so every person's "
                           "fit (the population prior needs all of the first pass)")
        pop_fits = {name: {(r["subject"], r["eyes"]): r["population_fits"][name]["params"] for r in mrecs
                           if r.get("success") and "params" in (r.get("population_fits") or {}).get(name, {})}
                    for name in population_effects}
        for r in mrecs:
            if r.get("success"):
                ml[(r["subject"], r["eyes"])] = np.asarray(r["theta"], float)
                ml_vaf[(r["subject"], r["eyes"])] = r["frf_vaf"]
                ml_rec[(r["subject"], r["eyes"])] = r
        for e in eyes if not missing else ():  # a cut first pass makes no prior (nobody is fitted)
            th_e = {s: t for (s, ee), t in ml.items() if ee == e}
            n_prior[e] = len(th_e)
            fb = float(np.sqrt(nvar[e]))
            for s, ee in keys:
                if ee == e:
                    pr = population_prior(th_e, s, person_noise_sd(data, s, e, fb))
                    if pr is not None:
                        priors[(s, e)] = pr
            # each fitted person against the others' maximum-likelihood fits (journals of an older
            # run carry no Gauss–Newton matrix: the comparison then goes without standard errors)
            fits_e = comparison_fits(ml_rec.values(), data, e)
            names, models = fitted_by_eyes[e], {}
            for s, ee in keys:
                if ee == e:
                    c = population_comparison(fits_e, s, names)
                    if c and any(v["atypical"] for v in c.values()) and (s, e) in ml:
                        # an atypical parameter is confirmed on the profile of the person's objective
                        m = person_model(shared, e, {a for _, a in data[(s, e)]}, models)
                        c = profile_check(m, data[(s, e)], ml[(s, e)], c,
                                          person_noise_sd(data, s, e, fb), max_iter=max_iter,
                                          objective=ml_rec[(s, e)].get("objective"))
                    comparisons[(s, e)] = c
        shared.update(priors=priors, ml=ml)
    recs = [] if not_run else run_tasks(person_task, shared, tasks, workers=workers, run_dir=run_dir, resume=resume,
                                        progress=progress, executor=executor, scheduler=scheduler, label="people",
                                        journal="people.jsonl", persistent=True, deadline=deadline,
                                        identity=_identity(shared))
    recs = sorted(labelled(recs, tasks, ("subject", "eyes")), key=lambda r: r["index"])
    if not not_run and len(recs) < len(tasks):
        done = {r["index"] for r in recs}
        left = [f"{s} eyes {e}" for i, (s, e, _) in tasks if i not in done]
        not_run.append(f"the fits of {len(left)} of {len(tasks)} person-eye conditions ("
                       + ", ".join(left[:5]) + (", ..." if len(left) > 5 else "") + ")")
    people_cut = bool(not_run)  # the tests over people need all of them: made whole or not at all
    if people_cut and discover:
        not_run.append("the population tests")
    prec = []
    if population_effects and prior and (people_cut or past_deadline(deadline)):
        population_effects = ()
        if not people_cut:
            not_run.append("the population-effect tests")
    if population_effects and prior:
        # third pass: each population effect at the median of the other people's maximum-likelihood
        # fits with it (same eye condition; the first pass's people, like the prior), except where
        # that median is the effect's null (to a millionth of the parameter's range: a fit at its
        # bound stops that close): the model with the effect is then the base model, and a test
        # would compare two fits of one model (its gains the fits' numerical noise); those people
        # are counted, not tested
        ptasks, at_null = [], {}
        for name in population_effects:
            for r in recs:
                s, e = r["subject"], r["eyes"]
                values = population_values(pop_fits[name], s, e)
                if not r.get("success") or values is None:
                    continue
                if EFFECTS[name].at_null(values):
                    at_null.setdefault(e, {}).setdefault(name, []).append(s)
                else:
                    ptasks.append((len(ptasks), (s, e, data[(s, e)], name, values)))
        if ptasks:
            prec = run_tasks(population_effect_task, shared, ptasks, workers=workers, run_dir=run_dir, resume=resume,
                             progress=progress, executor=executor, scheduler=scheduler, label="population effects",
                             journal="population_effects.jsonl", persistent=True, deadline=deadline,
                             identity=_identity(shared))
            prec = labelled(prec, ptasks, ("subject", "eyes", None, "effect"))
            if len(prec) < len(ptasks):
                not_run.append(f"{len(ptasks) - len(prec)} of {len(ptasks)} population-effect fits (so the "
                               "population-effect tests)")
                population_effects = ()
    for r in recs:  # baselines (need everybody's data)
        s, e = r["subject"], r["eyes"]
        r["frf_vaf_ml"] = ml_vaf.get((s, e))  # the first pass's fit without the prior
        r["ceiling"] = noise_ceiling(data, s, e)
        r["ceiling_equal_noise"] = noise_ceiling(data, s, e, remnant="equal")
        r["loo_group_mean"] = loo_group_mean(data, s, e)
        r["other_amplitude"] = other_amplitude(data, s, e)
        r["population_comparison"] = comparisons.get((s, e))
        r["atypical"] = atypical_words(comparisons.get((s, e)))
        if r.get("success"):
            r["fraction_of_ceiling"] = r["frf_vaf"] / r["ceiling"] if r["ceiling"] > 0 else None
            r["overfit"] = bool(r["frf_vaf"] > r["ceiling"] + 0.03)
            # no other person with this eye condition: no leave-one-out baseline to beat (None, not False)
            r["beats_loo"] = bool(r["frf_vaf"] > r["loo_group_mean"]) if np.isfinite(r["loo_group_mean"]) else None
    ok = [r for r in recs if r.get("success")]
    summary = {"n": len(recs), "n_ok": len(ok), "wall_s": time.perf_counter() - t0, "fitted": fitted_by_eyes,
               "group_frf_vaf_fit": {e: group[e]["frf_vaf"] for e in eyes},
               "prior": {"used": bool(priors), "people_with_prior": len(priors), "ml_fits": n_prior},
               "budget": None if max_time is None else {"max_time_s": float(max_time), "not_run": not_run,
                                                        "complete": not not_run}}
    for tag, sub in [("all", ok)] + [(e, [r for r in ok if r["eyes"] == e]) for e in eyes]:
        summary[tag] = {"ceiling": _summary_stats(r["ceiling"] for r in sub),
                        "loo_group_mean": _summary_stats(r["loo_group_mean"] for r in sub),
                        "other_amplitude": _summary_stats(r["other_amplitude"] for r in sub),
                        "heldout_beats_other_amplitude": _share_above(sub, "heldout_frf_vaf", "other_amplitude"),
                        "frf_vaf_before": _summary_stats(r["frf_vaf"] for r in sub),
                        "frf_vaf_ml": _summary_stats(r.get("frf_vaf_ml") for r in sub),
                        "frf_vaf_after": _summary_stats(r["frf_vaf_after"] for r in sub),
                        "heldout_frf_vaf": _summary_stats(r.get("heldout_frf_vaf") for r in sub),
                        "fraction_of_ceiling": _summary_stats(r.get("fraction_of_ceiling") for r in sub),
                        "beats_loo": _share_above(sub, "frf_vaf", "loo_group_mean"),
                        "heldout_beats_loo": _share_above(sub, "heldout_frf_vaf", "loo_group_mean"),
                        "n_overfit": int(sum(r["overfit"] for r in sub)),
                        "atypical": _atypical_summary(sub),
                        "selected": {k: sum((r.get("selected") or "none") == k for r in sub)
                                     for k in sorted({r.get("selected") or "none" for r in sub})}}
    # the mean of the people's model FRFs against the group mean, and the amplitude dependence
    for e in eyes:
        sub = [r for r in ok if r["eyes"] == e]
        if not sub:
            continue
        G = group[e]["measured"]
        Hb = {k: np.mean([as_complex(r["H"][f"{k[0]}_{k[1]}"]) for r in sub], axis=0) for k in G}
        Ha = {k: np.mean([as_complex((r.get("H_after") or r["H"])[f"{k[0]}_{k[1]}"]) for r in sub], axis=0) for k in G}
        summary[f"group_frf_vaf_before_{e}"] = frf_vaf(Hb, G)
        summary[f"group_frf_vaf_after_{e}"] = frf_vaf(Ha, G)
        group[e]["H_people_before"], group[e]["H_people_after"] = Hb, Ha
        amps = sorted({a for _, a in G})
        if len(amps) >= 2:
            low = F_BINS < 0.4
            A, B = amps[0], amps[-1]
            summary[f"gain_ratio_below_0.4Hz_{e}"] = {
                seg: {"measured": float(np.mean(np.abs(G[(seg, A)][low]) / np.abs(G[(seg, B)][low]))),
                      "model": float(np.mean(np.abs(Hb[(seg, A)][low]) / np.abs(Hb[(seg, B)][low])))}
                for seg in SEGMENTS if (seg, A) in G and (seg, B) in G}
        # what stays unexplained: relative residual power per band and segment
        bands = {"below 0.3 Hz": F_BINS < 0.3, "0.3-1 Hz": (F_BINS >= 0.3) & (F_BINS < 1.0), "above 1 Hz": F_BINS >= 1.0}
        un = {}
        for seg in SEGMENTS:
            for bname, bm in bands.items():
                num = den = 0.0
                for r in sub:
                    for k, res in r["residual"].items():
                        if k.startswith(seg):
                            res = as_complex(res)
                            meas = data[(r["subject"], e)][(seg, float(k.rsplit("_", 1)[1]))]
                            ok_ = np.isfinite(meas) & bm
                            num += float(np.sum(np.abs(res[ok_]) ** 2))
                            den += float(np.sum(np.abs(meas[ok_]) ** 2))
                un[f"{seg} {bname}"] = num / den if den else None
        summary[f"unexplained_{e}"] = un
    summary["systematic_heldout"] = systematic_heldout(ok, data)
    if discover and not people_cut:
        summary["population_tests"] = population_tests(ok, effects)
    if population_effects and prior:
        summary["population_effects"] = {e: population_effect_tests(ok, [p for p in prec if p["eyes"] == e],
                                                                    at_null.get(e))
                                         for e in eyes}
    return {"people": recs, "group": group, "identifiability": ident, "summary": summary,
            "population_effects": prec}
