"""Fixed-step simulation of the closed loop over whole trials.

One CasADi Function (``mapaccum`` of the model step) runs a trial; it is compiled
to C once (``compile.py``). The result keeps the full trial; ``cycle_average``
gives the thesis' fitted signals: the average over cycles 2–8, made zero-mean.
A simulation whose |LS| or |TS| passes :data:`FALL_LIMITS`, or turns non-finite,
raises :class:`~deccasadi.errors.FallError` naming the time and the condition.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from .compile import BufferedFunction, compiled
from ..model.dec import INPUTS, ModelSpec, build_model
from ..errors import FallError, InputError
from ..metrics import cycle_rows, vaf  # cycle_rows: re-exported beside cycle_average

__all__ = ["Simulator", "SimResult", "cycle_average", "cycle_rows", "FALL_LIMITS"]

#: |LS| and |TS| (rad) beyond which the body is taken to have fallen.
FALL_LIMITS = {"LS": 0.3, "TS": 0.6}


def cycle_average(x: np.ndarray, n: int, skip: int = 1, zero_mean: bool = True) -> np.ndarray:
    """Average of a trial over its cycles after the first ``skip`` (thesis: cycles 2–8)."""
    x = np.asarray(x, float)
    c = len(x) // n
    if c <= skip:
        raise InputError(f"cycle average: {c} cycle(s) of {n} samples, need more than {skip}")
    avg = x[skip * n:c * n].reshape(c - skip, n).mean(axis=0)
    return avg - avg.mean() if zero_mean else avg


@dataclass
class SimResult:
    """One simulated trial.

    Attributes
    ----------
    condition : name of the stimulus condition
    dt, cycles, n : step (s), number of cycles, samples per cycle
    t : time (s) of each sample; LS, TS : segment angles (rad) at t
    inputs : (n_inputs, N) stimulus actually applied (``dec.INPUTS`` order)
    signals : internal signals by name when requested
    """

    condition: str
    dt: float
    cycles: int
    n: int
    t: np.ndarray
    LS: np.ndarray
    TS: np.ndarray
    inputs: np.ndarray
    signals: dict = field(default_factory=dict)

    def average(self, skip: int = 1) -> dict:
        """Cycle-averaged (cycles skip+1 …), zero-mean LS and TS."""
        return {"LS": cycle_average(self.LS, self.n, skip), "TS": cycle_average(self.TS, self.n, skip)}

    def periodicity(self) -> float:
        """Largest difference (rad) between the last two cycles of LS and TS."""
        n = self.n
        return float(max(np.abs(s[-n:] - s[-2 * n:-n]).max() for s in (self.LS, self.TS)))

    def vaf_against(self, measured: dict) -> dict:
        avg = self.average()
        return {k: vaf(avg[k], measured[k]) for k in ("LS", "TS")}


class Simulator:
    """Builds the model once and simulates trials with any parameter set.

    Parameters
    ----------
    spec : :class:`~deccasadi.dec.ModelSpec` (step, smooth or sharp dead zones, effects)
    compile : compile the trial Functions to C (default True; falls back silently)
    """

    def __init__(self, spec: ModelSpec | None = None, compile: bool = True):
        self.spec = spec or ModelSpec()
        self.model = build_model(self.spec)
        self.compile = compile
        self._trial_fns: dict = {}

    # --- Functions ---------------------------------------------------------------------
    def trial_function(self, N: int, signals=False) -> ca.Function:
        """(x0, U, p, w) -> (Y, x_N): N steps from x0 (Y stacks the internal signals too
        with ``signals``: True for every one in ``model.signal_names`` order, or a tuple of
        names in that order). Trials run cycle by cycle through the one-cycle Function."""
        if signals and signals is not True:
            signals = tuple(signals)
            bad = [n for n in signals if n not in self.model.signal_names]
            if bad:
                raise InputError(f"unknown signal {bad[0]!r}; known: {', '.join(self.model.signal_names)}")
        key = (N, signals)
        if key not in self._trial_fns:
            m = self.model
            if signals:
                # one step that also returns the internal signals
                xs, us = ca.SX.sym("x", m.nx), ca.SX.sym("u", len(INPUTS))
                ps, ws = ca.SX.sym("p", m.np), ca.SX.sym("w", m.nw)
                xn, y = m.step(xs, us, ps, ws)
                sig = m.probe(xs, us, ps, ws)
                if signals is not True:
                    sig = ca.vertcat(*[sig[m.signal_names.index(n)] for n in signals])
                step = ca.Function("step_sig", [xs, us, ps, ws], [xn, ca.vertcat(y, sig)])
            else:
                step = m.step
            acc = step.mapaccum("trial", N)
            x0 = ca.MX.sym("x0", m.nx)
            U = ca.MX.sym("U", len(INPUTS), N)
            p = ca.MX.sym("p", m.np)
            w = ca.MX.sym("w", m.nw)
            X, Y = acc(x0, U, p, w)
            tag = "all" if signals is True else (f"{len(signals)}sig" if signals else "out")
            f = ca.Function(f"dec_trial_{N}_{tag}", [x0, U, p, w], [Y, X[:, -1]], ["x0", "U", "p", "w"],
                            ["Y", "xN"])
            # the cache key: everything the Function is built from (serialising it costs 0.2 s)
            desc = repr(("trial", N, signals, dataclasses.astuple(self.spec)))
            self._trial_fns[key] = compiled(f, key=desc) if self.compile else f
        return self._trial_fns[key]

    def _buffered(self, N: int, signals: bool = False):
        """The trial Function evaluated through CasADi's buffers (numpy in and out without DM
        conversion: 13 ms against 35 ms for the 24 cycles of the bench simulation)."""
        key = ("buffered", N, signals)
        if key not in self._trial_fns:
            self._trial_fns[key] = BufferedFunction(self.trial_function(N, signals), {})
        return self._trial_fns[key]

    # --- running ------------------------------------------------------------------------
    def run(self, params, stimulus, cycles: int = 8, signals=None, check_fall: bool = True) -> SimResult:
        """Simulate ``cycles`` cycles of ``stimulus`` with ``params`` (a ParameterSet).

        ``signals``: ``True`` for every internal signal, or a list of names
        (``self.model.signal_names``).
        """
        if abs(stimulus.dt - self.spec.dt) > 1e-12:
            raise InputError(f"stimulus {stimulus.name}: step {stimulus.dt} s differs from the model's {self.spec.dt} s")
        if not isinstance(cycles, int) or cycles < 1:
            raise InputError(f"cycles must be a positive integer, got {cycles!r}")
        m = self.model
        p = m.param_vector(params)
        w = np.asarray(m.weights(p)).ravel()
        Uc = stimulus.cycle()
        n = Uc.shape[1]
        want = signals is not None and signals is not False
        f = self._buffered(n, want)
        x, Ys = m.x0(), []
        f._set({1: Uc, 2: p, 3: w})
        for _ in range(cycles):  # the stimulus is periodic: one compiled cycle, run repeatedly
            Yc, xn = f({0: x})
            Ys.append(Yc.copy())
            x = xn.ravel().copy()
        Y = np.hstack(Ys)
        U = np.tile(Uc, (1, cycles))
        N = U.shape[1]
        t = np.arange(N) * self.spec.dt
        res = SimResult(stimulus.name, self.spec.dt, cycles, stimulus.n, t, Y[0].copy(), Y[1].copy(), U)
        if want:
            names = m.signal_names if signals is True else list(signals)
            for nm in names:
                if nm not in m.signal_names:
                    raise InputError(f"unknown signal {nm!r}; known: {', '.join(m.signal_names)}")
                res.signals[nm] = Y[2 + m.signal_names.index(nm)].copy()
        if check_fall:
            check_upright(res)
        return res

    def run_conditions(self, params, stimuli, cycles: int = 8, check_fall: bool = True) -> list:
        return [self.run(params, s, cycles, check_fall=check_fall) for s in stimuli]


def check_upright(res: SimResult) -> None:
    """Raise FallError at the first sample where the body left the upright region."""
    for name in ("LS", "TS"):
        x = getattr(res, name)
        bad = ~np.isfinite(x) | (np.abs(x) > FALL_LIMITS[name])
        if bad.any():
            k = int(np.argmax(bad))
            what = "is not finite" if not np.isfinite(x[k]) else f"= {x[k]:+.3f} rad passed ±{FALL_LIMITS[name]} rad"
            raise FallError(f"fall in condition {res.condition!r} at t = {res.t[k]:.2f} s: {name} {what}",
                            time=float(res.t[k]), condition=res.condition)
