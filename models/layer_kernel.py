"""Surface compliance of the bonded tissue layer on a cell grid (docs/models.md 2.10).

The layer of the finite-element study (:mod:`lapcam.models.fe`): plane strain, thickness H,
fixed on its far side, unit Young's modulus, Poisson's ratio nu. For a grid of cells (faces
``f_0 < ... < f_N``) the cell influence matrix is

    K[i, j] = mean over cell i of the vertical surface displacement [m] under a uniform unit
              pressure (1 Pa) on cell j, per unit length of the capsule, at E = 1 Pa.

It is assembled from the FE's own surface kernel (:class:`lapcam.models.fe.layer.SurfaceKernel`,
the biquadratic layer solved once per thickness): the cell pressures are spread to the strip's
nodes as consistent nodal loads (the integrals of the quadratic edge shape functions over the
part of each edge the cell covers, ``B``), the nodal vertical displacements are ``G_yy B e``,
and the cell mean of the quadratic displacement field is ``B^T u / b_i`` (the same integrals):

    K = diag(1/b) B^T G_yy B.

A Galerkin projection of the FE's own surface response, so a cell grid that coincides with the
FE's elements reproduces the FE's elastic surface response exactly (to the kernel's far-field
interpolation). ``K`` has units m / Pa * Pa = m per unit "strain" e = p/E: with a creep strain
e [1] per cell the surface deflection is ``w = K e`` (the correspondence principle, see
:mod:`lapcam.models.tissue_layer`).

An independent reference for tests: :func:`strip_load_centre_displacement` integrates the
bonded layer's closed-form Fourier compliance (no finite elements).
"""

from __future__ import annotations

import hashlib
import math
import os
import tempfile
import zipfile
from functools import lru_cache
from pathlib import Path

import numpy as np
from scipy import sparse
from lapcam.models.errors import ParameterError

#: FE strip element size [m] of the kernels (9-node quads: nodes every h/2), the FE study's.
KERNEL_H_SURFACE_M = 0.00025
#: Largest element of the kernels' graded mesh [m] and its growth ratio (the FE study's).
KERNEL_H_MAX_M = 0.004
KERNEL_MESH_RATIO = 1.2
#: Uniformly meshed part of the kernel mesh either side of the load [m] (offsets within it are
#: exact kernel nodes; farther out the smooth far field is interpolated).
KERNEL_NEAR_M = 0.030
#: Distance from the kernel's reach to the domain's ends [m] (the FE study's end distance).
KERNEL_END_DISTANCE_M = 0.060
#: Smallest reach of a kernel [m]: the FE study's (its domain then spans 2 x 0.21 m).
KERNEL_MIN_REACH_M = 0.150


def _shape_integrals(xa: float, xb: float) -> np.ndarray:
    """Integrals over [xa, xb] (local coordinate in [0, 1]) of the quadratic edge shape
    functions N0 = (1-x)(1-2x), N1 = 4x(1-x), N2 = x(2x-1)."""
    def F(x):
        return np.array([x - 1.5 * x * x + 2.0 / 3.0 * x ** 3,
                         2.0 * x * x - 4.0 / 3.0 * x ** 3,
                         2.0 / 3.0 * x ** 3 - 0.5 * x * x])
    return F(xb) - F(xa)


def load_matrix(faces_m: np.ndarray, h_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Strip node indices (node k at x = k h/2, even k at element corners) and B[k, j] =
    integral over cell j of node k's shape function [m]."""
    faces = np.asarray(faces_m, float)
    m_lo = int(math.floor(faces[0] / h_m + 1e-9))
    m_hi = int(math.ceil(faces[-1] / h_m - 1e-9))
    nodes = np.arange(2 * m_lo, 2 * m_hi + 1)
    B = np.zeros((len(nodes), len(faces) - 1))
    for j in range(len(faces) - 1):
        a, b = faces[j], faces[j + 1]
        for m in range(int(math.floor(a / h_m + 1e-9)), int(math.ceil(b / h_m - 1e-9))):
            lo, hi = max(a, m * h_m), min(b, (m + 1) * h_m)
            if hi <= lo:
                continue
            w = h_m * _shape_integrals(lo / h_m - m, hi / h_m - m)
            k0 = 2 * m - nodes[0]
            B[k0:k0 + 3, j] += w
    return nodes, B


#: The environment variable of the FMU build cache's folder (lapcam.fmus.build_cache), whose
#: ``layer-kernels/`` keeps computed matrices between processes.
BUILD_CACHE_VARIABLE = "LAPCAM_BUILD_CACHE"
#: Source files whose code the matrices are computed by: with scikit-fem's version, part of
#: the disk cache's key.
_KERNEL_SOURCES = ("layer_kernel.py", "fe/layer.py", "fe/mesh.py")


def _disk_key(faces: tuple, thickness_m: float, nu: float, h_m: float) -> str:
    import skfem
    here = Path(__file__).resolve().parent
    digest = hashlib.sha256(f"scikit-fem {skfem.__version__}".encode())
    for name in _KERNEL_SOURCES:
        path = here / name
        digest.update(path.read_bytes() if path.exists() else name.encode())
    digest.update(np.asarray(faces, float).tobytes())
    digest.update(np.array([thickness_m, nu, h_m], float).tobytes())
    return digest.hexdigest()


def _disk_cache_path(key: str) -> Path | None:
    """Where a computed pair of matrices is kept between processes: under the FMU build
    cache's folder (``LAPCAM_BUILD_CACHE``, which ``make`` sets), in ``layer-kernels/``; None
    (no disk cache) when it is not set. Each thickness costs about 3 s of FE solves, and every
    stage and test that builds the layer model needs six of them."""
    folder = os.environ.get(BUILD_CACHE_VARIABLE, "").strip()
    return Path(folder) / "layer-kernels" / f"{key}.npz" if folder else None


def _read_cached(path: Path, n: int):
    """The cached pair, or None when the file is missing or not a pair of n x n matrices
    (a corrupt entry is recomputed and overwritten, never used)."""
    try:
        with np.load(path) as data:
            yy, yx = data["yy"], data["yx"]
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile):
        return None
    if yy.shape != (n, n) or yx.shape != (n, n) or not (np.all(np.isfinite(yy))
                                                        and np.all(np.isfinite(yx))):
        return None
    return yy, yx


def _write_cached(path: Path, yy: np.ndarray, yx: np.ndarray) -> None:
    """Atomically (a temporary file renamed into place); a cache that cannot be written is
    skipped, not an error: the matrices are correct without it."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz.tmp")
        with os.fdopen(fd, "wb") as f:
            np.savez(f, yy=yy, yx=yx)
        os.replace(tmp, path)
    except OSError:
        pass


@lru_cache(maxsize=64)
def _influence(faces: tuple, thickness_m: float, nu: float, h_m: float) \
        -> tuple[np.ndarray, np.ndarray]:
    path = _disk_cache_path(_disk_key(faces, thickness_m, nu, h_m))
    if path is not None:
        cached = _read_cached(path, len(faces) - 1)
        if cached is not None:
            return cached
    yy, yx = _compute_influence(faces, thickness_m, nu, h_m)
    if path is not None:
        _write_cached(path, yy, yx)
    return yy, yx


def _compute_influence(faces: tuple, thickness_m: float, nu: float, h_m: float) \
        -> tuple[np.ndarray, np.ndarray]:
    from lapcam.models.fe.layer import SurfaceKernel
    f = np.array(faces)
    nodes, B = load_matrix(f, h_m)
    reach = max((nodes[-1] - nodes[0]) * h_m / 2 + h_m, KERNEL_MIN_REACH_M)
    kernel = SurfaceKernel(thickness_m, h_m, min(KERNEL_NEAR_M, reach), reach,
                           KERNEL_END_DISTANCE_M, nu, max(KERNEL_H_MAX_M, h_m),
                           KERNEL_MESH_RATIO)
    G = kernel.matrix(nodes, nodes)
    b = np.diff(f)[:, None]
    # B^T G B through scipy's sparse products (B has 3 entries per column): their sums run in
    # one fixed order, where a dense BLAS product's order, and so its last bits, depends on the
    # number of BLAS threads (the exported FMUs' constants would then depend on it)
    Bs = sparse.csr_matrix(B)

    def project(g):
        return Bs.T @ (Bs.T @ g.T).T

    # vertical response to vertical loads (yy) and to horizontal loads (yx)
    return project(G[1::2, 1::2]) / b, project(G[1::2, 0::2]) / b


def influence_matrix(faces_m, thickness_m: float, nu: float,
                     h_m: float = KERNEL_H_SURFACE_M, component: str = "yy") -> np.ndarray:
    """K (N x N) of the cells between ``faces_m`` on a layer of ``thickness_m`` (module doc);
    ``component`` "yx": the vertical (+y) response to a horizontal (+x) unit traction."""
    if component not in ("yy", "yx"):
        raise ParameterError(f"component must be 'yy' or 'yx', got {component!r}")
    if not (isinstance(thickness_m, (int, float)) and math.isfinite(thickness_m)
            and thickness_m > 0):
        raise ParameterError(f"layer thickness must be a finite number > 0, got {thickness_m!r}")
    faces = tuple(float(x) for x in np.asarray(faces_m, float))
    if any(b <= a for a, b in zip(faces, faces[1:])):
        raise ParameterError("cell faces must increase strictly")
    return _influence(faces, round(float(thickness_m), 12), float(nu),
                      float(h_m))[0 if component == "yy" else 1].copy()


# ---- independent reference: the bonded layer's Fourier compliance --------------------------

def layer_compliance(k_per_m, thickness_m: float, nu: float, E_Pa: float = 1.0):
    """Vertical surface displacement per unit vertical traction at wavenumber k [m/Pa * m]:
    ``2 (1 - nu^2) / (E k) * L(k H)``, ``L(t) = (kappa sinh 2t - 2t) / (kappa cosh 2t + 2 t^2
    + (1 + kappa^2) / 2)``, kappa = 3 - 4 nu: plane strain, layer bonded to a rigid base
    (L -> 1: the half-space; L ~ t (1 - 2 nu) / (2 (1 - nu)^2) as t -> 0: the oedometer,
    H / M_oed)."""
    k = np.asarray(k_per_m, float)
    t = k * thickness_m
    kap = 3.0 - 4.0 * nu
    with np.errstate(over="ignore", invalid="ignore"):
        big = t > 15.0
        ts = np.where(big, 1.0, t)
        Ls = (kap * np.sinh(2 * ts) - 2 * ts) / (kap * np.cosh(2 * ts) + 2 * ts * ts
                                                 + 0.5 * (1 + kap * kap))
        # large t: sinh/cosh -> 1 up to exp(-4t) and 4 t^2 exp(-2t) terms
        Lb = 1.0 - (2 * t + 2 * t * t + 0.5 * (1 + kap * kap)) * 2 \
            * np.exp(-2 * np.minimum(t, 350)) / kap
        L = np.where(big, Lb, Ls)
    return 2.0 * (1.0 - nu * nu) / (E_Pa * k) * L


def strip_load_centre_displacement(half_width_m: float, thickness_m: float, nu: float,
                                   at_m: float = 0.0, pressure_Pa: float = 1.0,
                                   E_Pa: float = 1.0) -> float:
    """Surface displacement [m] at x = ``at_m`` under a uniform pressure on |x| < a of the
    bonded layer, from its Fourier compliance: ``w(x) = (1/pi) int_0^inf C(k) 2 sin(k a)/k
    cos(k x) dk`` (scipy quad, oscillatory weights; no finite elements)."""
    from scipy.integrate import quad
    a, H = float(half_width_m), float(thickness_m)

    def f(k):
        return layer_compliance(k, H, nu, E_Pa) / k if k > 0 else 0.0

    # 2 sin(ka) cos(kx) = sin(k(a+x)) + sin(k(a-x)); C(k)/k ~ 1/k^2 for large k
    total = 0.0
    for w in (a + at_m, a - at_m):
        if w == 0:
            continue
        sgn = math.copysign(1.0, w)
        w = abs(w)
        k_split = 50.0 / H
        # small k: C(k) -> H/M_oed, C/k * sin(kw) finite; integrate directly
        near = quad(lambda k: f(k) * math.sin(k * w) if k > 0 else
                    layer_compliance(1e-12, H, nu, E_Pa) * w, 0.0, k_split, limit=400)[0]
        far = quad(f, k_split, np.inf, weight="sin", wvar=w, limlst=200)[0]
        total += sgn * (near + far)
    return pressure_Pa * total / math.pi
