"""Bordered-banded LU for the Newton matrices ``A = I - c J`` of the co-simulation master.

The plant's Jacobian is a banded tissue bed (each cell couples to its upwind neighbours)
bordered by a few dense rows and columns (the capsule: every cell's pressure sums into the
normal force, the indentation enters every cell). A general sparse LU (SuperLU) spends most
of its time on fill in that border. Here the border B (rows/columns with many entries) is
split off, the interior I is permuted by reverse Cuthill-McKee into a band and factorized by
LAPACK's banded LU (dgbtrf), and the border is solved through its Schur complement
``S = A_BB - A_BI A_II^-1 A_IB`` (dense, size |B|). Exact (no approximation): a direct
solve of A with partial pivoting inside the band and in S. Falls back to SuperLU when the
interior is not narrow-banded.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.linalg import lu_factor, lu_solve
from scipy.linalg.lapack import dgbtrf, dgbtrs
from scipy.sparse.csgraph import reverse_cuthill_mckee
from scipy.sparse.linalg import splu


class _SuperLU:
    def __init__(self, A):
        self.lu = splu(sp.csc_matrix(A))

    def solve(self, b):
        return self.lu.solve(b)


class BorderedBanded:
    """Structure analysis of J, done once per Jacobian; ``factor(A)`` per Newton matrix."""

    def __init__(self, J: sp.spmatrix, max_border: int = 32):
        n = J.shape[0]
        P = (sp.csr_matrix(J, copy=True) != 0).astype(np.int8) + sp.eye(n, dtype=np.int8,
                                                                          format="csr")
        P = P.tocsr()
        row_nnz = np.diff(P.indptr)
        col_nnz = np.diff(P.tocsc().indptr)
        threshold = max(24, n // 10)
        border = np.nonzero((row_nnz > threshold) | (col_nnz > threshold))[0]
        self.n = n
        self.ok = len(border) <= max_border
        if not self.ok:
            return
        interior = np.setdiff1d(np.arange(n), border)
        S = P[interior][:, interior]
        perm = reverse_cuthill_mckee(sp.csr_matrix(S + S.T), symmetric_mode=True)
        self.I = interior[perm]
        self.B = border
        pos = np.full(n, -1)
        pos[self.I] = np.arange(len(self.I))
        self.pos = pos
        coo = P.tocoo()
        inner = (pos[coo.row] >= 0) & (pos[coo.col] >= 0)
        d = pos[coo.row[inner]] - pos[coo.col[inner]]
        self.kl = int(max(d.max(), 0)) if d.size else 0
        self.ku = int(max((-d).max(), 0)) if d.size else 0
        self.ok = (self.kl + self.ku) < len(self.I) // 3
        bpos = np.full(n, -1)
        bpos[self.B] = np.arange(len(self.B))
        self.bpos = bpos

    def factor(self, A):
        if not self.ok:
            return _SuperLU(A)
        A = sp.coo_matrix(A)
        A.sum_duplicates()
        return _Factor(self, A)


class _Factor:
    def __init__(self, s: BorderedBanded, A: sp.coo_matrix):
        self.s = s
        nI, nB, kl, ku = len(s.I), len(s.B), s.kl, s.ku
        r, c, v = A.row, A.col, A.data
        pr, pc = s.pos[r], s.pos[c]
        br, bc = s.bpos[r], s.bpos[c]
        ab = np.zeros((2 * kl + ku + 1, nI))
        m = (pr >= 0) & (pc >= 0)
        ab[kl + ku + pr[m] - pc[m], pc[m]] = v[m]  # (row, col) unique in a sparse matrix
        A_IB = np.zeros((nI, nB))
        m = (pr >= 0) & (bc >= 0)
        A_IB[pr[m], bc[m]] = v[m]
        self.A_BI = np.zeros((nB, nI))
        m = (br >= 0) & (pc >= 0)
        self.A_BI[br[m], pc[m]] = v[m]
        A_BB = np.zeros((nB, nB))
        m = (br >= 0) & (bc >= 0)
        A_BB[br[m], bc[m]] = v[m]
        self.lub, self.piv, info = dgbtrf(ab, kl, ku)
        if info != 0:
            raise np.linalg.LinAlgError(f"banded LU failed (dgbtrf info {info})")
        if nB:
            X, info = dgbtrs(self.lub, kl, ku, A_IB, self.piv)
            self.X = X
            self.S = lu_factor(A_BB - self.A_BI @ X, check_finite=False)

    def solve(self, b):
        s = self.s
        y, info = dgbtrs(self.lub, s.kl, s.ku, b[s.I], self.piv)
        x = np.empty_like(b)
        if len(s.B):
            xb = lu_solve(self.S, b[s.B] - self.A_BI @ y, check_finite=False)
            x[s.B] = xb
            x[s.I] = y - self.X @ xb
        else:
            x[s.I] = y
        return x
