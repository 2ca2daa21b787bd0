"""The variables and constraints of the multiple-shooting NLP, and where each lives.

Intervals: every trial is cut into intervals of ``L`` steps (one perturbation cycle by
default, docs/model.md "The NLP"); a trial starts at rest, so its first interval has no
node variable. Variables, in order: θ̃ (fitted parameters, ``parametrization.py``), X̃ (the
scaled start state of every other interval), ã (the lifted outputs; lifted formulation
only) and μ (the objective's free offsets). Constraints: the continuity gap at every
node, then (lifted only) ã = A·z(Y).
"""
from __future__ import annotations

import casadi as ca
import numpy as np
import scipy.sparse as sp

from ..errors import InputError
from ..model.dec import INPUTS

__all__ = ["NLPLayout", "dm_sparse"]


class NLPLayout:
    """Intervals, nodes, gaps, the per-interval blocks of A, and the variable offsets."""

    def __init__(self, objective, L: int, nx: int, nth: int):
        for nm, U in objective.trials:
            if U.shape[0] != len(INPUTS):
                raise InputError(f"fit: trial {nm} has {U.shape[0]} input channels, expected {len(INPUTS)}")
            if U.shape[1] % L:
                raise InputError(f"fit: interval of {L} steps does not divide trial {nm} ({U.shape[1]} steps)")
        self.L, self.nx, self.nth = int(L), int(nx), int(nth)
        # intervals: (trial, first step); the input of each, concatenated
        self.intervals, Ucols, self.trial_first, self.trial_zoff = [], [], [], []
        zoff = 0
        for ti, (_, U) in enumerate(objective.trials):
            self.trial_first.append(len(self.intervals))
            self.trial_zoff.append(zoff)
            for k0 in range(0, U.shape[1], L):
                self.intervals.append((ti, k0))
                Ucols.append(U[:, k0:k0 + L])
            zoff += 2 * U.shape[1]
        self.Q = Q = len(self.intervals)
        self.U_all = np.hstack(Ucols)
        first = set(self.trial_first)
        self.free_nodes = [q for q in range(Q) if q not in first]
        self.node_of = {q: i for i, q in enumerate(self.free_nodes)}
        last = {self.trial_first[t + 1] - 1 for t in range(len(objective.trials) - 1)} | {Q - 1}
        self.gap_q = [q for q in range(Q) if q not in last]
        self.na, self.nmu = objective.A.shape[0], objective.n_mu
        self.ng_gap = nx * len(self.gap_q)
        # per-interval blocks of A (the rows of ã the outputs of interval q touch)
        A = sp.csc_matrix(objective.A)
        self.A_blocks = []
        for ti, k0 in self.intervals:
            c0 = self.trial_zoff[ti] + 2 * k0
            Aq = A[:, c0:c0 + 2 * L].tocsr()
            Aq.eliminate_zeros()
            self.A_blocks.append(Aq)
        self.A_rows = [np.unique(Aq.nonzero()[0]) for Aq in self.A_blocks]
        self.A_dm = [dm_sparse(Aq[self.A_rows[q], :]) if len(self.A_rows[q]) else None
                     for q, Aq in enumerate(self.A_blocks)]
        self.set_formulation(lifted=True)

    def set_formulation(self, lifted: bool):
        """Variable offsets [θ̃, X̃, ã (lifted only), μ]; constraints: gaps, then ã rows (lifted)."""
        self.lifted = bool(lifted)
        nth, nx, nfree = self.nth, self.nx, len(self.free_nodes)
        na = self.na if lifted else 0
        self.off = {"X": nth, "a": nth + nx * nfree, "mu": nth + nx * nfree + na}
        self.nv = self.off["mu"] + self.nmu
        self.ng = self.ng_gap + na

    def split(self, V):
        """(θ̃, X̃ as nx × free nodes, ã, μ) of a (symbolic) variable vector."""
        Xf = ca.reshape(V[self.off["X"]:self.off["a"]], self.nx, len(self.free_nodes))
        return V[:self.nth], Xf, V[self.off["a"]:self.off["mu"]], V[self.off["mu"]:]

    def starts(self, Xf, xscale):
        """Start state of every interval (x0 = 0 for each trial's first), unscaled."""
        xs = ca.DM(xscale)
        return ca.horzcat(*[ca.MX.zeros(self.nx, 1) if q not in self.node_of else Xf[:, self.node_of[q]] * xs
                            for q in range(self.Q)])


def dm_sparse(S) -> ca.DM:
    """A scipy sparse matrix as a CasADi DM with the same sparsity."""
    S = sp.csc_matrix(S)
    S.sort_indices()
    spc = ca.Sparsity(S.shape[0], S.shape[1], S.indptr.tolist(), S.indices.tolist())
    return ca.DM(spc, S.data.tolist())
