"""The Radau IIA solver on its own (no FMU): Robertson's chemical kinetics, the classic stiff
test problem (rate constants 0.04, 1e4 and 3e7 1/s: eigenvalues down to about -1e4 while the
solution evolves over 1e4 s), against scipy's Radau at much tighter tolerance."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import lu_factor, lu_solve

from lapcam.pipeline.cosim.radau import Radau5

TIMES_S = np.array([0.4, 4.0, 40.0, 400.0, 4000.0, 4.0e4])


def robertson(t, y):
    return np.array([-0.04 * y[0] + 1e4 * y[1] * y[2],
                     0.04 * y[0] - 1e4 * y[1] * y[2] - 3e7 * y[1] ** 2,
                     3e7 * y[1] ** 2])


def robertson_jacobian(t, y):
    return np.array([[-0.04, 1e4 * y[2], 1e4 * y[1]],
                     [0.04, -1e4 * y[2] - 6e7 * y[1], -1e4 * y[1]],
                     [0.0, 6e7 * y[1], 0.0]])


class DenseLinear:
    """The solver's linear-algebra interface on a dense J: ``factor_shifted(sigma)``
    factorizes ``sigma I - J`` (sigma real or complex) with LAPACK's dense LU."""

    def __init__(self, J):
        self.J = np.asarray(J)

    def factor_shifted(self, sigma):
        lu = lu_factor(sigma * np.eye(len(self.J)) - self.J)

        class Factor:
            def solve(self, b):
                return lu_solve(lu, b)
        return Factor()


@pytest.fixture(scope="module")
def reference():
    """scipy's Radau at rtol 1e-12 (the components' absolute tolerances 1e-16, 1e-20, 1e-16),
    checked against the published solution at t = 40 s (Hairer & Wanner, Solving ODEs II,
    Sec. IV.10: 0.7158270687, 0.9185534765e-5, 0.2841637457)."""
    ref = solve_ivp(robertson, (0.0, TIMES_S[-1]), [1.0, 0.0, 0.0], method="Radau",
                    t_eval=TIMES_S, rtol=1e-12, atol=[1e-16, 1e-20, 1e-16],
                    jac=robertson_jacobian)
    assert ref.success
    np.testing.assert_allclose(ref.y[:, 2], [0.7158270687, 0.9185534765e-5, 0.2841637457],
                               rtol=1e-8)
    return ref.y


def test_radau_solves_robertson_to_its_tolerance(reference):
    """rtol 1e-6 with atol 1e-6 x each component's scale (1, 1e-5, 1: y2 stays below 4e-5).
    Tolerance: every component within 1e-6 relative of the reference at every output time.
    The solver controls the local error to rtol in a weighted RMS norm; on this dissipative
    problem the global error stays of that order (measured: 8.5e-8, so the bound leaves a
    margin of 12; at rtol 1e-4 the error is 5.5e-5, at 1e-8 it is 2.8e-10). The reference's
    own error (rtol 1e-12) is negligible against it."""
    rtol = 1e-6
    solver = Radau5(robertson, robertson_jacobian, DenseLinear, rtol,
                    rtol * np.array([1.0, 1e-5, 1.0]))
    solver.restart(0.0, np.array([1.0, 0.0, 0.0]))
    ours = []
    for t in TIMES_S:
        solver.advance(t)
        assert solver.t == t    # output times are step ends
        ours.append(solver.y.copy())
    ours = np.array(ours).T
    np.testing.assert_allclose(ours, reference, rtol=1e-6, atol=0)
    # mass is conserved (y1 + y2 + y3 = 1: the three rates sum to zero) to rounding
    np.testing.assert_allclose(ours.sum(axis=0), 1.0, rtol=0, atol=1e-12)
    # stiff: an explicit method would need ~1e4 steps per second for stability over 4e4 s;
    # Radau takes a few hundred (measured 175) with a handful of Jacobians (measured 8)
    assert solver.n_steps < 400 and solver.n_jac < 20
