"""The Newton matrices of a dense Jacobian (the layer tissue) through one Hessenberg reduction
per Jacobian: against LAPACK's dense solve of sigma I - J (numpy.linalg.solve)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from lapcam.pipeline.cosim.linalg import DENSE_FRACTION, BorderedBanded, _HessenbergFactor


def _dense_jacobian(n, seed=0):
    rng = np.random.default_rng(seed)
    J = rng.standard_normal((n, n)) * 0.3
    J[np.arange(n), np.arange(n)] -= 20.0 * rng.random(n)      # stiff, like a penalty layer
    return J


@pytest.mark.parametrize("sigma", [3.7, 250.0, 2.1 + 1.3j, 90.0 - 40.0j])
def test_shifted_solves_match_a_dense_solve(sigma):
    n = 120
    J = _dense_jacobian(n)
    structure = BorderedBanded(sp.csr_matrix(J))
    assert not structure.ok                      # no narrow band: not the bordered LU
    factor = structure.factor_shifted(sigma)
    assert isinstance(factor, _HessenbergFactor)
    rng = np.random.default_rng(1)
    for b in (rng.standard_normal(n), rng.standard_normal(n) + 1j * rng.standard_normal(n)):
        x = factor.solve(b)
        expected = np.linalg.solve(sigma * np.eye(n) - J, b)
        assert np.max(np.abs(x - expected)) <= 1e-10 * np.max(np.abs(expected))


def test_sparse_jacobians_without_a_band_keep_superlu():
    n = 200
    rng = np.random.default_rng(2)
    J = sp.random(n, n, density=0.5 * DENSE_FRACTION, random_state=3, format="csr")
    J = J + sp.diags(-5.0 - rng.random(n))
    structure = BorderedBanded(sp.csr_matrix(J))
    factor = structure.factor_shifted(4.0)
    assert not isinstance(factor, _HessenbergFactor)
    b = rng.standard_normal(n)
    assert np.allclose((4.0 * sp.eye(n) - J) @ factor.solve(b), b, atol=1e-10)


def test_non_finite_jacobian_is_refused():
    J = _dense_jacobian(60)
    J[3, 7] = np.nan
    with pytest.raises(np.linalg.LinAlgError, match="non-finite"):
        BorderedBanded(sp.csr_matrix(J)).factor_shifted(1.0)


def _contact_rows_jacobian(n_cells=60, n_el=4, contact=(20, 40), seed=4):
    """The layer Plant's pattern: element chains along the cells (upwind couplings), a capsule
    state coupled to every cell, and the element rows of the cells in contact dense in every
    cell's creep (the layer's influence through the contact pressure)."""
    rng = np.random.default_rng(seed)
    n = n_cells * n_el + 1
    J = np.zeros((n, n))
    for i in range(n_el):
        for c in range(n_cells):
            r = 1 + i * n_cells + c
            J[r, r] = -10.0 * (1 + i) - rng.random()
            if c:
                J[r, r - 1] = 2.0 * rng.random()
            J[r, 0] = rng.standard_normal()           # the capsule's indentation
    creep = rng.standard_normal(n_cells)
    for i in range(n_el):
        for c in range(*contact):
            J[1 + i * n_cells + c, 1:] += rng.random() * np.tile(creep, n_el)
    J[0, 1:] = rng.standard_normal(n - 1)             # the capsule: every cell's pressure
    J[0, 0] = -1.0
    return J


@pytest.mark.parametrize("native", [True, False])
@pytest.mark.parametrize("sigma", [3.7, 250.0, 2.1 + 1.3j])
def test_dense_contact_rows_take_a_row_border(sigma, native, monkeypatch):
    """The rows in contact (and the capsule) go into the border, the other rows stay a band:
    against the dense solve, in C and with SciPy's LAPACK wrappers."""
    import lapcam.pipeline.cosim.linalg as linalg
    if not native:
        monkeypatch.setattr(linalg, "library", lambda: None)
    J = _contact_rows_jacobian()
    structure = BorderedBanded(sp.csr_matrix(J))
    assert structure.ok
    assert len(structure.B) == 4 * 20 + 1          # the contact's element rows, the capsule
    assert structure.kl + structure.ku <= 4
    factor = structure.factor_shifted(sigma)
    n = len(J)
    rng = np.random.default_rng(5)
    rhs = [rng.standard_normal(n)]          # a real factor solves real systems (Radau's use)
    if isinstance(sigma, complex):
        rhs.append(rng.standard_normal(n) + 1j * rng.standard_normal(n))
    for b in rhs:
        x = factor.solve(b)
        expected = np.linalg.solve(sigma * np.eye(n) - J, b)
        assert np.max(np.abs(x - expected)) <= 1e-10 * np.max(np.abs(expected))
