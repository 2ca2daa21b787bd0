"""Elementary blocks of Fig. 4: dead zones, fractional delays, low-pass filters.

Each works on numbers, numpy arrays and CasADi expressions alike.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

__all__ = [
    "dead_zone_sharp",
    "dead_zone_smooth",
    "smoothing_width",
    "SMOOTH_KAPPA",
    "keys_kernel",
    "delay_weights",
    "delay_length",
    "butterworth2_step",
    "lowpass1_step",
]

#: Dead-zone smoothing width as a fraction of the threshold (plus a per-threshold floor).
SMOOTH_KAPPA = 0.1


def _lib(x):
    return ca if isinstance(x, (ca.SX, ca.MX, ca.DM)) else np


def dead_zone_sharp(x, T):
    """Dead zone: 0 for |x| <= T, x - T·sign(x) outside (T >= 0)."""
    lib = _lib(x) if _lib(T) is np else ca
    if lib is ca:
        return ca.fmax(x - T, 0) + ca.fmin(x + T, 0)
    return np.maximum(x - T, 0.0) + np.minimum(x + T, 0.0)


def smoothing_width(T, floor, kappa=SMOOTH_KAPPA):
    """Smoothing width w = kappa·T + floor (see docs/model.md, "Thresholds")."""
    return kappa * T + floor


def dead_zone_smooth(x, T, w):
    """Smooth dead zone: x + (sqrt((x−T)² + w²) − sqrt((x+T)² + w²)) / 2.

    It is odd, monotone and C∞; it equals x exactly when T = 0 (whatever w), and
    differs from the sharp dead zone by at most w/2 (at x = ±T). With w > 0 both
    square roots are bounded away from zero, so values and derivatives stay finite.
    """
    lib = ca if (_lib(x) is ca or _lib(T) is ca or _lib(w) is ca) else np
    return x + 0.5 * (lib.sqrt((x - T) ** 2 + w**2) - lib.sqrt((x + T) ** 2 + w**2))


def keys_kernel(s):
    """Keys' cubic convolution kernel (a = −1/2): K(0) = 1, K(n) = 0 for integers n ≠ 0,
    C¹, support (−2, 2). Interpolating with it is exact at grid points, reproduces
    quadratics, and makes a delay a continuously differentiable parameter."""
    a = -0.5
    if isinstance(s, (ca.SX, ca.MX)):
        u = ca.fabs(s)
        inner = (a + 2) * u**3 - (a + 3) * u**2 + 1
        outer = a * u**3 - 5 * a * u**2 + 8 * a * u - 4 * a
        return ca.if_else(u <= 1, inner, ca.if_else(u < 2, outer, 0))
    u = np.abs(np.asarray(s, float))
    inner = (a + 2) * u**3 - (a + 3) * u**2 + 1
    outer = a * u**3 - 5 * a * u**2 + 8 * a * u - 4 * a
    return np.where(u <= 1, inner, np.where(u < 2, outer, 0.0))


def delay_length(td_max: float, dt: float) -> int:
    """Number of buffer slots needed for delays up to ``td_max`` on grid ``dt``."""
    return int(np.ceil(td_max / dt - 1e-9)) + 2


def delay_weights(td, dt: float, D: int):
    """Weights w_j, j = 1..D, with u(t_k − td) ≈ Σ_j w_j u_{k−j}.

    Slot j of the delay line holds the command of j steps ago. Requires
    2·dt <= td <= (D − 2)·dt so that the current (not yet computed) command
    has zero weight and the kernel's support fits in the buffer.
    """
    j = np.arange(1, D + 1)
    if isinstance(td, (ca.SX, ca.MX)):
        s = td / dt
        return ca.vertcat(*[keys_kernel(s - jj) for jj in j])
    return keys_kernel(float(td) / dt - j)


def butterworth2_step(y, v, u, fc, dt, midpoint: bool = True):
    """One step of the 2nd-order Butterworth low-pass ÿ = ωc²(u − y) − √2 ωc ẏ (unit DC gain,
    ζ = 1/√2), the input held over the step. ``midpoint``: the explicit midpoint rule
    (second order); otherwise semi-implicit Euler. Returns (y⁺, v⁺)."""
    wc = 2 * np.pi * fc

    def acc(yy, vv):
        return wc**2 * (u - yy) - np.sqrt(2.0) * wc * vv

    if midpoint:
        v_mid, y_mid = v + 0.5 * dt * acc(y, v), y + 0.5 * dt * v
        return y + dt * v_mid, v + dt * acc(y_mid, v_mid)
    v_next = v + dt * acc(y, v)
    return y + dt * v_next, v_next


def lowpass1_step(y, u, fc, dt):
    """One exact zero-order-hold step of the 1st-order low-pass τẏ = u − y, τ = 1/(2π fc)."""
    lib = ca if isinstance(fc, (ca.SX, ca.MX)) else np
    alpha = 1 - lib.exp(-2 * np.pi * fc * dt)
    return y + alpha * (u - y)
