"""The Freiburg posture-lab tilt FRFs: loading, the lab's experiment in the model, fitting.

Data: ``../shared/data/freiburg/`` (read from there; ``data_dir`` overrides). See
that folder's README for provenance (COMTEST and FRF-statistics repositories),
conventions and caveats. 49 healthy people, eyes open and closed, hip-marker
(LS) and shoulder-minus-hip (TS) angle FRFs to pseudorandom support-surface
tilt of 0.5° and 1° peak-to-peak, 11 bins from 0.05 to 2.2 Hz.

The experiment in the model (docs/model.md, "Freiburg experiment")
-----------------------------------------------------------------
Six trials per person and eye condition, as pooled by the lab: tilt 0.5° with
no translation, 0.8 cm and 1.5 cm peak-to-peak translation (conditions 2, 5, 8)
and the same at 1° (3, 6, 9). Each trial: 1.97 s at rest, then three 20-s cycles
of the 80-state tilt PRTS (0.25 s per state) and six 10-s cycles of the
translation PRTS, both starting at the end of the rest (the relative timing is
undocumented; ``translation_shift`` moves it). Sampling 100 Hz = the model grid.
Translation enters as the base acceleration, the displacement's second
derivative band-limited at 10 Hz. Eyes closed: no vision; eyes open: a still
visual scene (which, in this noise-free model, adds nothing to the vestibular
estimate — the two eye conditions differ only through their fitted parameters).
The model's LS and TS are the lab's marker angles (``frf.marker_angles``) and its
FRFs come from the lab's estimator (``frf.lab_frf``): the same windows, bins, H1
and complex pooling over the three trials.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from ..model.dec import INPUTS, ModelSpec
from ..errors import InputError
from ..data.frf import BINS, HIP_MARKER, N_WIN, SHOULDER_MARKER, STIM_DELAY, dft_lines, lab_frf, marker_angles, \
    window_starts
from ..model.stimuli import freiburg_tilt, freiburg_translation
from ..fit.transcription import Objective

__all__ = ["DEFAULT_DATA", "load_freiburg", "FreiburgExperiment", "FRFObjective", "FRF_FITTED", "frf_vaf",
           "FreiburgProblem"]



def default_data_dir() -> Path:
    """Where the Freiburg data are read from by default: ``$DECCASADI_DATA`` if set, else the
    first existing of ``../shared/data/freiburg`` next to the source tree and relative to the
    current directory (the project's layout; the package carries no data)."""
    import os

    env = os.environ.get("DECCASADI_DATA")
    if env:
        return Path(env)
    cands = [Path(__file__).resolve().parents[3] / "shared" / "data" / "freiburg",
             Path.cwd().parent / "shared" / "data" / "freiburg", Path.cwd() / "shared" / "data" / "freiburg"]
    return next((c for c in cands if c.exists()), cands[0])


DEFAULT_DATA = default_data_dir()
AMPS = (0.5, 1.0)
SEGMENTS = ("hip", "shoulder")  # LS, TS
TRANSLATIONS = (0.0, 0.8, 1.5)  # cm peak-to-peak, pooled into each tilt FRF
LEAD = 197  # samples at rest before the PRTS starts (prtsShort_1.csv: 1.97 s of zeros)
N_TRIAL = 6200  # 62 s: the lab's second window ends at 4194 + 2000; a multiple of the shooting interval
#: Fitted for tilt FRFs: the visual weights and thresholds have no pathway without a moving
#: scene, and the small torque thresholds (a few hundredths of N·m) none at these torques.
#: Candidates for the tilt FRFs: the library without force_lag (no rod forces in these trials).
FRF_CANDIDATES = ("activation_lag", "torque_feedback", "integral_control", "ankle_stiffness_cubic", "vestibular_bias",
                  "tilt_scale")
#: In-sample tolerance of the FRF selection (ΔBIC on the 0.5° fit must stay below this).
FRF_BIC_TOLERANCE = 2.0
FRF_FITTED = ("g_ih", "g_gh", "g_ph", "g_eh", "g_ls", "t_ls", "g_ga", "g_pa", "g_ea", "g_fs", "t_fs", "td_h", "td_a")


def load_freiburg(data_dir=None, path=None) -> dict:
    """{(subject, eyes): {(segment, amplitude): complex H (11,)}} from ``freiburg_np_frf.csv``
    (or any FRF file of that schema, ``path``; ``data.frf_files``; a folder as ``path`` is read
    as ``data_dir``). Bins a file does not give are NaN."""
    from ..data.frf_files import read_frf_file
    from ..data.frf import F_BINS

    if path is not None and Path(path).is_dir():  # the data folder given as the path
        path, data_dir = None, path
    if path is None:
        d = Path(data_dir) if data_dir else default_data_dir()
        path = d / "freiburg_np_frf.csv"
        if not path.exists():
            raise InputError(f"{path}: no such file (give the folder that holds freiburg_np_frf.csv, or an FRF file itself)")
    raw = read_frf_file(path)
    out = {}
    for key, dd in raw.items():
        out[key] = {}
        for sk, byb in dd.items():
            H = np.full(len(F_BINS), np.nan + 1j * np.nan)
            for b, h in byb.items():
                H[b] = h
            out[key][sk] = H
    return out


def frf_vaf(H_model: dict, H_meas: dict, keys=None) -> float:
    """1 − Σ|H_model − H_meas|² / Σ|H_meas|² over bins, segments and amplitudes (bins missing
    from the measurement, NaN, are left out)."""
    keys = [k for k in (keys or list(H_meas)) if k in H_meas]
    num = den = 0.0
    for k in keys:
        ok = np.isfinite(H_meas[k])
        num += float(np.sum(np.abs(H_model[k][ok] - H_meas[k][ok]) ** 2))
        den += float(np.sum(np.abs(H_meas[k][ok]) ** 2))
    return 1.0 - num / den if den > 0 else float("nan")


@dataclass
class FreiburgExperiment:
    """The six trials of one person and eye condition, on the model grid (10 ms = the lab's 100 Hz)."""

    amplitudes: tuple = AMPS
    translations: tuple = TRANSLATIONS
    translation_shift: float = 0.0  # s, translation start relative to the tilt start
    f_max_translation: float = 10.0
    dt: float = 0.01
    trials: list = field(default_factory=list)

    def __post_init__(self):
        if abs(self.dt - 0.01) > 1e-12:
            raise InputError("Freiburg experiment: the model grid must be the lab's 100 Hz (dt = 0.01 s)")
        self.trials = []
        for amp in self.amplitudes:
            for tr in self.translations:
                self.trials.append((f"tilt{amp}_trans{tr}", amp, tr, self._inputs(amp, tr)))

    def _inputs(self, amp_deg, trans_cm):
        N = N_TRIAL
        U = np.zeros((len(INPUTS), N))
        pos, _ = freiburg_tilt(amp_deg)
        fs = np.zeros(N)
        cyc = np.tile(pos, 3)
        fs[LEAD:LEAD + len(cyc)] = cyc
        fs[LEAD + len(cyc):] = cyc[-1]
        fs = np.radians(fs)
        U[INPUTS.index("FS")] = fs
        U[INPUTS.index("FS_dot")] = np.r_[np.diff(fs), 0.0] / self.dt  # exact: piecewise-linear tilt
        if trans_cm:
            d = freiburg_translation(trans_cm / 100.0)  # m, one 10-s cycle (1000 samples)
            n = len(d)
            Df = np.fft.rfft(d)
            f = np.fft.rfftfreq(n, self.dt)
            Df[f > self.f_max_translation] = 0
            acc = np.fft.irfft(Df * (2j * np.pi * f) ** 2, n)
            shift = int(round(self.translation_shift / self.dt))
            a = np.zeros(N)
            a[LEAD:LEAD + 6 * n] = np.roll(np.tile(acc, 6), shift)
            U[INPUTS.index("a_b")] = a
        return U

    def stimulus_deg(self, amp):
        """The recorded tilt channel of a trial in deg, the FRF denominator. The lab's
        channel leads the platform's movement by 4 samples (``stimdel = -4``: "delay between
        platf command and movement"); the model's FS is the movement, so the channel is the
        movement advanced by 4 samples, and the lab's estimator re-aligns the two."""
        pos, _ = freiburg_tilt(amp)
        x = np.zeros(N_TRIAL)
        cyc = np.tile(pos, 3)
        x[LEAD:LEAD + len(cyc)] = cyc
        x[LEAD + len(cyc):] = cyc[-1]
        return np.r_[x[-STIM_DELAY:], np.full(-STIM_DELAY, x[-1])]


class FRFObjective(Objective):
    """The lab's pooled FRFs as lifted outputs: H1 is linear in the response samples once the
    stimulus is known, so ã = A·z with z the marker angles; residual r = w (H_model − H_meas)
    per bin (real and imaginary parts), w = 1/|H_meas| ("relative": a 10 % error counts the
    same at every frequency) or 1 ("none")."""

    def __init__(self, exp: FreiburgExperiment, measured: dict, l_l: float, weighting: str = "relative",
                 amplitudes=None):
        amplitudes = tuple(amplitudes or exp.amplitudes)
        self.exp, self.measured, self.amplitudes = exp, measured, amplitudes
        self.trials = [(nm, U) for nm, amp, _, U in exp.trials if amp in amplitudes]
        self.trial_amp = [amp for _, amp, _, _ in exp.trials if amp in amplitudes]
        self.default_interval = 1550
        self.transform = ("markers", l_l, HIP_MARKER, SHOULDER_MARKER)
        nb = len(BINS)
        self.keys = [(seg, amp) for amp in amplitudes for seg in SEGMENTS]
        na = 2 * nb * len(self.keys)
        N = N_TRIAL
        starts = window_starts(N)
        rows, cols, vals = [], [], []
        for ti, amp in enumerate(self.trial_amp):
            x = np.radians(exp.stimulus_deg(amp))  # rad, as the model's marker angles
            ntr = sum(1 for a in self.trial_amp if a == amp)
            # H1 over windows: Σ_w conj(X_w) Y_w / Σ_w |X_w|², Y_w = DFT of z over window w
            X = [dft_lines(x[s + STIM_DELAY:s + STIM_DELAY + N_WIN]) for s in starts]
            k = np.arange(N_WIN)
            for b, lines in enumerate(BINS):
                idx = np.array(lines) - 1
                den = sum(float(np.sum(np.abs(Xw[idx]) ** 2)) for Xw in X)
                for wi, s in enumerate(starts):
                    E = (2.0 / N_WIN) * np.exp(-2j * np.pi * np.outer(np.array(lines), k) / N_WIN)
                    wts = (np.conj(X[wi][idx])[:, None] * E).sum(axis=0) / den / ntr  # pooled mean
                    for si, seg in enumerate(SEGMENTS):
                        key = self.keys.index((seg, amp))
                        col = ti * 2 * N + 2 * (s + k) + si
                        for part, v in ((0, wts.real), (1, wts.imag)):
                            rows.append(np.full(N_WIN, 2 * nb * key + 2 * b + part))
                            cols.append(col)
                            vals.append(v)
        rows, cols, vals = map(np.concatenate, (rows, cols, vals))
        self.A = sp.csr_matrix((vals, (rows, cols)), shape=(na, 2 * N * len(self.trials)))
        d, w = [], []
        for key in self.keys:
            H = measured[key]
            ww = 1.0 / np.maximum(np.abs(H), 1e-6) if weighting == "relative" else np.ones(len(H))
            for b in range(nb):
                d += [ww[b] * H[b].real, ww[b] * H[b].imag]
                w += [ww[b], ww[b]]
        self.weights_ = np.array(w)
        self.C = sp.diags(self.weights_).tocsr()
        self.d = np.array(d)
        self.n_mu = 0
        self.a_scale = np.ones(na)
        self.fit_samples = na

    def H_from_lifted(self, a) -> dict:
        nb = len(BINS)
        return {key: a[2 * nb * i:2 * nb * (i + 1):2] + 1j * a[2 * nb * i + 1:2 * nb * (i + 1):2]
                for i, key in enumerate(self.keys)}


class FreiburgProblem:
    """Fit one person and eye condition (both amplitudes at once, or the given ones)."""

    def __init__(self, measured: dict, eyes: str, body=None, base=None, fitted=FRF_FITTED, effects=(),
                 amplitudes=AMPS, weighting="relative", translation_shift=0.0, objectives=None,
                 translations=TRANSLATIONS):
        from ..model.body import Body
        from ..model.parameters import ParameterSet

        if eyes not in ("open", "closed"):
            raise InputError(f"eyes must be 'open' or 'closed', got {eyes!r}")
        self.measured, self.eyes = measured, eyes
        self.body = body or Body.winter()
        self.base = base if base is not None else ParameterSet.from_preset("start", self.body)
        self.fitted = tuple(fitted)
        self.spec = ModelSpec(vision=(eyes == "open"), effects=tuple(effects))
        self.amplitudes = tuple(amplitudes)
        self.exp = FreiburgExperiment(amplitudes=tuple(sorted(set(self.amplitudes))), translations=tuple(translations),
                                      translation_shift=translation_shift)
        self.weighting = weighting
        # FRF objectives by (leg length, weighting, amplitudes, translation shift): a dict
        # shared by the problems of one person's data (effects do not change the objective)
        self._objectives = {} if objectives is None else objectives
        self._ms = None
        self._sim = None

    @property
    def simulator(self):
        if self._sim is None:
            from ..sim.simulator import Simulator

            self._sim = Simulator(self.spec)
        return self._sim

    def objective(self):
        """The lifted FRF objective (built once per leg length, weighting, amplitudes and
        translation timing, and shared through ``objectives`` with the other problems of
        the same person's data)."""
        key = (self.base["l_l"], self.weighting, self.amplitudes, self.exp.translation_shift)
        if key not in self._objectives:
            self._objectives[key] = FRFObjective(self.exp, self.measured, self.base["l_l"], self.weighting,
                                                 self.amplitudes)
        return self._objectives[key]

    def transcription(self, threads=2):
        if self._ms is None:
            from ..fit.transcription import MultipleShooting

            self._ms = MultipleShooting(self.simulator, self.objective(), self.base, self.fitted, threads=threads)
        return self._ms

    def params(self, fitted_values):
        return self.base.replace(**{k: float(v) for k, v in fitted_values.items()})

    def model_frf(self, params, amplitudes=None) -> dict:
        """Forward-simulated model FRFs {(segment, amp): H} with the lab's estimator."""
        ps = params if not isinstance(params, dict) else self.params(params)
        sim = self.simulator
        m = sim.model
        p = m.param_vector(ps)
        w = np.asarray(m.weights(p)).ravel()
        out = {}
        for nm, amp, tr, U in self.exp.trials:
            if amp not in (amplitudes or self.amplitudes):
                continue
            f = sim._buffered(U.shape[1])
            Y = f({0: m.x0(), 1: U, 2: p, 3: w})[0]
            if not np.all(np.isfinite(Y)) or np.max(np.abs(Y)) > 0.3:
                from ..errors import FallError

                raise FallError(f"fall in Freiburg trial {nm}", condition=nm)
            ls, ts = marker_angles(Y[0], Y[1], ps["l_l"])
            x = self.exp.stimulus_deg(amp)
            for seg, z in (("hip", ls), ("shoulder", ts)):
                H = lab_frf(x, np.degrees(z))["H"]
                out.setdefault((seg, amp), []).append(H)
        return {k: np.mean(v, axis=0) for k, v in out.items()}

    def evaluate(self, params, amplitudes=None) -> dict:
        H = self.model_frf(params, amplitudes)
        keys = list(H)
        return {"frf_vaf": frf_vaf(H, self.measured, keys), "H": H}

    def residuals(self, params):
        H = self.model_frf(params)
        obj = self.objective()
        a = np.concatenate([np.column_stack([H[k].real, H[k].imag]).ravel() for k in obj.keys])
        return obj.C @ a - obj.d


# --- one person: fit, residual, discovery (runs in a worker process) ----------------------
def _solve(prob, start: dict | None, threads: int, max_iter: int = 40, stall_tol: float = 0.02):
    """One IPOPT fit. FRF fits of real data end in long flat valleys; a fit stops when the
    objective fell by less than 2 % over 5 iterations, or after 40 iterations."""
    ms = prob.transcription(threads=threads)
    ms.stall_tol = stall_tol
    vals = {**dict(zip(ms.model.param_names, ms.p_base)), **(start or {})}
    sol = ms.solve(params_start=vals, ipopt_options={"max_iter": max_iter})
    return sol


def _interval_report(prob, params):
    from ..fit.identifiability import analyze

    try:
        ms = prob.transcription()
        r, J = ms.residual_jacobian(ms.theta_from_params({**dict(zip(ms.model.param_names, ms.p_base)), **params}))
        ident = analyze(_Shim(prob), params, r, J)
        return {n: [float(lo), float(hi)] for n, (lo, hi) in zip(ident.names, ident.ci95)}, ident.identifiable
    except Exception as e:  # reported, never sinks the person
        return {"error": f"{type(e).__name__}: {e}"}, []


class _Shim:
    """What ``identifiability.analyze`` needs of a problem."""

    def __init__(self, prob):
        self.fitted = prob.fitted
        self.conditions = [None] * 2


def residual_by_bin(H_model: dict, H_meas: dict) -> dict:
    """Complex residual H_meas − H_model per (segment, amplitude) and its magnitude relative to |H_meas|."""
    return {f"{seg}_{amp}": {"abs": np.abs(H_meas[(seg, amp)] - H_model[(seg, amp)]).tolist(),
                             "rel": (np.abs(H_meas[(seg, amp)] - H_model[(seg, amp)]) / np.abs(H_meas[(seg, amp)])).tolist()}
            for seg, amp in H_meas if (seg, amp) in H_model}


def person_task(shared, index, payload) -> dict:
    """Fit one person and eye condition, trace the residual, try the effect library.

    Held-out selection: candidates are fitted on the 0.5° FRFs and tested on the 1° FRFs;
    a candidate passes if its error on 1° is lower than the base's by more than 10 % and its
    BIC on 0.5° is not worse by more than 2. The held-out amplitude carries the decision:
    a fit set of 44 numbers gives the in-sample BIC little power (docs/model.md,
    "Freiburg: closing the loop"). The chosen effect is then refitted on both amplitudes.
    """
    import time as _time

    from ..loop.discover import HELDOUT_GAIN, lm_score, score_step_start
    from ..model.effects import EFFECTS
    from ..errors import FallError
    from ..fit.identifiability import analyze  # noqa: F401  (import early: clear failure if missing)

    t0 = _time.perf_counter()
    subject, eyes, measured = payload
    threads = shared.get("threads", 1)
    max_iter = shared.get("max_iter", 40)
    rec = {"index": index, "subject": subject, "eyes": eyes}
    try:
        from ..model.body import Body

        from functools import partial

        body = Body.winter(shared.get("height", 1.70), shared.get("mass", 68.0))
        # every problem of this person shares one objective per amplitude set
        Problem = partial(FreiburgProblem, measured, eyes, body=body, objectives={})
        base = Problem()
        timing = {}
        sol = _solve(base, None, threads, max_iter)
        timing["base_fit_s"] = _time.perf_counter() - t0
        ev = base.evaluate(sol.params)
        rec.update(frf_vaf_before=ev["frf_vaf"], params_before=sol.params, status_before=sol.status)
        rec["intervals_before"], rec["identifiable_before"] = _interval_report(base, sol.params)
        rec["residual_before"] = residual_by_bin(ev["H"], measured)
        rec["H_before"] = {f"{k[0]}_{k[1]}": [[z.real, z.imag] for z in v] for k, v in ev["H"].items()}
        rec["selected"], rec["after_params"], rec["frf_vaf_after"] = None, sol.params, ev["frf_vaf"]
        if shared.get("discover", True):
            half = Problem(amplitudes=(0.5,))
            sol_h = _solve(half, None, threads, max_iter)
            obj_fit = float(np.sum(half.residuals(sol_h.params) ** 2))
            test = Problem(amplitudes=(1.0,))
            obj_test = float(np.sum(test.residuals(sol_h.params) ** 2))
            # score every library effect at its null value on the 0.5° fit
            ranking = []
            base_half = half.params(sol_h.params)
            for name in shared.get("effects", FRF_CANDIDATES):
                e = EFFECTS[name]
                pe = Problem(amplitudes=(0.5,), effects=(name,),
                             base=base_half.replace(**e.null()), fitted=FRF_FITTED + e.score)
                ms = pe.transcription(threads=threads)
                vals = {**dict(zip(ms.model.param_names, ms.p_base))}
                r, J = ms.residual_jacobian(ms.theta_from_params(vals))
                sc = lm_score(r, J, len(FRF_FITTED), e)
                ranking.append({"effect": name, **{k: sc[k] for k in ("score", "p_value", "step")}})
            ranking.sort(key=lambda d: -d["score"])
            rec["ranking"] = ranking
            timing["scores_done_s"] = _time.perf_counter() - t0
            cands = []
            N = len(half.objective().d)
            for d in ranking[:shared.get("n_refit", 2)]:
                if d["p_value"] > shared.get("refit_p", 0.05):
                    continue  # no evidence at the null: not worth a refit
                e = EFFECTS[d["effect"]]
                start = score_step_start(sol_h.params, e, d["step"])
                pe = Problem(amplitudes=(0.5,), effects=(e.name,),
                             base=base.base.replace(**e.null()), fitted=FRF_FITTED + e.param_names)
                try:
                    s_e = _solve(pe, start, threads, max_iter)
                    fit_e = float(np.sum(pe.residuals(s_e.params) ** 2))
                    te = Problem(amplitudes=(1.0,), effects=(e.name,),
                                 base=base.base.replace(**e.null()), fitted=FRF_FITTED + e.param_names)
                    test_e = float(np.sum(te.residuals(s_e.params) ** 2))
                except FallError as ex:
                    cands.append({"effect": e.name, "success": False, "reason": str(ex)})
                    continue
                k = len(e.param_names)
                dbic = N * np.log(max(fit_e, 1e-300) / max(obj_fit, 1e-300)) + k * np.log(N)
                gain = (obj_test - test_e) / obj_test if obj_test > 0 else 0.0
                cands.append({"effect": e.name, "success": True, "delta_bic": float(dbic), "heldout_gain": float(gain),
                              "params": {pn: s_e.params[pn] for pn in e.param_names},
                              "passes": bool(dbic < FRF_BIC_TOLERANCE and gain > HELDOUT_GAIN), "all": s_e.params})
            rec["candidates"] = [{k: v for k, v in c.items() if k != "all"} for c in cands]
            timing["candidates_done_s"] = _time.perf_counter() - t0
            passing = [c for c in cands if c.get("passes")]
            if passing:
                best = max(passing, key=lambda c: c["heldout_gain"])
                e = EFFECTS[best["effect"]]
                full = Problem(effects=(e.name,),
                               base=base.base.replace(**e.null()), fitted=FRF_FITTED + e.param_names)
                start = {**sol.params, **best["params"]}
                s_f = _solve(full, start, threads, max_iter)
                ev_f = full.evaluate(s_f.params)
                if ev_f["frf_vaf"] > ev["frf_vaf"]:
                    rec.update(selected=e.name, after_params=s_f.params, frf_vaf_after=ev_f["frf_vaf"])
                    rec["intervals_after"], _ = _interval_report(full, s_f.params)
                    rec["H_after"] = {f"{k[0]}_{k[1]}": [[z.real, z.imag] for z in v] for k, v in ev_f["H"].items()}
                    rec["residual_after"] = residual_by_bin(ev_f["H"], measured)
        rec["success"] = True
        rec["timing"] = timing
    except FallError as e:
        rec.update(success=False, reason=f"fall: {e}")
    except Exception as e:  # recorded; the population run goes on
        import traceback

        rec.update(success=False, reason=f"{type(e).__name__}: {e}"[:300], traceback=traceback.format_exc()[-1500:])
    rec["wall_s"] = _time.perf_counter() - t0
    return rec
