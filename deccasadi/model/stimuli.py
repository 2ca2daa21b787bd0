"""Perturbation signals: BalRoom-like multisines, the Freiburg PRTS, and conditions.

BalRoom-like design (docs/model.md, "Perturbations")
----------------------------------------------------
All four perturbations repeat every 16 s (f0 = 1/16 Hz) and use only *odd*
harmonics of f0, dealt out in turn so that each signal has its own lines:

=====  ===================================  ========================
signal harmonics k (f = k/16 Hz)            amplitude spectrum
=====  ===================================  ========================
FS     1, 9, 17, 25, 35                      ∝ 1/k (flat velocity)
VS     3, 11, 19, 27, 39                     ∝ 1/k
F_h    5, 13, 21, 29, 43                     flat
F_s    7, 15, 23, 31, 47                     flat
=====  ===================================  ========================

Odd harmonics only make every signal half-wave antisymmetric, u(t + P/2) = −u(t).
The model is odd-symmetric too (odd dead zones, odd pendulum), so its periodic
response has the same symmetry and the velocity integrators of the leg- and
foot-space estimates do not drift from cycle to cycle. Phases are Schroeder's
(low crest factor); each signal is then shifted in time so that it starts at a
zero crossing, as in the thesis (all signals 0 at t = 0). Amplitudes (zero-to-peak):
FS 0.02 / 0.03 / 0.04 rad for ``low`` / ``med`` / ``high``; VS 0.02 rad;
F_h 20 N; F_s 10 N (chosen so that leg sway peaks near 1°, as in Fig. 9).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import brentq

from ..errors import InputError

__all__ = [
    "Multisine",
    "BALROOM_PERIOD",
    "BALROOM_HARMONICS",
    "FS_PEAK",
    "balroom_design",
    "Stimulus",
    "condition",
    "CONDITIONS",
    "prts_states",
    "prts_signal",
    "freiburg_tilt",
    "freiburg_translation",
]

BALROOM_PERIOD = 16.0
_ODD = [1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31, 35, 39, 43, 47]
BALROOM_HARMONICS = {name: tuple(_ODD[i::4]) for i, name in enumerate(("FS", "VS", "F_h", "F_s"))}
FS_PEAK = {"low": 0.02, "med": 0.03, "high": 0.04}
DEFAULT_PEAKS = {"VS": 0.05, "F_h": 10.0, "F_s": 5.0}
#: amplitude spectra (per harmonic k): FS ∝ k (a flat acceleration spectrum: its velocity reaches the
#: foot-space tilt thresholds of Table IIa), VS ∝ 1/k, forces flat (docs/model.md, "Perturbations")
SHAPES = {"FS": "k", "VS": "1/k", "F_h": "flat", "F_s": "flat"}
CONDITIONS = tuple(FS_PEAK)


@dataclass(frozen=True)
class Multisine:
    """u(t) = Σ a_i sin(2π k_i t / P + φ_i)."""

    harmonics: tuple
    amplitudes: tuple
    phases: tuple
    period: float

    def derivative(self, t, order: int = 0) -> np.ndarray:
        t = np.asarray(t, float)
        out = np.zeros_like(t)
        for k, a, ph in zip(self.harmonics, self.amplitudes, self.phases):
            w = 2 * np.pi * k / self.period
            # d^n/dt^n sin(wt + φ) = w^n sin(wt + φ + nπ/2)
            out += a * w**order * np.sin(w * t + ph + order * np.pi / 2)
        return out

    def __call__(self, t):
        return self.derivative(t, 0)

    def peak(self, n: int = 16000) -> float:
        return float(np.max(np.abs(self(np.arange(n) * self.period / n))))

    def scaled(self, peak: float) -> "Multisine":
        s = peak / self.peak()
        return Multisine(self.harmonics, tuple(a * s for a in self.amplitudes), self.phases, self.period)

    @classmethod
    def design(cls, harmonics, shape: str, peak: float, period: float = BALROOM_PERIOD) -> "Multisine":
        """Schroeder-phased multisine with ``shape`` "flat" or "1/k", shifted to start at a
        zero crossing and scaled to zero-to-peak ``peak``."""
        k = np.asarray(harmonics, float)
        shapes = {"flat": np.ones_like(k), "1/k": 1.0 / k, "k": k}
        if shape not in shapes:
            raise InputError(f"stimulus: amplitude shape must be one of {', '.join(shapes)}, got {shape!r}")
        amp = shapes[shape]
        K = len(k)
        ph = -np.pi * np.arange(1, K + 1) * np.arange(K) / K  # Schroeder
        ms = cls(tuple(int(v) for v in k), tuple(amp), tuple(ph), period)
        # shift the time origin to an upward zero crossing: u(t + t0), t0 a root of u
        t = np.linspace(0, period, 4001)  # includes t = P, so a crossing at the wrap is found
        u = ms(t)
        eps = 1e-12 * np.max(np.abs(u))
        if abs(u[0]) <= eps and u[1] > 0:
            t0 = 0.0  # already starts at an upward zero crossing
        else:
            up = np.where((u[:-1] < -eps) & (u[1:] >= -eps))[0]
            idx = up[0]  # a zero-mean sum of sines always crosses upwards within a period
            t0 = brentq(ms, t[idx], t[idx + 1], xtol=1e-14) if abs(u[idx + 1]) > eps else t[idx + 1]
        w = 2 * np.pi * k / period
        ms = cls(ms.harmonics, ms.amplitudes, tuple(ph + w * t0), period)
        return ms.scaled(peak)


def harmonics_for(period: float) -> dict:
    """Odd harmonics dealt out in turn to FS, VS, F_h, F_s: the documented set for the 16-s
    BalRoom period; for another period (short test problems) all odd lines up to 3 Hz."""
    if abs(period - BALROOM_PERIOD) < 1e-12:
        return BALROOM_HARMONICS
    odd = [k for k in range(1, int(3.0 * period) + 1, 2)]
    if len(odd) < 4:
        raise InputError(f"stimulus: a period of {period} s has fewer than 4 odd harmonics below 3 Hz")
    return {name: tuple(odd[i::4]) for i, name in enumerate(("FS", "VS", "F_h", "F_s"))}


def balroom_design(peaks: dict | None = None, period: float = BALROOM_PERIOD) -> dict:
    """The four BalRoom-like multisines (see module docstring); ``peaks`` overrides the
    zero-to-peak amplitudes (keys FS, VS, F_h, F_s)."""
    pk = {"FS": FS_PEAK["high"], **DEFAULT_PEAKS, **(peaks or {})}
    harm = harmonics_for(period)
    return {n: Multisine.design(harm[n], SHAPES[n], pk[n], period) for n in harm}


#: each signal a user gives and the input channels it makes: the signal, then its rates in
#: derivative order (a tilt's FS_dot enters the sensors; the scene's VS_dot, VS_ddot too)
SIGNAL_CHANNELS = {"FS": ("FS", "FS_dot"), "VS": ("VS", "VS_dot", "VS_ddot"), "F_h": ("F_h",), "F_s": ("F_s",),
                   "a_b": ("a_b",)}


@dataclass
class Stimulus:
    """One cycle of every input channel on the model grid, repeated for a trial.

    ``channels`` maps each name of ``dec.INPUTS`` to an array of one cycle
    (``n = period / dt`` samples at t = 0, dt, …). Missing channels are zero, but a position
    (FS, VS) needs its rates (FS_dot; VS_dot, VS_ddot) beside it: :meth:`from_samples` derives them.
    """

    name: str
    period: float
    dt: float
    channels: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        from .dec import INPUTS

        n = self.n
        for k, v in list(self.channels.items()):
            if k not in INPUTS:
                raise InputError(f"stimulus {self.name}: unknown channel {k!r}")
            v = np.asarray(v, float)
            if v.shape != (n,):
                raise InputError(f"stimulus {self.name}: channel {k} has {v.shape} samples, expected ({n},)")
            if not np.all(np.isfinite(v)):
                raise InputError(f"stimulus {self.name}: channel {k} has non-finite values")
            self.channels[k] = v
        # a position without its rates would be simulated with zero rates (the tilt's FS_dot
        # enters the vestibular and proprioceptive sensors): refuse it rather than guess
        for pos, (_, *rates) in SIGNAL_CHANNELS.items():
            missing = [r for r in rates if r not in self.channels]
            if pos in self.channels and missing:
                raise InputError(f"stimulus {self.name}: channel {pos} given without {', '.join(missing)}; "
                                 f"Stimulus.from_samples derives the rates (or give them explicitly)")

    @property
    def n(self) -> int:
        n = self.period / self.dt
        if abs(n - round(n)) > 1e-6:
            raise InputError(f"stimulus {self.name}: the step {self.dt} s does not divide the period {self.period} s")
        return int(round(n))

    def cycle(self) -> np.ndarray:
        """(n_inputs, n) array of one cycle in ``dec.INPUTS`` order."""
        from .dec import INPUTS

        return np.vstack([self.channels.get(k, np.zeros(self.n)) for k in INPUTS])

    def inputs(self, cycles: int) -> np.ndarray:
        return np.tile(self.cycle(), (1, cycles))

    def time(self) -> np.ndarray:
        return np.arange(self.n) * self.dt

    def scaled(self, **factors) -> "Stimulus":
        """A copy with channels multiplied (``FS=0`` switches tilt off; derivatives follow)."""
        ch = dict(self.channels)
        for g, f in factors.items():
            if g not in SIGNAL_CHANNELS:
                raise InputError(f"stimulus: unknown signal {g!r}; known: {', '.join(SIGNAL_CHANNELS)}")
            for k in SIGNAL_CHANNELS[g]:
                if k in ch:
                    ch[k] = ch[k] * f
        return Stimulus(self.name, self.period, self.dt, ch, dict(self.meta))

    @classmethod
    def from_multisines(cls, name, signals: dict, dt: float, period: float = BALROOM_PERIOD, meta=None):
        t = np.arange(int(round(period / dt))) * dt
        ch = {}
        if "FS" in signals:
            ch["FS"], ch["FS_dot"] = signals["FS"](t), signals["FS"].derivative(t, 1)
        if "VS" in signals:
            vs = signals["VS"]
            ch["VS"], ch["VS_dot"], ch["VS_ddot"] = vs(t), vs.derivative(t, 1), vs.derivative(t, 2)
        for k in ("F_h", "F_s"):
            if k in signals:
                ch[k] = signals[k](t)
        return cls(name, period, dt, ch, meta or {})

    @classmethod
    def from_samples(cls, name, t, signals: dict, dt: float, period: float, f_max: float | None = None, meta=None):
        """From one measured (cycle-averaged) period sampled at ``t``: resample to the model
        grid by band-limited Fourier interpolation; rates spectrally (iω). ``f_max`` (Hz)
        limits the band (default: half the model's Nyquist frequency)."""
        t = np.asarray(t, float)
        m = len(t)
        f_max = f_max if f_max is not None else 0.25 / dt
        n = int(round(period / dt))
        freqs = np.fft.rfftfreq(m, d=period / m)
        keep = freqs <= f_max + 1e-12
        ch = {}
        for key, x in signals.items():
            if key not in SIGNAL_CHANNELS:
                raise InputError(f"stimulus {name}: unknown signal {key!r} (its rates are derived); known: "
                                 f"{', '.join(SIGNAL_CHANNELS)}")
            x = np.asarray(x, float)
            if x.shape != t.shape:
                raise InputError(f"stimulus {name}: signal {key} has {x.shape} samples, the times {t.shape}")
            X = np.fft.rfft(x) / m
            X[~keep] = 0
            for order, out in enumerate(SIGNAL_CHANNELS[key]):
                Y = X * (2j * np.pi * freqs) ** order
                ch[out] = _irfft_resample(Y, n)
        return cls(name, period, dt, ch, meta or {})


def _irfft_resample(Y, n):
    """Evaluate the one-sided spectrum ``Y`` (coefficients of a unit-period signal) at n points."""
    full = np.zeros(n // 2 + 1, complex)
    k = min(len(Y), len(full))
    full[:k] = Y[:k]
    if n % 2 == 0 and k == len(full):
        full[-1] = full[-1].real  # Nyquist bin of an even-length signal is real
    return np.fft.irfft(full * n, n)


def condition(name: str, dt: float = 0.01, peaks: dict | None = None, off=(), period: float = BALROOM_PERIOD) -> Stimulus:
    """The BalRoom-like condition ``low``, ``med`` or ``high`` (FS 0.02 / 0.03 / 0.04 rad).

    ``peaks`` overrides the VS, F_h, F_s amplitudes; ``off`` names signals switched off;
    ``period`` other than 16 s gives a shorter design of the same kind (for tests).
    """
    if name not in FS_PEAK:
        raise InputError(f"unknown condition {name!r}; known: {', '.join(FS_PEAK)}")
    pk = {"FS": FS_PEAK[name], **DEFAULT_PEAKS, **(peaks or {})}
    sig = balroom_design(pk, period)
    for k in off:
        if k not in sig:
            raise InputError(f"condition: unknown signal {k!r} to switch off; known: FS, VS, F_h, F_s")
        sig.pop(k)
    return Stimulus.from_multisines(name, sig, dt, period, meta={"peaks": pk, "off": list(off), "period": period})


# --- PRTS ------------------------------------------------------------------------------
def prts_states(degree: int = 4, taps=(0, 0, -1, 1), init=(0, 0, 0, 1)) -> np.ndarray:
    """Ternary maximum-length shift-register sequence (values −1, 0, +1).

    a_n = Σ_i taps[i]·a_{n−1−i} (mod 3), started from ``init``; 0, 1, 2 map to
    0, +1, −1. The Freiburg lab's ``pseudogen3(4, [0,0,-1,1], [0 0 0 1], 25)`` is the
    default: 3⁴ − 1 = 80 states, antisymmetric (x[k + 40] = −x[k]).
    """
    taps = [t % 3 for t in taps]
    n = 3**degree - 1
    out = []
    hist = list(init)  # a_{n-4} ... a_{n-1}
    for _ in range(n):
        new = sum(t * hist[-1 - i] for i, t in enumerate(taps)) % 3
        out.append(hist[0])
        hist = hist[1:] + [new]
    return np.array([{0: 0, 1: 1, 2: -1}[a] for a in out], dtype=float)


def prts_signal(states, samples_per_state: int, peak_to_peak: float = 1.0) -> np.ndarray:
    """Integrate a PRTS velocity sequence (``samples_per_state`` samples each) to a position
    signal of one cycle, scaled to ``peak_to_peak``."""
    vel = np.repeat(np.asarray(states, float), samples_per_state)
    pos = np.cumsum(vel)
    return pos * peak_to_peak / (pos.max() - pos.min())


#: The Freiburg tilt cycle starts 986 samples into the integrated sequence (the lab's
#: rotation "ln = 913" of its own array; reproduced against freiburg_stimulus_tilt_prts.csv).
FREIBURG_ROTATION = 986


def freiburg_tilt(peak_to_peak_deg: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """The lab's tilt PRTS at 100 Hz: (angle in deg, velocity state), one 20-s cycle."""
    s = prts_states()
    pos = np.roll(prts_signal(s, 25, 1.0), -FREIBURG_ROTATION)
    pos = (pos - pos[0]) * peak_to_peak_deg
    state = np.roll(np.repeat(s, 25), -(FREIBURG_ROTATION + 1))  # slope from sample k to k+1
    return pos, state


def freiburg_translation(peak_to_peak: float = 1.0) -> np.ndarray:
    """The lab's translation PRTS at 100 Hz (``prts(2:2:end)``): one 10-s cycle."""
    pos, _ = freiburg_tilt(1.0)
    tr = pos[1::2]
    return tr * peak_to_peak / (tr.max() - tr.min())
