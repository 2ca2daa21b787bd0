"""Frequency response functions computed the way the Freiburg lab computed them.

Established in ``../shared/data/freiburg/README.md`` (``PRTS2012.m``, ``dft.m``,
``decimate2.m``):

* 100 Hz; 20-s windows (2000 samples) starting at MATLAB sample ``200 + (k − 1)·1997``
  (0-based 199 + (k − 1)·1997),
  k = 2 … ⌊N/1997⌋ (the first cycle is dropped); the stimulus window 4 samples
  earlier (``stimdel = −4``);
* DFT at lines n·0.05 Hz, n = 1 … 50, scaled so that a unit sinusoid has unit
  amplitude; cross- and auto-spectra kept at the odd lines and averaged over
  windows, then over the lines of 11 partly overlapping bins;
* H1 = ⟨G_xy⟩ / ⟨G_xx⟩ (kernel e^{−iωt}: a negative phase is a lag);
  coherence |G_xy|² / (G_xx G_yy);
* trials pooled by complex averaging of their H (conditions 2, 5, 8 for 0.5°
  and 3, 6, 9 for 1°).

Marker angles (``combine2SubjectFile.m``): LS = asin(x_hip / h3) with the hip
marker h3 = 0.90 m above the platform axis; TS = asin((x_sh − x_hip)/(h2 − h3))
with the shoulder marker h2 = 1.155 m. In the model a marker at height h above
the ankle lies on the legs if h ≤ l_l and on the trunk otherwise.
"""
from __future__ import annotations

import numpy as np

__all__ = ["BINS", "F_BINS", "dft_lines", "lab_frf", "bin_frf", "marker_angles", "HIP_MARKER", "SHOULDER_MARKER",
           "window_starts"]

FS_LAB = 100.0
N_WIN = 2000
N_STEP = 80 * 25 - 3  # 1997, as in PRTS2012.m
START_IDX = 199  # MATLAB's startidx = 200 (1-based); reproduces COMTEST's pi_prts_frf.yaml to 5e-7
STIM_DELAY = -4
HIP_MARKER = 0.90
SHOULDER_MARKER = 1.155
#: harmonics of 0.05 Hz averaged into each of the 11 bins
BINS = ((1,), (3,), (5, 7), (7, 9), (9, 11, 13), (11, 13, 15, 17), (15, 17, 19, 21), (19, 21, 23, 25),
        (23, 25, 27, 29, 31), (31, 33, 35, 37, 39), (39, 41, 43, 45, 47, 49))
F_BINS = np.array([np.mean(b) * 0.05 for b in BINS])


_DFT = {}


def _dft_matrix(N, fs, n_lines, f0):
    key = (N, fs, n_lines, f0)
    if key not in _DFT:  # a few fixed window lengths: built once per process
        k = np.arange(N)
        n = np.arange(1, n_lines + 1)
        _DFT[key] = (2.0 / N) * np.exp(-2j * np.pi * np.outer(n, k) * f0 / fs)
    return _DFT[key]


def dft_lines(x, fs=FS_LAB, n_lines=50, f0=0.05) -> np.ndarray:
    """DFT of a window at lines n·f0, n = 1…n_lines, scaled so a unit sinusoid has unit amplitude
    (``dft.m``): X_n = (2/N) Σ x_k e^{−i 2π n f0 k/fs}."""
    x = np.asarray(x, float)
    return _dft_matrix(len(x), fs, n_lines, f0) @ x


def window_starts(n_samples: int) -> list:
    """Start samples of the analysis windows (the first cycle dropped)."""
    last = n_samples // N_STEP
    return [START_IDX + (k - 1) * N_STEP for k in range(2, last + 1)
            if START_IDX + (k - 1) * N_STEP + N_WIN <= n_samples and START_IDX + (k - 1) * N_STEP + STIM_DELAY >= 0]


def lab_frf(stimulus, response, fs=FS_LAB, stim_delay=STIM_DELAY) -> dict:
    """The lab's FRF of ``response`` to ``stimulus`` (same units → unitless) at the 11 bins.

    Returns {"H": complex (11,), "coherence": (11,), "f": (11,), "windows": n}.
    """
    x, y = np.asarray(stimulus, float), np.asarray(response, float)
    starts = window_starts(len(y))
    if not starts:
        raise ValueError("lab_frf: the signals are too short for one analysis window after the first cycle")
    Gxy = np.zeros(50, complex)
    Gxx = np.zeros(50)
    Gyy = np.zeros(50)
    for s in starts:
        X = dft_lines(x[s + stim_delay:s + stim_delay + N_WIN], fs)
        Y = dft_lines(y[s:s + N_WIN], fs)
        Gxy += np.conj(X) * Y
        Gxx += np.abs(X) ** 2
        Gyy += np.abs(Y) ** 2
    return bin_frf(Gxy, Gxx, Gyy, len(starts))


def bin_frf(Gxy, Gxx, Gyy=None, windows=1) -> dict:
    """Average spectra over the lines of each bin and form H1 (and coherence)."""
    H, C = [], []
    for b in BINS:
        idx = np.array(b) - 1
        sxy, sxx = Gxy[idx].sum(), Gxx[idx].sum()
        H.append(sxy / sxx)
        if Gyy is not None:
            C.append(abs(sxy) ** 2 / (sxx * Gyy[idx].sum()) if Gyy[idx].sum() > 0 else np.nan)
    return {"H": np.array(H), "coherence": np.array(C) if Gyy is not None else None, "f": F_BINS, "windows": windows}


def bin_weights(x_window, fs=FS_LAB) -> np.ndarray:
    """The linear map from a response window (N_WIN samples) to the 11 bin values of H1 for a
    fixed stimulus window: H = W @ y (complex W of shape (11, N_WIN)). H1 is linear in the
    response once the stimulus is known, which is what lets the NLP carry the DFT exactly."""
    X = dft_lines(x_window, fs)
    N = len(x_window)
    k = np.arange(N)
    W = np.zeros((len(BINS), N), complex)
    for i, b in enumerate(BINS):
        idx = np.array(b)
        E = (2.0 / N) * np.exp(-2j * np.pi * np.outer(idx, k) * 0.05 / fs)  # Y_n rows
        W[i] = (np.conj(X[idx - 1])[:, None] * E).sum(axis=0) / np.sum(np.abs(X[idx - 1]) ** 2)
    return W


def marker_angles(LS, TS, l_l, h_hip=HIP_MARKER, h_shoulder=SHOULDER_MARKER, lib=np):
    """The lab's leg and trunk angles from marker positions on the model's two segments (rad)."""

    def x_at(h):
        if h <= l_l:
            return h * lib.sin(LS)
        return l_l * lib.sin(LS) + (h - l_l) * lib.sin(TS)

    xh, xs = x_at(h_hip), x_at(h_shoulder)
    return lib.arcsin(xh / h_hip) if lib is np else lib.asin(xh / h_hip), \
        (lib.arcsin((xs - xh) / (h_shoulder - h_hip)) if lib is np else lib.asin((xs - xh) / (h_shoulder - h_hip)))
