"""How the fitted parameters appear to the optimiser: θ̃, scaled, linear or logarithmic.

A fitted parameter p with scale s (its start value) is the decision variable

    θ̃ = p / s           (linear: weights, and effect parameters whose null value is 0)
    θ̃ = log(p / s)      (logarithmic: positive gains, thresholds, delays, time constants,
                          PD and passive gains, cut-offs)

Thresholds and small gains span decades across people (Table IIa: T_f2 from 6e-7 to
0.05 rad/s, G_p,a from 6e-7 to 0.24): in log space a factor of 100 is a distance of 4.6,
a few Gauss–Newton steps, where a linear step from 1e-4 would have to be resolved against
the bound at 0 (docs/model.md, "Parametrization"). A log parameter's lower bound is the
registry's, raised to a floor that is zero for the model (a threshold far below its
dead zone's smoothing floor, a gain of 1e-8); its upper bound is the registry's.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from ..errors import InputError
from ..model.parameters import REGISTRY, resolved_bounds

__all__ = ["Parametrization", "LOG_KINDS", "LOG_FLOOR"]

#: registry kinds fitted in log space (when the start value is positive)
LOG_KINDS = ("gain", "threshold", "delay", "pd", "passive", "cutoff", "time_constant")
#: lower bound of a log parameter when the registry's is 0: values that act as zero in the model
LOG_FLOOR = {"gain": 1e-8, "threshold": 1e-9, "pd": 1e-6, "passive": 1e-6, "cutoff": 1e-4, "time_constant": 1e-5,
             "delay": 1e-3}


class Parametrization:
    """The map between the fitted parameters' physical values and the scaled decision
    variables θ̃ of the NLP.

    Parameters
    ----------
    model : the built :class:`~deccasadi.model.dec.Model` (parameter order, time step)
    base : ParameterSet holding every value (the fitted ones at their start values)
    fitted : names of the fitted parameters
    log : "auto" (log for the positive kinds in :data:`LOG_KINDS`), True (the same), False
        (all linear), or a collection of the names to fit in log space
    """

    def __init__(self, model, base, fitted, log="auto"):
        self.model = model
        self.names = tuple(fitted)
        for n in self.names:
            if n not in model.param_names:
                raise InputError(f"fit: parameter {n!r} is not in the model (effects switched on: {model.spec.effects})")
        self.p_base = model.param_vector(base)
        self.pidx = np.array([model.param_names.index(n) for n in self.names], dtype=int)
        start = self.p_base[self.pidx]
        lo, hi = [], []
        for n in self.names:
            l, h = resolved_bounds(n, base.values)
            if n in ("td_h", "td_a"):
                l, h = max(l, model.spec.td_min), min(h, model.spec.td_max)
            lo.append(l)
            hi.append(h)
        lo, hi = np.array(lo, float), np.array(hi, float)
        if log in ("auto", True):
            want = {n for n in self.names if REGISTRY[n].kind in LOG_KINDS}
        elif log is False or log is None:
            want = set()
        else:
            want = set(log)
            unknown = want - set(self.names)
            if unknown:
                raise InputError(f"fit: log-space parameter {sorted(unknown)[0]!r} is not fitted")
        self.log = np.array([n in want and start[i] > 0 and hi[i] > 0 for i, n in enumerate(self.names)])
        for i, n in enumerate(self.names):
            if self.log[i] and lo[i] <= 0:
                lo[i] = min(LOG_FLOOR.get(REGISTRY[n].kind, 1e-9), 1e-3 * start[i])
        self.lower, self.upper = lo, hi
        # scale: the start value; a parameter starting at zero by a tenth of its range
        self.scale = np.where(np.abs(start) > 1e-12, np.abs(start), 0.1 * (hi - lo))

    # --- numbers ------------------------------------------------------------------------
    @property
    def n(self) -> int:
        return len(self.names)

    def theta(self, values) -> np.ndarray:
        """θ̃ of physical values (a mapping with the fitted names); clipped into the bounds."""
        return self._to_theta(np.clip(np.array([float(values[n]) for n in self.names]), self.lower, self.upper))

    def values(self, theta) -> np.ndarray:
        """Physical values of θ̃ (fitted order), inside the bounds (θ̃ on its bound maps to the
        bound exactly, not to a rounding of exp(log(bound)) a few ulps outside it)."""
        th = np.asarray(theta, float)
        v = np.where(self.log, self.scale * np.exp(np.minimum(th, 700.0)), self.scale * th)
        return np.clip(v, self.lower, self.upper)

    def dvalues(self, theta) -> np.ndarray:
        """dp/dθ̃ (diagonal), for turning sensitivities to θ̃ into sensitivities to p."""
        th = np.asarray(theta, float)
        return np.where(self.log, self.scale * np.exp(np.minimum(th, 700.0)), self.scale)

    def _to_theta(self, v) -> np.ndarray:
        out = np.asarray(v, float) / self.scale
        out[self.log] = np.log(np.maximum(out[self.log], 1e-300))
        return out

    @property
    def theta_lower(self) -> np.ndarray:
        return self._to_theta(self.lower)

    @property
    def theta_upper(self) -> np.ndarray:
        return self._to_theta(self.upper)

    def clip(self, theta) -> np.ndarray:
        return np.clip(np.asarray(theta, float), self.theta_lower, self.theta_upper)

    def at_bound(self, theta, rel=1e-6) -> np.ndarray:
        """Which θ̃ sit on a bound (within ``rel`` of the θ̃ range)."""
        th = np.asarray(theta, float)
        span = np.maximum(self.theta_upper - self.theta_lower, 1e-12)
        return (th - self.theta_lower < rel * span) | (self.theta_upper - th < rel * span)

    # --- natural variables z = p / s (linear in every parameter) ----------------------------
    @property
    def natural_lower(self) -> np.ndarray:
        return self.lower / self.scale

    @property
    def natural_upper(self) -> np.ndarray:
        return self.upper / self.scale

    def natural(self, theta) -> np.ndarray:
        """z = p / s of θ̃: e^θ̃ for a log parameter, θ̃ itself for a linear one (inside the bounds).
        Where an effect is linear in a parameter near zero (a small gain or threshold) the
        residual is linear in z, so Gauss–Newton takes one step where log space shrinks it by
        a factor e per step (the end game's second stage, ``peers.single_shooting``)."""
        return self.values(theta) / self.scale

    def theta_of_natural(self, z) -> np.ndarray:
        """θ̃ of z, projected into the bounds first."""
        return self._to_theta(self.scale * np.clip(np.asarray(z, float), self.natural_lower, self.natural_upper))

    def dtheta_dnatural(self, z) -> np.ndarray:
        """dθ̃/dz (diagonal): 1/z for a log parameter, 1 for a linear one (z projected)."""
        zc = np.clip(np.asarray(z, float), self.natural_lower, self.natural_upper)
        return np.where(self.log, 1.0 / np.maximum(zc, 1e-300), 1.0)

    # --- symbolic -------------------------------------------------------------------------
    def full(self, th, pb=None, sc=None):
        """The model's full parameter vector from θ̃ (symbolic). With ``pb`` and ``sc`` symbolic,
        the base values and the scales are inputs rather than constants, so compiled code does
        not depend on them (one library serves every start and every person); the log/linear
        choice is structural and part of the code."""
        m = self.model
        pb = ca.DM(self.p_base) if pb is None else pb
        sc = ca.DM(self.scale) if sc is None else sc
        fitted_at = {int(j): i for i, j in enumerate(self.pidx)}
        parts = []
        for k in range(m.np):
            i = fitted_at.get(k)
            if i is None:
                parts.append(pb[k])
            else:
                parts.append(sc[i] * ca.exp(th[i]) if self.log[i] else sc[i] * th[i])
        return ca.vertcat(*parts)

    def key(self) -> tuple:
        """What compiled code built from :meth:`full` depends on."""
        return (self.names, tuple(bool(b) for b in self.log))
