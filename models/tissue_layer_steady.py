"""Independent steady-state reference of the layer model (docs/models.md 2.10).

Written apart from :mod:`lapcam.models.tissue_layer` (it shares the parameter object and the
layer's influence matrices, :mod:`lapcam.models.layer_kernel`): no penalty layer, no upwind
scheme, no time integration; rigid contact with complementarity conditions.

At constant sliding speed v > 0 the tissue streams through the capsule's frame at -v. On cells
of constant pressure p_j the chain's element equations integrate exactly along a material
point's path (time in cell j: T_j = width_j / v, lambda_i = k_i / c_i):

    u_out = u_in exp(-lambda_i T_j) + (p_j / k_i) (1 - exp(-lambda_i T_j)),
    cell mean  u_bar = p_j / k_i + (u_in - p_j / k_i) (1 - exp(-lambda_i T_j)) / (lambda_i T_j),

from undisturbed tissue (u = 0) at the grid's front end. So the cells' creep strains
``e = sum_i u_bar_i / h0`` are a linear (upper triangular: only cells ahead matter) map E of
the pressures, the deflection is ``w = K_H E p`` and the contact is the linear
complementarity problem ``w = z_c`` where p > 0, ``w >= z_c`` where p = 0, solved by an
active-set iteration at a given indentation. At v = 0 the map is the relaxed chain,
``e = p / (h0 k_s)``. Forces as the model's (Eq. 4): ``F_n = L sum p_j width_j``,
``F_p = -L sum p_j int_j dz_c/ds``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from lapcam.models.errors import ParameterError
from lapcam.models.layer_kernel import influence_matrix
from lapcam.models.parameters import SPECIMEN_AREA_M2


@dataclass(frozen=True)
class LayerSteady:
    delta_m: float
    speed_m_per_s: float
    F_n_N: float
    F_p_N: float
    s_m: np.ndarray
    p_Pa: np.ndarray
    w_m: np.ndarray


def reference_faces_m(radius_m: float, half_width_m: float, fine_m: float = 0.000125,
                      wake_m: float = 0.0005) -> np.ndarray:
    """Uniform cells of ``fine_m`` on [-r, r], ``wake_m`` on [-S, -r] and [r, S]."""
    n_in = int(round(2 * radius_m / fine_m))
    n_out = int(math.ceil((half_width_m - radius_m) / wake_m))
    out = radius_m + wake_m * np.arange(1, n_out + 1)
    return np.concatenate([-out[::-1], np.linspace(-radius_m, radius_m, n_in + 1), out])


def steady_layer_contact(params, delta_m: float, speed_m_per_s: float, thickness_m: float,
                         faces_m: np.ndarray | None = None) -> LayerSteady:
    """Steady contact of the layer at indentation ``delta_m`` and speed v >= 0 (module doc)."""
    if speed_m_per_s < 0:
        raise ParameterError("steady_layer_contact: v >= 0 (the mirror image for v < 0)")
    r, L, h0 = params.radius_m, params.length_m, params.specimen_height_m
    faces = reference_faces_m(r, params.half_width_m) if faces_m is None else np.asarray(faces_m)
    s = 0.5 * (faces[1:] + faces[:-1])
    b = np.diff(faces)
    N = len(s)
    k = np.array(params.chain.stiffness_N_per_m) / SPECIMEN_AREA_M2
    c = np.array(params.chain.viscosity_Ns_per_m) / SPECIMEN_AREA_M2
    if speed_m_per_s == 0:
        E = np.eye(N) * np.sum(1.0 / k) / h0
    else:
        E = np.zeros((N, N))
        for ki, ci in zip(k, c):
            lam = ki / ci
            u_in = np.zeros(N)                   # u at the front face of the cell, per p
            for j in range(N - 1, -1, -1):       # from the front end backwards
                T = b[j] / speed_m_per_s
                a = math.exp(-lam * T)
                g = -math.expm1(-lam * T) / (lam * T)
                mean = u_in * g
                mean[j] += (1.0 - g) / ki
                E[j] += mean / h0
                u_in = u_in * a
                u_in[j] += (1.0 - a) / ki
    K = influence_matrix(faces, thickness_m, params.nu, params.kernel_h_m)
    C = K @ E                                    # w = C p
    fc = np.clip(faces, -r, r)
    G = 0.5 * (fc * np.sqrt(r * r - fc * fc) + r * r * np.arcsin(fc / r))
    drop = r - np.diff(G) / b                    # cell mean of r - sqrt(r^2 - s^2)
    under = (np.abs(faces[:-1]) <= r * (1 + 1e-12)) & (np.abs(faces[1:]) <= r * (1 + 1e-12))
    z = np.where(under, delta_m - drop, -np.inf)
    drop_face = r - np.sqrt(r * r - fc * fc)
    slope_int = -np.diff(drop_face)
    A = z > 0
    p = np.zeros(N)
    diag = np.abs(np.diag(C))
    seen = set()
    for _ in range(10 * N):
        p[:] = 0.0
        idx = np.flatnonzero(A)
        if len(idx):
            p[idx] = np.linalg.solve(C[np.ix_(idx, idx)], z[idx])
        gap = C @ p - z                           # >= 0 where no contact
        # the worst violation, as a displacement: a pulling cell (C_jj |p_j|) or a
        # penetrated one (|gap_j|); one change per iteration (bulk changes can cycle)
        pull = np.where(A & (p < 0), diag * -p, 0.0)
        pen = np.where(~A & under & (gap < 0), -gap, 0.0)
        tol = 1e-12 * max(delta_m, 1e-9)
        if max(pull.max(), pen.max()) <= tol:
            break
        key = A.tobytes()
        if key in seen:
            raise ParameterError("steady_layer_contact: the active set cycles")
        seen.add(key)
        if pull.max() >= pen.max():
            A[int(np.argmax(pull))] = False
        else:
            A[int(np.argmax(pen))] = True
    else:
        raise ParameterError("steady_layer_contact: active set did not settle")
    return LayerSteady(delta_m, speed_m_per_s, float(L * np.dot(p, b)),
                       float(-L * np.dot(p, slope_int)), s, p, C @ p)


def delta_for_force(params, F_n_N: float, speed_m_per_s: float, thickness_m: float,
                    faces_m: np.ndarray | None = None) -> LayerSteady:
    """The steady contact carrying ``F_n_N`` (secant iteration on delta; F_n is increasing)."""
    from scipy.optimize import brentq
    faces = reference_faces_m(params.radius_m, params.half_width_m) if faces_m is None \
        else faces_m
    cache = {}

    def f(d):
        res = steady_layer_contact(params, d, speed_m_per_s, thickness_m, faces)
        cache[d] = res
        return res.F_n_N - F_n_N

    lo, hi = 0.0, 1e-4                           # bracket by doubling (a deep trial contact
    while f(hi) < 0:                             # costs many active-set changes)
        lo, hi = hi, 2 * hi
        if hi > 0.5 * params.radius_m:
            raise ParameterError(f"steady_layer_contact: {F_n_N} N needs an indentation "
                                 f"beyond r/2")
    d = brentq(f, max(lo, 1e-9), hi, xtol=1e-10, rtol=1e-6)
    return cache.get(d) or steady_layer_contact(params, d, speed_m_per_s, thickness_m, faces)

