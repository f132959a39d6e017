"""Exact linearisation of the plant at a rest state, model reduction and the checks of both.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import control as ct
import numpy as np
from lapcam.models.base import ComponentModel, SymbolicCache
from lapcam.models.errors import FitError


@dataclass
class Linearisation:
    """Exact Jacobians of a ComponentModel at (x, u, p): all inputs, all outputs (SI)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    x: np.ndarray
    u: np.ndarray
    y: np.ndarray
    input_names: tuple
    output_names: tuple

    def ss(self, inputs=("plant.D", "plant.H"), outputs=("plant.F_c", "plant.h")) -> ct.StateSpace:
        """The python-control state-space model from ``inputs`` to ``outputs``."""
        iu = [self.input_names.index(n) for n in inputs]
        iy = [self.output_names.index(n) for n in outputs]
        return ct.ss(self.A, self.B[:, iu], self.C[iy, :], self.D[np.ix_(iy, iu)],
                     inputs=[n.replace("plant.", "") for n in inputs],
                     outputs=[n.replace("plant.", "") for n in outputs], name="plant")


_JACOBIANS = SymbolicCache()


def linearise(model: ComponentModel, x, u, p=None) -> Linearisation:
    """``A = df/dx``, ``B = df/du``, ``C = dg/dx``, ``D = dg/du`` by CasADi's algorithmic
    differentiation at (x, u, p). States keep the model's scaling (capsule mm, tissue mm).
    The Jacobian function is built once per model (and its copies with other start values)."""
    p = model.p0() if p is None else np.asarray(p, dtype=float)
    jac = _JACOBIANS.get((model,), None, lambda: ca.Function(
        "jacobians", [model.x, model.u, model.p],
        [ca.jacobian(model.ode, model.x), ca.jacobian(model.ode, model.u),
         ca.jacobian(model.y, model.x), ca.jacobian(model.y, model.u), model.y]))
    A, B, C, D, y = (np.array(m, dtype=float) for m in jac(x, u, p))
    return Linearisation(A, B, C, D, np.asarray(x, float), np.asarray(u, float), y.ravel(),
                         tuple(v.name for v in model.inputs), tuple(v.name for v in model.outputs))


def balanced_truncation(sys: ct.StateSpace, rel_tol: float = 1e-9) -> tuple[ct.StateSpace, np.ndarray]:
    """Square-root balanced truncation of a stable continuous system (no slycot needed).

    Gramians from the Lyapunov equations ``A Wc + Wc A^T + B B^T = 0`` and
    ``A^T Wo + Wo A + C^T C = 0``; Hankel singular values sigma_i from the SVD of ``Lo^T Lc``
    (symmetric square-root factors); the states with ``sigma_i / sigma_1 > rel_tol`` are kept.
    The H-infinity error is at most ``2 sum(dropped sigma_i)``. Returns (reduced, sigma).
    """
    import scipy.linalg as sl
    A, B, C, D = (np.asarray(m, dtype=float) for m in (sys.A, sys.B, sys.C, sys.D))
    # one real Schur form A = U T U^T serves the stability check (the real parts of the
    # eigenvalues are T's diagonal: LAPACK standardises 2x2 blocks to equal diagonals) and both
    # Lyapunov equations (Bartels-Stewart, as scipy's solve_continuous_lyapunov does per call)
    T, U = sl.schur(A, output="real")
    if np.max(np.diag(T)) >= 0:
        raise FitError("balanced_truncation: the plant linearisation is not stable")

    def lyap(Q, trans):
        """X with op(A) X + X op(A)^T = Q, op(A) = A (trans "N") or A^T ("T")."""
        F = U.T @ Q @ U
        Y, scale, info = sl.lapack.dtrsyl(T, T, F, trana=trans,
                                          tranb="T" if trans == "N" else "N")
        if info < 0:
            raise FitError(f"balanced_truncation: LAPACK dtrsyl failed (info {info})")
        return U @ (Y / scale) @ U.T          # dtrsyl solves for scale * F (overflow guard)

    Wc = lyap(-B @ B.T, "N")
    Wo = lyap(-C.T @ C, "T")

    def factor(W):
        w, V = np.linalg.eigh(0.5 * (W + W.T))
        return V * np.sqrt(np.clip(w, 0.0, None))

    Lc, Lo = factor(Wc), factor(Wo)
    U, sigma, Vt = np.linalg.svd(Lo.T @ Lc)
    r = int(np.sum(sigma / sigma[0] > rel_tol))
    S = np.diag(sigma[:r] ** -0.5)
    T = Lc @ Vt[:r].T @ S
    Ti = S @ U[:, :r].T @ Lo.T
    red = ct.ss(Ti @ A @ T, Ti @ B, C @ T, D, inputs=sys.input_labels,
                outputs=sys.output_labels, name=sys.name)
    return red, sigma


