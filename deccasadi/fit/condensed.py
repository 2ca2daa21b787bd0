"""The condensed Gauss–Newton NLP: the lifted outputs eliminated.

The lifted formulation (``transcription.py``) makes ã decision variables tied to the
outputs by n_a dense constraint rows. When the objective compares many samples with
few node states — the BalRoom fit: 800 cycle-averaged samples per condition against
7 nodes × 68 states — those rows are the bulk of the KKT system, and the sparse
factorisation spends most of each iteration eliminating them again. Here ã is a
function of (θ̃, X̃) instead:

    min  ‖r(θ̃, X̃, μ)‖²,  r = C [A·z(Y(θ̃, X̃)); μ] − d,    s.t. the continuity gaps = 0,

with the Gauss–Newton Hessian 2 J_rᵀ J_r (+ Levenberg–Marquardt damping on θ̃) given to
IPOPT through ``hess_lag``. Both formulations give IPOPT the same Gauss–Newton step
from the same point (the lift constraint is linear in ã, so the lifted QP's ã is
eliminated exactly); the condensed one forms J_rᵀ J_r per group of residual rows
with dense BLAS instead of leaving that elimination to the sparse factorisation
(bench self-fit: 0.72 s per iteration against 1.0 s, 1.8 s to the first iterate
against 5.3 s; docs/model.md, "The NLP").

Every quantity is computed from one evaluation of the mapped interval Functions
(outputs and exact interval Jacobians, compiled to C, threads) per point, cached by
the point: IPOPT's f, g, ∇f, ∂g and the Hessian at one iterate cost one such call.
"""
from __future__ import annotations

import casadi as ca
import numpy as np
import scipy.sparse as sp

from ..sim.compile import BufferedFunction
from .solver import NumericFunction

__all__ = ["CondensedGN", "prefer_condensed", "residual_groups"]


def residual_groups(ms):
    """Residual rows grouped by the set of intervals their lifted rows read, with each
    group's columns in the condensed layout [θ̃, X̃, μ] (θ̃, the free nodes of those
    intervals, the μ the rows use) and the intervals. Needs only ``ms``'s structure
    (intervals, nodes, A blocks), not its variable layout."""
    C = sp.csr_matrix(ms.obj.C)
    na = ms.layout.na
    Ca = C[:, :na].tocsr()
    Cm = C[:, na:].tocsr()
    a_int = [[] for _ in range(na)]  # intervals feeding each lifted row
    for q, rq in enumerate(ms.layout.A_rows):
        for i in rq:
            a_int[i].append(q)
    groups = {}
    for i in range(C.shape[0]):
        ints = frozenset(q for j in Ca.indices[Ca.indptr[i]:Ca.indptr[i + 1]] for q in a_int[j])
        groups.setdefault(ints, []).append(i)
    nth, nx = len(ms.fitted), ms.model.nx
    off_mu = nth + nx * len(ms.layout.free_nodes)
    out = []
    for ints, rows in groups.items():
        rows = np.array(rows)
        nodes = sorted(ms.layout.node_of[q] for q in ints if q in ms.layout.node_of)
        mu = np.unique(Cm[rows].indices)
        cols = np.concatenate([np.arange(nth)] + [nth + n * nx + np.arange(nx) for n in nodes]
                              + [off_mu + mu])  # ascending: θ̃, then nodes, then μ
        out.append((rows, cols.astype(np.int64), sorted(ints)))
    return out


def prefer_condensed(groups) -> bool:
    """Condense when the lifted rows outnumber the columns they couple (per group of
    :func:`residual_groups`): the Jacobian block the lifted KKT carries (rows × cols) is
    then larger than the Hessian block (cols × cols) that condensing forms."""
    lifted = sum(len(r) * len(c) for r, c, _ in groups)
    condensed = sum(len(c) ** 2 for _, c, _ in groups)
    return condensed < lifted


class CondensedGN:
    """Numeric f, g, ∇f, ∂g (sparse) and Gauss–Newton Hessian (sparse, upper triangle)
    of the condensed NLP of a :class:`~deccasadi.transcription.MultipleShooting`."""

    def __init__(self, ms, threads=2):
        self.ms = ms
        m = ms.model
        nx, nth = m.nx, len(ms.fitted)
        self.nx, self.nth, self.ncol = nx, nth, nx + nth
        nthr = max(1, int(threads))
        # only the output samples the objective reads (every 4th step in the BalRoom fit):
        # with a transform, both channels of each such step (z depends on both)
        used = np.unique(np.concatenate([ms.layout.A_blocks[q].nonzero()[1] for q in range(ms.Q)] + [np.zeros(0, int)]))
        if ms.obj.transform is not None:
            steps = np.unique(used // 2)
            used = np.sort(np.concatenate([2 * steps, 2 * steps + 1]))
        self.used = used.astype(np.int64)
        sel = np.concatenate([np.arange(nx), nx + self.used]).tolist()
        x, U = ca.MX.sym("x", nx), ca.MX.sym("U", *ms.intervals.phi_core.size_in(1))
        th, pb, sc = ca.MX.sym("th", nth), ca.MX.sym("pb", m.np), ca.MX.sym("sc", nth)
        phi_sel = ca.Function("ms_phi_used", [x, U, th, pb, sc], [ms.intervals.phi_core(x, U, th, pb, sc)[sel]])
        o, J = ms.intervals.phi_jac_core(x, U, th, pb, sc)
        jac_sel = ca.Function("ms_phi_jac_used", [x, U, th, pb, sc], [o[sel], J[sel, :]])
        fixed = {1: ms.U_all, 3: ms.p_base, 4: ms.scale}  # inputs (x, U, th, pb, sc): U, pb, sc fixed
        # (a map with θ̃, pb, sc as non-repeated inputs, reduce_in, measured slower: 0.54 s
        # against 0.40 s per call of the 24-interval Jacobian map)
        self._phi = BufferedFunction(phi_sel.map(ms.Q, "thread", nthr), fixed)
        self._phi_jac = BufferedFunction(jac_sel.map(ms.Q, "thread", nthr), fixed)
        self._zmap = None if ms.obj.transform is None else ms.marker_function().map(len(self.used) // 2 * ms.Q)
        C = sp.csr_matrix(ms.obj.C)
        self.Ca, self.Cm = C[:, :ms.layout.na].tocsr(), C[:, ms.layout.na:].toarray()
        self.d = np.asarray(ms.obj.d, float)
        self.A = {q: (ms.layout.A_rows[q], sp.csr_matrix(ms.layout.A_blocks[q][ms.layout.A_rows[q], :][:, self.used]))
                  for q in range(ms.Q) if len(ms.layout.A_rows[q])}
        self._structure()
        self._key = self._jkey = None

    # --- sparsity patterns and the maps from computed blocks to their nonzeros -------------
    def _structure(self):
        ms, nx, nth, ncol = self.ms, self.nx, self.nth, self.ncol
        xs = ms.xscale
        # ∂gaps: per gap the θ̃ block, the own node's block (if it has one) and −I for the next
        rows, cols, src = [], [], []
        ng = len(ms.layout.gap_q)
        ii, cc = np.meshgrid(np.arange(nx), np.arange(ncol), indexing="ij")  # (nx, ncol)
        flat = (np.arange(ng)[:, None, None] * nx * ncol + ii * ncol + cc)  # index into B (ng, nx, ncol)
        for gi, q in enumerate(ms.layout.gap_q):
            r = gi * nx + ii
            mt = cc >= nx
            rows.append(r[mt]); cols.append(cc[mt] - nx); src.append(flat[gi][mt])
            if q in ms.layout.node_of:
                mx = ~mt
                rows.append(r[mx]); cols.append(ms.off["X"] + ms.layout.node_of[q] * nx + cc[mx]); src.append(flat[gi][mx])
            rows.append(gi * nx + np.arange(nx)); cols.append(ms.off["X"] + ms.layout.node_of[q + 1] * nx + np.arange(nx))
            src.append(ng * nx * ncol + np.arange(nx))  # the −1 entries, after B in the source vector
        rows, cols, src = map(np.concatenate, (rows, cols, src))
        M = sp.csc_matrix((np.arange(1, len(rows) + 1, dtype=float), (rows, cols)), shape=(ms.ng, ms.nv))
        M.sort_indices()
        self._jsrc = src[M.data.astype(np.int64) - 1]
        self.jac_sparsity = ca.Sparsity(ms.ng, ms.nv, M.indptr.tolist(), M.indices.tolist())
        # scale of each source entry: θ̃ columns 1/xs_i, node columns xs_j/xs_i
        sc = np.where(cc >= nx, 1.0 / xs[ii], xs[np.minimum(cc, nx - 1)] / xs[ii])
        self._jscale = np.concatenate([np.tile(sc.ravel(), ng), -np.ones(nx)])
        self._gap_q = np.array(ms.layout.gap_q, dtype=np.int64)
        self._gap_next = np.array([ms.layout.node_of[q + 1] for q in ms.layout.gap_q], dtype=np.int64)  # node after each gap
        # per group of residual rows: J_r block (rows × cols) from the lifted rows it reads
        nv = ms.nv
        self.groups, keys = [], []
        for rows, cols, ints in ms._residual_groups or residual_groups(ms):
            pos = np.full(nv, -1, dtype=np.int64)
            pos[cols] = np.arange(len(cols))
            CaG = self.Ca[rows]
            arows = np.unique(CaG.indices)
            apos = np.full(ms.layout.na, -1, dtype=np.int64)
            apos[arows] = np.arange(len(arows))
            parts = []
            for q in ints:
                if q not in self.A:
                    continue
                lr = apos[self.A[q][0]]
                keep = np.flatnonzero(lr >= 0)
                npos = pos[ms.off["X"] + ms.layout.node_of[q] * nx + np.arange(nx)] if q in ms.layout.node_of else None
                parts.append((q, keep, lr[keep], npos))
            mu = cols[cols >= ms.off["mu"]]
            iu, ju = np.triu_indices(len(cols))
            k = cols[ju] * nv + cols[iu]  # column-major key of each upper-triangle entry
            keys.append(k)
            self.groups.append({"rows": rows, "cols": cols, "Ca": CaG[:, arows].tocsr(), "na": len(arows),
                                "parts": parts, "mu_pos": pos[mu], "Cm": self.Cm[rows][:, mu - ms.off["mu"]],
                                "iu": iu, "ju": ju, "keys": k})
        keys.append(np.arange(nth) * (nv + 1))  # the θ̃ diagonal (damping)
        uniq = np.unique(np.concatenate(keys))
        hc, hr = uniq // nv, uniq % nv
        colind = np.searchsorted(hc, np.arange(nv + 1))
        self.hess_sparsity = ca.Sparsity(nv, nv, colind.tolist(), hr.tolist())
        for G in self.groups:
            G["hpos"] = np.searchsorted(uniq, G.pop("keys"))
        self._hdiag = np.searchsorted(uniq, np.arange(nth) * (nv + 1))
        self._nh = len(uniq)

    # --- evaluation --------------------------------------------------------------------
    def _unpack(self, V):
        ms, nx = self.ms, self.nx
        th = V[:self.nth]
        X = V[ms.off["X"]:ms.off["mu"]].reshape((nx, len(ms.layout.free_nodes)), order="F")
        starts = np.zeros((nx, ms.Q))
        starts[:, ms.layout.free_nodes] = X * ms.xscale[:, None]
        return th, X, starts, V[ms.off["mu"]:]

    def _values(self, V, outs):
        ms, nx = self.ms, self.nx
        _, X, _, mu = self._unpack(V)
        Y = outs[nx:, :]
        zs = None
        if self._zmap is not None:  # (LS, TS) pairs → z and its 2x2 derivative blocks
            n = Y.shape[0] // 2
            vals = self._zmap(Y[0::2].reshape(1, -1, order="F"), Y[1::2].reshape(1, -1, order="F"))
            zs = [np.asarray(v).reshape((n, Y.shape[1]), order="F") for v in vals]
            Y = np.empty_like(Y)
            Y[0::2], Y[1::2] = zs[0], zs[1]
            zs = zs[2:]
        a = np.zeros(ms.layout.na)
        for q, (rq, Aq) in self.A.items():
            a[rq] += Aq @ Y[:, q]
        r = self.Ca @ a + self.Cm @ mu - self.d
        XE = outs[:nx, self._gap_q]
        g = ((XE - X[:, self._gap_next] * ms.xscale[:, None]) / ms.xscale[:, None]).ravel(order="F")
        return r, g, zs

    def fg(self, V):
        """(f, g) at V (interval outputs only, no sensitivities)."""
        V = np.asarray(V, float).ravel()
        key = V.tobytes()
        if key != self._key:
            th, _, starts, _ = self._unpack(V)
            (outs,) = self._phi({0: starts, 2: th})
            r, g, _ = self._values(V, outs)
            with np.errstate(over="ignore"):  # a trial point far off: f = inf, IPOPT backtracks
                self._key, self._fg = key, (float(r @ r), g)
        return self._fg

    def derivatives(self, V):
        """(f, g, ∇f, ∂g nonzeros, r, [J_r block of each residual group]) at V, from one
        call of the interval Jacobians."""
        V = np.asarray(V, float).ravel()
        key = V.tobytes()
        if key == self._jkey:
            return self._der
        ms, nx, nth, ncol = self.ms, self.nx, self.nth, self.ncol
        th, _, starts, _ = self._unpack(V)
        outs, JJ = self._phi_jac({0: starts, 2: th})
        r, g, zs = self._values(V, outs)
        J3 = JJ.reshape(JJ.shape[0], ms.Q, ncol)  # column q·ncol + c of JJ is (q, c)
        # ∂gaps
        B = J3[:nx][:, self._gap_q, :].transpose(1, 0, 2)  # (ngap, nx, ncol)
        jsrc = np.concatenate([B.ravel(), np.ones(nx)]) * self._jscale
        jvals = jsrc[self._jsrc]
        # P_q = A_q ∂z/∂(x, θ̃) per interval, node columns in scaled units
        P = {}
        for q, (rq, Aq) in self.A.items():
            JY = J3[nx:, q, :]
            if zs is not None:
                JLS, JTS = JY[0::2], JY[1::2]
                JY = np.empty_like(JY)
                JY[0::2] = zs[0][:, q, None] * JLS + zs[1][:, q, None] * JTS
                JY[1::2] = zs[2][:, q, None] * JLS + zs[3][:, q, None] * JTS
            Pq = Aq @ JY
            Pq[:, :nx] *= ms.xscale[None, :]
            P[q] = Pq
        # per group: J_r = C_a J_a + [0 C_m] on the group's rows and columns
        grad = np.zeros(ms.nv)
        Jr = []
        for G in self.groups:
            Ja = np.zeros((G["na"], len(G["cols"])))
            for q, keep, lr, npos in G["parts"]:
                Pk = P[q][keep]
                Ja[lr, :nth] += Pk[:, nx:]
                if npos is not None:
                    Ja[np.ix_(lr, npos)] += Pk[:, :nx]
            JG = np.asarray(G["Ca"] @ Ja)
            JG[:, G["mu_pos"]] += G["Cm"]
            grad[G["cols"]] += 2.0 * (JG.T @ r[G["rows"]])
            Jr.append(JG)
        f = float(r @ r)
        self._key, self._fg = key, (f, g)
        self._jkey, self._der = key, (f, g, grad, jvals, r, Jr)
        return self._der

    def hessian_values(self, V, lam_f, damping):
        """Nonzeros of lam_f·(2 J_rᵀ J_r + damping on θ̃), upper triangle."""
        Jr = self.derivatives(V)[5]
        h = np.zeros(self._nh)
        for G, JG in zip(self.groups, Jr):
            HG = JG.T @ JG
            h[G["hpos"]] += HG[G["iu"], G["ju"]]  # positions are distinct within a group
        h *= 2.0
        h[self._hdiag] += damping
        return lam_f * h

    # --- CasADi Functions for nlpsol -------------------------------------------------------
    def functions(self, damping, damping_rel):
        """(fg, grad_f, jac_g, hess_lag) as CasADi Functions backed by this evaluator."""
        ms = self.ms
        ev = self
        dense = ca.Sparsity.dense

        def lm(f):
            return damping + damping_rel * f

        specs = {
            "nlp_fg": ([("x", dense(ms.nv))], [("f", dense(1)), ("g", dense(ms.ng))],
                       lambda x: list(ev.fg(x))),
            "nlp_grad_f": ([("x", dense(ms.nv)), ("p", dense(0))], [("f", dense(1)), ("grad_f_x", dense(ms.nv))],
                           lambda x, p: [ev.derivatives(x)[0], ev.derivatives(x)[2]]),
            "nlp_jac_g": ([("x", dense(ms.nv)), ("p", dense(0))],
                          [("g", dense(ms.ng)), ("jac_g_x", ev.jac_sparsity)],
                          lambda x, p: [ev.derivatives(x)[1], ca.DM(ev.jac_sparsity, ev.derivatives(x)[3])]),
            "nlp_hess_l": ([("x", dense(ms.nv)), ("p", dense(0)), ("lam_f", dense(1)), ("lam_g", dense(ms.ng))],
                           [("hess_gamma_x_x", ev.hess_sparsity)],
                           lambda x, p, lf, lg: [ca.DM(ev.hess_sparsity, ev.hessian_values(
                               x, float(lf[0]), lm(ev.derivatives(x)[0])))]),
        }
        self._callbacks = {n: NumericFunction(n, *s) for n, s in specs.items()}
        return self._callbacks
