"""The lifted formulation's pieces: the outputs' transform, the lifted outputs, and the
constraint Jacobian assembled from the per-interval Jacobians by one sparse linear map.

In the lifted NLP the objective compares ã (variables) with data, and the constraints
tie ã to the simulated outputs: ã = A·z(Y). Its Jacobian has, per interval q, the block
P_q = A_q ∂z/∂(x, θ̃) (the nonzero rows of A_q only) next to the interval's end-state
rows; :class:`LiftedMaps` gathers all of them into the NLP's nonzeros with one sparse
matrix whose coefficients carry the variable and row scales, so its cost grows linearly
with the horizon. The output transform (:meth:`LiftedMaps.z`) and P_q are shared with
the single-shooting residual Jacobian (``transcription.residual_jacobian``).
"""
from __future__ import annotations

import casadi as ca
import numpy as np
import scipy.sparse as sp

from .layout import dm_sparse
from .objective import marker_function

__all__ = ["LiftedMaps"]


class LiftedMaps:
    """Output transform, lifted outputs and the lifted constraint Jacobian of a layout."""

    def __init__(self, layout, objective):
        self.lay, self.obj = layout, objective
        self._marker_fn = None

    # --- outputs and their transform ---------------------------------------------------
    def marker_function(self) -> ca.Function:
        if self._marker_fn is None:
            self._marker_fn = marker_function(self.obj.transform)
        return self._marker_fn

    def z(self, Yvec):
        """Pointwise transform of the interleaved outputs (LS, TS per step) and, for the
        Jacobian, the 2x2 derivative blocks as four (L,) vectors."""
        if self.obj.transform is None:
            return Yvec, None
        L = self.lay.L
        Y = ca.reshape(Yvec, 2, L)
        zm = self.marker_function().map(L)(Y[0, :], Y[1, :])
        return ca.vec(ca.vertcat(zm[0], zm[1])), zm[2:]

    def P(self, q, outs_q, JJ_q):
        """P_q = A_q · dz/d(x, θ̃) for interval q (only the nonzero rows of A_q)."""
        nx = self.lay.nx
        JY = JJ_q[nx:, :]
        if self.obj.transform is not None:
            _, D = self.z(outs_q[nx:])
            JLS, JTS = JY[0::2, :], JY[1::2, :]
            ncol = JY.shape[1]
            rep = lambda v: ca.repmat(v.T, 1, ncol)  # noqa: E731  (L,1) -> (L, ncol)
            J0 = rep(D[0]) * JLS + rep(D[1]) * JTS
            J1 = rep(D[2]) * JLS + rep(D[3]) * JTS
            JY = _interleave(J0, J1)
        return ca.mtimes(self.lay.A_dm[q], JY)

    def lifted(self, outs):
        """A·z(Y) summed over the intervals (symbolic in the outputs ``outs``, n_out × Q)."""
        tot = 0
        lay = self.lay
        for q in range(lay.Q):
            if lay.A_dm[q] is None:
                continue
            z, _ = self.z(outs[lay.nx:, q])
            tot = tot + _scatter(ca.mtimes(lay.A_dm[q], z), lay.A_rows[q], lay.na)
        return tot

    # --- the NLP's expressions ------------------------------------------------------------
    def g(self, V, outs, xscale):
        """Constraints: the scaled continuity gaps, then the scaled lift rows."""
        lay = self.lay
        _, Xf, a, _ = lay.split(V)
        XE = outs[:lay.nx, :]
        xs = ca.DM(xscale)
        gaps = [(XE[:, q] - Xf[:, lay.node_of[q + 1]] * xs) / xs for q in lay.gap_q]
        asc = ca.DM(self.obj.a_scale)
        return ca.vertcat(*gaps, (a * asc - self.lifted(outs)) / asc)

    def objective(self, V):
        _, _, a, mu = self.lay.split(V)
        z = ca.vertcat(a * ca.DM(self.obj.a_scale), mu)
        r = ca.mtimes(dm_sparse(self.obj.C), z) - ca.DM(self.obj.d)
        return ca.sumsqr(r)

    def gn_hessian(self):
        """Constant Hessian of the objective (quadratic in ã, μ), 2 Cᵀ C with the ã scales."""
        lay = self.lay
        sc = np.concatenate([self.obj.a_scale, np.ones(lay.nmu)])
        Cs = sp.csr_matrix(self.obj.C) @ sp.diags(sc)
        H = sp.coo_matrix(2 * (Cs.T @ Cs))
        o = lay.off["a"]
        return sp.csc_matrix((H.data, (H.row + o, H.col + o)), shape=(lay.nv, lay.nv))

    # --- the constraint Jacobian ------------------------------------------------------------
    def build_jacobian_map(self, xscale):
        """One sparse linear map from the sources — the per-interval Jacobians' x_end rows
        and the per-interval products P_q (nonzero rows of A_q only) — to the nonzeros of the
        NLP constraint Jacobian, with all variable and row scales folded in."""
        lay = self.lay
        nx, nth = lay.nx, lay.nth
        ncol = nx + nth
        xs, asc = xscale, self.obj.a_scale
        rows, cols, src, coef = [], [], [], []
        # sources 1: vec of JJ_x (nx x ncol·Q) column-major
        rr = np.tile(np.arange(nx), ncol)
        cc = np.repeat(np.arange(ncol), nx)
        for gi, q in enumerate(lay.gap_q):
            base = q * ncol * nx
            row = gi * nx + rr
            m_t = cc >= nx  # θ columns
            rows.append(row[m_t]); cols.append(cc[m_t] - nx); src.append(base + np.flatnonzero(m_t))
            coef.append(1.0 / xs[rr[m_t]])
            if q in lay.node_of:
                m_x = ~m_t
                rows.append(row[m_x]); cols.append(lay.off["X"] + lay.node_of[q] * nx + cc[m_x])
                src.append(base + np.flatnonzero(m_x)); coef.append(xs[cc[m_x]] / xs[rr[m_x]])
        n_src = ncol * nx * lay.Q
        # sources 2: vec of each P_q (len(A_rows[q]) x ncol) column-major, in q order
        for q in range(lay.Q):
            rq = lay.A_rows[q]
            nr = len(rq)
            if nr == 0:
                continue
            ri = np.tile(np.arange(nr), ncol)
            ci = np.repeat(np.arange(ncol), nr)
            row = lay.ng_gap + rq[ri]
            base = n_src
            m_t = ci >= nx
            rows.append(row[m_t]); cols.append(ci[m_t] - nx); src.append(base + np.flatnonzero(m_t))
            coef.append(-1.0 / asc[rq[ri[m_t]]])
            if q in lay.node_of:
                m_x = ~m_t
                rows.append(row[m_x]); cols.append(lay.off["X"] + lay.node_of[q] * nx + ci[m_x])
                src.append(base + np.flatnonzero(m_x)); coef.append(-xs[ci[m_x]] / asc[rq[ri[m_x]]])
            n_src += nr * ncol
        rows, cols, src, coef = map(np.concatenate, (rows, cols, src, coef))
        # constants: -1 for the next node in gap rows, +1 for ã in its own row
        crow, ccol, cval = [], [], []
        for gi, q in enumerate(lay.gap_q):
            crow.append(gi * nx + np.arange(nx))
            ccol.append(lay.off["X"] + lay.node_of[q + 1] * nx + np.arange(nx))
            cval.append(-np.ones(nx))
        crow.append(lay.ng_gap + np.arange(lay.na)); ccol.append(lay.off["a"] + np.arange(lay.na))
        cval.append(np.ones(lay.na))
        crow, ccol, cval = map(np.concatenate, (crow, ccol, cval))
        allr, allc = np.concatenate([rows, crow]), np.concatenate([cols, ccol])
        key = allc.astype(np.int64) * lay.ng + allr
        uniq, inv = np.unique(key, return_inverse=True)
        ur, uc = (uniq % lay.ng).astype(np.int64), (uniq // lay.ng).astype(np.int64)
        nvp = len(rows)
        used, src_c = np.unique(src, return_inverse=True)
        self._used_src = used
        S = sp.csc_matrix((coef, (inv[:nvp], src_c)), shape=(len(uniq), len(used)))
        const = np.zeros(len(uniq))
        np.add.at(const, inv[nvp:], cval)
        colind = np.searchsorted(uc, np.arange(lay.nv + 1))  # uniq is sorted by (column, row)
        self.jac_sparsity = ca.Sparsity(lay.ng, lay.nv, colind.tolist(), ur.tolist())
        self._S = dm_sparse(S)
        self._const = ca.DM(const)

    def jacobian_nonzeros(self, outs, JJ):
        """Nonzeros of the NLP constraint Jacobian from the stacked per-interval Jacobians."""
        lay = self.lay
        ncol = lay.nx + lay.nth
        parts = [ca.vec(JJ[:lay.nx, :])]
        for q in range(lay.Q):
            if lay.A_dm[q] is None:
                continue
            parts.append(ca.vec(self.P(q, outs[:, q], JJ[:, q * ncol:(q + 1) * ncol])))
        src = ca.vertcat(*parts)
        return ca.mtimes(self._S, src[self._used_src.tolist()]) + self._const


def _interleave(J0, J1):
    """Rows of J0 and J1 interleaved: row 2l is J0[l], row 2l+1 is J1[l]."""
    L, ncol = J0.shape
    idx = np.empty(2 * L * ncol, dtype=np.int64)
    c = np.arange(ncol)
    for l in range(L):
        idx[c * 2 * L + 2 * l] = c * L + l
        idx[c * 2 * L + 2 * l + 1] = L * ncol + c * L + l
    both = ca.vertcat(ca.vec(J0), ca.vec(J1))
    return ca.reshape(both[idx.tolist()], 2 * L, ncol)


def _scatter(v, rows, n):
    """An (n, 1) MX with ``v`` at ``rows`` (zeros elsewhere)."""
    M = sp.csc_matrix((np.ones(len(rows)), (rows, np.arange(len(rows)))), shape=(n, len(rows)))
    return ca.mtimes(dm_sparse(M), v)
