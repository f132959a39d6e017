"""The compiled inner loops of the co-simulation master (lapcam.pipeline.cosim_native) against
independent references: the bordered-banded LU against a dense solve of the same matrix, the
compiled run of a system against the master's Python paths (ctypes loop, SciPy LAPACK, Python
Newton iteration) and against CasADi-native integration."""

import numpy as np
import pytest
import scipy.sparse as sp

from lapcam.pipeline import cosim_native
from lapcam.pipeline.cosim_linalg import BorderedBanded, _Factor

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


@pytest.fixture(scope="module")
def fmus_for_attempt(tmp_path_factory):
    """Plant, PlantTissue, Capsule and Magnet FMUs without adjoint derivatives (the master's
    per-state output rows and partial Jacobians; test_cosim.py runs the adjoint ones)."""
    from lapcam.fmus.export import export_fmu, tissue_chain
    from lapcam.models.capsule import build_capsule
    from lapcam.models.magnet import build_magnet
    from lapcam.models.plant import PlantParams, build_plant, default_plant_tissue
    from lapcam.models.plant_tissue import build_plant_tissue
    out = tmp_path_factory.mktemp("fmus_native")
    plant = build_plant(PlantParams(tissue=default_plant_tissue()))
    return {"Plant": export_fmu(plant, out),
            "PlantTissue": export_fmu(build_plant_tissue(tissue_chain(None, 2.0)), out),
            "Capsule": export_fmu(build_capsule(), out),
            "Magnet": export_fmu(build_magnet(), out)}


def test_compiled_master_equals_its_python_paths_and_native(fmus_for_attempt, monkeypatch):
    """Capsule + tissue + magnet with a stator-gap step: the compiled run (C plan, C LU,
    C Newton and step attempts) against the Python paths and CasADi-native integration of
    the Plant model."""
    from lapcam.models.base import simulate
    from lapcam.models.plant import PlantParams, build_plant, default_plant_tissue
    from lapcam.pipeline.cosim import run
    from test_cosim import STOP_S, component_system, d_of_t   # tests/ is on sys.path

    plant = build_plant(PlantParams(tissue=default_plant_tissue()))
    paths = fmus_for_attempt
    record = ["tissue.F_n", "capsule.delta"]
    fast = run(component_system(paths), STOP_S, output_interval_s=0.01, rtol=1e-8,
               record=record, progress=False)
    monkeypatch.setattr(cosim_native, "_LIB", None)   # library() -> None: Python paths
    slow = run(component_system(paths), STOP_S, output_interval_s=0.01, rtol=1e-8,
               record=record, progress=False)
    assert fast.stats["steps"] > 0 and slow.stats["steps"] > 0
    native = simulate(plant, fast.time_s, lambda tt: np.array([d_of_t(tt), 0.0, 0.0, 0.026]))
    for ours, theirs in (("tissue.F_n", "plant.F_c"), ("capsule.delta", "plant.delta")):
        scale = np.max(np.abs(native[theirs]))
        # both master runs solve the same equations to rtol 1e-8: they differ by rounding
        # carried through different step sequences, far below the 1e-4 of the issue
        np.testing.assert_allclose(fast[ours], slow[ours], rtol=0, atol=1e-6 * scale)
        np.testing.assert_allclose(fast[ours], native[theirs], rtol=0, atol=1e-4 * scale)


def test_compiled_step_attempt_equals_the_python_step(fmus_for_attempt):
    """One Radau step attempt in C (lc_attempt: predictor from the last step's polynomial,
    Newton, error estimate, derivative at the step's end) against the same attempt in Python
    (Dense.at, the Python Newton loop, LU solve, the solver's RHS), from the same state with
    the same factors: equal to rounding (1e-9 relative; the two sum in different orders)."""
    from lapcam.pipeline.cosim_engine import Master
    from lapcam.pipeline import cosim_solver as cs
    from test_cosim import component_system   # tests/ is on sys.path

    master = Master(component_system(fmus_for_attempt), rtol=1e-6)
    try:
        master.simulate(0.3, 0.01, None, False)   # after the gap step, in contact
        solver = master._radau
        t, y, f, h = solver.t, solver.y.copy(), solver.f.copy(), solver.h
        t_new = t + h
        LR, LC = solver._lu(h)
        faccon = solver.faccon
        master._begin_interval(t, t_new + 1.0)
        converged, n_iter, Z, rate, cause, estimate = solver._attempt(
            t, y, h, t_new, True, False, LR, LC)
        assert converged, cause
        y_new, err, error, ZE, f_new, Q = (np.array(v) if isinstance(v, np.ndarray) else v
                                           for v in estimate)
        Z = Z.copy()
        solver.faccon, solver.attempt = faccon, None   # the Python path
        Z0 = solver.dense.at(t + h * cs.C) - y
        ok, n_py, Z_py, _, why = solver._collocation(t, y, h, Z0, solver.atol + np.abs(y)
                                                     * solver.rtol, LR, LC)
        assert ok, why
        y_py = y + Z_py[-1]
        error_py = LR.solve(f + Z_py.T @ cs.E / h)
        scale = solver.atol + np.maximum(np.abs(y), np.abs(y_py)) * solver.rtol
        err_py = float(np.sqrt(np.mean((error_py / scale) ** 2)))
        f_py = solver.fun(t_new, y_py)
        master._end_interval()
    finally:
        master.close()
    assert n_iter == n_py
    for ours, theirs in ((Z, Z_py), (y_new, y_py), (Q, Z_py.T @ cs.P), (error, error_py)):
        np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-9 * np.max(np.abs(theirs)))
    assert err == pytest.approx(err_py, rel=1e-9)
    if err <= 1:
        np.testing.assert_allclose(f_new, f_py, rtol=0, atol=1e-9 * np.max(np.abs(f_py)))
    else:
        assert f_new is None
