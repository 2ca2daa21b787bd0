"""Identifiability at an optimum: sensitivities, SVD, correlations, standard errors, intervals.

The output sensitivity is the Jacobian of the residual vector of Eq. 7 (at the
residual samples the fit used, ``fit_every``, all conditions) with respect to the fitted
parameters, exact, chained through the shooting intervals' structured
sensitivities (``transcription.py``). With relative parameters
(∂r/∂log θ) the singular values compare like with like.

Fisher information F = Jᵀ J / σ², σ² = SSR / (N − p) from the residuals at the
optimum; covariance F⁻¹ (pseudo-inverse); standard errors, 95 % intervals
(θ ± 1.96 se), and the correlation matrix. Two caveats, reported with the
numbers: the residual samples of real sway are correlated in time (the intervals
are then too narrow), and with a residual near zero (a noise-free self-fit) σ is
floored at a relative noise of 0.1 % of the signal's RMS, so that "identifiable"
means "determined to better than 10 % by data with 0.1 % noise".

Weak directions: right singular vectors whose singular value is below 1e-3 of
the largest; each is named in words by the parameters that dominate it.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Identifiability", "analyze", "output_sensitivity"]

REL_NOISE_FLOOR = 1e-3
WEAK_RATIO = 1e-3
IDENTIFIABLE_REL_SE = 0.10


def output_sensitivity(problem, params: dict):
    """(r, J): the fit's residual vector at ``params`` (at the residual samples the fit
    used) and its exact Jacobian w.r.t. the fitted parameters (columns in
    ``problem.fitted`` order, unscaled units)."""
    ms = problem.transcription()
    vals = {**dict(zip(ms.model.param_names, ms.p_base)), **params}
    return ms.residual_jacobian(ms.theta_from_params(vals))


@dataclass
class Identifiability:
    names: tuple
    values: np.ndarray
    singular_values: np.ndarray
    condition_number: float
    sigma: float
    sigma_floored: bool
    std_errors: np.ndarray
    ci95: np.ndarray
    correlation: np.ndarray
    identifiable: list
    weak_directions: list = field(default_factory=list)
    n_residuals: int = 0
    notes: list = field(default_factory=list)

    def to_json(self) -> dict:
        from ..jsonio import jsonable

        return jsonable({
            "parameters": list(self.names),
            "values": dict(zip(self.names, self.values)),
            "singular_values": self.singular_values,
            "condition_number": self.condition_number,
            "residual_sd": self.sigma,
            "residual_sd_floored": self.sigma_floored,
            "std_errors": dict(zip(self.names, self.std_errors)),
            "ci95": {n: list(ci) for n, ci in zip(self.names, self.ci95)},
            "relative_std_errors": dict(zip(self.names, self.std_errors / np.maximum(np.abs(self.values), 1e-300))),
            "correlation": self.correlation,
            "identifiable": self.identifiable,
            "not_identifiable": [n for n in self.names if n not in self.identifiable],
            "weak_directions": self.weak_directions,
            "n_residuals": self.n_residuals,
            "notes": self.notes,
        })

    def summary(self) -> str:
        lines = [f"condition number {self.condition_number:.3g}; identifiable: {', '.join(self.identifiable) or 'none'}"]
        for w in self.weak_directions:
            lines.append(f"weak: {w['words']}")
        return "\n".join(lines)


def analyze(problem, params: dict, r=None, J=None) -> Identifiability:
    """Identifiability report at ``params`` (a fitted {name: value} mapping)."""
    if r is None or J is None:
        r, J = output_sensitivity(problem, params)
    names = tuple(problem.fitted)
    vals = np.array([params[n] for n in names])
    N, p = J.shape
    # relative sensitivities for the SVD (a parameter at zero: unit scale)
    scale = np.where(np.abs(vals) > 1e-12, np.abs(vals), 1.0)
    Jrel = J * scale[None, :]
    U, sv, Vt = np.linalg.svd(Jrel, full_matrices=False)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
    ssr = float(r @ r)
    sigma = np.sqrt(ssr / max(N - p, 1))
    n_per_signal = N / max(1, 2 * len(getattr(problem, "conditions", [None])))
    floor = REL_NOISE_FLOOR / np.sqrt(n_per_signal)
    floored = sigma < floor
    sig = max(sigma, floor)
    # covariance in relative units from the SVD (pseudo-inverse below 1e-12 of the largest)
    keep = sv > 1e-12 * sv[0]
    Cr = (Vt[keep].T / sv[keep] ** 2) @ Vt[keep] * sig**2
    C = Cr * np.outer(scale, scale)
    se = np.sqrt(np.maximum(np.diag(C), 0))
    # a direction the pseudo-inverse dropped has infinite variance
    if (~keep).any():
        null_w = np.sum(Vt[~keep] ** 2, axis=0)
        se = np.where(null_w > 1e-3, np.inf, se)
    with np.errstate(invalid="ignore", divide="ignore"):
        d = np.sqrt(np.diag(C))
        corr = C / np.outer(d, d)
    ci = np.column_stack([vals - 1.96 * se, vals + 1.96 * se])
    rel_se = se / scale
    identifiable = [n for n, s in zip(names, rel_se) if s < IDENTIFIABLE_REL_SE]
    weak = []
    for i in np.where(sv < WEAK_RATIO * sv[0])[0]:
        v = Vt[i]
        order = np.argsort(-np.abs(v))
        main = [(names[j], float(v[j])) for j in order if abs(v[j]) > 0.25][:4]
        if len(main) == 1:
            words = f"{main[0][0]} barely changes the fit"
        else:
            words = " and ".join(f"{n} {'up' if c * main[0][1] > 0 else 'down'}" for n, c in main) + \
                    " together barely change the fit"
        weak.append({"singular_value_ratio": float(sv[i] / sv[0]), "combination": dict(main), "words": words,
                     "vector": dict(zip(names, map(float, v)))})
    notes = ["intervals assume independent residual samples; sway residuals are correlated in time, so they are "
             "lower bounds on the uncertainty"]
    if floored:
        notes.append(f"residual SD {sigma:.3g} below the floor {floor:.3g} (0.1 % relative noise): the floor is used")
    return Identifiability(names, vals, sv, cond, float(sig), bool(floored), se, ci, corr, identifiable, weak, N, notes)
