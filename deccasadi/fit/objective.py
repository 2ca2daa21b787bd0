"""What the NLP compares with data: lifted outputs ã = A·z(Y), residual r = C [ã; μ] − d.

An objective holds the trials (their inputs), the sparse map A from the simulated output
samples to the lifted outputs, the residual map (C, d), the number of free offsets μ and
an optional pointwise transform z of the outputs. ``BalRoomObjective`` is the thesis'
Eqs. 2–7 on cycle averages; the Freiburg FRF objective lives with its experiment
(``experiments/freiburg.py``).
"""
from __future__ import annotations

import casadi as ca
import numpy as np
import scipy.sparse as sp

from ..errors import InputError

__all__ = ["Objective", "BalRoomObjective", "marker_function"]


class Objective:
    """What the NLP compares with data. Subclasses fill in:

    trials   list of (name, U) with U the (n_inputs, N) input of each trial
    A        scipy sparse (n_a, Σ 2 N): ã-rows from the output samples z, whose
             index for trial t, step k, channel c (0 LS, 1 TS) is offset_t + 2k + c
    C, d     the residual r = C [a; μ] − d (C sparse (n_r, n_a + n_mu))
    n_mu     number of extra free variables
    a_scale  (n_a,) typical size of each lifted output (variable scaling)
    transform None, or ("markers", l_l, h_hip, h_shoulder): z = the lab's marker angles
    """

    trials: list
    A: sp.spmatrix
    C: sp.spmatrix
    d: np.ndarray
    n_mu: int = 0
    a_scale: np.ndarray
    transform = None
    default_interval: int | None = None
    fit_samples: int | None = None

    def mu_start(self, a) -> np.ndarray:
        """Least-squares values of μ for given a."""
        if self.n_mu == 0:
            return np.zeros(0)
        Ca = self.C[:, :len(a)]
        Cm = self.C[:, len(a):].toarray()
        rhs = self.d - Ca @ a
        return np.linalg.lstsq(Cm, rhs, rcond=None)[0]


class BalRoomObjective(Objective):
    """Cycle averages (cycles after ``skip``) of LS and TS at every ``fit_every``-th step,
    compared zero-mean with the measured averages (the thesis' Eqs. 2–7, norm reading).

    ``per_cycle=True``: each measured cycle (the conditions' ``cycles``, their own indices in
    the trial) against the same cycle of the simulation, with one offset per signal and
    condition and the weight w/(‖ȳ‖√K) (K cycles, ȳ the measured average): E = (1/K) Σ_k
    ‖m_k − y_k‖²/‖ȳ‖². For a model whose cycles are equal (a periodic steady state) this is
    E of the averages plus a constant (the data's own spread about their mean), so the two
    objectives have the same optimum; for a model whose cycles differ (a self-sustained
    oscillation, which the zero-mean average cannot follow in phase) it is the least-squares
    fit to white measurement noise that the average is not (docs/model.md, "Fitting the
    cycles themselves")."""

    def __init__(self, conditions, cycles=8, skip=1, weights=None, relative=True, fit_every=1, per_cycle=False):
        self.conditions = list(conditions)
        ns = {c.stimulus.n for c in self.conditions}
        if len(ns) != 1:
            raise InputError("fit: all conditions must have the same cycle length on the model grid")
        self.n = n = ns.pop()
        self.cycles, self.skip = int(cycles), int(skip)
        if self.cycles <= self.skip:
            raise InputError(f"fit: {cycles} cycles leave nothing to average after skipping {skip}")
        if not (isinstance(fit_every, int) and 1 <= fit_every <= n):
            raise InputError(f"fit: fit_every must be an integer in [1, {n}], got {fit_every!r}")
        self.samples = np.arange(0, n, fit_every)
        self.weights = {"LS": 1.0, "TS": 1.0, **(weights or {})}
        self.relative = relative
        self.per_cycle = bool(per_cycle)
        ns_, C, K = len(self.samples), len(self.conditions), self.cycles - self.skip
        self.trials = [(c.name, c.stimulus.inputs(self.cycles)) for c in self.conditions]
        self.default_interval = n  # one interval per cycle (docs/model.md, "The NLP")
        N = self.cycles * n
        if self.per_cycle:
            self._per_cycle(N, ns_)
            return
        rows, cols = [], []
        for ci in range(C):
            for s in range(2):
                for kk in range(self.skip, self.cycles):
                    rows.append((2 * ci + s) * ns_ + np.arange(ns_))
                    cols.append(ci * 2 * N + 2 * (kk * n + self.samples) + s)
        rows, cols = np.concatenate(rows), np.concatenate(cols)
        self.A = sp.csr_matrix((np.full(len(rows), 1.0 / K), (rows, cols)), shape=(2 * ns_ * C, 2 * N * C))
        self.n_mu = 2 * C
        # r = w/‖y‖ · (a − μ − y), per signal and condition
        rr, rc, rv, d = [], [], [], []
        na = 2 * ns_ * C
        asc = []
        for ci, c in enumerate(self.conditions):
            for s, key in enumerate(("LS", "TS")):
                y = c.measured[key][self.samples]
                nrm = float(np.linalg.norm(y)) if self.relative else 1.0
                w = self.weights[key] / max(nrm, 1e-300)
                k0 = (2 * ci + s) * ns_
                idx = k0 + np.arange(ns_)
                rr += list(idx); rc += list(idx); rv += [w] * ns_
                rr += list(idx); rc += [na + 2 * ci + s] * ns_; rv += [-w] * ns_
                d.append(w * y)
                asc.append(np.full(ns_, max(float(np.sqrt(np.mean(c.measured[key] ** 2))), 1e-6)))
        self.C = sp.csr_matrix((rv, (rr, rc)), shape=(na, na + self.n_mu))
        self.d = np.concatenate(d)
        self.a_scale = np.concatenate(asc)
        self.fit_samples = ns_

    def _per_cycle(self, N, ns_):
        """A, C, d of ``per_cycle``: one block of rows per condition, signal and measured cycle."""
        n, C = self.n, len(self.conditions)
        self.n_mu = 2 * C
        rows, cols, rr, rc, rv, d, asc = [], [], [], [], [], [], []
        r0 = 0
        blocks = []
        for ci, c in enumerate(self.conditions):
            if c.cycles is None:
                raise InputError(f"fit: condition {c.name} holds no individual cycles to fit cycle by cycle")
            idx = [int(k) for k in c.cycles["indices"]]
            if not idx or min(idx) < self.skip or max(idx) >= self.cycles:
                raise InputError(f"fit: condition {c.name}: cycles {idx} are not among the simulated cycles "
                                 f"{self.skip + 1}–{self.cycles} (1-based)")
            for s, key in enumerate(("LS", "TS")):
                y = np.asarray(c.cycles[key], float)[:, self.samples]
                y = y - y.mean()
                nrm = float(np.linalg.norm(c.measured[key][self.samples])) * np.sqrt(len(idx)) if self.relative else 1.0
                w = self.weights[key] / max(nrm, 1e-300)
                a = max(float(np.sqrt(np.mean(c.measured[key] ** 2))), 1e-6)
                for kk, yk in zip(idx, y):
                    ri = r0 + np.arange(ns_)
                    rows.append(ri)
                    cols.append(ci * 2 * N + 2 * (kk * n + self.samples) + s)
                    blocks.append((ri, ci, s, w))
                    d.append(w * yk)
                    asc.append(np.full(ns_, a))
                    r0 += ns_
        rows, cols = np.concatenate(rows), np.concatenate(cols)
        self.A = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(r0, 2 * N * C))
        for ri, ci, s, w in blocks:  # r = w (a − μ − y)
            rr += list(ri) * 2
            rc += list(ri) + [r0 + 2 * ci + s] * len(ri)
            rv += [w] * len(ri) + [-w] * len(ri)
        self.C = sp.csr_matrix((rv, (rr, rc)), shape=(r0, r0 + self.n_mu))
        self.d = np.concatenate(d)
        self.a_scale = np.concatenate(asc)
        self.fit_samples = ns_


def marker_function(transform) -> ca.Function:
    """(LS, TS) → (z0, z1, ∂z0/∂LS, ∂z0/∂TS, ∂z1/∂LS, ∂z1/∂TS): an objective's pointwise
    ``("markers", l_l, h_hip, h_shoulder)`` transform (the lab's marker angles) and its 2×2
    derivative, for one sample."""
    from ..data.frf import marker_angles

    _, l_l, h1, h2 = transform
    ls, ts = ca.SX.sym("ls"), ca.SX.sym("ts")
    z0, z1 = marker_angles(ls, ts, l_l, h1, h2, lib=ca)
    return ca.Function("markers", [ls, ts], [z0, z1, *[ca.jacobian(z, v) for z in (z0, z1) for v in (ls, ts)]])
