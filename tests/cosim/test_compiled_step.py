"""The compiled step attempt (lapcam.pipeline.cosim.compiled_step) against the solver's Python
step attempt."""

import numpy as np
import pytest

from lapcam.pipeline.cosim import Master
from lapcam.pipeline.cosim import native as cosim_native
from lapcam.pipeline.cosim import radau as cs

pytestmark = pytest.mark.skipif(cosim_native.library() is None,
                                reason="no C compiler: the master uses its Python paths")


def test_compiled_step_attempt_equals_the_python_step(fmus_without_adjoints, scenario):
    """One Radau step attempt in C (lc_attempt: predictor from the last step's polynomial,
    Newton, error estimate, derivative at the step's end) against the same attempt in Python
    (Dense.at, the Python Newton loop, LU solve, the solver's RHS), from the same state with
    the same factors: equal to rounding (1e-9 relative; the two sum in different orders)."""
    master = Master(scenario.component_system(fmus_without_adjoints), rtol=1e-6)
    try:
        master.simulate(0.3, 0.01, None, False)   # after the gap step, in contact
        solver = master.radau
        t, y, f, h = solver.t, solver.y.copy(), solver.f.copy(), solver.h
        t_new = t + h
        LR, LC = solver._lu(h)
        faccon = solver.faccon
        master.evaluator.begin_interval(t, t_new + 1.0)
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
        master.evaluator.end_interval()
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
