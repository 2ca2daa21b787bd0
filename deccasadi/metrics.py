"""Fit quality: VAF (Eq. 1) and the thesis' error vectors (Eqs. 2–7).

Reading of Eqs. 4–5 (docs/model.md, "Objective"): the division by LS_e and TS_e is
a normalisation by the measured signal's 2-norm, E_LS = (LS_s − LS_e)/‖LS_e‖, since
dividing sample by sample by a signal that crosses zero is unbounded. Then
Σ E_LS² = 1 − VAF_LS, and E_tot (Eq. 2) over the concatenated vector (Eqs. 6–7) is
the sum of (1 − VAF) over signals and conditions, each weighted by the square of
its factor (2 for LS in Eq. 3).
"""
from __future__ import annotations

import numpy as np

__all__ = ["vaf", "error_vector", "cycle_error_vector", "e_tot", "robust_sd", "nanmean_stack"]


def vaf(sim, meas) -> float:
    """Variance accounted for, Eq. 1: 1 − Σ(ŷ − y)² / Σ y² (a fraction; ×100 for %)."""
    sim, meas = np.asarray(sim, float), np.asarray(meas, float)
    den = float(np.sum(meas**2))
    if den == 0:
        return float("nan")
    return 1.0 - float(np.sum((sim - meas) ** 2)) / den


def error_vector(sim: dict, meas: dict, weights=None, relative: bool = True) -> np.ndarray:
    """E = [w_LS·E_LS, w_TS·E_TS] (Eqs. 3–6) for one condition.

    ``relative=False`` gives plain differences (least squares in rad).
    """
    w = {"LS": 1.0, "TS": 1.0, **(weights or {})}
    parts = []
    for k in ("LS", "TS"):
        d = np.asarray(sim[k], float) - np.asarray(meas[k], float)
        if w[k] == 0:  # a signal not fitted (e.g. a segment not measured, zeros): no 0/0
            parts.append(np.zeros_like(d))
            continue
        if relative:
            d = d / np.linalg.norm(meas[k])
        parts.append(w[k] * d)
    return np.concatenate(parts)


def cycle_rows(x: np.ndarray, n: int, cycles: int, indices) -> np.ndarray:
    """The cycles ``indices`` (0-based) of a trial of ``cycles`` cycles of ``n`` samples, one per row."""
    return np.asarray(x, float)[:cycles * n].reshape(cycles, n)[list(indices)]


def cycle_error_vector(sim, cond, weights=None, relative: bool = True) -> np.ndarray:
    """The per-cycle error of one condition (``BalRoomObjective(per_cycle=True)``, at every
    step): each measured cycle of ``cond.cycles`` against the same cycle of the simulation
    ``sim``, one offset per signal over all of them, weighted w/(‖ȳ‖√K) with ȳ the measured
    average — so that Σ r² = (1/K) Σ_k ‖m_k − y_k‖²/‖ȳ‖² per signal."""
    w = {"LS": 1.0, "TS": 1.0, **(weights or {})}
    idx = list(cond.cycles["indices"])
    n = cond.stimulus.n
    parts = []
    for k in ("LS", "TS"):
        y = np.asarray(cond.cycles[k], float)
        m = cycle_rows(getattr(sim, k), n, sim.cycles, idx)
        d = (m - m.mean()) - (y - y.mean())
        if w[k] == 0:
            parts.append(np.zeros(d.size))
            continue
        if relative:
            d = d / (np.linalg.norm(cond.measured[k]) * np.sqrt(len(idx)))
        parts.append(w[k] * d.ravel())
    return np.concatenate(parts)


def e_tot(sims, meas, weights=None, relative=True) -> float:
    """Eqs. 2 and 7: sum of squares of the concatenated error vectors of all conditions."""
    return float(sum(np.sum(error_vector(s, m, weights, relative) ** 2) for s, m in zip(sims, meas)))


#: the median absolute deviation's factor to a normal distribution's SD (1/Φ⁻¹(3/4), to the
#: four digits the Freiburg priors were built with)
MAD_TO_SD = 1.4826


def robust_sd(x, axis=None):
    """A normal-consistent robust SD: 1.4826 × the median absolute deviation from the median."""
    x = np.asarray(x, float)
    med = np.median(x, axis=axis, keepdims=axis is not None)
    return MAD_TO_SD * np.median(np.abs(x - med), axis=axis)


def nanmean_stack(arrays, axis=0):
    """The mean over ``arrays`` (stacked on ``axis``) ignoring NaN — a bin nobody has is NaN,
    as ``np.nanmean`` gives it, without its "Mean of empty slice" warning (an FRF file with
    a subset of the bins has such bins by design)."""
    import warnings

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "Mean of empty slice", RuntimeWarning)
        return np.nanmean(np.asarray(arrays), axis=axis)
