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

import math

import numpy as np
import scipy.sparse as sp
from lapcam.pipeline.cosim.native import NATIVE_MAX_BORDER, NativeBand, library
from scipy.linalg import lu_factor, lu_solve
from scipy.linalg.lapack import dgbtrf, dgbtrs, zgbtrf, zgbtrs
from scipy.sparse.csgraph import reverse_cuthill_mckee
from scipy.sparse.linalg import splu


#: Jacobians with more than this fraction of their entries non-zero and no narrow band (the
#: layer tissue: every cell's pressure depends on every cell's creep) are factorized through
#: one Hessenberg reduction per Jacobian (:class:`_HessenbergShifts`) instead of SuperLU.
DENSE_FRACTION = 0.15
#: ... up to this size (the reduction is dense, O(n^3) once per Jacobian, O(n^2) memory).
DENSE_MAX_N = 3000
#: Borders above this size (of dense rows) solve for X = A_II^-1 A_IB on its used columns
#: only; the small borders of the bed keep the full products (and their results).
WIDE_BORDER = 64
#: A border of dense rows (:meth:`BorderedBanded._row_border`) up to this fraction of the
#: unknowns: its Schur complement, dense, costs ~ (fraction n)^3 / 3 per factorization, a
#: third of a dense LU's at 0.5 (the layer Plant's: 134 of 390).
MAX_ROW_BORDER_FRACTION = 0.5
#: ... with the rows and columns that have more than this many entries among the other rows
#: (the tissue's rows have 1-6: a cell, its element chain and its upwind neighbours).
ROW_BORDER_DEGREE = 8


class _HessenbergShifts:
    """``sigma I - J`` for many shifts sigma from one orthogonal Hessenberg reduction
    ``J = Q H Q^T`` (LAPACK dgehrd/dorghr through scipy.linalg.hessenberg): ``sigma I - H`` is
    upper Hessenberg, a band matrix with one sub-diagonal, so each factorization is LAPACK's
    banded LU with kl = 1, O(n^2) instead of a dense or fill-heavy sparse LU's O(n^3); a
    solve is ``Q (sigma I - H)^-1 Q^T b``. The Radau solver factorizes two shifts (real and
    complex) for every new step size of a Jacobian, many times per Jacobian, so the O(n^3)
    reduction is paid once for all of them: the approach of Hairer and Wanner's RADAU5 for
    full Jacobians (its Hessenberg option, DECH/SOLH). Exact up to rounding (the reduction is
    backward stable; partial pivoting inside the band)."""

    def __init__(self, J):
        from scipy.linalg import hessenberg
        Jd = J.toarray() if sp.issparse(J) else np.array(J, dtype=float)
        if not np.all(np.isfinite(Jd)):
            raise np.linalg.LinAlgError("the Newton matrix has non-finite entries")
        H, self.Q = hessenberg(Jd, calc_q=True, check_finite=False)
        n = self.n = len(H)
        self.kl, self.ku = 1, max(n - 1, 1)
        rows, cols = np.nonzero(np.tri(n, n, 1, dtype=bool).T)   # i <= j + 1
        self._band = np.zeros((2 * self.kl + self.ku + 1, n))
        self._band[self.kl + self.ku + rows - cols, cols] = -H[rows, cols]

    def factor_shifted(self, sigma):
        return _HessenbergFactor(self, sigma)


class _HessenbergFactor:
    def __init__(self, s: _HessenbergShifts, sigma):
        self.s = s
        self.complex = isinstance(sigma, complex)
        ab = s._band.astype(complex) if self.complex else s._band.copy()
        ab[s.kl + s.ku, :] += sigma
        gbtrf, self._gbtrs = (zgbtrf, zgbtrs) if self.complex else (dgbtrf, dgbtrs)
        self.lub, self.piv, info = gbtrf(ab, s.kl, s.ku)
        if info != 0:
            raise np.linalg.LinAlgError(f"Hessenberg LU failed (gbtrf info {info}: a singular "
                                        f"Newton matrix)")

    def solve(self, b):
        s = self.s
        if not self.complex and np.iscomplexobj(b):     # a real LU: real and imaginary parts
            return self.solve(b.real) + 1j * self.solve(b.imag)
        y = _real_times(s.Q.T, b)
        z, _ = self._gbtrs(self.lub, s.kl, s.ku, y.astype(complex) if self.complex else y,
                           self.piv)
        return _real_times(s.Q, z)


def _real_times(M: np.ndarray, b: np.ndarray) -> np.ndarray:
    """M @ b for a real M and a real or complex b, without casting M to complex (a copy of M
    per product: it doubled the solve's time)."""
    if np.iscomplexobj(b):
        y = M @ np.column_stack((b.real, b.imag))
        return y[:, 0] + 1j * y[:, 1]
    return M @ b


class _SuperLU:
    def __init__(self, A):
        A = sp.csc_matrix(A)
        if not np.all(np.isfinite(A.data)):
            raise np.linalg.LinAlgError("the Newton matrix has non-finite entries")
        self.lu = splu(A)

    def solve(self, b):
        return self.lu.solve(b)


def _spectral_order(S: sp.csr_matrix, iterations: int = 30):
    """Nodes sorted by the Fiedler vector of the graph Laplacian, component by component (a
    bandwidth-reducing order for quasi one-dimensional graphs). The vector by inverse
    iteration on L + 1e-3 I with the constant vector projected out, sparse LU (SuperLU): a
    dense LAPACK eigensolver costs 30x more when OpenBLAS's threads compete with other
    processes. Contraction per iteration (lambda_2 / lambda_3) ~ 1/4 on a chain."""
    from scipy.sparse.csgraph import connected_components
    from scipy.sparse.linalg import splu
    ncomp, label = connected_components(S, directed=False)
    rng = np.random.default_rng(0)
    order = []
    for c in range(ncomp):
        idx = np.flatnonzero(label == c)
        if len(idx) <= 2:
            order.extend(idx)
            continue
        A = sp.csr_matrix(S[idx][:, idx], dtype=float)
        A.setdiag(0.0)
        A.eliminate_zeros()
        A.data[:] = 1.0
        L = sp.diags(np.asarray(A.sum(axis=1)).ravel()) - A
        lu = splu(sp.csc_matrix(L + 1e-3 * sp.eye(len(idx))))
        v = rng.standard_normal(len(idx))
        for _ in range(iterations):
            v -= v.mean()
            v /= np.linalg.norm(v)
            v = lu.solve(v)
        order.extend(idx[np.argsort(v, kind="stable")])
    return np.asarray(order, dtype=int)


def _cost(ordering) -> float:
    """Flops of a factorization and ten solves, relative (see BorderedBanded._analyse)."""
    kl, ku, ok = ordering[4], ordering[5], ordering[6]
    return kl * (kl + ku) + 10 * (2 * kl + ku) if ok else math.inf


class BorderedBanded:
    """Structure analysis of J, done once per Jacobian; ``factor(A)`` per Newton matrix."""

    def __init__(self, J: sp.spmatrix, max_border: int = 32, orderings: dict | None = None):
        n = J.shape[0]
        self.J = J            # for the SuperLU fallback (converted there)
        self.native = False   # the C factorization, set up at the first factor_shifted
        self.dense = None     # the Hessenberg reduction of a dense J, at the first shift
        self.n = n
        if sp.isspmatrix_csr(J) and J.has_canonical_format:
            # the master's J: sorted, no duplicates; its COO form is too (row-major order)
            Jc = J.tocoo()
            Jc.has_canonical_format = True
        else:
            Jc = sp.coo_matrix(J)
            Jc.sum_duplicates()
        # The ordering of the last J is kept while the new J's entries fit into its band
        # and border (the contact set changes only a few entries): the LU is exact for any
        # ordering whose band holds the entries, and the analysis (RCM) costs more than the
        # factorization. ``orderings`` (n -> the last analysed ordering) belongs to one run:
        # shared across runs, a run's rounding would depend on what the process ran before.
        orderings = {} if orderings is None else orderings
        last = orderings.get(n)
        if last is None or not self._fits(last, Jc.row, Jc.col):
            last = self._analyse(J, max_border)
            if last is None:
                self.ok = False
                return
            orderings[n] = last
        self.I, self.B, self.pos, self.bpos, self.kl, self.ku, self.ok = last
        if not self.ok:
            return
        # J's entries sorted into the interior band and the border blocks, once per J, so
        # that factor_shifted(sigma) only fills arrays (no sparse-matrix work per LU)
        r, c, v = Jc.row, Jc.col, Jc.data
        pos, bpos = self.pos, self.bpos
        pr, pc, br, bc = pos[r], pos[c], bpos[r], bpos[c]
        m = (pr >= 0) & (pc >= 0)
        self._band = (self.kl + self.ku + pr[m] - pc[m], pc[m], v[m])
        m = (pr >= 0) & (bc >= 0)
        self._IB = (pr[m], bc[m], v[m])
        m = (br >= 0) & (pc >= 0)
        self._BI = (br[m], pc[m], v[m])
        m = (br >= 0) & (bc >= 0)
        self._BB = (br[m], bc[m], v[m])

    @staticmethod
    def _fits(ordering, rows, cols) -> bool:
        I, B, pos, bpos, kl, ku, ok = ordering
        if not ok:
            return False
        pr, pc = pos[rows], pos[cols]
        inner = (pr >= 0) & (pc >= 0)
        d = pr[inner] - pc[inner]
        return bool(d.size == 0 or (d.max() <= kl and -d.min() <= ku))

    @staticmethod
    def _analyse(J, max_border):
        """(I, B, pos, bpos, kl, ku, ok): border, RCM order of the interior, band widths;
        None when the border is too large."""
        n = J.shape[0]
        P = (sp.csr_matrix(J, copy=True) != 0).astype(np.int8) + sp.eye(n, dtype=np.int8,
                                                                          format="csr")
        P = P.tocsr()
        row_nnz = np.diff(P.indptr)
        col_nnz = np.diff(P.tocsc().indptr)
        threshold = max(24, n // 10)
        border = np.nonzero((row_nnz > threshold) | (col_nnz > threshold))[0]
        if len(border) > max_border:
            # Dense rows whose columns are not dense elsewhere (the layer tissue: the rows of
            # the cells in contact depend on every cell's creep, the other rows only on their
            # neighbours'): the dense rows and the columns dense in the remaining rows make
            # a larger border, solved through its Schur complement like the small one
            border = BorderedBanded._row_border(P, row_nnz, threshold)
            if border is None or len(border) > MAX_ROW_BORDER_FRACTION * n:
                return None
        interior = np.setdiff1d(np.arange(n), border)
        S = P[interior][:, interior]
        S = sp.csr_matrix(S + S.T)
        coo = P.tocoo()

        def widths(I):
            pos = np.full(n, -1)
            pos[I] = np.arange(len(I))
            inner = (pos[coo.row] >= 0) & (pos[coo.col] >= 0)
            d = pos[coo.row[inner]] - pos[coo.col[inner]]
            kl = int(max(d.max(), 0)) if d.size else 0
            ku = int(max((-d).max(), 0)) if d.size else 0
            return pos, kl, ku

        # Candidate orders of the interior: reverse Cuthill-McKee, and the Fiedler vector of
        # each connected component (on the sliding tissue bed, a ladder of 4 state chains per
        # slice with upwind couplings, RCM gives kl = ku = 17, the spectral order 9 and 10: a
        # factorization 3x, a solve 2x cheaper), each also reversed (kl and ku swap; the
        # LU's fill is kl + ku above the diagonal). The cheapest by flops: a factorization
        # ~ kl (kl + ku), a solve ~ 2 kl + ku, about ten solves per factorization.
        perm = reverse_cuthill_mckee(S, symmetric_mode=True)
        candidates = [interior[perm], interior[perm[::-1]]]
        _, kl, ku = widths(candidates[0])
        spectral = _spectral_order(S) if kl + ku > 6 else None   # RCM is good enough
        if spectral is not None:
            candidates += [interior[spectral], interior[spectral[::-1]]]
        best = None
        for I in candidates:
            pos, kl, ku = widths(I)
            cost = _cost((None, None, None, None, kl, ku, True))
            if best is None or cost < best[0]:
                best = (cost, I, pos, kl, ku)
        _, I, pos, kl, ku = best
        ok = (kl + ku) < len(I) // 3
        bpos = np.full(n, -1)
        bpos[border] = np.arange(len(border))
        return I, border, pos, bpos, kl, ku, ok

    @staticmethod
    def _row_border(P: sp.csr_matrix, row_nnz: np.ndarray, threshold: int):
        """The rows with more than ``threshold`` entries, then the rows and columns with more
        than ``ROW_BORDER_DEGREE`` entries among the others (the capsule's states: each
        joins cells all along the tissue, which would make the interior's band as wide as
        the tissue); None when there is no dense row."""
        dense = row_nnz > threshold
        if not dense.any():
            return None
        keep = sp.diags((~dense).astype(np.int8), dtype=np.int8)
        rest = sp.csr_matrix(keep @ P @ keep)
        rest_rows = np.diff(rest.indptr)
        rest_cols = np.diff(sp.csc_matrix(rest).indptr)
        return np.nonzero(dense | (rest_rows > ROW_BORDER_DEGREE)
                          | (rest_cols > ROW_BORDER_DEGREE))[0]

    def factor(self, A):
        if not self.ok:
            return _SuperLU(A)
        A = sp.coo_matrix(A)
        A.sum_duplicates()
        return _Factor(self, A)

    def factor_shifted(self, sigma):
        """Factorize ``sigma I - J`` (sigma real or complex) for J given at construction:
        in C (:mod:`lapcam.pipeline.cosim.native`, the same LAPACK routines) when the shim
        is available, else with SciPy's LAPACK wrappers (:class:`_Factor`)."""
        if not self.ok:
            if self.dense is None:
                nnz = self.J.nnz if sp.issparse(self.J) else np.count_nonzero(self.J)
                self.dense = _HessenbergShifts(self.J) if (
                    self.n <= DENSE_MAX_N and nnz > DENSE_FRACTION * self.n * self.n) else False
            if self.dense:
                return self.dense.factor_shifted(sigma)
            return _SuperLU(sigma * sp.eye(self.n, format="csc") - sp.csc_matrix(self.J))
        if self.native is False:
            lib = library()
            self.native = NativeBand(lib, self) if lib is not None and \
                len(self.B) <= NATIVE_MAX_BORDER else None
        if self.native is not None:
            return self.native.factor_shifted(sigma)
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
        self.cols = None
        if nB > WIDE_BORDER:
            # a border of dense rows: the interior couples to few of its columns (the
            # capsule's, the contact's edges), the others' columns of X are zero
            cols = np.flatnonzero(np.any(A_IB != 0, axis=0))
            X, info = self._gbtrs(self.lub, kl, ku, np.ascontiguousarray(A_IB[:, cols]),
                                  self.piv)
            self.cols, self.X = cols, X
            A_BB[:, cols] -= self.A_BI @ X
            self.S = lu_factor(A_BB, check_finite=False)
        elif nB:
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
            x[s.I] = y - self.X @ (xb if self.cols is None else xb[self.cols])
        else:
            x[s.I] = y
        return x
