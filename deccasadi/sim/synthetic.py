"""Synthetic BalRoom-like trials: a simulation plus measurement noise, as trial data."""
from __future__ import annotations

from dataclasses import asdict

import numpy as np

from ..model.dec import INPUTS, ModelSpec
from ..model.effects import EFFECTS
from ..model.stimuli import condition
from .simulator import Simulator

__all__ = ["simulate_trial", "measurement_noise"]


def measurement_noise(rng, shape, sd: float, corr_time: float = 0.0, dt: float = 0.01) -> np.ndarray:
    """Stationary Gaussian noise of standard deviation ``sd``: white, or with ``corr_time`` > 0
    a first-order autoregressive process x_k = a x_{k-1} + e_k, a = exp(−dt/corr_time)
    (exponential autocorrelation with that time constant; started in its stationary law)."""
    if sd == 0:
        return np.zeros(shape)
    e = rng.normal(0.0, sd, shape)
    if corr_time <= 0:
        return e
    from scipy.signal import lfilter

    a = float(np.exp(-dt / corr_time))
    x = np.empty_like(e)
    x[..., 0] = e[..., 0]  # the stationary law N(0, sd²)
    # x_k = a x_{k-1} + √(1 − a²) e_k keeps the variance sd² at every step
    x[..., 1:] = lfilter([np.sqrt(1 - a * a)], [1.0, -a], e[..., 1:], axis=-1, zi=a * e[..., :1])[0]
    return x


def simulate_trial(params, body, condition_name, cycles=8, noise=0.0, seed=0, effects=(), effect_values=None, dt=0.01,
                   peaks=None, period=16.0, noise_corr_time=0.0, sim=None, stimulus=None):
    """Simulate a BalRoom-like trial; returns (t, data columns, metadata) as :func:`deccasadi.data.io.write_trial`
    takes them. ``noise``: measurement noise SD (rad) on LS and TS, white or, with
    ``noise_corr_time`` (s) > 0, exponentially correlated (:func:`measurement_noise`).
    ``stimulus``: any :class:`~deccasadi.model.stimuli.Stimulus` on the step ``dt`` instead of the
    BalRoom-like condition (``condition_name`` then only names the trial)."""
    spec = ModelSpec(dt=dt, effects=tuple(effects))
    sim = sim if sim is not None and sim.spec == spec else Simulator(spec)
    ps = params.replace(**(effect_values or {}))
    st = stimulus if stimulus is not None else condition(condition_name, dt=dt, peaks=peaks, period=period)
    r = sim.run(ps, st, cycles)
    rng = np.random.default_rng(seed)
    LS = r.LS + measurement_noise(rng, r.LS.shape, noise, noise_corr_time, dt)
    TS = r.TS + measurement_noise(rng, r.TS.shape, noise, noise_corr_time, dt)
    U = r.inputs
    data = {"FS": U[INPUTS.index("FS")], "VS": U[INPUTS.index("VS")], "Fh": U[INPUTS.index("F_h")],
            "Fs": U[INPUTS.index("F_s")], "LS": LS, "TS": TS}
    meta = {"condition": condition_name, "period": st.period, "cycles": cycles, "dt": dt,
            "body": {k: v for k, v in asdict(body).items() if v is not None},
            "noise_sd_rad": noise, "noise_corr_time_s": noise_corr_time, "seed": seed,
            "effects": {n: {k: v for k, v in (effect_values or {}).items() if k in EFFECTS[n].param_names}
                        for n in effects},
            "generator": "deccasadi simulate"}
    return r.t, data, meta
