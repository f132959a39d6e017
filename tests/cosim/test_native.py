"""The compiled kernel (lapcam.pipeline.cosim.native) against independent references: the
bordered-banded LU against a dense solve of the same matrix, the compiled run of a system
against the master's Python paths (ctypes loop, SciPy LAPACK, Python Newton iteration) and
against CasADi-native integration."""

import numpy as np
import pytest
import scipy.sparse as sp

from lapcam.models.base import simulate
from lapcam.pipeline.cosim import native as cosim_native
from lapcam.pipeline.cosim import run
from lapcam.pipeline.cosim.linalg import BorderedBanded, _Factor

pytestmark = pytest.mark.skipif(cosim_native.library() is None,
                                reason="no C compiler: the master uses its Python paths")


def _bordered_banded(n=300, n_border=4, seed=0):
    """A random matrix shaped like the plant's Jacobian: a band (|i - j| <= 3) with weak
    diagonal (pivoting needed) plus dense border rows and columns."""
    rng = np.random.default_rng(seed)
    J = np.zeros((n, n))
    for k in range(-3, 4):
        J += np.diag(rng.standard_normal(n - abs(k)) * (1.0 if k else 0.05), k)
    border = rng.choice(n, n_border, replace=False)
    J[border, :] = rng.standard_normal((n_border, n))
    J[:, border] = rng.standard_normal((n, n_border))
    return sp.csr_matrix(J), border


@pytest.mark.parametrize("sigma", [0.7, 2.5e3, 0.7 + 1.3j, 2.5e3 - 4.0e2j])
def test_compiled_lu_solves_like_a_dense_solve(sigma):
    J, border = _bordered_banded()
    s = BorderedBanded(J)
    assert s.ok and set(s.B) == set(border)   # the structure under test was found
    fac = s.factor_shifted(sigma)
    assert type(fac).__name__ == "NativeFactor"
    A = sigma * np.eye(J.shape[0]) - J.toarray()
    rng = np.random.default_rng(1)
    b = rng.standard_normal(J.shape[0])
    if isinstance(sigma, complex):
        b = b + 1j * rng.standard_normal(J.shape[0])
    x_ref = np.linalg.solve(A, b)
    x = fac.solve(b)
    # exact direct solves: agreement to rounding times the condition of A
    cond = np.linalg.cond(A)
    assert np.max(np.abs(x - x_ref)) <= 1e-13 * cond * np.max(np.abs(x_ref))
    # the same as the SciPy-LAPACK factorization of the Python path
    np.testing.assert_allclose(x, _Factor(s, None, sigma).solve(b), rtol=0,
                               atol=1e-13 * cond * np.max(np.abs(x_ref)))


def test_compiled_lu_refuses_a_singular_or_non_finite_matrix():
    J = sp.csr_matrix(np.diag(np.ones(100)) + np.diag(np.ones(99), 1))
    s = BorderedBanded(J)
    with pytest.raises(np.linalg.LinAlgError, match="singular"):
        s.factor_shifted(1.0)   # sigma I - J = -(superdiagonal): its first column is zero
    J = J.tolil()
    J[5, 5] = np.nan
    with pytest.raises(np.linalg.LinAlgError, match="non-finite"):
        BorderedBanded(sp.csr_matrix(J)).factor_shifted(3.0)


def test_compiled_master_equals_its_python_paths_and_native(fmus_without_adjoints, plant_model,
                                                            monkeypatch, scenario):
    """Capsule + tissue + magnet with a stator-gap step: the compiled run (C plan, C LU,
    C Newton and step attempts) against the Python paths and CasADi-native integration of
    the Plant model."""
    sc = scenario
    plant, paths = plant_model, fmus_without_adjoints
    record = ["tissue.F_n", "capsule.delta"]
    fast = run(sc.component_system(paths), sc.STOP_S, output_interval_s=0.01, rtol=1e-8,
               record=record, progress=False)
    monkeypatch.setattr(cosim_native, "_LIB", None)   # library() -> None: Python paths
    slow = run(sc.component_system(paths), sc.STOP_S, output_interval_s=0.01, rtol=1e-8,
               record=record, progress=False)
    assert fast.stats["steps"] > 0 and slow.stats["steps"] > 0
    native = simulate(plant, fast.time_s, lambda tt: np.array([sc.d_of_t(tt), 0.0, 0.0, 0.026]))
    for ours, theirs in (("tissue.F_n", "plant.F_c"), ("capsule.delta", "plant.delta")):
        scale = np.max(np.abs(native[theirs]))
        # both master runs solve the same equations to rtol 1e-8: they differ by rounding
        # carried through different step sequences, far below the required 1e-4
        np.testing.assert_allclose(fast[ours], slow[ours], rtol=0, atol=1e-6 * scale)
        np.testing.assert_allclose(fast[ours], native[theirs], rtol=0, atol=1e-4 * scale)
