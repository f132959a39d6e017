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
from scipy.linalg.lapack import dgbtrf, dgbtrs, zgbtrf, zgbtrs
from scipy.sparse.csgraph import reverse_cuthill_mckee
from scipy.sparse.linalg import splu


class _SuperLU:
    def __init__(self, A):
        A = sp.csc_matrix(A)
        if not np.all(np.isfinite(A.data)):
            raise np.linalg.LinAlgError("the Newton matrix has non-finite entries")
        self.lu = splu(A)

    def solve(self, b):
        return self.lu.solve(b)


class BorderedBanded:
    """Structure analysis of J, done once per Jacobian; ``factor(A)`` per Newton matrix."""

    def __init__(self, J: sp.spmatrix, max_border: int = 32):
        n = J.shape[0]
        self.J = sp.csc_matrix(J)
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
        # J's entries sorted into the interior band and the border blocks, once per J, so
        # that factor_shifted(sigma) only fills arrays (no sparse-matrix work per LU)
        Jc = sp.coo_matrix(J)
        Jc.sum_duplicates()
        r, c, v = Jc.row, Jc.col, Jc.data
        pr, pc, br, bc = pos[r], pos[c], bpos[r], bpos[c]
        m = (pr >= 0) & (pc >= 0)
        self._band = (self.kl + self.ku + pr[m] - pc[m], pc[m], v[m])
        m = (pr >= 0) & (bc >= 0)
        self._IB = (pr[m], bc[m], v[m])
        m = (br >= 0) & (pc >= 0)
        self._BI = (br[m], pc[m], v[m])
        m = (br >= 0) & (bc >= 0)
        self._BB = (br[m], bc[m], v[m])

    def factor(self, A):
        if not self.ok:
            return _SuperLU(A)
        A = sp.coo_matrix(A)
        A.sum_duplicates()
        return _Factor(self, A)

    def factor_shifted(self, sigma):
        """Factorize ``sigma I - J`` (sigma real or complex) for J given at construction."""
        if not self.ok:
            return _SuperLU(sigma * sp.eye(self.n, format="csc") - self.J)
        return _Factor(self, None, sigma)


class _Factor:
    """LU of A (a coo matrix with unique entries) or, with ``A=None``, of ``sigma I - J``."""

    def __init__(self, s: BorderedBanded, A: sp.coo_matrix | None, sigma=None):
        self.s = s
        nI, nB, kl, ku = len(s.I), len(s.B), s.kl, s.ku
        if A is None:
            dtype = complex if isinstance(sigma, complex) else float
            ab = np.zeros((2 * kl + ku + 1, nI), dtype=dtype)
            A_IB = np.zeros((nI, nB), dtype=dtype)
            self.A_BI = np.zeros((nB, nI), dtype=dtype)
            A_BB = np.zeros((nB, nB), dtype=dtype)
            for (i, j, v), M in ((s._band, ab), (s._IB, A_IB), (s._BI, self.A_BI),
                                 (s._BB, A_BB)):
                M[i, j] = -v
            ab[kl + ku, :] += sigma
            A_BB[np.arange(nB), np.arange(nB)] += sigma
        else:
            r, c, v = A.row, A.col, A.data
            dtype = v.dtype
            pr, pc = s.pos[r], s.pos[c]
            br, bc = s.bpos[r], s.bpos[c]
            ab = np.zeros((2 * kl + ku + 1, nI), dtype=dtype)
            m = (pr >= 0) & (pc >= 0)
            ab[kl + ku + pr[m] - pc[m], pc[m]] = v[m]  # (row, col) unique in a sparse matrix
            A_IB = np.zeros((nI, nB), dtype=dtype)
            m = (pr >= 0) & (bc >= 0)
            A_IB[pr[m], bc[m]] = v[m]
            self.A_BI = np.zeros((nB, nI), dtype=dtype)
            m = (br >= 0) & (pc >= 0)
            self.A_BI[br[m], pc[m]] = v[m]
            A_BB = np.zeros((nB, nB), dtype=dtype)
            m = (br >= 0) & (bc >= 0)
            A_BB[br[m], bc[m]] = v[m]
        # LAPACK's banded LU takes NaN/inf silently (info 0, NaN factors): refuse it here;
        # the solver turns it into a rejected step or an error naming t
        if not (np.all(np.isfinite(ab)) and np.all(np.isfinite(A_BB))
                and np.all(np.isfinite(A_IB)) and np.all(np.isfinite(self.A_BI))):
            raise np.linalg.LinAlgError("the Newton matrix has non-finite entries")
        self.complex = np.iscomplexobj(ab)
        gbtrf, self._gbtrs = (zgbtrf, zgbtrs) if self.complex else (dgbtrf, dgbtrs)
        self.lub, self.piv, info = gbtrf(ab, kl, ku)
        if info != 0:
            raise np.linalg.LinAlgError(f"banded LU failed (gbtrf info {info}: a singular "
                                        f"Newton matrix)")
        if nB:
            X, info = self._gbtrs(self.lub, kl, ku, A_IB, self.piv)
            self.X = X
            self.S = lu_factor(A_BB - self.A_BI @ X, check_finite=False)

    def solve(self, b):
        s = self.s
        if self.complex and not np.iscomplexobj(b):
            b = b.astype(complex)
        y, info = self._gbtrs(self.lub, s.kl, s.ku, b[s.I], self.piv)
        x = np.empty_like(b)
        if len(s.B):
            xb = lu_solve(self.S, b[s.B] - self.A_BI @ y, check_finite=False)
            x[s.B] = xb
            x[s.I] = y - self.X @ xb
        else:
            x[s.I] = y
        return x
